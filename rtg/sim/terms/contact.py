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

import math
from typing import NamedTuple

import numba as nb
import numpy as np
import torch

from rtg.sim.terms.barrier import barrier, barrier_compiled
from rtg.sim.terms.kinematics import (psd_project, pull_back_gradient, pull_back_hessian, relative_position,
                                      scatter_stencil_compiled)

__all__ = [
    "ClosestPoints", "closest_points", "contact_stencils", "closest_point_compiled", "contact_stencil_compiled",
    "contact_candidates_compiled",
]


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


@nb.njit(cache=True)
def closest_point_compiled(qx, qy, verts, nv):
    """Closest point of polygon ``verts[:nv]`` (CCW, its frame) to q: diff, s, on_edge, normal, inside."""
    best = np.inf
    bdx = bdy = bnx = bny = 0.0
    bt = 0.0
    inside = True
    for k in range(nv):
        ax, ay = verts[k, 0], verts[k, 1]
        k1 = k + 1 if k + 1 < nv else 0
        ex, ey = verts[k1, 0] - ax, verts[k1, 1] - ay
        l2 = ex * ex + ey * ey
        rx, ry = qx - ax, qy - ay
        t = (rx * ex + ry * ey) / l2
        t = min(max(t, 0.0), 1.0)
        dx, dy = rx - t * ex, ry - t * ey
        s = dx * dx + dy * dy
        ln = math.sqrt(l2)
        nx, ny = ey / ln, -ex / ln
        if rx * nx + ry * ny >= 0:
            inside = False
        if s < best:
            best, bdx, bdy, bt, bnx, bny = s, dx, dy, t, nx, ny
    return bdx, bdy, best, (bt > 0) and (bt < 1), bnx, bny, inside


@nb.njit(cache=True)
def contact_stencil_compiled(p, i, j, vx, vy, verts, nverts, kappa, s_hat, grad, hess, order, g6, h6, jac):
    """Barrier of vertex (vx, vy) of body i against body j; returns its value (inf if inside)."""
    ti, tj = p[i, 2], p[j, 2]
    cij, sij = math.cos(ti - tj), math.sin(ti - tj)
    cj, sj = math.cos(tj), math.sin(tj)
    rvx, rvy = cij * vx - sij * vy, sij * vx + cij * vy
    dcx, dcy = p[i, 0] - p[j, 0], p[i, 1] - p[j, 1]
    qx, qy = rvx + cj * dcx + sj * dcy, rvy - sj * dcx + cj * dcy
    dx, dy, s, on_edge, nx, ny, inside = closest_point_compiled(qx, qy, verts[j], nverts[j])
    if inside:
        return np.inf
    if s >= s_hat:
        return 0.0
    b, b1, b2 = barrier_compiled(s, s_hat)
    if order == 0:
        return kappa * b
    # Jacobian of q: [R_jᵀ, perp(rv), -R_jᵀ, -perp(q)]
    jac[0, 0], jac[0, 1], jac[1, 0], jac[1, 1] = cj, sj, -sj, cj
    jac[0, 2], jac[1, 2] = -rvy, rvx
    jac[0, 3], jac[0, 4], jac[1, 3], jac[1, 4] = -cj, -sj, sj, -cj
    jac[0, 5], jac[1, 5] = qy, -qx
    gx, gy = 2 * kappa * b1 * dx, 2 * kappa * b1 * dy
    for a in range(6):
        g6[a] = jac[0, a] * gx + jac[1, a] * gy
    if order >= 2:
        if on_edge:
            hs00, hs01, hs11 = 2 * nx * nx, 2 * nx * ny, 2 * ny * ny
        else:
            hs00, hs01, hs11 = 2.0, 0.0, 2.0
        h00 = kappa * (4 * b2 * dx * dx + b1 * hs00)
        h01 = kappa * (4 * b2 * dx * dy + b1 * hs01)
        h11 = kappa * (4 * b2 * dy * dy + b1 * hs11)
        for a in range(6):
            a0 = jac[0, a] * h00 + jac[1, a] * h01
            a1 = jac[0, a] * h01 + jac[1, a] * h11
            for c in range(6):
                h6[a, c] = a0 * jac[0, c] + a1 * jac[1, c]
        grv, gq = gx * rvx + gy * rvy, gx * qx + gy * qy
        h6[2, 2] += -grv
        h6[2, 5] += grv
        h6[5, 2] += grv
        h6[5, 5] += -gq
        gj0, gj1 = gx * sj + gy * cj, -gx * cj + gy * sj  # gᵀ J R_jᵀ
        h6[0, 5] += -gj0
        h6[1, 5] += -gj1
        h6[5, 0] += -gj0
        h6[5, 1] += -gj1
        h6[3, 5] += gj0
        h6[4, 5] += gj1
        h6[5, 3] += gj0
        h6[5, 4] += gj1
    scatter_stencil_compiled(grad, hess, i, j, g6, h6, order)
    return kappa * b


@nb.njit(cache=True)
def contact_candidates_compiled(p, model, stencils):
    """Vertex stencils ``(a, b, vertex, pair)``: vertices of body a within d̂ of the bounding circle
    of body b, for the collision pairs whose circles are within d̂ (the torch contact set at margin
    0). Fills ``stencils`` and returns their count."""
    verts, nverts, radius, pairs, d_hat = model.vertices, model.num_vertices, model.radius, model.pairs, model.contact_distance
    count = 0
    for q in range(pairs.shape[0]):
        i, j = pairs[q, 0], pairs[q, 1]
        cx, cy, reach = p[i, 0] - p[j, 0], p[i, 1] - p[j, 1], radius[i] + radius[j] + d_hat
        if cx * cx + cy * cy >= reach * reach:  # (squared distances: math.hypot costs a sixth of a push)
            continue
        for way in range(2):
            a, b = (i, j) if way == 0 else (j, i)
            ca, sa = math.cos(p[a, 2]), math.sin(p[a, 2])
            rb = radius[b] + d_hat
            for v in range(nverts[a]):
                wx = ca * verts[a, v, 0] - sa * verts[a, v, 1] + p[a, 0] - p[b, 0]
                wy = sa * verts[a, v, 0] + ca * verts[a, v, 1] + p[a, 1] - p[b, 1]
                if wx * wx + wy * wy < rb * rb:
                    stencils[count, 0], stencils[count, 1], stencils[count, 2], stencils[count, 3] = a, b, v, q
                    count += 1
    return count
