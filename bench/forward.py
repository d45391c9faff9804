"""Forward push benchmark: ms per env-action of ``rtg.sim.push`` (compiled and torch backends)
versus pybox2d on the same pushes.

Scene: the pusher and six mixed convex objects (``rtg.sim.mixed_scene``), random collision-free
placements, random discrete push actions (object, one of 8 directions), stride 2.0, h sub-steps.
Box2D: the same start states and the same pusher start points (our α rule), a kinematic pusher
driven at constant speed for 1 s at 60 Hz, friction joints for table friction; timed per push
with world construction excluded.

Hinges: ArtManip's scene (a chain of six hinged links), ``--hinge-batch`` start states from p(s0) and random
actions, compiled pushes with and without the hinges' second-order correction
(``NewtonOptions.hinge_correction``): ms per action, Newton iterations per sub-step, and how many
pushes end within 1e-6 of each other (the rest took the other branch at a buckling point).

Usage:
    python bench/forward.py [--batches 1 16 64 256] [--substeps 10] [--repeats 3] [--hinge-batch 64]

Writes bench/results/forward.json next to this file.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from pathlib import Path

import torch

import rtg
from rtg.machine import machine_info
from rtg.sim import NewtonOptions, Simulator, mixed_scene, push, pusher_start, random_placements


def random_actions(n: int, n_objects: int, gen: torch.Generator):
    body = torch.randint(1, n_objects + 1, (n,), generator=gen)
    angle = torch.randint(0, 8, (n,), generator=gen).to(torch.float64) * (2 * math.pi / 8)
    return body, angle


def time_ours(sim: Simulator, state, body, angle, substeps: int, repeats: int, backend: str) -> dict:
    push(sim, state, body, angle, substeps=substeps, backend=backend)  # warm-up (and numba compile)
    times, iters, conv = [], [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = push(sim, state, body, angle, substeps=substeps, backend=backend)
        times.append(time.perf_counter() - t0)
        iters.append(out.newton_iterations.double().mean().item() / substeps)
        conv.append(out.converged.double().mean().item())
    wall = statistics.median(times)
    return {"wall_s": wall, "ms_per_env_action": 1e3 * wall / state.shape[0],
            "newton_iterations_per_substep": statistics.median(iters), "converged_fraction": min(conv)}


def time_box2d(sim: Simulator, state: torch.Tensor, body: torch.Tensor, angle: torch.Tensor, stride: float) -> dict | None:
    try:
        from rtg.sim.box2d import Box2DWorld
    except ImportError:
        return None
    direction = torch.stack([torch.cos(angle), torch.sin(angle)], -1)
    start = pusher_start(sim, state, body, direction)
    worlds = [Box2DWorld(sim.scene, state[k], friction=sim.friction) for k in range(state.shape[0])]
    t0 = time.perf_counter()
    for k, world in enumerate(worlds):
        world.push(tuple(start[k].tolist()), tuple((stride * direction[k]).tolist()))
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "ms_per_env_action": 1e3 * wall / state.shape[0]}


def hinges(batch: int, substeps: int, repeats: int, seed: int) -> dict:
    """ArtManip pushes from p(s0), compiled, with and without the hinge correction."""
    env = rtg.make_env("artmanip", num_envs=batch, seed=seed)
    state = env.reset()["state"].double()
    body, angle = random_actions(batch, env.sim.num_bodies - 1, torch.Generator().manual_seed(seed))
    rows, ends = {}, {}
    for correction in (True, False):
        sim = Simulator(env.sim.scene, newton=NewtonOptions(hinge_correction=correction))
        rows[correction] = time_ours(sim, state, body, angle, substeps, repeats, "compiled")
        ends[correction] = push(sim, state, body, angle, substeps=substeps).state
    same = (ends[True] - ends[False])[..., :3].abs().amax((1, 2)) < 1e-6
    return {"scene": "artmanip", "batch": batch, "corrected": rows[True], "plain": rows[False],
            "speedup": rows[False]["wall_s"] / rows[True]["wall_s"], "same_end_fraction": same.double().mean().item()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64, 256])
    parser.add_argument("--substeps", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--hinge-batch", type=int, default=64, help="ArtManip pushes for the hinge-correction rows")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "forward.json")
    args = parser.parse_args()

    sim = Simulator(mixed_scene(), device=args.device)
    gen = torch.Generator().manual_seed(args.seed)
    rows = []
    print(f"{'batch':>6} {'compiled ms':>12} {'torch ms':>9} {'newton it/sub':>14} {'converged':>10} "
          f"{'box2d ms':>9} {'compiled/box2d':>15} {'torch/box2d':>12}")
    for batch in args.batches:
        state = random_placements(sim, batch, gen, half_width=3.2)
        body, angle = random_actions(batch, sim.num_bodies - 1, gen)
        fast = time_ours(sim, state, body, angle, args.substeps, args.repeats, "compiled")
        ref = time_ours(sim, state, body, angle, args.substeps, max(1, args.repeats // 2) if batch > 64 else args.repeats, "torch")
        b2 = time_box2d(sim, state, body, angle, 2.0)
        r = {"batch": batch, "compiled": fast, "torch": ref,
             "box2d_ms_per_env_action": b2["ms_per_env_action"] if b2 else None}
        r["ratio_compiled_over_box2d"] = fast["ms_per_env_action"] / b2["ms_per_env_action"] if b2 else None
        r["ratio_torch_over_box2d"] = ref["ms_per_env_action"] / b2["ms_per_env_action"] if b2 else None
        rows.append(r)
        b2_ms = f"{r['box2d_ms_per_env_action']:9.3f}" if b2 else f"{'n/a':>9}"
        c_ratio = f"{r['ratio_compiled_over_box2d']:15.2f}" if b2 else f"{'n/a':>15}"
        t_ratio = f"{r['ratio_torch_over_box2d']:12.1f}" if b2 else f"{'n/a':>12}"
        print(f"{batch:>6} {fast['ms_per_env_action']:12.3f} {ref['ms_per_env_action']:9.2f} "
              f"{fast['newton_iterations_per_substep']:14.2f} {fast['converged_fraction']:10.3f} {b2_ms} {c_ratio} {t_ratio}")
    hinged = hinges(args.hinge_batch, args.substeps, args.repeats, args.seed)
    print(f"\nArtManip (hinged chain), batch {hinged['batch']}, compiled: with the hinge correction "
          f"{hinged['corrected']['ms_per_env_action']:.3f} ms, {hinged['corrected']['newton_iterations_per_substep']:.2f} "
          f"it/sub | without {hinged['plain']['ms_per_env_action']:.3f} ms, "
          f"{hinged['plain']['newton_iterations_per_substep']:.2f} it/sub | {hinged['speedup']:.2f}x, "
          f"{100 * hinged['same_end_fraction']:.0f} % same ends")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"command": "python bench/forward.py " + " ".join(
                f"--{k} {' '.join(map(str, v)) if isinstance(v, list) else v}" for k, v in vars(args).items() if k != "out"),
            "machine": machine_info(),
            "substeps": args.substeps, "stride": 2.0, "scene": "mixed_scene (pusher + 6 objects)"}
    args.out.write_text(json.dumps({"meta": meta, "rows": rows, "hinges": hinged}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
