"""Single shooting in hinge coordinates: predecessors of pushes that move a whole chain.

The straight slide-back guess of :class:`~rtg.reverse.ReverseSimulator` is 1–2 away from the true
start of an ArtManip push (the push turns and bends the chain), far outside the basin of the
trajectory SQP (measured: it converges from the true trajectory perturbed by 1e-4, not by 1e-2).
Shooting keeps every iterate a simulated push instead: the unknown is the start of the chain, in
coordinates in which its hinges are closed by construction (:class:`HingeCoordinates`), and a
Levenberg–Marquardt iteration drives the forward push's end onto the given state. The Jacobian
comes from finite differences of the push, refreshed only where steps keep failing and otherwise
kept up to date by Broyden's rank-one update, so an iteration costs about one push per candidate.
A shot that lands is then a true forward trajectory up to its miss, and the SQP polishes it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch

from rtg.sim.geometry import wrap_angle
from rtg.sim.scene import Scene

__all__ = ["HingeCoordinates", "Shot", "shoot"]


def _rotate(angle: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


class HingeCoordinates:
    """Coordinates of a scene's objects in which every hinge is closed.

    A body that is no hinge's second body (a chain's root, or a free object) has ``(x, y, θ)``;
    every other body has only its angle θ, and its position follows from its hinge's anchor on
    the body before it. The pusher (body 0) is left out.

    Args:
        scene: the scene; each hinge's first body must be placed before its second, i.e. the
            hinges, in order, form trees grown from their roots (as :func:`rtg.sim.catalog.hinged_chain`).

    Example:
        >>> import torch
        >>> from rtg.sim.catalog import hinged_chain
        >>> coords = HingeCoordinates(hinged_chain(3, length=1.0))
        >>> coords.size                                   # root (x, y, θ) and two link angles
        5
        >>> p = coords.poses(torch.tensor([[0.0, 0.0, 0.0, 0.0, 1.5707963]]), torch.zeros(1, 4, 3))
        >>> [round(x, 3) for x in p[0, 3, :2].tolist()]  # the last link hangs from the second's end
        [1.5, 0.5]
    """

    def __init__(self, scene: Scene):
        joints = scene.joint_bodies
        n = scene.num_bodies
        second = joints[:, 1].tolist()
        if len(set(second)) != len(second) or 0 in joints.flatten().tolist():
            raise ValueError("HingeCoordinates needs hinges that form trees (each body the second body of "
                             "at most one hinge) among the objects (never the pusher, body 0)")
        placed = {b for b in range(1, n) if b not in second}
        for a, b in joints.tolist():
            if a not in placed:
                raise ValueError(f"hinge ({a}, {b}) comes before body {a} is placed: order the hinges from "
                                 "each tree's root outwards")
            placed.add(b)
        self.joints, self.anchors = joints, scene.joint_anchors
        self.roots = torch.tensor(sorted(set(range(1, n)) - set(second)), dtype=torch.long)
        self.hinged = torch.tensor(second, dtype=torch.long)
        self.size = 3 * self.roots.numel() + self.hinged.numel()

    def reduce(self, poses: torch.Tensor) -> torch.Tensor:
        """``(B, size)`` coordinates of poses ``(B, N, 3)`` (their positions of hinged bodies are dropped)."""
        return torch.cat([poses[:, self.roots].flatten(1), poses[:, self.hinged, 2]], -1)

    def poses(self, z: torch.Tensor, template: torch.Tensor) -> torch.Tensor:
        """Poses ``(B, N, 3)`` of coordinates ``z (B, size)``; the pusher's row is copied from
        ``template``. Out of place, so it is differentiable in ``z``."""
        r = self.roots.numel()
        pose = {0: template[:, 0, :3].to(z.dtype)}
        for k, b in enumerate(self.roots.tolist()):
            pose[b] = z[:, 3 * k:3 * k + 3]
        angle = dict(zip(self.hinged.tolist(), z[:, 3 * r:].unbind(-1)))
        anchors = self.anchors.to(z.dtype)
        for j, (a, b) in enumerate(self.joints.tolist()):
            world = pose[a][:, :2] + _rotate(pose[a][:, 2], anchors[j, 0].expand(z.shape[0], 2))
            centre = world - _rotate(angle[b], anchors[j, 1].expand(z.shape[0], 2))
            pose[b] = torch.cat([centre, angle[b][:, None]], -1)
        return torch.stack([pose[b] for b in range(len(pose))], 1)


    def object_jacobian(self, z: torch.Tensor, template: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
        """``(B, 3(N-1), size)`` ∂(objects' poses)/∂z at ``z``, by central differences (smooth
        trigonometry only: exact to ~1e-9)."""
        B, m = z.shape
        step = eps * torch.eye(m, dtype=z.dtype)
        rows = template.repeat_interleave(m, 0)
        ahead, behind = (self.poses((z[:, None] + sign * step).flatten(0, 1), rows)[:, 1:] for sign in (1.0, -1.0))
        return ((ahead - behind) / (2 * eps)).reshape(B, m, -1).transpose(1, 2)


class Shot(NamedTuple):
    """The best shot per candidate: coordinates, end miss (∞ where no start was valid), and the
    simulated trajectory ``(B, h+1, N, 3)`` with its pusher start ``(B, 2)``."""

    z: torch.Tensor
    miss: torch.Tensor
    trajectory: torch.Tensor
    start: torch.Tensor


# forward(z, rows) -> (trajectory (b, h+1, N, 3), pusher start (b, 2), valid (b,)) of candidates `rows`
Forward = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]
# jacobian(z, trajectory, start, rows) -> (b, N-1, 3, m): ∂(objects' end poses)/∂z of those pushes
Jacobian = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def shoot(forward: Forward, z: torch.Tensor, end: torch.Tensor, iterations: int = 60, tolerance: float = 1e-9,
          window: int = 10, length_scale: float = 0.5, max_step: float = 0.5, fd_step: float = 1e-6,
          jacobian: Jacobian | None = None, history: list[torch.Tensor] | None = None,
          give_up: tuple[tuple[int, float], ...] = ()) -> Shot:
    """Levenberg–Marquardt on ``z`` so that ``forward`` ends at ``end``.

    Args:
        forward: simulates the pushes of candidates ``rows`` from coordinates ``z (b, m)``.
        z: ``(B, m)`` starting coordinates.
        end: ``(B, N, 3)`` poses the pushes must end at (the pusher's row is not compared).
        iterations: LM iterations at most.
        tolerance: a candidate stops once its miss is below this.
        window: a candidate also stops when ``window`` iterations shrank its miss by less than 10 %
            (a stalled shot: a local minimum of the miss, or a push whose forward solve is rough).
        length_scale: angles count as arcs of this radius in the miss.
        max_step: largest change of one coordinate per iteration.
        fd_step: finite-difference step of the Jacobian.
        jacobian: the pushes' exact Jacobian, evaluated at every new iterate; None: finite
            differences (``fd_step``), refreshed where steps keep failing and otherwise kept current
            by Broyden's rank-one update.
        history: if given, the ``(B,)`` misses after every iteration are appended to it.
        give_up: ``(iteration, miss)`` pairs: a candidate whose miss is still above ``miss`` after
            ``iteration`` iterations stops there (a shot that far off so late seldom lands);
            ``miss`` is a number or a ``(B,)`` tensor of per-candidate thresholds.

    Returns:
        :class:`Shot`; ``miss`` is the 2-norm of the end-pose error (positions, and angles × ``length_scale``).

    Example:
        >>> import torch
        >>> from rtg.sim.catalog import hinged_chain
        >>> coords = HingeCoordinates(hinged_chain(2))
        >>> template = torch.zeros(1, 3, 3, dtype=torch.float64)
        >>> def forward(z, rows):  # a made-up push: the chain slides 1 along x
        ...     p = coords.poses(z, template[rows]) + torch.tensor([1.0, 0.0, 0.0], dtype=z.dtype)
        ...     return p[:, None], torch.zeros(len(rows), 2, dtype=z.dtype), torch.ones(len(rows), dtype=torch.bool)
        >>> end = coords.poses(torch.tensor([[2.0, 0.0, 0.0, 0.0]], dtype=torch.float64), template)
        >>> shot = shoot(forward, torch.zeros(1, 4, dtype=torch.float64), end)
        >>> [round(x, 6) + 0.0 for x in shot.z[0].tolist()], bool(shot.miss[0] < 1e-9)
        ([1.0, 0.0, 0.0, 0.0], True)
    """
    B, m = z.shape
    z = z.clone()

    def residual(traj: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        d = traj[:, -1, 1:] - end[rows, 1:]
        turn = wrap_angle(d[..., 2]) * length_scale
        return torch.cat([d[..., :2].flatten(1), turn], -1)

    def residual_jacobian(zr: torch.Tensor, traj: torch.Tensor, st: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        d_end = jacobian(zr, traj, st, rows)  # (b, N-1, 3, m), rows ordered as residual()'s
        return torch.cat([d_end[..., :2, :].flatten(1, 2), length_scale * d_end[..., 2, :]], 1)

    def evaluate(zr: torch.Tensor, rows: torch.Tensor):
        traj, start, valid = forward(zr, rows)
        r = residual(traj, rows)
        return traj, start, r, torch.where(valid, r.pow(2).sum(-1), torch.inf)

    trajectory, start, r, cost = evaluate(z, torch.arange(B))
    trajectory, start = trajectory.clone(), start.clone()  # updated in place below
    jac = torch.zeros(B, r.shape[-1], m, dtype=z.dtype)
    damping = torch.full((B,), 1e-3, dtype=z.dtype)
    refresh = torch.ones(B, dtype=torch.bool)
    eye = torch.eye(m, dtype=z.dtype)
    stalled = torch.zeros(B, dtype=torch.bool)
    reference = cost.clone()
    for it in range(iterations):
        if it and it % window == 0:
            stalled |= cost > 0.81 * reference  # the miss (√cost) fell by less than 10 %
            reference = cost.clone()
        for after, miss in give_up:
            if it == after:
                stalled |= cost > torch.as_tensor(miss, dtype=cost.dtype) ** 2
        going = torch.isfinite(cost) & (cost > tolerance ** 2) & ~stalled
        rows = (going & refresh).nonzero().squeeze(-1)
        if rows.numel() and jacobian is not None:
            jac[rows] = residual_jacobian(z[rows], trajectory[rows], start[rows], rows)
        elif rows.numel():  # finite differences, all candidates' m perturbations in one batch
            zz = (z[rows, None] + fd_step * eye).flatten(0, 1)
            traj, _, _ = forward(zz, rows.repeat_interleave(m))
            rr = residual(traj, rows.repeat_interleave(m)).unflatten(0, (rows.numel(), m))
            jac[rows] = ((rr - r[rows, None]) / fd_step).transpose(1, 2)
        rows = going.nonzero().squeeze(-1)
        if rows.numel() == 0:
            break
        Jr, rr = jac[rows], r[rows]
        normal = Jr.transpose(1, 2) @ Jr
        scaled = damping[rows, None, None] * torch.diag_embed(normal.diagonal(dim1=1, dim2=2) + 1e-12)
        step = -torch.linalg.solve(normal + scaled, (Jr.transpose(1, 2) @ rr[..., None]))[..., 0]
        step = step * (max_step / step.abs().amax(-1, keepdim=True).clamp(min=max_step))
        traj, st, rn, cn = evaluate(z[rows] + step, rows)
        better = cn < cost[rows]
        if jacobian is not None:
            refresh[rows] = better  # the exact Jacobian at each new iterate
        else:
            tried = torch.isfinite(cn)  # Broyden: the secant along the step, taken or not
            secant = (((rn - rr) - (Jr @ step[..., None])[..., 0])[..., None] * step[:, None]
                      / step.pow(2).sum(-1)[:, None, None])
            jac[rows] = torch.where(tried[:, None, None], Jr + secant, Jr)
            refresh[rows] = ~better & (damping[rows] > 1e-2)  # differences again where steps keep failing
        won = rows[better]
        z[won], r[won], cost[won] = z[won] + step[better], rn[better], cn[better]
        trajectory[won], start[won] = traj[better], st[better]
        damping[rows] = torch.where(better, damping[rows] / 3, damping[rows] * 4).clamp(1e-9, 1e6)
        if history is not None:
            history.append(cost.sqrt())
    return Shot(z, cost.sqrt(), trajectory, start)
