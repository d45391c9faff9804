"""Reproduce the paper's experiments with one command: runs declared as data, each run once, then plotted.

    python recipes/reproduce.py --experiment main --jobs 2          # Figures 3-5: RTG vs DQN / DDQN, every task
    python recipes/reproduce.py --experiment table1 --tasks gathering --seeds 0 1 2
    python recipes/reproduce.py --experiment main --dry-run         # what would run, what is finished
    python recipes/reproduce.py --experiment figure6 figure8        # ArtManip studies: Box2D, Backplay

An experiment (``EXPERIMENTS``) is a list of runs: task, algorithm, method, learner and seed (and for
the studies the simulator, the breadth and depth of the search that made its dataset, or another
option), each trained by ``recipes/train.py`` at the task's budget (Table 2: 350k interactions,
ArtManip 400k) into ``<--out>/<learner>/<task>/<method>-<algo>[-box2d][-b<B>-d<D>][-<option>-<value>]/seed<k>/``;
``--tasks`` (by default every task, ArtManip for the studies ``figure6``-``figure9`` and Sorting for
the ablation ``offline-until``), ``--methods`` and
``--learners`` pick some of its rows. A run whose folder holds the same options (``run.json``), trained on the dataset
on disk now (where its checkpoint is there to tell), to its budget is finished and skipped; an
unfinished one resumes from its checkpoint (starts again where that is gone); a folder holding other options is reported and left
alone. Before starting, it prints what the pending runs cost at the rates the runs on disk
measured. The RTG datasets the pending runs need are generated first (``recipes/generate.py``, the
task's command of ``DATASETS``, with ``--action-mode continuous`` for TD3 and the study's breadth and
depth for the beam ablation). ``--jobs`` runs train side by side, one thread each (``--threads``); one
progress bar counts the interactions of all runs. A run that fails is reported with its log
(``<--out>/logs/``) and the others go on. ``--backend ray`` makes each run a Ray task of
``--threads`` CPUs (and each generation round one of one CPU), on a local Ray or on the cluster at
``--address``; across machines the checkout and ``--out`` must be on a shared disk. At the end it
redraws, from every run on disk (not only the ones this call selected), the figures, a panel per
task (``<--out>/figures/<metric>.png``), each task's ``<--out>/<task>/summary.csv`` (a row per run)
and ``<--out>/summary.md``: per experiment, final success as mean ± std over seeds, a row per
method and learner, a column per task; a study also gets its own figure (``<--out>/figures/<experiment>.png``)
and the beam ablation its final success against B, D and each dataset's generation time
(``<--out>/figures/figure9-budget.png``) and a table of what each dataset cost to generate.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).parent))
from plot import METRICS, SUMMARY_COLUMNS, budget, draw, label, read_log, read_runs, summary_rows  # noqa: E402
from train import METHOD, PAPER_LEARNER, PRESETS, Config, differing_options, run_name, validate  # noqa: E402

from rtg.search import SearchSettings, read_metadata  # noqa: E402
from rtg.search.dataset import is_complete  # noqa: E402

RECIPES = Path(__file__).parent
TASKS = ("gathering", "sorting", "artmanip")
BUDGET = {"gathering": 350_000, "sorting": 350_000, "artmanip": 400_000}  # Table 2
DATASETS = {  # the generation command of each task's RTG dataset (recipes/generate.py options)
    "gathering": ["--transitions", "49144"],
    "sorting": ["--transitions", "67793"],
    "artmanip": ["--transitions", "89905", "--pairs", "2", "--patience", "2"],
}
CONTINUOUS = ["--action-mode", "continuous"]  # TD3's dataset: the same search, each node expanded into sampled pushes
STUDY_TASKS = ("artmanip",)  # the paper's robustness studies (§5.3, Figures 6-9) are on ArtManip


@dataclass(frozen=True)
class Run:
    """One training run of ``recipes/train.py``."""

    learner: str  # a --preset of recipes/train.py (PRESETS): the folder its runs share
    task: str
    algo: str  # "dqn" | "ddqn" | "td3"
    method: str  # recipes/train.py --method
    seed: int
    simulator: str = "native"  # recipes/train.py --simulator
    search: tuple[int, int] | None = None  # (breadth, depth) of its own RTG dataset; None: the task's (DATASETS)
    options: tuple[tuple[str, int], ...] = ()  # other recipes/train.py options (name, value), named in its folder

    @property
    def tag(self) -> str:
        search = [f"b{self.search[0]}-d{self.search[1]}"] if self.search else []
        return "-".join(search + [f"{name.replace('_', '-')}-{value}" for name, value in self.options])

    @property
    def dataset(self) -> str:
        search = f"-b{self.search[0]}-d{self.search[1]}" if self.search else ""
        return f"data/{self.task}" + "-continuous" * (self.algo == "td3") + search

    @property
    def name(self) -> str:
        return run_name(self.method, self.algo, self.simulator, self.tag)

    @property
    def generation(self) -> list[str]:
        """The ``recipes/generate.py`` options of its dataset."""
        search = ["--breadth", str(self.search[0]), "--depth", str(self.search[1])] if self.search else []
        return DATASETS[self.task] + CONTINUOUS * (self.algo == "td3") + search

    def config(self, out: Path, interactions: int | None = None) -> Config:
        return Config(task=self.task, algo=self.algo, method=self.method, seed=self.seed, preset=self.learner,
                      interactions=interactions or BUDGET[self.task], dataset=self.dataset,
                      simulator=self.simulator, tag=self.tag, out=str(out / self.learner), **dict(self.options))

    def folder(self, out: Path) -> Path:
        return out / self.learner / self.task / self.name / f"seed{self.seed}"


def _runs(learner: str, algos_methods: list[tuple[str, str]], tasks, seeds, **variant) -> list[Run]:
    return [Run(learner, task, algo, method, seed, **variant) for task in tasks for algo, method in algos_methods
            for seed in seeds]


class Experiment(NamedTuple):
    about: str
    runs: Callable[[list[str], list[int]], list[Run]]  # the runs for the given tasks and seeds
    tasks: tuple[str, ...] = TASKS  # the tasks it runs on when --tasks is not given
    study: bool = False  # drawn in a figure of its own (<out>/figures/<name>.png), not in the main panels


# Figure 9's (B, D), one factor at a time as the paper reads it ("robust across a wide range of beam breadths
# and moderate changes in depth"): B at the task's depth 16, D at its breadth 8; (8, 16) is the task's dataset.
BEAMS = [(b, 16) for b in (1, 2, 4, 8)] + [(8, d) for d in (4, 8)]
TASK_BEAM = (SearchSettings.breadth, SearchSettings.depth)  # the (B, D) of DATASETS' commands: generate.py's defaults
EXPERIMENTS = {
    "main": Experiment("Figures 3-5: RTG-DDQN, RTG-DQN, DDQN and DQN with the project's best learner, and RTG-DDQN "
                       "and DDQN with the paper's Table 2 learner",
                       lambda tasks, seeds: _runs("best", [("ddqn", "rtg"), ("dqn", "rtg"), ("ddqn", "vanilla"),
                                                           ("dqn", "vanilla")], tasks, seeds)
                       + _runs("paper", [("ddqn", "rtg"), ("ddqn", "vanilla")], tasks, seeds)),
    "baselines": Experiment("the baselines with the best learner: implicit HER, RCG, Backplay, random offline data, "
                            "RTG with domain randomisation (App. D)",
                            lambda tasks, seeds: _runs("best", [("ddqn", m) for m in ("iher", "rcg", "backplay",
                                                                                      "random", "rtg_dr")],
                                                       tasks, seeds)),
    "table1": Experiment("Table 1: BC and CQL on the RTG data",
                         lambda tasks, seeds: _runs("best", [("ddqn", "bc"), ("ddqn", "cql")], tasks, seeds)),
    "figure6": Experiment("Figure 6, sim-to-sim: RTG-DDQN and DDQN interacting with and evaluated in the Box2D twin "
                          "(the RTG data from this simulator), beside RTG-DDQN in this simulator",
                          lambda tasks, seeds: _runs("best", [("ddqn", "rtg"), ("ddqn", "vanilla")], tasks, seeds,
                                                     simulator="box2d")
                          + _runs("best", [("ddqn", "rtg")], tasks, seeds), STUDY_TASKS, study=True),
    "figure6-viscous": Experiment("an ablation (not in the paper): Figure 6 in a Box2D twin whose table friction is this "
                                  "simulator's viscous damping, beside the Coulomb twin: is the friction model what "
                                  "the RTG data loses in Box2D?",
                                  lambda tasks, seeds: [run for sim in ("box2d-viscous", "box2d") for run in _runs(
                                      "best", [("ddqn", "rtg"), ("ddqn", "vanilla")], tasks, seeds, simulator=sim)],
                                  STUDY_TASKS, study=True),
    "figure7": Experiment("Figure 7, continuous pushes: RTG-TD3 and TD3 (x, y, dx, dy; the RTG data from sampled "
                          "candidate pushes)",
                          lambda tasks, seeds: _runs("best", [("td3", "rtg"), ("td3", "vanilla")], tasks, seeds),
                          STUDY_TASKS, study=True),
    "figure8": Experiment("Figure 8: Backplay (a curriculum along an RTG chain) against RTG-DDQN",
                          lambda tasks, seeds: _runs("best", [("ddqn", "backplay"), ("ddqn", "rtg")], tasks, seeds),
                          STUDY_TASKS, study=True),
    "figure9": Experiment("Figure 9, beam ablation: RTG-DDQN on datasets of the same size searched with breadth B "
                          "1-8 at depth 16 and depth D 4-16 at breadth 8 (folders rtg-ddqn-b<B>-d<D>), beside what "
                          "each cost to generate",
                          lambda tasks, seeds: [run for b, d in BEAMS for run in _runs(
                              "best", [("ddqn", "rtg")], tasks, seeds, search=None if (b, d) == TASK_BEAM else (b, d))],
                          STUDY_TASKS, study=True),
    "offline-until": Experiment("an ablation (not in the paper): RTG-DDQN with its offline data (batch share and "
                                "reset pool) for the first 100k interactions only, beside RTG-DDQN and RCG: is the "
                                "offline half what holds RTG below RCG mid-run on Sorting?",
                                lambda tasks, seeds: _runs("best", [("ddqn", "rtg")], tasks, seeds,
                                                           options=(("offline_until", 100_000),))
                                + _runs("best", [("ddqn", "rtg"), ("ddqn", "rcg")], tasks, seeds),
                                ("sorting",), study=True),
}


def status(run: Run, out: Path, interactions: int | None = None) -> tuple[str, int]:
    """``(state, budget reached)``: state is ``"todo"``, ``"unfinished"``, ``"finished"`` or
    ``"conflict: ..."`` (the folder holds a run with other options, or one trained on another dataset).
    An unfinished run whose checkpoint is gone (a fresh clone keeps only the logs) is ``"todo"``: it
    starts again from 0."""
    cfg, folder = run.config(out, interactions), run.folder(out)
    info = folder / "run.json"
    if not info.exists():
        return "todo", 0
    differ = differing_options(json.loads(info.read_text())["config"], cfg)
    if differ:
        return f"conflict: {folder} holds other options ({'; '.join(differ)})", 0
    reached = reached_budget(folder)
    if reached < cfg.interactions:
        return ("unfinished", reached) if (folder / "checkpoint.pt").exists() else ("todo", 0)
    if METHOD[cfg.method].reads_dataset and (folder / "checkpoint.pt").exists() and (
            Path(cfg.dataset) / "metadata.json").exists():  # (a committed run has no checkpoint to check)
        trained_on = torch.load(folder / "checkpoint.pt", mmap=True, weights_only=False)["dataset"]
        meta = read_metadata(Path(cfg.dataset), cfg.task)
        if trained_on != {k: meta[k] for k in ("config", "transitions", "rtg_version")}:
            return f"conflict: {folder} was trained on another dataset than {cfg.dataset} holds now", reached
    return "finished", reached


def last_row(folder: Path) -> dict:
    """The last evaluation row of the run in ``folder`` (its ``metrics.jsonl``); ``{}`` before the first."""
    rows = read_log(folder / "metrics.jsonl")
    return rows[-1] if rows else {}


def reached_budget(folder: Path) -> int:
    """The budget of the last evaluation of the run in ``folder``; 0 before the first."""
    last = last_row(folder)
    return budget(last) if last else 0


def one_thread_each(threads: int) -> dict[str, str]:
    env = dict(os.environ)
    env.update({k: str(threads) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")})
    return env


def ensure_datasets(runs: list[Run], out: Path, workers: int, on_ray: list[str]) -> list[str]:
    """Generate (or finish) every dataset the runs need (``on_ray``: the options that put its rounds on
    the Ray instance of the runs); the datasets whose generation failed."""
    failed = []
    needed = {r.dataset: r for r in runs if METHOD[r.method].reads_dataset}
    for dataset, run in sorted(needed.items()):
        path = Path(dataset)
        if (path / "metadata.json").exists() and is_complete(read_metadata(path, run.task)):
            continue
        log = out / "logs" / f"generate-{path.name}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        tqdm.write(f"generating the dataset {path} (log: {log})")
        cmd = [sys.executable, str(RECIPES / "generate.py"), "--task", run.task, "--out", str(path),
               "--workers", str(workers), *on_ray, *run.generation]
        with log.open("a") as f:
            if subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT).returncode:
                failed.append(dataset)
                tqdm.write(f"FAILED: generating {path}; see {log}")
    return failed


def seconds_per_interaction(run: Run, out: Path) -> float | None:
    """Measured cost of one interaction of ``run``: the median over the runs on disk of the same learner and
    task and the nearest kind that has any: its own folder, else the folders that share the longest prefix
    of its name (``rtg-ddqn-box2d*`` for ``rtg-ddqn-box2d-viscous``, down to ``rtg-ddqn*``), else its
    algorithm, else the task, else the learner on any task; each run timed by its logged time split at its
    last evaluation. ``None`` without any."""
    def rate(pattern: str) -> list[float]:
        rows = [last_row(f) for f in (out / run.learner).glob(pattern)]
        return [sum(v for k, v in r.items() if k.startswith("time_")) / budget(r) for r in rows if r]
    parts, shortest = run.name.split("-"), len(run_name(run.method, run.algo).split("-"))
    prefixes = ["-".join(parts[:k]) + "*" for k in range(len(parts), shortest - 1, -1)]
    kinds = [run.name, *prefixes] + [f"*-{run.algo}*"] * METHOD[run.method].interacts + ["*"]
    measured = next((m for m in (rate(f"{run.task}/{kind}/seed*") for kind in kinds) if m), None) or rate("*/*/seed*")
    return statistics.median(measured) if measured else None


def learner_label(folder: Path, preset: str) -> str:
    """The learner a run in ``folder`` trained with, by name: the preset whose options its ``run.json`` holds,
    ``"paper"`` for the Table 2 MLP (which BC and CQL take under every preset), else ``preset``."""
    info = folder / "run.json"
    if not info.exists():
        return preset
    config = json.loads(info.read_text())["config"]
    for name, options in ((preset, PRESETS[preset].get(config["algo"])), ("paper", PAPER_LEARNER)):
        if options and all(str(config.get(k)) == str(v) for k, v in options.items()):
            return name
    return preset


def plan(runs: list[Run], states: dict, out: Path, jobs: int, interactions: int | None) -> str:
    """What the pending runs cost, from the rates measured on disk (``seconds_per_interaction``)."""
    left = [(r, r.config(out, interactions).interactions - states[r][1]) for r in runs
            if states[r][0] in ("todo", "unfinished")]
    rated = [(n, seconds_per_interaction(r, out)) for r, n in left]
    known = sum(n * s for n, s in rated if s is not None)
    unknown = sum(1 for _, s in rated if s is None)
    return (f"{len(left)} run(s) to train, {sum(n for _, n in left):,} interactions: {known / 3600:.1f} h of measured "
            f"run time, about {known / 3600 / max(min(jobs, len(left)), 1):.1f} h wall at --jobs {jobs}"
            + (f", plus {unknown} run(s) with no measured rate for their learner yet" if unknown else ""))


def table(out: Path, runs: list[Run], budgets: dict[str, int]) -> str:
    """Markdown: final success rate (mean ± std over the seeds at their budget), a row per method and learner,
    a column per task; runs still short of their budget are counted beside."""
    tasks = sorted({r.task for r in runs}, key=TASKS.index)
    cells: dict[tuple[str, str], dict[str, list]] = {}
    for run in runs:
        last = last_row(run.folder(out))
        shown = f"{label(run.name)} ({learner_label(run.folder(out), run.learner)})"
        cell = cells.setdefault((shown, run.task), {"final": [], "short": []})
        if last and budget(last) >= budgets[run.task]:
            cell["final"].append(last["success_rate"])
        elif last:
            cell["short"].append(budget(last))

    def text(cell: dict | None) -> str:
        if not cell or not (cell["final"] or cell["short"]):
            return "–"
        final, short = cell["final"], cell["short"]
        mean = f"{100 * statistics.mean(final):.1f} ± {100 * statistics.pstdev(final):.1f} % ({len(final)})" \
            if final else ""
        return ", ".join(filter(None, [mean, f"{len(short)} short (at {min(short):,})" if short else ""]))

    rows = sorted({name for name, _ in cells})
    lines = ["| method (learner) | " + " | ".join(tasks) + " |", "|---" * (len(tasks) + 1) + "|"]
    lines += [f"| {name} | " + " | ".join(text(cells.get((name, t))) for t in tasks) + " |" for name in rows]
    return "\n".join(lines) + "\n"


def write_results(out: Path, interactions: int | None) -> None:
    """The figures (a panel per task, ``<out>/figures/<metric>.png``, of the methods of ``main``,
    ``baselines`` and ``table1``; each study has its own), each task's ``summary.csv`` and
    ``<out>/summary.md`` (a table of final success per experiment) of every run on disk under ``out``,
    whichever of them this call trained."""
    panels: dict[str, dict] = {}
    core = {label(r.name) for experiment in EXPERIMENTS.values() if not experiment.study
            for r in experiment.runs(list(TASKS), [0])}  # (the studies' own runs are in their own figures)
    for task in TASKS:
        panels[task], rows = {}, []
        for learner in (learner for learner in PRESETS if (out / learner / task).is_dir()):
            found, folders = read_runs(out / learner / task)
            panels[task] |= {f"{name} ({learner_label(folders[name, min(seeds)], learner)})": seeds
                             for name, seeds in found.items() if name in core}
            rows += [[learner_label(folders[row[0], row[1]], learner), *row] for row in summary_rows(found, folders)]
        if rows:
            (out / task).mkdir(parents=True, exist_ok=True)
            write_summary(out / task / "summary.csv", rows)
    panels = {task: found for task, found in panels.items() if found}
    out.mkdir(parents=True, exist_ok=True)
    if panels:
        (out / "figures").mkdir(exist_ok=True)
        for metric in METRICS:
            draw(panels, metric, out / "figures" / f"{metric}.png")
    seeds = sorted({int(p.name[4:]) for p in out.glob("*/*/*/seed*") if p.name[4:].isdigit()})
    sections, earlier = [], set()  # earlier: the runs of the experiments declared before this one
    for name, experiment in EXPERIMENTS.items():
        runs = [r for r in experiment.runs(list(experiment.tasks), seeds) if last_row(r.folder(out))]
        shown = not set(runs) <= earlier  # (an experiment is shown once a run of its own is there)
        earlier |= set(experiment.runs(list(TASKS), seeds))
        if not shown:
            continue
        budgets = {t: interactions or BUDGET[t] for t in sorted({r.task for r in runs}, key=TASKS.index)}
        sections.append(f"## {name}: {experiment.about}\n\nFinal success, mean ± std over the seeds at the budget "
                        f"({', '.join(f'{t} {b:,}' for t, b in budgets.items())} interactions; seeds in "
                        f"brackets).\n\n" + table(out, runs, budgets))
        if experiment.study:  # its own figure, and per task its own summary
            write_study(out, name, runs)
            sections[-1] += f"\n![{name}](figures/{name}.png)\n"
        if any(r.search for r in runs):
            draw_beams(beam_points(out, runs, budgets), out / "figures" / f"{name}-budget.png")
            sections[-1] += f"\n![{name} at the budget](figures/{name}-budget.png)\n\n" + dataset_costs(runs)
    (out / "summary.md").write_text("\n".join(sections))


def write_summary(path: Path, rows: list[list]) -> None:
    """A summary CSV: a row per run, ``learner`` and then :data:`SUMMARY_COLUMNS` (plot.py's)."""
    with path.open("w", newline="") as f:
        csv.writer(f).writerows([["learner", *SUMMARY_COLUMNS], *rows])


def write_study(out: Path, name: str, runs: list[Run]) -> None:
    """The success curves of a study's ``runs`` on disk (``<out>/figures/<name>.png``, a panel per task) and
    per task a row per run (``<out>/<task>/<name>.csv``, the columns of ``summary.csv``)."""
    panels: dict[str, dict[str, dict[int, list[dict]]]] = {}
    tables: dict[str, list[list]] = {}
    for run in runs:
        rows = read_log(run.folder(out) / "metrics.jsonl")
        if rows:
            folder, learner = run.folder(out), learner_label(run.folder(out), run.learner)
            panels.setdefault(run.task, {}).setdefault(f"{label(run.name)} ({learner})", {})[run.seed] = rows
            tables.setdefault(run.task, []).extend(
                [learner, *row] for row in summary_rows({label(run.name): {run.seed: rows}},
                                                         {(label(run.name), run.seed): folder}))
    draw(panels, "success_rate", out / "figures" / f"{name}.png")
    for task, rows in tables.items():
        write_summary(out / task / f"{name}.csv", rows)


def beam_points(out: Path, runs: list[Run], budgets: dict[str, int]) -> dict[str, dict[tuple[int, int], dict]]:
    """Per task and (B, D) of the beam ablation's ``runs``: ``{"success": [final success of each seed at the
    budget], "minutes": its dataset's generation wall (None before it is generated)}``."""
    points: dict[str, dict[tuple[int, int], dict]] = {}
    for run in runs:
        meta = Path(run.dataset) / "metadata.json"
        point = points.setdefault(run.task, {}).setdefault(run.search or TASK_BEAM, {
            "success": [], "minutes": read_metadata(Path(run.dataset))["wall_s"] / 60 if meta.exists() else None})
        last = last_row(run.folder(out))
        if last and budget(last) >= budgets[run.task]:
            point["success"].append(last["success_rate"])
    return points


def draw_beams(points: dict[str, dict[tuple[int, int], dict]], path: Path) -> None:
    """Figure 9 at the budget, a row per task: final success (mean ± std over seeds) against the breadth B at
    the task's depth, against the depth D at its breadth, and against the wall time its dataset took to
    generate (what the search cost, as the paper's reviewers asked). Only (B, D) with a finished seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(points), 3, figsize=(13, 3.6 * len(points)), squeeze=False, sharey=True)
    for row, (task, beams) in zip(axes, points.items(), strict=True):
        done = {beam: p for beam, p in sorted(beams.items()) if p["success"]}
        mean = {beam: 100 * statistics.mean(p["success"]) for beam, p in done.items()}
        std = {beam: 100 * statistics.pstdev(p["success"]) for beam, p in done.items()}
        for ax, axis, fixed, name in ((row[0], 0, 1, "breadth B"), (row[1], 1, 0, "depth D")):
            swept = [beam for beam in done if beam[fixed] == TASK_BEAM[fixed]]
            ax.errorbar([b[axis] for b in swept], [mean[b] for b in swept], [std[b] for b in swept], marker="o",
                        capsize=3)
            ax.set_xscale("log", base=2)
            ax.set_xticks([b[axis] for b in swept], [str(b[axis]) for b in swept])
            ax.set_xlabel(f"{name} ({'D' if fixed else 'B'} = {TASK_BEAM[fixed]})")
            ax.set_title(task)
        timed = [beam for beam in done if done[beam]["minutes"] is not None]
        row[2].errorbar([done[b]["minutes"] for b in timed], [mean[b] for b in timed], [std[b] for b in timed],
                        linestyle="none", marker="o", capsize=3)
        for beam in timed:
            row[2].annotate(f"B{beam[0]} D{beam[1]}", (done[beam]["minutes"], mean[beam]), fontsize="small",
                            textcoords="offset points", xytext=(4, 4))
        row[2].set_xlabel("dataset generation wall (min)")
        row[2].set_title(f"{task}: what each search cost")
        row[0].set_ylabel("final success (%)")
        for ax in row:
            ax.set_ylim(0, 105)
            ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def dataset_costs(runs: list[Run]) -> str:
    """Markdown: what each dataset of ``runs`` cost to generate and what its search reached (its metadata)."""
    lines = ["| dataset | B | D | transitions | generation wall | nodes expanded | reverse solves "
             "| genuine predecessors per node | median closure |", "|---" * 9 + "|"]
    for dataset in sorted({r.dataset for r in runs}):
        if not (Path(dataset) / "metadata.json").exists():
            lines.append(f"| {dataset} | | | not generated | | | | | |")
            continue
        meta = read_metadata(Path(dataset))
        config, genuine = meta["config"], meta["branching"].get("genuine")  # (none without an expanded node)
        lines.append(f"| {dataset} | {config['breadth']} | {config['depth']} | {meta['transitions']:,} "
                     f"| {meta['wall_s'] / 60:.1f} min | {meta['expansions']:,} "
                     f"| {sum(r['candidates'] for r in meta['rounds']):,} "
                     f"| {'–' if genuine is None else f'{genuine:.1f}'} "
                     f"| {100 * meta['closed_fraction_quantiles']['q50']:.0f} % |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--experiment", nargs="+", choices=tuple(EXPERIMENTS), default=["main"])
    parser.add_argument("--tasks", nargs="+", choices=TASKS,
                        help="default: each experiment's (every task; ArtManip for figure6-9, Sorting for offline-until)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--methods", nargs="+", metavar="NAME",
                        help="only the runs of these methods, named as their folders (e.g. rtg-ddqn vanilla-ddqn bc)")
    parser.add_argument("--learners", nargs="+", choices=tuple(PRESETS), help="only the runs of these learners")
    parser.add_argument("--jobs", type=int, help="training runs side by side (default: 2; on Ray, its CPUs / --threads)")
    parser.add_argument("--backend", choices=("local", "ray"), default="local",
                        help="ray: each run (and each generation round) a Ray task (pip install -e '.[ray]')")
    parser.add_argument("--address", help="ray: the cluster to run on; default a local Ray of --jobs x --threads CPUs")
    parser.add_argument("--threads", type=int, default=1, help="torch / numba threads per run")
    parser.add_argument("--out", type=Path, default=Path("results"))
    parser.add_argument("--interactions", type=int, default=0,
                        help="> 0: every run trains this many interactions instead of its task's budget (a smoke test)")
    parser.add_argument("--dry-run", action="store_true", help="list the runs and their state; run nothing")
    args = parser.parse_args()
    if (args.jobs is not None and args.jobs < 1) or args.threads < 1 or args.interactions < 0 or min(args.seeds) < 0:
        parser.error("--jobs and --threads must be >= 1, --interactions >= 0 and every --seeds >= 0")
    if args.address and args.backend != "ray":
        parser.error("--address needs --backend ray")
    interactions = args.interactions or None
    runs = list(dict.fromkeys(r for name in args.experiment
                              for r in EXPERIMENTS[name].runs(args.tasks or list(EXPERIMENTS[name].tasks), args.seeds)))
    names = {r.name for r in runs}
    if args.methods and not set(args.methods) <= names:
        parser.error(f"--methods: {sorted(set(args.methods) - names)} not in these experiments; "
                     f"allowed: {sorted(names)}")
    runs = [r for r in runs if (not args.methods or r.name in args.methods)
            and (not args.learners or r.learner in args.learners)]
    for run in runs:
        try:
            validate(run.config(args.out, interactions))
        except ValueError as error:
            parser.error(f"{run.learner} {run.task} {run.name} seed {run.seed}: {error}")

    states = {run: status(run, args.out, interactions) for run in runs}
    for run, (state, reached) in states.items():
        tqdm.write(f"{run.learner:>6} {run.task:>9} {run.name:>14} seed {run.seed}: {state}"
                   + (f" at {reached:,}" if state == "unfinished" else ""))
    tqdm.write(plan(runs, states, args.out, args.jobs or 2, interactions))
    if args.dry_run:
        return
    on_ray: list[str] = []
    if args.backend == "ray":
        from rtg.distributed import RemoteCommand, address, connect

        cpus = connect(args.address, None if args.address else (args.jobs or 2) * args.threads)
        args.jobs = args.jobs or max(cpus // args.threads, 1)
        on_ray = ["--backend", "ray", "--address", address(), "--num-cpus", str(cpus)]
    args.jobs = args.jobs or 2
    pending = [r for r in runs if states[r][0] in ("todo", "unfinished")]
    unmade = ensure_datasets(pending, args.out, args.jobs, on_ray)
    failed = {r: f"generating {r.dataset} failed" for r in pending if METHOD[r.method].reads_dataset
              and r.dataset in unmade}
    pending = [r for r in pending if r not in failed]
    failed |= {r: states[r][0] for r in runs if states[r][0].startswith("conflict")}
    total = sum(r.config(args.out, interactions).interactions for r in runs)
    done = {r: states[r][1] for r in runs}
    bar = tqdm(total=total, initial=sum(done.values()), unit="it", dynamic_ncols=True)
    running: dict[Run, subprocess.Popen] = {}
    while pending or running:
        while pending and len(running) < args.jobs:
            run = pending.pop(0)
            cfg = run.config(args.out, interactions)
            argv = [sys.executable, str(RECIPES / "train.py")]
            for f in dataclasses.fields(Config):
                value = getattr(cfg, f.name)
                if value != f.default:  # (a switch whose default is None, the preset's, has a --no- form)
                    flag = f.name.replace('_', '-')
                    argv += [f"--{'no-' * (not value)}{flag}"] if isinstance(value, bool) else [f"--{flag}", str(value)]
            log = args.out / "logs" / run.learner / run.task / f"{run.name}-seed{run.seed}.log"
            log.parent.mkdir(parents=True, exist_ok=True)
            if args.backend == "ray":
                running[run] = RemoteCommand(argv, str(log), one_thread_each(args.threads), args.threads)
            else:
                with log.open("a") as f:
                    running[run] = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT,
                                                    env=one_thread_each(args.threads))
        time.sleep(2.0)
        for run, proc in list(running.items()):
            reached = reached_budget(run.folder(args.out))
            bar.update(max(reached - done[run], 0))
            done[run] = max(done[run], reached)
            if proc.poll() is not None:
                del running[run]
                if proc.returncode:
                    failed[run] = f"exit {proc.returncode}; see {args.out / 'logs' / run.learner / run.task}/" \
                                  f"{run.name}-seed{run.seed}.log"
                    tqdm.write(f"FAILED: {run.learner} {run.task} {run.name} seed {run.seed}: {failed[run]}")
        bar.set_postfix(running=len(running), pending=len(pending), failed=len(failed))
    bar.close()

    write_results(args.out, interactions)
    print(f"wrote {args.out / 'summary.md'}; {len(failed)} run(s) failed" + "".join(
        f"\n  {r.learner} {r.task} {r.name} seed {r.seed}: {why}" for r, why in failed.items()))
    if failed:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
