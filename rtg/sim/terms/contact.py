"""Normal contact: a barrier on the distance from each vertex of body i to convex body j.

For a vertex ``v`` of body i, ``q`` is its position in the frame of body j and
``s = dist(q, body j)²`` the exact squared point-to-polygon distance (minimum over edge segments;
the distance to a convex set is C¹ outside it). The stencil energy is ``κ b(s)`` with ``b`` from
:mod:`rtg.sim.terms.barrier`. In q-space ``∇s = 2 (q - q*)`` and ``∇²s`` is ``2 n nᵀ`` on an edge
and ``2 I`` at a corner, so the stencil's value, gradient and Hessian are closed forms. The
projected Hessian is the exact 6×6 stencil Hessian with its negative eigenvalues clamped to 0,
as IPC projects each contact stencil.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from rtg.sim.terms.barrier import barrier
from rtg.sim.terms.kinematics import psd_project, pull_back_gradient, pull_back_hessian, relative_position

__all__ = ["ClosestPoints", "closest_points", "contact_stencils"]


class ClosestPoints(NamedTuple):
    """Closest point on a convex body j to a point q given in the frame of j."""

    diff: torch.Tensor  # (..., 2) q - q*, in the frame of body j
    sq_dist: torch.Tensor  # (...,) |q - q*|²
    on_edge: torch.Tensor  # (...,) bool: q* lies inside an edge (else at a corner)
    normal: torch.Tensor  # (..., 2) outward unit normal of that edge
    inside: torch.Tensor  # (...,) bool: q is inside body j
    point: torch.Tensor  # (..., 2) q*, the closest point on body j, in its frame


def closest_points(
    q: torch.Tensor,
    edge_start: torch.Tensor,
    edge_vec: torch.Tensor,
    edge_normal: torch.Tensor,
    edge_valid: torch.Tensor,
) -> ClosestPoints:
    """Closest points from points ``q (..., 2)`` to convex polygons with edges ``(..., E, 2)``.

    Degenerate (padding) edges, marked False in ``edge_valid``, are zero-length segments at a real
    vertex, so they never change the minimum; they are excluded from the inside test.
    """
    ax, ay = edge_start[..., 0], edge_start[..., 1]  # (..., E)
    ex, ey = edge_vec[..., 0], edge_vec[..., 1]
    rx, ry = q[..., 0, None] - ax, q[..., 1, None] - ay
    len2 = (ex * ex + ey * ey).clamp_min(torch.finfo(q.dtype).tiny)
    t = ((rx * ex + ry * ey) / len2).clamp(0, 1)
    dx, dy = rx - t * ex, ry - t * ey
    s_min, k = (dx * dx + dy * dy).min(-1)
    pick = lambda x: torch.gather(x, -1, k[..., None]).squeeze(-1)  # noqa: E731
    diff = torch.stack([pick(dx), pick(dy)], -1)
    t_k = pick(t)
    normal = torch.gather(edge_normal, -2, k[..., None, None].expand(*k.shape, 1, 2)).squeeze(-2)
    height = torch.where(edge_valid, rx * edge_normal[..., 0] + ry * edge_normal[..., 1], -torch.inf)
    return ClosestPoints(diff, s_min, (t_k > 0) & (t_k < 1), normal, height.amax(-1) < 0, q - diff)


def contact_stencils(
    pose_i: torch.Tensor,
    vertex: torch.Tensor,
    pose_j: torch.Tensor,
    edges_j: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
    kappa: float,
    s_hat: float,
    kind: str = "ipc",
    order: int = 2,
    project: bool = True,
):
    """Barrier energy of S vertices of bodies i against bodies j, one stencil per vertex.

    Args:
        pose_i, pose_j: ``(S, 3)`` poses.
        vertex: ``(S, 2)`` body-frame vertex of body i.
        edges_j: ``(start, vec, normal, valid)`` of body j, each ``(S, E, ...)``, body frame.
        kappa: barrier stiffness κ.
        s_hat: squared activation distance d̂².
        kind: barrier kind (``"ipc"`` or ``"log"``).
        order: 0 for the value only, 1 adds the gradient, 2 adds the Hessian.
        project: PSD-project each stencil's Hessian instead of returning the exact one.

    Returns:
        ``(value (S,), grad (S, 6) | None, hess (S, 6, 6) | None, closest)``; the value is +inf
        for a vertex inside body j.
    """
    q, jac, curvature = relative_position(pose_i, vertex, pose_j)
    cp = closest_points(q, *edges_j)
    s = cp.sq_dist.clamp_min(torch.finfo(q.dtype).tiny)
    b, b1, b2 = barrier(s, s_hat, kind)
    value = torch.where(cp.inside, torch.inf, kappa * b)
    if order == 0:
        return value, None, None, cp
    g_q = (2 * kappa * b1)[..., None] * cp.diff  # (S, 2)
    grad = pull_back_gradient(jac, g_q)
    if order == 1:
        return value, grad, None, cp
    eye = torch.eye(2, dtype=q.dtype, device=q.device)
    n = cp.normal
    h_s = torch.where(cp.on_edge[..., None, None], 2 * n[..., :, None] * n[..., None, :], 2 * eye)
    h_q = kappa * (4 * b2[..., None, None] * cp.diff[..., :, None] * cp.diff[..., None, :] + b1[..., None, None] * h_s)
    hess = pull_back_hessian(jac, h_q) + curvature(g_q)
    return value, grad, psd_project(hess) if project else hess, cp
