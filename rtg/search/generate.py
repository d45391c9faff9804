"""Dataset generation: rounds of beam searches written as resumable shards (recipes/generate.py).

Work proceeds in rounds of ``pairs`` (goal state, target initial state) pairs; round r draws its
pairs from seed ``(seed, r)``, so a dataset is reproducible and an interrupted run resumes after
the last finished round (each round is one shard, written atomically, then recorded in
``metadata.json``). Generation stops once the dataset holds at least ``transitions``.
"""

from __future__ import annotations

import functools
import itertools
import multiprocessing
import os
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import rtg
from rtg.search.beam import GAP_TOLERANCE, beam_search, genuine
from rtg.search.dataset import finished_shards, load_dataset, read_metadata, write_metadata, write_shard

__all__ = ["branching", "generate_dataset", "summary_table"]

OLDER_DEFAULTS = {"action_mode": "discrete", "require_converged": True}  # of datasets written before these settings


def generate_dataset(out: str | Path, task: str = "gathering", transitions: int = 49144, breadth: int = 8,
                     depth: int = 16, min_improvement: float = 0.0, gap_tolerance: float = GAP_TOLERANCE, pairs: int = 8,
                     seed: int = 0, progress: bool = True, patience: int = 1, action_mode: str = "discrete",
                     candidates: int = 48, require_converged: bool = False, workers: int = 1,
                     focus_shots: bool = True) -> dict:
    """Generate (or resume, or extend) the dataset at ``out``; returns its metadata.

    Args:
        out: dataset directory.
        task: one of ``rtg.TASKS``.
        transitions: stop once the dataset holds at least this many (>= 1).
        breadth, depth, min_improvement, gap_tolerance, patience, require_converged, focus_shots:
            :func:`rtg.search.beam_search` settings (the beam ablation of the paper's Figure 9 varies breadth and depth).
            Two defaults differ from ``beam_search``'s (Algorithm 1 with certified predecessors):
            breadth 8, and ``require_converged=False``, so that a candidate whose replay lands
            within ``gap_tolerance`` is a node even where the SQP stalled short of its tolerance.
            Measured on 16 Gathering pairs (two rounds): the median beam closes 61 % of
            ``r(s_T)`` with both, 41 % with breadth 8 alone, 21 % with neither (40 pairs). Such
            nodes' chains hold in the object centres (the gap) but not exactly in angle: in the
            Gathering dataset of those 16 pairs, 24 % of the genuine rows did not converge, and
            their replays missed their node's largest object angle by a median 0.095 rad (q90
            0.44) and its centres by 0.009; the converged rows' by 1e-9 and 1e-10.
        pairs: pairs searched together in one round (>= 1).
        seed: base seed of the rounds.
        progress: show a progress bar (transitions, rate, ETA).
        action_mode: ``"discrete"`` (every action of every node) or ``"continuous"`` (the TD3
            variant: ``candidates`` sampled pushes per node, see :func:`rtg.search.beam_search`).
        candidates: continuous only: sampled pushes per node.
        workers: rounds searched at once, each in its own single-threaded process. The
            small batched solves of a search use a second core poorly (measured: one round on one
            thread beside another gave 47.9 transitions/s, about what one round gets with both
            threads), so two workers on two cores nearly double the rate. Every round is the one
            a single worker would search, but the dataset holds the rounds that finished first:
            once it reaches ``transitions`` the rounds still running are stopped, so it may lack
            a round that one worker would have searched and hold a later one instead (a later,
            larger run fills such gaps first).

    Raises:
        ValueError: if ``out`` holds a dataset of another task or made with other settings.
    """
    for name, value in (("transitions", transitions), ("breadth", breadth), ("depth", depth), ("pairs", pairs),
                        ("candidates", candidates), ("workers", workers)):
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    if action_mode not in rtg.envs.ACTION_MODES:
        raise ValueError(f"action_mode must be one of {rtg.envs.ACTION_MODES}, got {action_mode!r}")
    out = Path(out)
    config = {"task": task, "breadth": breadth, "depth": depth, "min_improvement": min_improvement,
              "gap_tolerance": gap_tolerance, "patience": patience, "pairs": pairs, "seed": seed,
              "action_mode": action_mode, "require_converged": require_converged}
    if action_mode == "continuous":
        config["candidates"] = candidates
    hinged = bool(_env(task, seed, action_mode).sim.scene.joint_bodies.numel())
    if hinged:  # focus_shots acts on the chain shot only
        config["focus_shots"] = focus_shots
    if (out / "metadata.json").exists():
        meta = read_metadata(out, task)
        older = OLDER_DEFAULTS | ({"focus_shots": False} if hinged else {})  # hinged datasets from before the focus
        if older | meta["config"] != config:
            raise ValueError(f"{out} was generated with other settings {meta['config']}, not {config}")
    else:
        meta = {"task": task, "rtg_version": rtg.__version__, "config": config, "rounds": []}
    rounds = {r["round"]: r for r in meta["rounds"]}
    done = [i for i in finished_shards(out) if i in rounds]
    rounds = {i: rounds[i] for i in done}
    total = sum(r["transitions"] for r in rounds.values())
    # wall time of the generate calls (older datasets: their rounds', searched one at a time)
    t_call, elapsed_before = time.perf_counter(), meta.get("elapsed_s", sum(r["wall_s"] for r in rounds.values()))
    bar = tqdm(total=transitions, initial=min(total, transitions), unit="tr", dynamic_ncols=True, mininterval=2.0,
               disable=not progress)
    search = {"breadth": breadth, "depth": depth, "min_improvement": min_improvement, "gap_tolerance": gap_tolerance,
              "patience": patience, "candidates": candidates, "require_converged": require_converged,
              "focus_shots": focus_shots}
    job = (str(out), task, action_mode, seed, pairs, search)
    todo = (r for r in itertools.count() if r not in rounds)  # in order, filling any round an interruption left out

    def record(entry: dict) -> None:
        nonlocal total
        rounds[entry["round"]] = entry
        total += entry["transitions"]
        meta["rounds"] = [rounds[i] for i in sorted(rounds)]
        meta["elapsed_s"] = elapsed_before + time.perf_counter() - t_call
        write_metadata(out, _summarise(meta))
        bar.set_postfix(nodes=sum(x["expansions"] for x in meta["rounds"]))

    if workers == 1:
        while total < transitions:
            r = next(todo)
            bar.set_description(f"round {r}")
            record(_run_round(*job, r, bar.update))
    else:
        _run_in_processes(job, todo, workers, lambda: total < transitions, record, bar)
    bar.close()
    meta["rounds"] = [rounds[i] for i in sorted(rounds)]
    meta = _summarise(meta, load_dataset(out, task, action_mode), gap_tolerance)
    write_metadata(out, meta)
    return meta


