"""Reverse Trajectory Generation by beam search (paper §4.3, Algorithm 1).

Backwards from goal states s_T towards target initial states s0*: at every depth all active nodes of
all pairs, times all actions, go to the reverse simulator in one batched call; every generated
transition is kept (Algorithm 1, line 12) — it is the *forward-replayed* one, so it is a true
transition of the environment even when the optimiser missed; the candidates that are genuine
predecessors (converged, and replay within ``gap_tolerance`` of the node; with
``require_converged=False`` the replay alone decides) are ranked by
``r(s) = ‖s − s0*‖_M`` (object centres only) and the best ``breadth`` *distinct* ones of each pair
become its next active nodes (two candidates within ``gap_tolerance`` of each other, typically the
same pushes in another order, count once). A pair stops at ``depth`` or when its best rank
improves by less than ``min_improvement`` (line 16), so the best rank it keeps never gets worse.
In a continuous-action env (the TD3 variant, paper §5.3) each node is expanded into ``candidates``
sampled object-relative pushes (:func:`sample_pushes`, reversed by
:meth:`~rtg.reverse.ReverseSimulator.reverse_pushes`), a sampled discretisation of the action space,
and the transitions store the continuous action ``(x, y, Δx, Δy)`` that replays each.
As in Algorithm 1 the best rank starts at infinity, so every pair expands its goal at least once,
even when no single push brings its state closer to the target. ``patience`` > 1 lets a pair go
on through that many depths without enough improvement (it keeps expanding its current top nodes;
its best rank stays the best seen); ``patience=1`` is Algorithm 1.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict

from rtg.envs.push_env import PushEnv
from rtg.reverse import ChainShotOptions, ReverseSimulator, replay_gap

__all__ = ["GAP_TOLERANCE", "SearchSettings", "SearchStats", "beam_search", "genuine", "rank", "sample_pushes",
           "transitions"]

# a predecessor whose replay lands within this mean object-centre distance of its successor is a
# genuine one (its chain to the goal holds): 1 % of the push stride
GAP_TOLERANCE = 0.02


@dataclass(frozen=True)
class SearchSettings:
    """The settings of Algorithm 1 and their defaults, one place for :func:`beam_search`,
    :func:`rtg.search.generate_dataset` and ``recipes/generate.py`` (a dataset records them in its config).

    Example:
        >>> SearchSettings.of({"breadth": 2, "seed": 0}).breadth, SearchSettings().require_converged
        (2, False)
    """

    breadth: int = 8
    depth: int = 16
    min_improvement: float = 0.0
    gap_tolerance: float = GAP_TOLERANCE
    patience: int = 1
    candidates: int = 48  # (continuous actions only)
    require_converged: bool = False  # (the replay alone decides; see beam_search)
    focus_shots: bool = True  # (hinged scenes only)

    @classmethod
    def of(cls, config: dict) -> SearchSettings:
        """The settings a dataset's recorded ``config`` holds (the defaults for those it leaves out)."""
        return cls(**{f.name: config[f.name] for f in dataclasses.fields(cls) if f.name in config})


_DEFAULT = SearchSettings()


