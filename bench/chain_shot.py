"""The chain shot's settings on held-out ArtManip pairs: time against yield.

Every action of each goal state ``task.sample_goal_states(1, seed)`` for seeds ``--first`` …
``--first + 8 * --batches - 1`` is reversed, 8 goal states (384 candidates) per call, once per
setting, side by side in one process (the settings see the same machine load). Each goal state is
paired with a target initial state (``task.sample_initial_states(1, seed + 100_000)``), as in a
beam search: settings marked *focus* pass the search's priority (the full shot for candidates
whose shot starts closer to the target than the goal state, ``ChainShotOptions.quick_give_up`` for the
others; ``beam_search(focus_shots=True)``). Reported per setting: seconds per 48-candidate
expansion, candidates that replay within the gap tolerance from a valid push at an admissible
state, those of them whose predecessor ranks closer to the target than the goal state
(*improving*: the ones that move a beam on), converged candidates, and within-tolerance and
improving candidates per second. Everything runs on one thread, as in a dataset worker. The
default goal states (32–47) are not the ones (0–15) the rules were read off.

Usage:
    python bench/chain_shot.py [--first 32] [--batches 2] [--json PATH]

Writes bench/results/chain_shot.json next to this file.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numba
import torch

import rtg
from rtg.machine import machine_info
from rtg.reverse import ChainShotOptions, ReverseSimulator
from rtg.search import GAP_TOLERANCE, rank

from reverse import within_tolerance  # bench/reverse.py, beside this file

BACK = {"slides": ()}  # the back-push start alone: beam_search's reverse simulator
QUICK = ChainShotOptions().quick_give_up
SETTINGS = {  # name: (ChainShotOptions settings, focus)
    "search: back, focus": (BACK, True),
    "back": (BACK, False),
    "back, no give-up, focus": ({**BACK, "give_up": ()}, True),
    "back, quick rule": ({**BACK, "give_up": QUICK}, False),
    "default: 3 starts": ({}, False),
    "3 starts, no give-up": ({"give_up": ()}, False),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--first", type=int, default=32, help="first goal-state seed")
    parser.add_argument("--batches", type=int, default=2, help="calls of 8 goal states each")
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "chain_shot.json")
    args = parser.parse_args()
    torch.set_num_threads(1)  # one thread, as each worker of recipes/generate.py --workers 2
    numba.set_num_threads(1)
    env = rtg.make_env("artmanip", num_envs=1, seed=0)
    warm = env.task.sample_goal_states(1, torch.Generator().manual_seed(10_000))
    ReverseSimulator(env).reverse(warm.expand(48, -1, -1).clone(), torch.arange(48))  # numba kernels load
    totals = {name: {"settings": dict(kw), "focus": focus, "s_per_expansion": 0.0,
                     "within_tolerance": 0, "improving": 0, "converged": 0} for name, (kw, focus) in SETTINGS.items()}
    for batch in range(args.batches):
        seeds = range(args.first + 8 * batch, args.first + 8 * (batch + 1))
        goal = torch.cat([env.task.sample_goal_states(1, torch.Generator().manual_seed(g)) for g in seeds])
        target = torch.cat([env.task.sample_initial_states(1, torch.Generator().manual_seed(g + 100_000))
                            for g in seeds])
        states, actions = goal.repeat_interleave(48, 0), torch.arange(48).repeat(len(seeds))
        aims = target.repeat_interleave(48, 0)
        here = rank(states, aims)

        def priority(start: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
            return rank(start, aims[rows]) < here[rows]

        for name, (kw, focus) in SETTINGS.items():
            t0 = time.perf_counter()
            out = ReverseSimulator(env, chain=ChainShotOptions(**kw)).reverse(states, actions,
                                                                           priority=priority if focus else None)
            wall = (time.perf_counter() - t0) / len(seeds)
            ok = within_tolerance(env, out)
            improving = ok & (rank(out["prev_state"], aims) < here)
            total = totals[name]
            total["s_per_expansion"] += wall / args.batches
            total["within_tolerance"] += int(ok.sum())
            total["improving"] += int(improving.sum())
            total["converged"] += int(out["converged"].sum())
            print(f"goals {seeds.start}-{seeds.stop - 1}  {name:>24}  {wall:5.2f} s / 48  ≤ {GAP_TOLERANCE}: "
                  f"{int(ok.sum()):>3} (improving {int(improving.sum()):>2})  "
                  f"converged {int(out['converged'].sum()):>3}",
                  flush=True)
    candidates = 48 * 8 * args.batches
    print(f"\n{'setting':>24} {'s / 48':>7} {'≤ 0.02':>7} {'improving':>10} {'conv':>5} {'≤ 0.02 / s':>11}"
          f" {'improving / s':>14}   ({candidates} candidates)")
    for name, t in totals.items():
        seconds = t["s_per_expansion"] * candidates / 48
        t["within_tolerance_per_s"], t["improving_per_s"] = t["within_tolerance"] / seconds, t["improving"] / seconds
        print(f"{name:>24} {t['s_per_expansion']:>7.2f} {t['within_tolerance']:>7} {t['improving']:>10} "
              f"{t['converged']:>5} {t['within_tolerance_per_s']:>11.2f} {t['improving_per_s']:>14.2f}")
    report = {"command": f"python bench/chain_shot.py --first {args.first} --batches {args.batches}",
              "machine": machine_info(), "candidates": candidates, "settings": totals}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
