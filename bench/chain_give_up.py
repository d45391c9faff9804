"""The chain shot's give-up rule on held-out ArtManip goal states: time against yield.

Every action of each goal state ``task.sample_goal_states(1, seed)`` for seeds ``--first`` …
``--first + 8 * --batches - 1`` is reversed, 8 goal states (384 candidates) per call, once per
``ReverseSimulator(chain_give_up=...)`` rule, side by side in one process (the rules see the same
machine load). Reported per rule: seconds per 48-candidate expansion, candidates that replay within
the gap tolerance from a valid push at an admissible state, and converged candidates. The default
goal states (32–47) are not the ones (0–15) the default rule was read off.

Usage:
    python bench/chain_give_up.py [--first 32] [--batches 2] [--json PATH]

Writes bench/results/chain_give_up.json next to this file.
"""

from __future__ import annotations

import argparse
import inspect
import json
import platform
import time
from pathlib import Path

import torch

import rtg
from rtg.reverse import ReverseSimulator
from rtg.search import GAP_TOLERANCE

from reverse import within_tolerance  # bench/reverse.py, beside this file

DEFAULT = inspect.signature(ReverseSimulator).parameters["chain_give_up"].default
RULES = {"default": DEFAULT, "10:1.0 20:0.5": ((10, 1.0), (20, 0.5)), "none": ()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--first", type=int, default=32, help="first goal-state seed")
    parser.add_argument("--batches", type=int, default=2, help="calls of 8 goal states each")
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "chain_give_up.json")
    args = parser.parse_args()
    env = rtg.make_env("artmanip", num_envs=1, seed=0)
    warm = env.task.sample_goal_states(1, torch.Generator().manual_seed(10_000))
    ReverseSimulator(env).reverse(warm.expand(48, -1, -1).clone(), torch.arange(48))  # numba kernels load
    totals = {name: {"rule": rule, "s_per_expansion": 0.0, "within_tolerance": 0, "converged": 0}
              for name, rule in RULES.items()}
    for batch in range(args.batches):
        seeds = range(args.first + 8 * batch, args.first + 8 * (batch + 1))
        goal = torch.cat([env.task.sample_goal_states(1, torch.Generator().manual_seed(g)) for g in seeds])
        states, actions = goal.repeat_interleave(48, 0), torch.arange(48).repeat(len(seeds))
        for name, rule in RULES.items():
            t0 = time.perf_counter()
            out = ReverseSimulator(env, chain_give_up=rule).reverse(states, actions)
            wall = (time.perf_counter() - t0) / len(seeds)
            ok = within_tolerance(env, out)
            total = totals[name]
            total["s_per_expansion"] += wall / args.batches
            total["within_tolerance"] += int(ok.sum())
            total["converged"] += int(out["converged"].sum())
            print(f"goals {seeds.start}-{seeds.stop - 1}  {name:>14}  {wall:5.2f} s / 48  "
                  f"≤ {GAP_TOLERANCE}: {int(ok.sum()):>3}  converged {int(out['converged'].sum()):>3}", flush=True)
    candidates = 48 * 8 * args.batches
    print(f"\n{'rule':>14} {'s / 48':>7} {'≤ 0.02':>7} {'conv':>5}   ({candidates} candidates)")
    for name, t in totals.items():
        print(f"{name:>14} {t['s_per_expansion']:>7.2f} {t['within_tolerance']:>7} {t['converged']:>5}")
    report = {"command": f"python bench/chain_give_up.py --first {args.first} --batches {args.batches}",
              "machine": platform.processor() or platform.machine(), "candidates": candidates, "rules": totals}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
