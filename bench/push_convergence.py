"""Push convergence: how often Newton stops at its iteration cap, and what that leaves behind.

Random discrete pushes are chained from each task's initial states (an episode of a random policy,
every env in one batch) once per Newton iteration cap (:class:`rtg.sim.NewtonOptions`
``max_iterations``). Counted per cap: pushes whose sub-steps did not all converge, states the task
does not admit afterwards (overlap, or a hinge open beyond ``HINGE_TOLERANCE``), the widest hinge
gap, Newton iterations and wall time per push. On the hinged chain a sub-step that jams the links
can need a few hundred iterations: stopped early, it returns poses with a hinge torn open, and the
chain stays jammed for the rest of the episode.

Usage:
    python bench/push_convergence.py [--tasks gathering sorting artmanip] [--envs 128] [--steps 60]
                                     [--caps 100 1000]

Writes bench/results/push_convergence.json (a row per task).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import torch

import rtg
from rtg.envs.dynamics import decode_discrete
from rtg.envs.tasks.base import HINGE_TOLERANCE
from rtg.sim import drive_pusher, pusher_start

from task_results import write_task_rows  # bench/task_results.py, beside this file


def chained_pushes(task: str, envs: int, steps: int, cap: int, seed: int) -> dict:
    """Counts over ``steps`` random pushes of ``envs`` chained episodes at iteration cap ``cap``."""
    env = rtg.make_env(task)
    sim, dyn = env.sim, env.dynamics
    sim.newton = dataclasses.replace(sim.newton, max_iterations=cap)
    generator = torch.Generator().manual_seed(seed)
    state = env.task.sample_initial_states(envs, generator)
    pushes = unconverged = inadmissible = iterations = 0
    widest, seconds = 0.0, 0.0
    for _ in range(steps):
        action = torch.randint(env.action_spec.space.n, (envs,), generator=generator)
        body, angle = decode_discrete(action, env.task.num_objects)
        direction = torch.stack([torch.cos(angle), torch.sin(angle)], -1)
        t0 = time.perf_counter()
        out = drive_pusher(sim, state, pusher_start(sim, state, body, direction), dyn.stride * direction,
                           dyn.substeps)
        seconds += time.perf_counter() - t0
        pushes += int(out.valid.sum())
        unconverged += int((out.valid & ~out.converged).sum())
        iterations += int(out.newton_iterations.sum())
        inadmissible += int((~env.task.admissible(out.state)).sum())
        widest = max([widest, *env.task.hinge_separation(out.state).flatten().tolist()])
        state = out.state
    return {"pushes": pushes, "unconverged": unconverged, "inadmissible_states": inadmissible,
            "states": envs * steps, "widest_hinge_gap": widest, "iterations_per_push": iterations / max(pushes, 1),
            "ms_per_push": 1e3 * seconds / max(pushes, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", choices=rtg.TASKS, default=list(rtg.TASKS))
    parser.add_argument("--envs", type=int, default=128, help="episodes pushed side by side")
    parser.add_argument("--steps", type=int, default=60, help="pushes per episode")
    parser.add_argument("--caps", type=int, nargs="+", default=[100, 1000], help="Newton iteration caps compared")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.envs < 1 or args.steps < 1 or min(args.caps) < 1:
        parser.error("--envs, --steps and every --caps value must be >= 1")
    print(f"{'task':>10} {'cap':>5} {'pushes':>7} {'unconverged':>11} {'inadmissible':>12} {'widest gap':>10} "
          f"{'it/push':>8} {'ms/push':>8}   (hinge tolerance {HINGE_TOLERANCE})")
    rows = []
    for task in args.tasks:
        row = {"task": task, "envs": args.envs, "steps": args.steps, "by_cap": {}}
        chained_pushes(task, 2, 1, args.caps[0], args.seed)  # warm-up (numba compilation), untimed
        for cap in args.caps:
            r = row["by_cap"][str(cap)] = chained_pushes(task, args.envs, args.steps, cap, args.seed)
            print(f"{task:>10} {cap:>5} {r['pushes']:>7} {r['unconverged']:>11} {r['inadmissible_states']:>12} "
                  f"{r['widest_hinge_gap']:>10.1e} {r['iterations_per_push']:>8.1f} {r['ms_per_push']:>8.2f}",
                  flush=True)
        rows.append(row)
    write_task_rows("push_convergence", rows, "python bench/push_convergence.py " + " ".join(sys.argv[1:]))


if __name__ == "__main__":
    main()
