"""Sim-to-sim gap: how far the Box2D twin's push lands from the RTG dataset's own next state.

The sim-to-sim experiment (paper §5.3, Figure 6) trains an agent that interacts only with Box2D on RTG
transitions this project's simulator made; what it tests is how far those transitions are from
Box2D's. Here rows of an RTG dataset are replayed, from their state and action, in both simulators
(:class:`rtg.envs.dynamics.NativeDynamics`, :class:`rtg.envs.dynamics.Box2DDynamics`), and the replay
gap (:func:`rtg.reverse.replay_gap`, mean object-centre distance) to the stored next state is taken:
natively it is the dataset's determinism (0 on the machine that made it), in Box2D the gap between
the simulators. The rewarded rows (the pushes into the goal) are replayed as well, and how many of
them still reach the goal in Box2D is counted. ``--viscous`` adds a Box2D whose table friction is
viscous damping, as this simulator's (``damping / dt`` per unit of mass and moment, no friction
joints): how much of the gap is the table-friction model.

Usage:
    python bench/sim_gap.py [--task artmanip] [--rows 2000] [--dataset data/artmanip] [--viscous]

Writes bench/results/sim_gap.json (a row per task) and results/<task>/sim_gap.png (the histograms).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

import rtg
from rtg.envs.dynamics import decode_discrete
from rtg.reverse import replay_gap
from rtg.search import GAP_TOLERANCE, load_dataset

from task_results import write_task_rows  # bench/task_results.py, beside this file

ROOT = Path(__file__).resolve().parents[1]


def simulators(task: str, viscous: bool) -> dict:
    """The envs the rows are replayed in, by name: this simulator, the Box2D twin (and its viscous variant)."""
    return {backend: rtg.make_env(task, backend=backend)
            for backend in ("native", "box2d") + ("box2d-viscous",) * viscous}


def replay(env, state: torch.Tensor, action: torch.Tensor, batch: int) -> torch.Tensor:
    """The next states of pushing ``action`` from ``state`` in ``env``'s simulator, ``batch`` rows at a time."""
    out = []
    for rows in torch.arange(state.shape[0]).split(batch):
        body, angle = decode_discrete(action[rows], env.task.num_objects)
        out.append(env.dynamics.discrete(state[rows], body, angle).state)
    return torch.cat(out)


def measure(task: str, dataset: Path, rows: int, batch: int, seed: int, viscous: bool = False) -> tuple[dict, dict]:
    data = load_dataset(dataset, task, "discrete")
    generator = torch.Generator().manual_seed(seed)
    rewarded = (data["next", "reward"][:, 0] > 0).nonzero().flatten()
    picks = {"random rows": torch.randperm(data.shape[0], generator=generator)[:rows],
             "rewarded rows": rewarded[torch.randperm(rewarded.numel(), generator=generator)[:rows]]}
    envs = simulators(task, viscous)
    shown = dataset.relative_to(ROOT) if dataset.is_relative_to(ROOT) else dataset
    gaps, row = {}, {"task": task, "dataset": str(shown), "dataset_rows": data.shape[0]}
    for kind, index in picks.items():
        state, target = data["state"][index], data["next", "state"][index]
        for name, env in envs.items():
            t0 = time.perf_counter()
            reached = replay(env, state, data["action"][index], batch)
            seconds = time.perf_counter() - t0
            gap = replay_gap(reached, target)
            gaps[kind, name] = gap
            key = f"{kind.split()[0]}_{name}"
            row[f"{key}_rows"] = index.numel()
            row[f"{key}_gap_quantiles"] = {f"q{q}": float(gap.quantile(q / 100)) for q in (10, 25, 50, 75, 90)}
            row[f"{key}_ms_per_push"] = 1e3 * seconds / max(index.numel(), 1)
            if kind == "rewarded rows":
                row[f"rewarded_{name}_still_succeed"] = float(env.task.reward(reached).double().mean())
    return row, gaps


def histogram(gaps: dict, task: str, path: Path, tolerance: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = sorted({kind for kind, _ in gaps})
    names = list(dict.fromkeys(name for _, name in gaps))
    fig, axes = plt.subplots(1, len(kinds), figsize=(6 * len(kinds), 3.6), squeeze=False)
    for ax, kind in zip(axes[0], kinds):
        for name in names:
            gap = gaps[kind, name].double()
            zero = int((gap == 0).sum())  # (a log scale has no place for them: counted in the legend)
            ax.hist(gap[gap > 0].log10().numpy(), bins=60, alpha=0.6,
                    label=f"{name}: median {gap.median().item():.1e}" + f", {zero} exactly 0" * bool(zero))
        ax.axvline(torch.tensor(tolerance).log10().item(), color="#cc3311", ls="--", label=f"tolerance {tolerance}")
        ax.set_xlabel("log10 replay gap to the dataset's next state (mean object-centre distance)")
        ax.set_ylabel("transitions")
        ax.set_title(f"{task}: {kind} ({gaps[kind, names[0]].numel()})")
        ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", choices=rtg.TASKS, default="artmanip")
    parser.add_argument("--dataset", type=Path, help="an RTG dataset of --task (default: data/<task>)")
    parser.add_argument("--rows", type=int, default=2000, help="rows replayed per kind (random, rewarded)")
    parser.add_argument("--batch", type=int, default=256, help="pushes per simulator call")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--viscous", action="store_true",
                        help="also a Box2D with this simulator's viscous table friction")
    args = parser.parse_args()
    if args.rows < 1 or args.batch < 1:
        parser.error("--rows and --batch must be >= 1")
    row, gaps = measure(args.task, args.dataset or ROOT / "data" / args.task, args.rows, args.batch, args.seed,
                        args.viscous)
    figure = ROOT / "results" / args.task / "sim_gap.png"
    figure.parent.mkdir(parents=True, exist_ok=True)
    histogram(gaps, args.task, figure, GAP_TOLERANCE)
    print(f"{'rows':>14} {'simulator':>13} {'q10':>9} {'median':>9} {'q90':>9} {'ms/push':>8}")
    for kind, name in gaps:
        key = f"{kind.split()[0]}_{name}"
        q = row[f"{key}_gap_quantiles"]
        print(f"{kind:>14} {name:>13} {q['q10']:>9.2e} {q['q50']:>9.2e} {q['q90']:>9.2e} "
              f"{row[f'{key}_ms_per_push']:>8.2f}")
    for name in dict.fromkeys(name for _, name in gaps):
        print(f"rewarded rows still reaching the goal in {name}: {100 * row[f'rewarded_{name}_still_succeed']:.1f} %")
    write_task_rows("sim_gap", [row], "python bench/sim_gap.py " + " ".join(sys.argv[1:]))
    print(f"wrote {figure}")


if __name__ == "__main__":
    main()
