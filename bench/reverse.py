"""Reverse-simulator benchmark: one 48-candidate expansion (every action of a goal state) per task.

For each task and each of ``--goals`` goal states (``task.sample_goal_states``), all 48 discrete
actions are reversed in one batched ``ReverseSimulator.reverse`` call. Reported: wall time,
ms per candidate, converged / infeasible / iteration-cap counts, SQP iterations of converged
candidates (median, max), constraint violation and replay gap (median over converged), and
whether any predecessor overlaps or is non-finite. (The block-tridiagonal solver itself is
benchmarked by ``bench/linalg.py``.)

Usage:
    python bench/reverse.py [--tasks gathering sorting artmanip] [--goals 1] [--max-iterations 100]

Writes bench/results/reverse.json next to this file.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch

import rtg
from rtg.reverse import STATUS, ReverseSimulator, SQPOptions


def expansion(task: str, goal_seed: int, max_iterations: int) -> dict:
    env = rtg.make_env(task, num_envs=1, seed=0)
    goal = env.task.sample_goal_states(1, torch.Generator().manual_seed(goal_seed))
    rs = ReverseSimulator(env, SQPOptions(max_iterations=max_iterations))
    states, actions = goal.expand(env.num_actions, -1, -1).clone(), torch.arange(env.num_actions)
    t0 = time.perf_counter()
    out = rs.reverse(states, actions)
    wall = time.perf_counter() - t0
    conv = out["converged"]
    counts = {name: int((out["status"] == i).sum()) for i, name in enumerate(STATUS)}
    med = lambda t: statistics.median(t.tolist()) if t.numel() else None
    return {
        "task": task, "goal_seed": goal_seed, "candidates": env.num_actions, "wall_s": wall,
        "ms_per_candidate": 1e3 * wall / env.num_actions, **counts,
        "iterations_median": med(out["iterations"][conv].double()),
        "iterations_max": int(out["iterations"].max()),
        "violation_median": med(out["constraint_violation"][conv]),
        "gap_median": med(out["gap"][conv]), "gap_max": float(out["gap"][conv].max()) if conv.any() else None,
        "overlapping_predecessors": int(env.task.overlaps(out["prev_state"]).sum()),
        "non_finite": bool(~torch.isfinite(out["prev_state"]).all()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(rtg.TASKS), choices=rtg.TASKS)
    parser.add_argument("--goals", type=int, default=1)
    parser.add_argument("--max-iterations", type=int, default=100)
    args = parser.parse_args()
    rows = []
    print(f"{'task':>10} {'wall s':>7} {'ms/cand':>8} {'conv':>5} {'infeas':>6} {'cap':>4} {'its med':>7} "
          f"{'gap med':>9} {'overlap':>7}")
    for task in args.tasks:
        for g in range(args.goals):
            r = expansion(task, g, args.max_iterations)
            rows.append(r)
            gap = "-" if r["gap_median"] is None else f"{r['gap_median']:.1e}"
            its = "-" if r["iterations_median"] is None else f"{r['iterations_median']:.0f}"
            print(f"{task:>10} {r['wall_s']:>7.2f} {r['ms_per_candidate']:>8.1f} {r['converged']:>5} "
                  f"{r['infeasible']:>6} {r['iteration_cap']:>4} {its:>7} {gap:>9} {r['overlapping_predecessors']:>7}",
                  flush=True)
    out = Path(__file__).parent / "results" / "reverse.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"command": f"python bench/reverse.py --goals {args.goals} --max-iterations "
                                          f"{args.max_iterations}",
                               "machine": platform.processor() or platform.machine(), "results": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