def rank(state: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``‖s − s0*‖_M``: Euclidean distance between the stacked object centres of ``state`` and ``target``.

    Example:
        >>> import torch
        >>> s, t = torch.zeros(3, 6), torch.zeros(3, 6)
        >>> t[1:, 0] = 3.0                        # both objects 3 away along x (body 0, the pusher, is ignored)
        >>> round(float(rank(s, t)), 4)
        4.2426
    """
    return (state[..., 1:, :2] - target[..., 1:, :2]).flatten(-2).norm(dim=-1)


def transitions(env: PushEnv, state: torch.Tensor, action: torch.Tensor, next_state: torch.Tensor) -> TensorDict:
    """Transitions ``(state, action) → next_state`` in the layout ``env.step`` writes (TorchRL).

    Keys: ``observation``, ``state``, ``action`` and ``("next", observation | state | reward | done |
    terminated | truncated)``; the reward and ``terminated`` are the task's success of ``next_state``.
    """
    task = env.task
    success = task.reward(next_state)[:, None]
    return TensorDict({
        "observation": task.observation(state), "state": state, "action": action,
        "next": {"observation": task.observation(next_state), "state": next_state,
                 "reward": success.to(torch.float32), "done": success.clone(), "terminated": success,
                 "truncated": torch.zeros_like(success)},
    }, batch_size=[state.shape[0]])


def genuine(data: TensorDict, gap_tolerance: float = GAP_TOLERANCE) -> torch.Tensor:
    """``(M,)`` bool: which rows of a search's output are genuine predecessors of their successor node,
    the rows the beam could expand (its ``genuine`` column; for datasets written before that column,
    converged with a replay gap within ``gap_tolerance``).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> rows = TensorDict({"converged": torch.tensor([True, True, False]),
        ...                    "gap": torch.tensor([0.0, 0.5, 0.0])}, batch_size=[3])
        >>> genuine(rows).tolist()
        [True, False, False]
    """
    if "genuine" in data.keys():
        return data["genuine"]
    return data["converged"] & (data["gap"] <= gap_tolerance)


def sample_pushes(count: int, env: PushEnv, generator: torch.Generator, travel: tuple[float, float] = (0.5, 1.0)
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """``count`` random object-relative pushes: a uniform object, a uniform direction, and a length
    uniform in ``travel`` (fractions of ``env.push_stride``), so every displacement lies in the
    continuous action box.

    Returns:
        ``(body (count,), displacement (count, 2))``: body indices (1 = the first object) and
        float64 displacements, as :meth:`~rtg.reverse.ReverseSimulator.reverse_pushes` takes them.

    Example:
        >>> import torch, rtg
        >>> env = rtg.make_env("gathering", seed=0, action_mode="continuous")
        >>> body, disp = sample_pushes(5, env, torch.Generator().manual_seed(0))
        >>> body.shape, disp.shape, bool((disp.norm(dim=-1) <= env.push_stride).all())
        (torch.Size([5]), torch.Size([5, 2]), True)
    """
    low, high = travel
    if not 0 < low <= high <= 1:
        raise ValueError(f"travel must be (low, high) with 0 < low <= high <= 1, got {travel!r}")
    body = torch.randint(1, env.task.num_objects + 1, (count,), generator=generator)
    angle = 2 * math.pi * torch.rand(count, generator=generator, dtype=torch.float64)
    length = env.push_stride * (low + (high - low) * torch.rand(count, generator=generator, dtype=torch.float64))
    return body, length[:, None] * torch.stack([torch.cos(angle), torch.sin(angle)], -1)


@dataclass
class SearchStats:
    """What a search did: counts per depth, how far the beams got, solver effort and wall time."""

    expansions: int = 0  # nodes expanded (each into every action, or into sampled candidates)
    candidates: int = 0  # reverse-simulator candidates
    wall_s: float = 0.0
    reverse_s: float = 0.0  # inside ReverseSimulator.reverse
    initial_rank: list[float] = field(default_factory=list)  # per pair: r(s_T)
    best_rank: list[float] = field(default_factory=list)  # per pair: best rank of a kept node (r(s_T) if none)
    best_rank_by_depth: list[list[float]] = field(default_factory=list)  # per depth, per pair, after selection (inf: none yet)
    depth_reached: list[int] = field(default_factory=list)  # per pair: depth of its best node
    transitions_per_depth: list[int] = field(default_factory=list)
    iterations: list[int] = field(default_factory=list)  # SQP iterations of every candidate
    gaps: list[float] = field(default_factory=list)  # replay gap of every converged candidate

    def closed_fraction(self) -> torch.Tensor:
        """Per pair, the fraction of its initial distance ``r(s_T)`` the beam closed."""
        initial, best = torch.tensor(self.initial_rank), torch.tensor(self.best_rank)
        return 1 - best / initial.clamp_min(1e-12)


def _distinct(states: torch.Tensor, order: torch.Tensor, count: int, tolerance: float) -> torch.Tensor:
    """The first ``count`` rows of ``order`` whose states differ from every row taken before by more
    than ``tolerance`` (mean object-centre distance, the replay-gap metric): pushes applied in another
    order reach the same state, and a beam of copies would search no wider than one node."""
    ordered = states[order]
    taken: list[int] = []
    for i in range(order.shape[0]):
        if len(taken) == count:
            break
        if not taken or replay_gap(ordered[taken], ordered[i]).min() > tolerance:
            taken.append(i)
    return order[taken]


def _closer_start(nodes: torch.Tensor, targets: torch.Tensor):
    """The reverse simulator's ``priority`` for candidates of ``nodes`` searched towards ``targets``:
    shots whose start ranks closer to the target than the candidate's node."""
    here = rank(nodes, targets)

    def priority(start: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        return rank(start, targets[rows]) < here[rows]

    return priority


def beam_search(
    env: PushEnv,
    goal_states: torch.Tensor,
    target_states: torch.Tensor,
    breadth: int = _DEFAULT.breadth,
    depth: int = _DEFAULT.depth,
    min_improvement: float = _DEFAULT.min_improvement,
    patience: int = _DEFAULT.patience,
    gap_tolerance: float = _DEFAULT.gap_tolerance,
    reverse: ReverseSimulator | None = None,
    max_candidates: int = 384,
    return_stats: bool = False,
    progress=None,
    candidates: int = _DEFAULT.candidates,
    generator: torch.Generator | None = None,
    require_converged: bool = _DEFAULT.require_converged,
    focus_shots: bool = _DEFAULT.focus_shots,
) -> TensorDict | tuple[TensorDict, SearchStats]:
    """Algorithm 1 for the pairs ``(goal_states[p], target_states[p])``, all pairs at once.

    Args:
        env: the :class:`~rtg.envs.PushEnv` whose pushes are reversed (discrete: every action
            of every node; continuous: ``candidates`` sampled pushes per node).
        goal_states: ``(P, N, 6)`` states with reward 1 (s_T).
        target_states: ``(P, N, 6)`` initial states to search towards (s0*).
        breadth: B, distinct nodes kept per pair and depth (>= 1).
        depth: d_max, reverse steps at most (>= 1).
        min_improvement: δr; a depth whose best node improves the pair's best rank by less
            counts as stale (>= 0).
        patience: a pair stops after this many stale depths in a row (>= 1; 1 is Algorithm 1).
        gap_tolerance: a candidate is a node (expanded further) only if it converged and its
            replay lands within this mean object-centre distance of its successor.
        reverse: the reverse simulator (default ``ReverseSimulator(env, chain=ChainShotOptions(slides=()))``: in
            hinged scenes the chain shot starts only from the back push, not also from two
            slid-back chains, which finds nearly every rank-improving predecessor in a fraction
            of the time; ``bench/chain_shot.py`` measures both).
        max_candidates: candidates per reverse call (bounds memory; results agree to round-off).
        return_stats: also return a :class:`SearchStats`.
        progress: optional callable ``progress(transitions_added)`` called after each reverse call.
        candidates: continuous env only: sampled pushes per node (>= 1).
        generator: continuous env only: draws the sampled pushes (default: seeded with 0).
        require_converged: False: the replay alone decides (any admissible candidate whose
            replay lands within ``gap_tolerance``, whatever the SQP's status): the chain to the
            goal holds just as well, and where the solver stalls short of its tolerance the
            replay still finds predecessors. True: a node's SQP must have converged as well.
            Only predecessors that are admissible states (``env.task.admissible``: no overlap,
            closed hinges) are stored at all.
        focus_shots: in hinged scenes, the reverse simulator's full chain shot goes only to the
            candidates whose shot starts closer to the pair's target than their node (the
            ``priority`` of :meth:`~rtg.reverse.ReverseSimulator.reverse`); the others stop early
            (``ChainShotOptions.quick_give_up``): nearly every predecessor that improves on its
            node's rank starts so, and those are the shots that land late (``bench/chain_shot.py``
            measures the time per expansion and the predecessors found with and without).

    Returns:
        The transitions (see :func:`transitions`) plus ``depth`` (reverse steps from the goal,
        1 = ends in s_T), ``pair``, ``gap``, ``converged``, ``genuine`` (the candidate qualified
        as a node, see :func:`genuine`), ``rank`` (of the predecessor) and
        ``parent`` (the row whose predecessor this transition's successor node is; -1 at depth 1),
        so following ``parent`` from a kept node walks its chain of true transitions to the goal;
        optionally the stats.

    Example:
        >>> import torch, rtg
        >>> from rtg.search import beam_search
        >>> env = rtg.make_env("gathering", seed=0)
        >>> g = torch.Generator().manual_seed(0)
        >>> goal, s0 = env.task.sample_goal_states(1, g), env.task.sample_initial_states(1, g)
        >>> data = beam_search(env, goal, s0, breadth=1, depth=1)
        >>> data.batch_size[0] > 0 and bool(data["next", "reward"].any())
        True
    """
    for name, value, low in (("breadth", breadth, 1), ("depth", depth, 1), ("patience", patience, 1),
                              ("max_candidates", max_candidates, 1), ("candidates", candidates, 1)):
        if not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    if min_improvement < 0 or gap_tolerance <= 0:
        raise ValueError(f"min_improvement must be >= 0 and gap_tolerance > 0, got {min_improvement}, {gap_tolerance}")
    n = env.sim.num_bodies
    goal_states = torch.as_tensor(goal_states, dtype=torch.float64)
    target_states = torch.as_tensor(target_states, dtype=torch.float64)
    if goal_states.shape != target_states.shape or goal_states.shape[1:] != (n, 6):
        raise ValueError(f"goal_states and target_states must both have shape (P, {n}, 6), got "
                         f"{tuple(goal_states.shape)} and {tuple(target_states.shape)}")
    if not env.task.reward(goal_states).all():
        raise ValueError("goal_states must all have reward 1 (env.task.reward)")
    reverse = reverse or ReverseSimulator(env, chain=ChainShotOptions(slides=()))
    stats = SearchStats()
    t_start = time.perf_counter()
    pairs = goal_states.shape[0]
    continuous = env.action_mode == "continuous"
    actions = candidates if continuous else env.num_actions
    generator = generator or torch.Generator().manual_seed(0)
    nodes, node_pair = goal_states.clone(), torch.arange(pairs)
    node_transition = torch.full((pairs,), -1)  # index in the output of the transition leading to each node
    stats.initial_rank = rank(goal_states, target_states).tolist()
    best = torch.full((pairs,), torch.inf, dtype=torch.float64)  # Algorithm 1, line 6
    reached = torch.zeros(pairs, dtype=torch.long)
    stale = torch.zeros(pairs, dtype=torch.long)
    out: list[TensorDict] = []
    stored = 0
    for d in range(1, depth + 1):
        if nodes.shape[0] == 0:
            break
        states = nodes.repeat_interleave(actions, 0)
        pair = node_pair.repeat_interleave(actions, 0)
        parent = node_transition.repeat_interleave(actions, 0)
        if continuous:
            body, displacement = sample_pushes(states.shape[0], env, generator)
        else:
            action = torch.arange(actions).repeat(nodes.shape[0])
        result = []
        for lo in range(0, states.shape[0], max_candidates):
            chunk = slice(lo, lo + max_candidates)
            priority = _closer_start(states[chunk], target_states[pair[chunk]]) if focus_shots else None
            t0 = time.perf_counter()
            if continuous:
                r = reverse.reverse_pushes(states[chunk], body[chunk], displacement[chunk], priority=priority)
            else:
                r = reverse.reverse(states[chunk], action[chunk], priority=priority)
            stats.reverse_s += time.perf_counter() - t0
            result.append(r.exclude("controls"))
            if progress is not None:
                progress(0)
        res = torch.cat(result)
        if continuous:
            action = res["action"]
        stats.expansions += nodes.shape[0]
        stats.candidates += states.shape[0]
        stats.iterations += res["iterations"].tolist()
        stats.gaps += res["gap"][res["converged"]].tolist()
        prev, replayed = res["prev_state"], res["replayed_state"]
        true = env.task.admissible(prev) & res["push_valid"]
        node_rank = rank(prev, target_states[pair])
        batch = transitions(env, prev[true], action[true], replayed[true])
        good = true & (res["gap"] <= gap_tolerance)
        if require_converged:
            good &= res["converged"]
        batch["depth"] = torch.full((int(true.sum()),), d, dtype=torch.long)
        for key in ("gap", "converged"):
            batch[key] = res[key][true]
        batch["genuine"] = good[true]
        batch["pair"], batch["rank"], batch["parent"] = pair[true], node_rank[true], parent[true]
        index = torch.full((states.shape[0],), -1)
        index[true] = stored + torch.arange(int(true.sum()))
        stored += int(true.sum())
        out.append(batch)
        stats.transitions_per_depth.append(batch.batch_size[0])
        if progress is not None:
            progress(batch.batch_size[0])
        # Select-Top-Nodes per pair among the genuine predecessors
        keep_nodes = []
        for p in pair[good].unique().tolist():
            mine = (good & (pair == p)).nonzero().squeeze(-1)
            order = _distinct(prev, mine[node_rank[mine].argsort()], breadth, gap_tolerance)
            top = node_rank[order[0]]
            stale[p] = stale[p] + 1 if top > best[p] - min_improvement else 0
            if stale[p] >= patience:
                continue  # line 16: the best rank did not improve enough; this pair stops
            if top < best[p]:
                best[p], reached[p] = top, d
            keep_nodes.append(order)
        stats.best_rank_by_depth.append(best.tolist())
        keep = torch.cat(keep_nodes) if keep_nodes else pair[:0]
        nodes, node_pair, node_transition = prev[keep], pair[keep], index[keep]
    never_kept = best.isinf()
    best[never_kept] = torch.tensor(stats.initial_rank, dtype=torch.float64)[never_kept]
    stats.best_rank, stats.depth_reached = best.tolist(), reached.tolist()
    stats.wall_s = time.perf_counter() - t_start
    no_action = env.action_spec_unbatched.zero()[None][:0]
    data = torch.cat(out) if out else transitions(env, goal_states[:0], no_action, goal_states[:0])
    return (data, stats) if return_stats else data