def _run_round(out: str, task: str, action_mode: str, seed: int, pairs: int, search: dict, r: int,
               progress=None) -> dict:
    """Search round ``r`` (its pairs drawn from seed ``(seed, r)``), write its shard, and return its record."""
    env = _env(task, seed, action_mode)
    gen = torch.Generator().manual_seed(seed * 1_000_003 + r)
    goals = env.task.sample_goal_states(pairs, gen)
    targets = env.task.sample_initial_states(pairs, gen)
    data, stats = beam_search(env, goals, targets, return_stats=True, progress=progress, generator=gen, **search)
    write_shard(out, r, data)
    return {
        "round": r, "transitions": data.batch_size[0], "expansions": stats.expansions,
        "candidates": stats.candidates, "wall_s": stats.wall_s, "reverse_s": stats.reverse_s,
        "transitions_per_depth": stats.transitions_per_depth, "initial_rank": stats.initial_rank,
        "best_rank": stats.best_rank, "depth_reached": stats.depth_reached,
        "closed_fraction": stats.closed_fraction().tolist(),
        "sqp_iterations_median": float(np.median(stats.iterations)),
        "converged_fraction": len(stats.gaps) / max(stats.candidates, 1),
    }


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


def _run_in_processes(job: tuple, todo, workers: int, short, record, bar) -> None:
    """Rounds from ``todo`` in ``workers`` single-threaded processes while ``short()``, each finished
    round passed to ``record`` (in the order they finish); once the target is reached the rounds
    still running, all beyond it, are stopped (their partial work is not kept)."""
    single = {k: "1" for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")}
    saved = {k: os.environ.get(k) for k in single}
    os.environ.update(single)  # inherited by the spawned workers
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    try:
        pool = context.Pool(workers, initializer=_start_worker, initargs=(queue, os.getpid()))
        try:
            running: dict = {}
            while short():
                while len(running) < workers:
                    r = next(todo)
                    running[r] = pool.apply_async(_run_round_reporting, (job, r))
                    bar.set_description(f"rounds to {r}")
                time.sleep(0.5)
                while not queue.empty():
                    bar.update(queue.get())
                for r in [r for r, result in running.items() if result.ready()]:
                    record(running.pop(r).get())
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
