"""Dataset generation: rounds of beam searches written as resumable shards (recipes/generate.py).

Work proceeds in rounds of ``pairs`` (goal state, target initial state) pairs; round r draws its
pairs from seed ``(seed, r)``, so a dataset is reproducible and an interrupted run resumes after
the last finished round (each round is one shard, written atomically with its own record and
checksums, then summarised in ``metadata.json``). Generation stops once the dataset holds at
least ``transitions``.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import multiprocessing
import os
import time
from pathlib import Path

import numba
import numpy as np
import torch
from tensordict import TensorDict
from tqdm import tqdm

import rtg
from rtg.files import exclusive_lock
from rtg.search.beam import GAP_TOLERANCE, SearchSettings, beam_search, genuine
from rtg.search.dataset import (finished_shards, load_dataset, read_metadata, read_round, write_metadata,
                                 write_shard)

GENERATION_BACKENDS = ("processes", "ray")  # where the rounds of a generation run


_DEFAULT = SearchSettings()

__all__ = ["GENERATION_BACKENDS", "branching", "generate_dataset", "summary_table"]

def generate_dataset(out: str | Path, task: str = "gathering", transitions: int = 49144,
                     breadth: int = _DEFAULT.breadth, depth: int = _DEFAULT.depth,
                     min_improvement: float = _DEFAULT.min_improvement, gap_tolerance: float = _DEFAULT.gap_tolerance,
                     pairs: int = 8, seed: int = 0, progress: bool = True, patience: int = _DEFAULT.patience,
                     action_mode: str = "discrete", candidates: int = _DEFAULT.candidates,
                     require_converged: bool = _DEFAULT.require_converged, workers: int = 1,
                     focus_shots: bool = _DEFAULT.focus_shots, backend: str = "processes") -> dict:
    """Generate (or resume, or extend) the dataset at ``out``; returns its metadata.

    The dataset is rounds 0, 1, … up to the first at which it holds ``transitions``; round r is
    the same whoever searches it (its pairs and the search's random draws come from seed
    ``(seed, r)``, and it runs on one thread in one batch), so on one machine the dataset is
    the same, bit for bit, for any ``workers`` and however often the run was interrupted. Across
    CPU families it is not: LAPACK and BLAS kernels differ with the SIMD width in the last bit,
    and the search's branching amplifies that (every stored transition is still a true
    transition of the env that replayed it).

    Args:
        out: dataset directory; one generation at a time may write it (a lock file says who).
        task: one of ``rtg.TASKS``.
        transitions: stop once the dataset holds at least this many (>= 1).
        breadth, depth, min_improvement, gap_tolerance, patience, require_converged, focus_shots:
            :func:`rtg.search.beam_search` settings (:class:`SearchSettings`; the beam ablation of
            the paper's Figure 9 varies breadth and depth). Two defaults differ from
            ``beam_search``'s: breadth 8, and ``require_converged=False``, so that a candidate whose
            replay lands within ``gap_tolerance`` is a node even where the SQP stalled short of its
            tolerance.
        pairs: pairs searched together in one round (>= 1).
        seed: base seed of the rounds (>= 0).
        progress: show a progress bar (transitions, rate, ETA).
        action_mode: ``"discrete"`` (every action of every node) or ``"continuous"`` (the TD3
            variant: ``candidates`` sampled pushes per node, see :func:`rtg.search.beam_search`).
        candidates: continuous only: sampled pushes per node.
        workers: rounds searched at once, each in its own single-threaded process (the small
            batched solves of a search use a second core poorly, so two workers on two cores
            nearly double the rate); one worker searches in this process where torch and numba
            run on one thread here, and in a worker process otherwise. A worker's round that finishes
            beyond the dataset's last round is kept on disk, outside the dataset, for a later,
            larger run.
        backend: where the rounds run: ``"processes"`` (local worker processes) or ``"ray"`` (each
            round a Ray task of one CPU, ``workers`` of them in flight, on the Ray instance this
            process is connected to, else on a local one of ``workers`` CPUs; see
            :mod:`rtg.search.ray_rounds`). The dataset is the same with either.

    Raises:
        ValueError: if an argument is out of range, or ``out`` holds a dataset of another task,
            made with other settings or by an older format.
        RuntimeError: if another generation is writing ``out``.
        PermissionError: if ``out`` cannot be written (before any round is searched).
    """
    for name, value in (("transitions", transitions), ("breadth", breadth), ("depth", depth), ("pairs", pairs),
                        ("candidates", candidates), ("workers", workers), ("patience", patience)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    if task not in rtg.TASKS:
        raise ValueError(f"task must be one of {rtg.TASKS}, got {task!r}")
    if action_mode not in rtg.envs.ACTION_MODES:
        raise ValueError(f"action_mode must be one of {rtg.envs.ACTION_MODES}, got {action_mode!r}")
    if backend not in GENERATION_BACKENDS:
        raise ValueError(f"backend must be one of {GENERATION_BACKENDS}, got {backend!r}")
    out = Path(out)
    config = {"task": task, "breadth": breadth, "depth": depth, "min_improvement": min_improvement,
              "gap_tolerance": gap_tolerance, "patience": patience, "pairs": pairs, "seed": seed,
              "action_mode": action_mode, "require_converged": require_converged}
    if action_mode == "continuous":
        config["candidates"] = candidates
    hinged = bool(_env(task, seed, action_mode).sim.scene.joint_bodies.numel())
    if hinged:  # focus_shots acts on the chain shot only
        config["focus_shots"] = focus_shots
    with exclusive_lock(out, "a dataset generation"):
        return _generate(out, config, transitions, workers, progress, backend)


def _generate(out: Path, config: dict, transitions: int, workers: int, progress: bool, backend: str) -> dict:
    if (out / "metadata.json").exists():
        meta = read_metadata(out, config["task"])
        if meta["format_version"] == 1:
            raise ValueError(f"{out} holds a dataset of format version 1 (shards without checksums); generate into "
                             "a new folder")
        if meta["config"] != config:
            differ = sorted(k for k in config.keys() | meta["config"].keys() if meta["config"].get(k) != config.get(k))
            raise ValueError(f"{out} was generated with other settings ({', '.join(differ)} differ): "
                             f"{meta['config']}, not {config}")
    else:
        meta = {"task": config["task"], "rtg_version": rtg.__version__, "config": config, "rounds": []}
    # every finished round, in the dataset or beyond it, from its shard's own record
    rounds = {i: info["record"] for i in finished_shards(out) if (info := read_round(out, i)) and info["record"]}

    def dataset_rounds() -> list[int]:  # rounds 0, 1, ... until the target is reached or a round is missing
        chosen, total = [], 0
        while total < transitions and len(chosen) in rounds:
            total += rounds[len(chosen)]["transitions"]
            chosen.append(len(chosen))
        return chosen

    def held() -> int:
        return sum(rounds[i]["transitions"] for i in dataset_rounds())

    t_call, elapsed_before = time.perf_counter(), meta.get("elapsed_s", 0.0)  # wall time of the generate calls
    bar = tqdm(total=transitions, initial=min(held(), transitions), unit="tr", dynamic_ncols=True, mininterval=2.0,
               disable=not progress)
    search = dataclasses.asdict(SearchSettings.of(config))
    job = (str(out), config["task"], config["action_mode"], config["seed"], config["pairs"], search)

    def save() -> None:
        chosen = dataset_rounds()
        total = sum(rounds[i]["transitions"] for i in chosen)
        meta.update(rounds=[rounds[i] for i in chosen], target_transitions=transitions, complete=total >= transitions,
                    elapsed_s=elapsed_before + time.perf_counter() - t_call)
        write_metadata(out, _summarise(meta))

    def record(entry: dict) -> None:
        rounds[entry["round"]] = entry
        save()
        bar.n = min(held(), transitions)
        bar.refresh()
        bar.set_postfix(nodes=sum(x["expansions"] for x in meta["rounds"]))

    def todo():  # the rounds the dataset still lacks, in order (so an interrupted run fills its gaps first)
        return (r for r in itertools.count() if r not in rounds)

    save()
    if backend == "ray":
        from rtg.search.ray_rounds import run_in_ray

        run_in_ray(job, todo, workers, lambda: held() < transitions, record, bar)
    elif workers == 1 and _single_threaded():  # (else in a single-threaded worker: see _run_in_processes)
        while held() < transitions:
            r = next(todo())
            bar.set_description(f"round {r}")
            record(_run_round(*job, r, bar.update))
    else:
        _run_in_processes(job, todo, workers, lambda: held() < transitions, record, bar)
    bar.close()
    save()
    return _finish(out, meta)


def _finish(out: Path, meta: dict) -> dict:
    """The metadata with the statistics of the stored transitions, written and returned."""
    data = load_dataset(out, meta["task"], meta["config"]["action_mode"])
    meta = _summarise(meta, data, meta["config"]["gap_tolerance"])
    write_metadata(out, meta)
    return meta


def _run_round(out: str, task: str, action_mode: str, seed: int, pairs: int, search: dict, r: int,
               progress=None) -> dict:
    """Search round ``r``, write its shard under ``out``, and return its record."""
    data, entry = search_round(task, action_mode, seed, pairs, search, r, progress)
    write_shard(out, r, data, entry)
    return entry


def search_round(task: str, action_mode: str, seed: int, pairs: int, search: dict, r: int,
                 progress=None) -> tuple[TensorDict, dict]:
    """Round ``r``'s transitions and record (its pairs drawn from seed ``(seed, r)``); writes nothing."""
    env = _env(task, seed, action_mode)
    gen = torch.Generator().manual_seed(seed * 1_000_003 + r)
    goals = env.task.sample_goal_states(pairs, gen)
    targets = env.task.sample_initial_states(pairs, gen)
    data, stats = beam_search(env, goals, targets, return_stats=True, progress=progress, generator=gen, **search)
    entry = {
        "round": r, "transitions": data.batch_size[0], "expansions": stats.expansions,
        "candidates": stats.candidates, "wall_s": stats.wall_s, "reverse_s": stats.reverse_s,
        "transitions_per_depth": stats.transitions_per_depth, "initial_rank": stats.initial_rank,
        "best_rank": stats.best_rank, "depth_reached": stats.depth_reached,
        "closed_fraction": stats.closed_fraction().tolist(),
        "sqp_iterations_median": float(np.median(stats.iterations)) if len(stats.iterations) else float("nan"),
        "converged_fraction": len(stats.gaps) / max(stats.candidates, 1),
    }
    return data, entry


def _single_threaded() -> bool:
    """Whether this process computes as a worker does: torch and numba on one thread each (the
    reverse simulator's compiled constraints come out differently, in the last bits, on two numba
    threads than on one)."""
    return torch.get_num_threads() == 1 and numba.get_num_threads() == 1


@functools.cache
def _env(task: str, seed: int, action_mode: str):
    return rtg.make_env(task, seed=seed, action_mode=action_mode)


_WORKER: dict = {}  # in a worker process: the queue its progress goes to, and the parent's pid


def _start_worker(queue, parent: int) -> None:
    _WORKER.update(queue=queue, parent=parent)


def _run_round_reporting(job: tuple, r: int) -> dict:
    """:func:`_run_round` in a worker process, its progress sent to the parent; the worker exits
    once the parent is gone, however it ended."""

    def report(n: int) -> None:
        if os.getppid() != _WORKER["parent"]:
            os._exit(1)
        _WORKER["queue"].put(n)

    return _run_round(*job, r, report)


SINGLE_THREADED = {k: "1" for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")}


def schedule(submit, ready, result, cancel, todo, workers: int, short, record, bar, poll=None) -> None:
    """Keep ``workers`` rounds from ``todo()`` in flight while ``short()``, each finished one's record
    passed to ``record`` (in the order they finish); once the target is reached the rounds still
    running are cancelled (their partial work is not kept). ``submit(r)`` starts round r and
    returns a handle; ``ready``, ``result`` and ``cancel`` take one; ``poll()`` runs between checks."""
    running: dict = {}
    try:
        while short():
            for r in todo():
                if len(running) == workers:
                    break
                if r not in running:
                    running[r] = submit(r)
            bar.set_description(f"rounds to {max(running)}")
            time.sleep(0.5)
            if poll is not None:
                poll()
            for r in [r for r, handle in running.items() if ready(handle)]:
                record(result(running.pop(r)))
    finally:
        for handle in running.values():
            cancel(handle)


def _run_in_processes(job: tuple, todo, workers: int, short, record, bar) -> None:
    """:func:`schedule` over ``workers`` single-threaded local processes.

    A round's arithmetic depends on torch's and numba's thread counts (multi-threaded BLAS, the
    compiled constraints), so even one worker runs in its own process unless this one is
    single-threaded already: switching a process between thread counts (``torch.set_num_threads``)
    corrupts MKL's batched LU here.
    """
    saved = {k: os.environ.get(k) for k in SINGLE_THREADED}
    os.environ.update(SINGLE_THREADED)  # inherited by the spawned workers
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()

    def progress() -> None:
        while not queue.empty():
            bar.update(queue.get())

    try:
        pool = context.Pool(workers, initializer=_start_worker, initargs=(queue, os.getpid()))
        try:
            schedule(lambda r: pool.apply_async(_run_round_reporting, (job, r)), lambda h: h.ready(),
                     lambda h: h.get(), lambda h: None, todo, workers, short, record, bar, progress)
        finally:
            pool.terminate()
            pool.join()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _summarise(meta: dict, data=None, gap_tolerance: float = GAP_TOLERANCE) -> dict:
    """Counts and statistics over all finished rounds (and over the stored transitions when given)."""
    rounds = meta["rounds"]
    closed = [c for r in rounds for c in r["closed_fraction"]]
    per_depth: list[int] = []
    for r in rounds:
        for d, n in enumerate(r["transitions_per_depth"]):
            per_depth += [0] * (d + 1 - len(per_depth))
            per_depth[d] += n
    search = sum(r["wall_s"] for r in rounds)  # summed over the rounds, which may have run side by side
    wall = meta.get("elapsed_s", search)
    expansions = sum(r["expansions"] for r in rounds)
    out = {**meta, "transitions": sum(r["transitions"] for r in rounds), "pairs": len(closed),
           "expansions": expansions, "wall_s": wall, "transitions_per_s": sum(r["transitions"] for r in rounds) / wall,
           "wall_s_per_expansion": search / max(expansions, 1), "transitions_per_depth": per_depth,
           "closed_fraction_quantiles": _quantiles(closed)}
    if data is not None:
        gap = data["gap"][data["converged"]].double()
        out["reward_fraction"] = float(data["next", "reward"].mean())
        out["converged_fraction"] = float(data["converged"].double().mean())
        out["replay_gap_quantiles_converged"] = _quantiles(gap.tolist())
        out["branching"] = branching(data, gap_tolerance)
    return out


def branching(data, gap_tolerance: float = GAP_TOLERANCE) -> dict:
    """What the search found below each expanded node (goals excluded), averaged over the nodes.

    ``stored``: transitions kept per node (of its candidates, those with a collision-free
    predecessor and pusher start); ``genuine``: of these, the ones the beam may expand
    (:func:`rtg.search.genuine`); ``improving``: genuine predecessors
    ranked closer to the target than the node; ``without_improving``: the fraction of nodes with
    none. Where ``improving`` is small the pairs stop early and the beams close little of their
    distance.

    Args:
        data: a dataset with the ``parent`` and ``rank`` columns of :func:`rtg.search.beam_search`
            and what :func:`rtg.search.genuine` reads.
        gap_tolerance: the search's gap tolerance (for datasets without a ``genuine`` column).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> rows = TensorDict({"parent": torch.tensor([-1, 0, 0]), "rank": torch.tensor([5.0, 4.0, 6.0]),
        ...                    "converged": torch.tensor([True, True, False]),
        ...                    "gap": torch.tensor([0.0, 0.0, 0.0])}, batch_size=[3])
        >>> branching(rows)
        {'nodes': 1, 'stored': 2.0, 'genuine': 1.0, 'improving': 1.0, 'without_improving': 0.0}
    """
    parent, rank = data["parent"], data["rank"].double()
    good = genuine(data, gap_tolerance)
    child = parent >= 0
    nodes, slot = parent[child].unique(return_inverse=True)
    if nodes.numel() == 0:
        return {"nodes": 0}

    def count(mask: torch.Tensor) -> torch.Tensor:  # per node, its children where mask holds
        return torch.zeros(nodes.numel(), dtype=torch.float64).index_add_(0, slot, mask[child].double())

    improving = count(good & (rank < rank[parent.clamp_min(0)]))
    return {"nodes": nodes.numel(), "stored": float(count(child).mean()), "genuine": float(count(good).mean()),
            "improving": float(improving.mean()), "without_improving": float((improving == 0).double().mean())}


def _quantiles(values) -> dict:
    if not len(values):
        return {}
    v = torch.tensor(values, dtype=torch.float64)
    qs = (0.1, 0.25, 0.5, 0.75, 0.9)
    return {f"q{int(q * 100)}": float(x) for q, x in zip(qs, v.quantile(torch.tensor(qs, dtype=torch.float64)))}


def _per_node(meta: dict) -> str:
    config = meta["config"]
    if config.get("action_mode") == "continuous":
        return f"{config['candidates']} sampled pushes"
    return f"{rtg.make_env(meta['task']).num_actions} actions"


def summary_table(meta: dict) -> str:
    q = meta["closed_fraction_quantiles"]
    g = meta.get("replay_gap_quantiles_converged", {})
    rows = [
        ("task", meta["task"]), ("transitions", meta["transitions"]), ("pairs searched", meta["pairs"]),
        ("nodes expanded", meta["expansions"]), ("wall time", f"{meta['wall_s']:.0f} s"),
        ("transitions / s", f"{meta['transitions_per_s']:.1f}"),
        (f"wall s per expansion in a round ({_per_node(meta)})", f"{meta['wall_s_per_expansion']:.2f}"),
        ("ending in the goal (reward 1)", f"{meta.get('reward_fraction', float('nan')):.1%}"),
        ("converged candidates", f"{meta.get('converged_fraction', float('nan')):.1%}"),
        ("closed fraction of r(s_T): q25 / median / q75", f"{q.get('q25', 0):.2f} / {q.get('q50', 0):.2f} / "
                                                          f"{q.get('q75', 0):.2f}"),
        ("replay gap (converged): median / q90", f"{g.get('q50', float('nan')):.2g} / {g.get('q90', float('nan')):.2g}"),
        ("transitions per depth", " ".join(str(n) for n in meta["transitions_per_depth"])),
    ]
    b = meta.get("branching", {})
    if b.get("nodes"):
        rows.append(("per expanded node: stored / genuine / rank-improving",
                     f"{b['stored']:.1f} / {b['genuine']:.1f} / {b['improving']:.1f} "
                     f"(none improving: {b['without_improving']:.0%})"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows) + "\n"
