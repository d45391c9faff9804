"""Learning curves (mean ± std over seeds) and a summary table from training logs.

    python recipes/plot.py --runs results/gathering [--metric success_rate]

Reads every ``<runs>/<method>-<algo>/seed*/metrics.jsonl`` written by ``recipes/train.py``; writes
``<runs>/<metric>.png`` (one curve per method, the band is ± one std over seeds) and
``<runs>/summary.csv`` (one row per run: method, seed, env interactions, gradient steps, final
success rate, episode length and return, and the CPU and precision the run's ``run.json``
records, ``unrecorded`` for runs from before it). The x axis is the run's budget in interactions: for the
offline methods (BC, CQL), which never interact, the gradient steps an online run of that many
interactions takes.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

METRICS = ("success_rate", "episode_length", "return")


def budget(row: dict) -> int:
    """The row's x coordinate (logs written before the budget column have only ``interactions``)."""
    return row.get("budget", row["interactions"])


def label(run_dir: str) -> str:
    """``rtg-ddqn`` for ``rtg-ddqn``, plain ``ddqn`` for ``vanilla-ddqn`` (the paper's names)."""
    method, _, algo = run_dir.partition("-")
    return algo if method == "vanilla" else run_dir


def read_runs(root: Path) -> tuple[dict[str, dict[int, list[dict]]], dict[tuple[str, int], Path]]:
    """``{method label: {seed: rows}}`` for every run under ``root``, and each run's folder."""
    runs: dict[str, dict[int, list[dict]]] = {}
    folders: dict[tuple[str, int], Path] = {}
    for log in sorted(root.glob("*/seed*/metrics.jsonl")):
        rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
        if rows:
            method, seed = label(log.parent.parent.name), int(log.parent.name.removeprefix("seed"))
            runs.setdefault(method, {})[seed] = rows
            folders[method, seed] = log.parent
    return runs, folders


def machine(run: Path) -> tuple[str, str]:
    """``(CPU model with its bf16 flags, precision)`` of the run at ``run`` (its ``run.json``)."""
    info = run / "run.json"
    if not info.exists():
        return "unrecorded", "unrecorded"
    saved = json.loads(info.read_text())
    cpu = saved["machine"]
    flags = [f for f in cpu["cpu_flags"] if f.startswith(("amx", "avx512"))] or ["no avx512 / amx"]
    return f"{cpu['cpu']} ({', '.join(flags)})", saved["precision"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=Path, default=Path("results/gathering"))
    parser.add_argument("--metric", choices=METRICS, default="success_rate")
    args = parser.parse_args()
    runs, folders = read_runs(args.runs)
    if not runs:
        parser.error(f"no metrics.jsonl under {args.runs}/<method>-<algo>/seed*/")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for method, seeds in sorted(runs.items()):
        steps = sorted(set.intersection(*(set(map(budget, rows)) for rows in seeds.values())))
        values = np.array([[next(r[args.metric] for r in rows if budget(r) == s) for s in steps]
                           for rows in seeds.values()])
        mean, std = values.mean(0), values.std(0)
        ax.plot(steps, mean, label=f"{method} ({len(seeds)} seed{'s' if len(seeds) > 1 else ''})")
        ax.fill_between(steps, mean - std, mean + std, alpha=0.25)
    ax.set_xlabel("environment interactions (offline methods: gradient steps × train frequency)")
    ax.set_ylabel(args.metric.replace("_", " "))
    ax.set_title(args.runs.name)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out = args.runs / f"{args.metric}.png"
    fig.savefig(out, dpi=120)

    with (args.runs / "summary.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "seed", "interactions", "grad_steps", *METRICS, "cpu", "precision"])
        for method, seeds in sorted(runs.items()):
            for seed, rows in sorted(seeds.items()):
                last, folder = rows[-1], folders[method, seed]
                w.writerow([method, seed, last["interactions"], last["grad_steps"], *(last[m] for m in METRICS),
                            *machine(folder)])
    print(f"wrote {out} and {args.runs / 'summary.csv'}")


if __name__ == "__main__":
    main()
