"""Learning curves (mean ± std over seeds) and a summary table from training logs.

    python recipes/plot.py --runs results/best/gathering [--metric success_rate]

Reads every ``<runs>/<method>-<algo>/seed*/metrics.jsonl`` written by ``recipes/train.py``; writes
``<runs>/<metric>.png`` (one curve per method, the band is ± one std over seeds; dashed where only some
seeds have reached the budget) and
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
    return row["budget"] if "budget" in row else row["interactions"]


def label(run_dir: str) -> str:
    """``rtg-ddqn`` for ``rtg-ddqn``, plain ``ddqn`` for ``vanilla-ddqn`` (the paper's names)."""
    method, _, algo = run_dir.partition("-")
    return algo if method == "vanilla" else run_dir


def read_log(log: Path) -> list[dict]:
    """The evaluation rows of one run's ``metrics.jsonl``; none if it is not there."""
    return [json.loads(line) for line in log.read_text().splitlines() if line.strip()] if log.exists() else []


def read_runs(root: Path) -> tuple[dict[str, dict[int, list[dict]]], dict[tuple[str, int], Path]]:
    """``{method label: {seed: rows}}`` for every run under ``root``, and each run's folder."""
    runs: dict[str, dict[int, list[dict]]] = {}
    folders: dict[tuple[str, int], Path] = {}
    for log in sorted(root.glob("*/seed*/metrics.jsonl")):
        rows = read_log(log)
        if rows:
            method, seed = label(log.parent.parent.name), int(log.parent.name.removeprefix("seed"))
            runs.setdefault(method, {})[seed] = rows
            folders[method, seed] = log.parent
    return runs, folders


def machine(run: Path) -> tuple[str, str]:
    """``(CPU, precision)`` of the run at ``run`` (its ``run.json``): the CPU model, family and bf16 flags, and
    where the run was resumed on another CPU, each with the budget it took over at."""
    info = run / "run.json"
    if not info.exists():
        return "unrecorded", "unrecorded"
    saved = json.loads(info.read_text())

    def name(cpu: dict) -> str:
        flags = [f for f in cpu["cpu_flags"] if f.startswith(("amx", "avx512"))] or ["no avx512 / amx"]
        return " ".join(filter(None, [cpu["cpu"], cpu.get("cpu_id")])) + f" ({', '.join(flags)})"

    sessions = saved.get("sessions", [])
    if not sessions or sessions[0]["from_budget"] > 0:  # (begun before run.json recorded its starts: its first)
        sessions = [{"machine": saved["machine"], "from_budget": 0}, *sessions]
    parts: list[tuple[str, int]] = []  # (CPU, budget from which it trained the run), a new one at each change
    for session in sessions:
        if not parts or parts[-1][0] != name(session["machine"]):
            parts.append((name(session["machine"]), session["from_budget"]))
    return " then ".join(cpu + (f" from {start}" if start else "") for cpu, start in parts), saved["precision"]


def curve(seeds: dict[int, list[dict]], metric: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(budgets, mean, std, seeds counted)`` of ``metric`` over the seeds that reached each budget."""
    steps = sorted(set().union(*(map(budget, rows) for rows in seeds.values())))
    values = [[r[metric] for rows in seeds.values() for r in rows if budget(r) == s] for s in steps]
    return (np.array(steps), np.array([np.mean(v) for v in values]), np.array([np.std(v) for v in values]),
            np.array([len(v) for v in values]))


BOUNDS = {"success_rate": (0.0, 1.0), "return": (0.0, 1.0)}  # (a 0/1 reward at the goal: the return is the success)


def draw(panels: dict[str, dict[str, dict[int, list[dict]]]], metric: str, path: Path) -> None:
    """One panel per title (a task), one curve per label: the mean over seeds with a ± std band, solid
    where every seed reached the budget and dashed beyond, where only some have (the legend says how far)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4), squeeze=False, sharey=True)  # one scale
    names = sorted({name for runs in panels.values() for name in runs})
    colour = dict(zip(names, plt.rcParams["axes.prop_cycle"].by_key()["color"] * len(names)))  # one per method
    for ax, (title, runs) in zip(axes[0], panels.items(), strict=True):
        for name, seeds in sorted(runs.items()):
            x, mean, std, n = curve(seeds, metric)
            full = n == len(seeds)
            last = int(np.flatnonzero(full)[-1]) if full.any() else 0
            extra = "" if full.all() else f", all to {x[last]:,}"
            label = f"{name} ({len(seeds)} seed{'s' if len(seeds) > 1 else ''}{extra})"
            (line,) = ax.plot(x[:last + 1], mean[:last + 1], marker=".", color=colour[name], label=label)
            ax.plot(x[last:], mean[last:], color=line.get_color(), linestyle="--")
            low, high = BOUNDS.get(metric, (0.0, np.inf))  # (a band past what the metric can be says nothing)
            ax.fill_between(x, np.clip(mean - std, low, high), np.clip(mean + std, low, high), color=line.get_color(),
                            alpha=0.2)
        ax.set_title(title)
        ax.set_xlabel("environment interactions")
        ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v / 1000:g}k"))
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    axes[0][0].set_ylabel(metric.replace("_", " "))
    axes[0][0].set_ylim(bottom=0)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


SUMMARY_COLUMNS = ["method", "seed", "interactions", "grad_steps", *METRICS, "cpu", "precision"]


def summary_rows(runs: dict[str, dict[int, list[dict]]], folders: dict[tuple[str, int], Path]) -> list[list]:
    """One row per run (``SUMMARY_COLUMNS``): its last evaluation and the machine it ran on."""
    return [[method, seed, rows[-1]["interactions"], rows[-1]["grad_steps"], *(rows[-1][m] for m in METRICS),
             *machine(folders[method, seed])]
            for method, seeds in sorted(runs.items()) for seed, rows in sorted(seeds.items())]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=Path, default=Path("results/best/gathering"))
    parser.add_argument("--metric", choices=METRICS, default="success_rate")
    args = parser.parse_args()
    runs, folders = read_runs(args.runs)
    if not runs:
        parser.error(f"no metrics.jsonl under {args.runs}/<method>-<algo>/seed*/")
    out = args.runs / f"{args.metric}.png"
    draw({args.runs.name: runs}, args.metric, out)
    with (args.runs / "summary.csv").open("w", newline="") as f:
        csv.writer(f).writerows([SUMMARY_COLUMNS, *summary_rows(runs, folders)])
    print(f"wrote {out} and {args.runs / 'summary.csv'}")


if __name__ == "__main__":
    main()
