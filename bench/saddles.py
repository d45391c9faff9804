"""Why some converged reverse steps replay elsewhere: saddles of the sub-step potential.

Samples ``--count`` rows of an RTG dataset whose candidate converged but replayed more than
``--tolerance`` from its successor node, and as many that replayed exactly (gap ≤ 1e-6), reverses
each (node, action) again with the current :class:`~rtg.reverse.ReverseSimulator` and counts the
statuses: a step whose trajectory sits at a saddle of some sub-step's potential comes back
``saddle``. On a dataset generated before the saddle test existed it tells how many of its misses
were saddles; on one generated with it, how many misses the test leaves that are not.

Usage:
    python bench/saddles.py [--dataset data/gathering] [--count 24] [--seed 0]

Writes bench/results/saddles.json next to this file.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

import rtg
from rtg.machine import machine_info
from rtg.reverse import STATUS, ReverseSimulator
from rtg.search import GAP_TOLERANCE, load_dataset, read_metadata


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, default=Path("data/gathering"))
    parser.add_argument("--count", type=int, default=24)
    parser.add_argument("--tolerance", type=float, default=GAP_TOLERANCE)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    task = read_metadata(args.dataset)["task"]
    data = load_dataset(args.dataset, task)
    rs = ReverseSimulator(rtg.make_env(task, seed=0))
    linked = data["converged"] & (data["parent"] >= 0)  # the successor node is a stored state
    groups = {"missed": linked & (data["gap"] > args.tolerance), "exact": linked & (data["gap"] <= 1e-6)}
    gen = torch.Generator().manual_seed(args.seed)
    results = {}
    print(f"{'group':>7} {'rows':>5} " + " ".join(f"{s:>13}" for s in STATUS) + f" {'gap > tol now':>13}")
    for name, mask in groups.items():
        rows = mask.nonzero().squeeze(-1)
        rows = rows[torch.randperm(rows.numel(), generator=gen)[:args.count]]
        out = rs.reverse(data["state"][data["parent"][rows]], data["action"][rows])
        counts = {s: int((out["status"] == i).sum()) for i, s in enumerate(STATUS)}
        results[name] = {"rows": rows.numel(), **counts, "gap_above_tolerance": int((out["gap"] > args.tolerance).sum())}
        print(f"{name:>7} {rows.numel():>5} " + " ".join(f"{counts[s]:>13}" for s in STATUS)
              + f" {results[name]['gap_above_tolerance']:>13}")
    out_file = Path(__file__).parent / "results" / "saddles.json"
    out_file.parent.mkdir(exist_ok=True)
    out_file.write_text(json.dumps({"command": f"python bench/saddles.py --dataset {args.dataset} --count {args.count} "
                                               f"--seed {args.seed}", "machine": machine_info(),
                                    "results": results}, indent=2))
    print(f"wrote {out_file}")


if __name__ == "__main__":
    main()
