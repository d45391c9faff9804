"""The exact polygon overlap test in torch and in numba, where the env calls it: its resets and pushes.

Each reset of an env draws a collision-free state body by body, testing every draw against the bodies
placed before it (``rtg.sim.place_bodies``), and each push checks that the pusher starts clear of
every body (``rtg.sim.push.pusher_overlaps``): many calls on small batches, where torch's per-operation
cost outweighs the arithmetic. Both tests run interleaved round by round on one thread, on the same
states and draws; the table gives median milliseconds per call and whether every answer agreed.

Usage:
    OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 python bench/overlap.py [--rounds 9] [--tasks gathering sorting]

Writes bench/results/overlap.json next to this file.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

import rtg
from rtg.machine import machine_info
from rtg.sim import polygons_overlap
from rtg.sim.geometry import polygons_overlap_compiled

PLACEMENT, PUSH = sys.modules["rtg.sim.placement"], sys.modules["rtg.sim.push"]


def timed(call, repeats: int) -> float:
    """Median milliseconds of ``call(i)`` over ``i = 0 … repeats - 1``."""
    times = []
    for i in range(repeats):
        tic = time.perf_counter()
        call(i)
        times.append(time.perf_counter() - tic)
    return 1000 * statistics.median(times)


def reset(env, count: int):
    """A reset's draws from seed ``i``, so both tests time the same draws."""
    def call(i: int) -> torch.Tensor:
        env.rng.manual_seed(i)
        return env._initial_states(count)
    return call


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=9)
    parser.add_argument("--repeats", type=int, default=20, help="calls per round")
    parser.add_argument("--tasks", nargs="+", default=["gathering", "sorting"], choices=rtg.TASKS)
    parser.add_argument("--envs", type=int, default=32, help="the batch of the pusher check (the recipe's envs)")
    parser.add_argument("--resets", type=int, default=2, help="envs reset per call (about 2 per step late in a run)")
    args = parser.parse_args()
    tests = {"torch": polygons_overlap, "numba": polygons_overlap_compiled}
    rows = []
    print(f"{'task':>10} {'call':>16} {'torch ms':>9} {'numba ms':>9} {'speed-up':>9} {'same':>5}")
    for task in args.tasks:
        env = rtg.make_env(task, num_envs=args.envs, seed=0)
        if env.sim.scene.joints:
            raise SystemExit(f"{task}: its resets build the chain from its hinges, not by placement; pick another")
        state = env.task.sample_initial_states(args.envs, torch.Generator().manual_seed(1))
        state[:, 0, :2] = state[:, 1, :2] - 0.8  # the pusher near (and sometimes in) the first object
        answers, times = {}, {"reset": {k: [] for k in tests}, "pusher_overlaps": {k: [] for k in tests}}
        for _ in range(args.rounds):
            for name, test in tests.items():
                PLACEMENT.polygons_overlap_compiled = PUSH.polygons_overlap_compiled = test
                answers[name] = (reset(env, 64)(0), PUSH.pusher_overlaps(env.sim, state))
                times["reset"][name].append(timed(reset(env, args.resets), args.repeats))
                times["pusher_overlaps"][name].append(timed(lambda i: PUSH.pusher_overlaps(env.sim, state), args.repeats))
        PLACEMENT.polygons_overlap_compiled = PUSH.polygons_overlap_compiled = polygons_overlap_compiled
        same = all(torch.equal(a, b) for a, b in zip(answers["torch"], answers["numba"]))
        for call, per in times.items():
            med = {k: statistics.median(v) for k, v in per.items()}
            rows.append({"task": task, "call": call, "torch_ms": med["torch"], "numba_ms": med["numba"], "same": same})
            print(f"{task:>10} {call:>16} {med['torch']:>9.3f} {med['numba']:>9.3f} "
                  f"{med['torch'] / med['numba']:>8.1f}x {str(same):>5}")
    out = Path(__file__).parent / "results" / "overlap.json"
    out.write_text(json.dumps({"machine": machine_info(), "threads": torch.get_num_threads(), "rounds": args.rounds,
                               "repeats": args.repeats, "envs": args.envs, "resets": args.resets, "rows": rows},
                              indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
