"""Initial guesses of the reverse push's SQP: the push slid back straight, then made consistent by shooting.

Every guess starts from :func:`straight_push`: the pushed body, with every body its swept path runs
into, slid back along the push. :class:`StraightPush` (scenes without hinges) then shoots the push
with only the pushed bodies present; :class:`ChainShot` (hinged scenes) shoots it in hinge
coordinates (:mod:`rtg.reverse.shooting`) from a few starts. A guess is called as
``guess(problem, end, body, priority)`` and returns ``(v, plausible, polish)``: the stage variables,
whether a collision-free guess was found, and which candidates the SQP should start from it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import torch

from rtg.reverse.shooting import HingeCoordinates, shoot
from rtg.reverse.trajectory import PushTrajectory
from rtg.sim import Simulator, drive_pusher, pusher_start
from rtg.sim.geometry import wrap_angle
from rtg.sim.placement import PARKED, overlapping_pairs

__all__ = ["ChainShot", "ChainShotOptions", "InitialGuess", "Priority", "StraightPush", "straight_push"]

# priority(start (b, N, 6), rows (b,)) -> (b,) bool: which shots, starting at `start`, of candidates `rows`
# of a reverse call are worth the full chain shot (see ReverseSimulator.reverse)
Priority = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
GiveUp = tuple[tuple[int, float], ...]


class InitialGuess(Protocol):
    """``(v, plausible, polish) = guess(problem, end, body, priority)`` for the candidates of ``problem``."""

    def __call__(self, problem: PushTrajectory, end: torch.Tensor, body: torch.Tensor | None,
                 priority: Priority | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]: ...


@dataclass(frozen=True)
class ChainShotOptions:
    """How :class:`ChainShot` shoots a hinged chain's push.

    Attributes:
        iterations: Levenberg–Marquardt iterations per shot (0: no shot, the straight push is the guess).
        slides: fractions of the pusher travel by which the chain is slid back to start a shot
            (may be empty with ``back_push``).
        back_push: also shoot from where pushing the given state back (the same body, the opposite
            direction) leaves the chain (discrete pushes). The back push alone (``slides=()``, what
            :func:`rtg.search.beam_search` uses) takes about half the time and recovers fewer
            forward pushes (``bench/chain_shot.py``).
        polish_miss: only shots that miss by at most this go on to the SQP (status ``"shot_missed"``
            otherwise): the SQP converges from shots that nearly land, not from far misses
            (``bench/chain_shot.py``).
        give_up: ``(iteration, miss)`` pairs; a shot still missing by more than ``miss`` after
            ``iteration`` iterations stops there (``()``: every shot runs until it lands or stalls;
            ``bench/chain_shot.py`` measures the default against that).
        quick_give_up: the rule for the shots that a call's ``priority`` leaves out.

    Example:
        >>> ChainShotOptions(slides=()).back_push
        True
    """

    iterations: int = 60
    slides: tuple[float, ...] = (1.0, 0.6)
    back_push: bool = True
    polish_miss: float = 1e-3
    give_up: GiveUp = ((5, 1.5), (10, 1.0), (20, 0.5))
    quick_give_up: GiveUp = ((1, 1.0), (3, 0.5), (6, 0.1))

    def __post_init__(self):
        if not isinstance(self.iterations, int) or self.iterations < 0:
            raise ValueError(f"iterations must be an integer >= 0, got {self.iterations!r}")
        if any(not 0 <= f <= 1 for f in self.slides) or not (self.slides or self.back_push):
            raise ValueError(f"slides must be a tuple of fractions in [0, 1], non-empty unless back_push, "
                             f"got {self.slides!r}")
        if not self.polish_miss > 0:
            raise ValueError(f"polish_miss must be > 0 (math.inf: polish every shot), got {self.polish_miss!r}")
        for name in ("give_up", "quick_give_up"):
            rule = getattr(self, name)
            if any(not isinstance(pair, (tuple, list)) or len(pair) != 2 or not (
                    isinstance(pair[0], int) and pair[0] > 0 and isinstance(pair[1], (int, float)) and pair[1] > 0)
                   for pair in rule):
                raise ValueError(f"{name} must hold (iteration > 0, miss > 0) pairs, got {rule!r}")
            object.__setattr__(self, name, tuple((int(k), float(m)) for k, m in rule))
        object.__setattr__(self, "slides", tuple(float(f) for f in self.slides))
        object.__setattr__(self, "back_push", bool(self.back_push))
        object.__setattr__(self, "polish_miss", float(self.polish_miss))


def straight_push(sim: Simulator, problem: PushTrajectory, end: torch.Tensor, body: torch.Tensor | None
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """A straight push ending at ``end``: its stage variables, whether it is collision-free, its poses
    ``(B, h+1, N, 3)`` and the bodies it slides back ``(B, N)``.

    The pushed body (and every body its swept path runs into, transitively) slides back along
    the push by the pusher travel, keeping a gap of d̂/2 to the pusher so that the contact
    is active in the first linearisation; the other bodies stay put. A candidate whose guess
    overlaps anyway — the pushed object would have had to come from inside a neighbour — is
    reported infeasible without iterating.
    """
    B, h, n = end.shape[0], problem.h, problem.bodies
    d = problem.direction
    travel = problem.displacement.norm(dim=-1)
    d_hat = sim.params.contact_distance
    frac = torch.arange(h + 1, dtype=end.dtype) / h  # (h+1,)
    back = travel[:, None] * (1 - frac[None]) - d_hat / 2 * (frac[None] == 0)  # pusher gap d̂ then d̂/2
    pushed = torch.zeros(B, n, dtype=torch.bool)
    if body is not None:
        pushed[torch.arange(B), body] = True
    else:  # continuous: the bodies the pusher touches where its path ends
        probe = end.clone()
        probe[:, 0, :2] = problem.start + problem.displacement + 2 * d_hat * d
        probe[:, 0, 2:] = 0.0
        i, j = sim.scene.collision_pairs.unbind(-1)
        touching = overlapping_pairs(sim, probe) & (i == 0)
        pushed[:, j[(i == 0)]] = touching[:, i == 0]
    for _ in range(n):
        pushed = with_chains(sim, pushed)
        poses = end[:, None, :, :3].expand(B, h + 1, n, 3).clone()
        shift = -(back[:, :, None, None] * d[:, None, None, :]) * pushed[:, None, :, None]
        poses[..., :2] += shift
        hits = hit_bodies(sim, poses, pushed)
        if not (hits & ~pushed).any():
            break
        pushed |= hits
    q = problem.action_start(poses[:, 0], torch.arange(B))
    path = q[:, None] + frac[None, :, None] * problem.displacement[:, None]
    poses[:, :, 0, :2], poses[:, :, 0, 2] = path, 0.0
    v = problem.pack(poses, q)
    return v, problem.valid(v, torch.arange(B)), poses, pushed


class StraightPush:
    """The straight push, refined by ``settle`` rounds of shooting it with only the pushed bodies present.

    Example:
        >>> import torch, rtg
        >>> from rtg.reverse import PushTrajectory
        >>> env = rtg.make_env("gathering", seed=0)
        >>> end = env.reset()["state"].double()
        >>> problem = PushTrajectory(env.sim, end, torch.tensor([[2.0, 0.0]], dtype=torch.float64), 10,
        ...                          body=torch.tensor([1]))
        >>> v, plausible, polish = StraightPush(env.sim)(problem, end, torch.tensor([1]))
        >>> v.shape[:2]
        torch.Size([1, 11])
    """

    def __init__(self, sim: Simulator, settle: int = 6):
        if not isinstance(settle, int) or settle < 0:
            raise ValueError(f"settle must be an integer >= 0, got {settle!r}")
        self.sim, self.settle = sim, settle

    def __call__(self, problem: PushTrajectory, end: torch.Tensor, body: torch.Tensor | None,
                 priority: Priority | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        v, plausible, poses, pushed = straight_push(self.sim, problem, end, body)
        if self.settle:
            settled, better = self._settled(problem, end, poses, pushed)
            v[better] = settled[better]
            plausible |= better
        return v, plausible, plausible

    def _settled(self, problem: PushTrajectory, end: torch.Tensor, poses: torch.Tensor, pushed: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """The straight-push guess made dynamically consistent, by shooting: the push is simulated
        forward with only the pushed bodies present (the others parked far away), and each pushed
        body's simulated path, with the pusher's, is translated and turned so that it ends at its
        given pose. Every sub-step then satisfies the forward conditions up to the turn and the
        bodies left out. Further rounds (``settle``) shoot again from a corrected start: translated
        by the position miss (exact for a push in free space) and turned by a secant step on the
        angle miss (the push turns the body, so the start angle is a root of a 1-D equation).

        Returns the stage variables of the round with the smallest miss, and whether some round gave
        a collision-free guess.
        """
        B, n = end.shape[0], problem.bodies
        pushed = with_chains(self.sim, pushed)
        far = torch.tensor(PARKED, dtype=end.dtype) + 10.0 * torch.arange(1, n + 1, dtype=end.dtype)[:, None]
        lead = torch.where(pushed.any(-1), pushed.float().argmax(-1), torch.zeros(B, dtype=torch.long))
        start = poses[:, 0].clone()
        best_v = end.new_zeros(B, problem.h + 1, problem.nv)
        best_miss = torch.full((B,), torch.inf, dtype=end.dtype)
        last_angle, last_miss = start[..., 2].clone(), torch.full_like(start[..., 2], torch.nan)
        rows = torch.arange(B)
        for _ in range(self.settle):
            q = problem.action_start(start[rows], rows)
            alone = torch.zeros_like(end[rows])
            alone[:, :, :3] = start[rows]
            alone[:, :, :2] = torch.where(pushed[rows, :, None], alone[:, :, :2], far)
            alone[:, 0, :2], alone[:, 0, 2] = q, 0.0
            clear = ~overlapping_pairs(self.sim, alone).any(-1)
            rows, q, alone = rows[clear], q[clear], alone[clear]
            if rows.numel() == 0:
                break
            traj = drive_pusher(self.sim, alone, q, problem.displacement[rows], problem.h).trajectory
            offset = end[rows, :, :3] - traj[:, -1]  # traj: (b, h+1, n, 3)
            offset[..., 2] = wrap_angle(offset[..., 2])
            mine = pushed[rows]
            lead_shift = offset[torch.arange(rows.numel()), lead[rows], :2]  # the pusher follows the first pushed body
            settled = torch.where(mine[:, None, :, None], traj + offset[:, None], end[rows, None, :, :3].expand_as(traj))
            settled[:, :, 0] = traj[:, :, 0]
            settled[:, :, 0, :2] += lead_shift[:, None]
            v = problem.pack(settled, q + lead_shift)
            miss = (offset.abs() * mine[..., None]).amax((-1, -2))
            better = problem.valid(v, rows) & (miss < best_miss[rows])
            best_v[rows[better]], best_miss[rows[better]] = v[better], miss[better]
            going = miss > 1e-10  # a shot that lands is done
            # the next start: translated by the position miss, turned by a secant step on the angle miss
            angle, g = start[rows, :, 2], -offset[..., 2]
            slope = (g - last_miss[rows]) / (angle - last_angle[rows])
            step = torch.where(torch.isfinite(slope) & (slope.abs() > 1e-3), -g / slope, -g)
            step = step.clamp(-0.5, 0.5)  # at most ~30° a round: the secant is only trusted locally
            last_angle[rows], last_miss[rows] = angle, g
            new = start[rows].clone()
            new[..., :2] += offset[..., :2]
            new[..., 2] += step
            start[rows] = torch.where(mine[..., None], new, start[rows])
            rows = rows[going]
        return best_v, torch.isfinite(best_miss)


class ChainShot:
    """The guess for scenes with hinges: the push shot from a closed chain, polished only where it landed.

    Args:
        sim: a simulator whose scene has hinges.
        options: how the shots start and when they give up.
    """

    def __init__(self, sim: Simulator, options: ChainShotOptions | None = None):
        if not sim.scene.joint_bodies.numel():
            raise ValueError("ChainShot needs a scene with hinges; StraightPush guesses the pushes of free bodies")
        self.sim, self.options = sim, options or ChainShotOptions()
        self.coordinates = HingeCoordinates(sim.scene)

    def __call__(self, problem: PushTrajectory, end: torch.Tensor, body: torch.Tensor | None,
                 priority: Priority | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        v, plausible, _, pushed = straight_push(self.sim, problem, end, body)
        shot, landed, miss = self._shoot(problem, end, pushed, priority)
        v[landed] = shot[landed]
        return v, plausible | landed, landed & (miss <= self.options.polish_miss)

    def _shoot(self, problem: PushTrajectory, end: torch.Tensor, pushed: torch.Tensor,
               priority: Priority | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The push shot from a closed chain (:mod:`rtg.reverse.shooting`).

        The pushed bodies (with their chains) start slid back along the push by each fraction of
        ``slides`` of the pusher travel, and (``back_push``) where the push reversed
        leaves them; the shot with the smallest miss is kept: its
        simulated trajectory, with the last stage set to the given end (the difference is the miss).
        Returns the stage variables, whether a collision-free shot was found, and its miss.
        """
        B, h, n = end.shape[0], problem.h, problem.bodies
        pushed = with_chains(self.sim, pushed)
        travel = problem.displacement.norm(dim=-1)[:, None, None]
        starts = []
        for fraction in self.options.slides:
            slid = end[:, :, :3].clone()
            slid[..., :2] -= fraction * travel * problem.direction[:, None] * pushed[..., None]
            starts.append(slid)
        if self.options.back_push and problem.body is not None:
            resting = end.clone()
            resting[..., 3:] = 0.0
            start = pusher_start(self.sim, resting, problem.body, -problem.direction)
            starts.append(drive_pusher(self.sim, resting, start, -problem.displacement, h).state[..., :3])
        if not starts:
            raise ValueError("slides=() leaves no start for pushes given by their pusher start (continuous "
                             "actions in reverse()): the back-push start needs the pushed body")
        K, poses = len(starts), torch.cat(starts)
        candidate = torch.arange(B).repeat(K)
        template = end[:, :, :3].repeat(K, 1, 1)

        def forward(z: torch.Tensor, rows: torch.Tensor):
            p0 = self.coordinates.poses(z, template[rows])
            b = candidate[rows]
            state = torch.cat([p0, torch.zeros_like(p0)], -1)
            q = problem.action_start(p0, b)
            placed = state.clone()
            placed[:, 0, :2] = q
            clear = ~overlapping_pairs(self.sim, placed).any(-1)
            traj = p0[:, None].expand(-1, h + 1, -1, -1).clone()
            if clear.any():
                traj[clear] = drive_pusher(self.sim, state[clear], q[clear], problem.displacement[b[clear]], h).trajectory
            return traj, q, clear

        def jacobian(z: torch.Tensor, traj: torch.Tensor, start: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
            d_end = problem.push_sensitivity(problem.pack(traj, start), candidate[rows])[:, 3:]  # (b, 3(N-1), 3(N-1))
            return (d_end @ self.coordinates.object_jacobian(z, template[rows])).unflatten(1, (n - 1, 3))

        give_up = self.options.give_up
        if priority is not None:
            full = priority(torch.cat([poses, torch.zeros_like(poses)], -1), candidate)
            give_up = self._either_rule(full, self.options.give_up, self.options.quick_give_up)
        shot = shoot(forward, self.coordinates.reduce(poses), end[:, :, :3].repeat(K, 1, 1), self.options.iterations,
                     jacobian=jacobian, give_up=give_up)
        best = shot.miss.reshape(K, B).argmin(0) * B + torch.arange(B)
        traj, start = shot.trajectory[best], shot.start[best]
        miss = end[:, 1:, :3] - traj[:, -1, 1:]
        miss[..., 2] = wrap_angle(miss[..., 2])
        traj[:, :, 1:] += (torch.arange(h + 1, dtype=end.dtype) / h)[None, :, None, None] * miss[:, None]
        v = problem.pack(traj, start)
        return v, torch.isfinite(shot.miss[best]) & problem.valid(v, torch.arange(B)), shot.miss[best]


    @staticmethod
    def _either_rule(first: torch.Tensor, rule: tuple, other: tuple) -> tuple[tuple[int, torch.Tensor], ...]:
        """One give-up rule with per-row thresholds: ``rule``'s where ``first``, ``other``'s elsewhere
        (an iteration that a rule does not name has no threshold in it)."""
        def threshold(pairs: tuple, iteration: int) -> torch.Tensor:
            return torch.tensor(dict(pairs).get(iteration, torch.inf), dtype=torch.float64)

        iterations = sorted({k for k, _ in rule} | {k for k, _ in other})
        return tuple((k, torch.where(first, threshold(rule, k), threshold(other, k))) for k in iterations)


def with_chains(sim: Simulator, pushed: torch.Tensor) -> torch.Tensor:
    """``pushed (B, N)`` grown by every body hinged to a pushed one, transitively: a chain moves
    as a whole (moving one link alone would open its hinges by the push stride)."""
    joints = sim.scene.joint_bodies
    pushed = pushed.clone()
    for _ in range(joints.shape[0]):
        linked = pushed[:, joints[:, 0]] | pushed[:, joints[:, 1]]
        pushed[:, joints[:, 0]] |= linked
        pushed[:, joints[:, 1]] |= linked
    return pushed


def hit_bodies(sim: Simulator, poses: torch.Tensor, pushed: torch.Tensor) -> torch.Tensor:
    """``(B, N)`` bodies overlapping a pushed body at some stage (and ahead of it)."""
    B, S, n, _ = poses.shape
    state = torch.cat([poses, torch.zeros_like(poses)], -1).flatten(0, 1)
    hit_pairs = overlapping_pairs(sim, state).reshape(B, S, -1).any(1)  # (B, P)
    i, j = sim.scene.collision_pairs.unbind(-1)
    hits = torch.zeros(B, n, dtype=torch.bool)
    objects = (i > 0) & (j > 0)
    ii, jj = i[objects], j[objects]
    hp = hit_pairs[:, objects]
    for col, (a, b) in enumerate(zip(ii.tolist(), jj.tolist())):
        hits[:, b] |= hp[:, col] & pushed[:, a]
        hits[:, a] |= hp[:, col] & pushed[:, b]
    return hits

