"""Energies of the world offset ``r = X(a, p_i) - X(b, p_j)`` between two body-attached points.

Hinges (``k/2 |r|²``) and lagged friction (``μ λ f0(|τ·r|)``) are both functions of such an offset,
so both share this chain rule: ``∇ = Jᵀ g_r``, ``∇² = Jᵀ H_r J + Σ_k (g_r)_k ∇² r_k``; the
projected Hessian clamps the negative eigenvalues of each 6×6 stencil Hessian to 0.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
import torch

from rtg.sim.terms.barrier import barrier_compiled
from rtg.sim.terms.contact import closest_point_compiled, contact_candidates_compiled
from rtg.sim.terms.kinematics import (psd_project, pull_back_gradient, pull_back_hessian, scatter_stencil_compiled,
                                      world_offset, world_offset_compiled, world_offset_jacobian_compiled)
from rtg.sim.terms.mollifier import friction_mollifier, friction_mollifier_compiled

__all__ = [
    "hinge_stencils", "friction_stencils", "two_point_compiled", "hinge_compiled", "friction_compiled",
    "lagged_friction_compiled",
]


def _chain(jac, curvature, g_r, h_r, order: int, project: bool):
    grad = pull_back_gradient(jac, g_r) if order >= 1 else None
    if order < 2:
        return grad, None
    hess = pull_back_hessian(jac, h_r) + curvature(g_r)
    return grad, psd_project(hess) if project else hess


def hinge_stencils(pose_a, anchor_a, pose_b, anchor_b, stiffness: float, order: int = 2, project: bool = True):
    """Penalty ``k/2 |X(a, p_a) - X(b, p_b)|²`` pinning two anchors together.

    Args:
        pose_a, pose_b: ``(J, 3)`` poses of the jointed bodies.
        anchor_a, anchor_b: ``(J, 2)`` anchors in each body's frame.
        stiffness: penalty stiffness ``k``.

    Returns:
        ``(value (J,), grad (J, 6) | None, hess (J, 6, 6) | None, residual (J,))``, the residual
        being the anchor separation ``|r|``.
    """
    r, jac, curvature = world_offset(pose_a, anchor_a, pose_b, anchor_b)
    value = 0.5 * stiffness * (r * r).sum(-1)
    eye = torch.eye(2, dtype=r.dtype, device=r.device).expand(*r.shape[:-1], 2, 2)
    grad, hess = _chain(jac, curvature, stiffness * r, stiffness * eye, order, project)
    return value, grad, hess, r.norm(dim=-1)


def friction_stencils(
    pose_i, vertex, pose_j, contact_point, tangent, normal_force, mu, eps: float,
    order: int = 2, project: bool = True,
):
    """Lagged, mollified friction ``μ λ f0(|u|)`` with slip ``u = τ · (X(v, p_i) - X(ℓ, p_j))``.

    The tangent ``τ`` (world), the normal force ``λ`` and the contact point ``ℓ`` (frame of body j)
    are taken at the start of the step, so ``u`` is the tangential displacement of the vertex
    relative to the material point of body j it touched.

    Args:
        pose_i, pose_j: ``(F, 3)`` poses at the end of the step.
        vertex: ``(F, 2)`` vertex of body i (its frame); contact_point ``(F, 2)`` (frame of j).
        tangent: ``(F, 2)`` unit world tangent; normal_force, mu: ``(F,)``.
        eps: slip (a displacement) below which friction is mollified, > 0.
    """
    r, jac, curvature = world_offset(pose_i, vertex, pose_j, contact_point)
    u = (tangent * r).sum(-1)
    f0, f1, f2 = friction_mollifier(u.abs(), eps)
    scale = mu * normal_force
    value = scale * f0
    g_r = (scale * f1 * torch.sign(u))[..., None] * tangent
    h_r = (scale * f2)[..., None, None] * tangent[..., :, None] * tangent[..., None, :]
    grad, hess = _chain(jac, curvature, g_r, h_r, order, project)
    return value, grad, hess


@nb.njit(cache=True)
def two_point_compiled(p, i, ax, ay, j, bx, by, grad, hess, order, gr0, gr1, h00, h01, h11, g6, h6):
    """Chain rule for an energy of r = X(a, p_i) - X(b, p_j) with ∇_r = g_r and ∇²_r = H_r."""
    jr = np.empty((2, 6))
    rax, ray, rbx, rby = world_offset_jacobian_compiled(p, i, ax, ay, j, bx, by, jr)
    for a in range(6):
        g6[a] = jr[0, a] * gr0 + jr[1, a] * gr1
    if order >= 2:
        for a in range(6):
            a0 = jr[0, a] * h00 + jr[1, a] * h01
            a1 = jr[0, a] * h01 + jr[1, a] * h11
            for c in range(6):
                h6[a, c] = a0 * jr[0, c] + a1 * jr[1, c]
        h6[2, 2] += -(gr0 * rax + gr1 * ray)
        h6[5, 5] += gr0 * rbx + gr1 * rby
    scatter_stencil_compiled(grad, hess, i, j, g6, h6, order)


@nb.njit(cache=True)
def hinge_compiled(p, i, ax, ay, j, bx, by, stiffness, grad, hess, order, g6, h6):
    """The compiled :func:`hinge_stencils` of one hinge: returns its value and accumulates its
    gradient and exact Hessian when ``order`` asks."""
    rx, ry = world_offset_compiled(p, i, ax, ay, j, bx, by)
    if order >= 1:
        two_point_compiled(p, i, ax, ay, j, bx, by, grad, hess, order, stiffness * rx, stiffness * ry, stiffness, 0.0,
                           stiffness, g6, h6)
    return 0.5 * stiffness * (rx * rx + ry * ry)


@nb.njit(cache=True)
def friction_compiled(p, fric, nfric, slip, grad, hess, order, g6, h6):
    """Lagged friction (rows of ``fric``: i, j, vertex, contact point, tangent, normal force, mu);
    returns its value and accumulates its gradient and exact Hessian when ``order`` asks."""
    value = 0.0
    for f in range(nfric):
        i, j = int(fric[f, 0]), int(fric[f, 1])
        rx, ry = world_offset_compiled(p, i, fric[f, 2], fric[f, 3], j, fric[f, 4], fric[f, 5])
        tx, ty = fric[f, 6], fric[f, 7]
        u = tx * rx + ty * ry
        f0, f1, f2 = friction_mollifier_compiled(abs(u), slip)
        scale = fric[f, 9] * fric[f, 8]
        value += scale * f0
        if order >= 1:
            gu = scale * f1 * (1.0 if u > 0 else (-1.0 if u < 0 else 0.0))
            hu = scale * f2
            two_point_compiled(p, i, fric[f, 2], fric[f, 3], j, fric[f, 4], fric[f, 5], grad, hess, order,
                               gu * tx, gu * ty, hu * tx * tx, hu * tx * ty, hu * ty * ty, g6, h6)
    return value


@nb.njit(cache=True)
def lagged_friction_compiled(p0, model, fric):
    """The friction stencils lagged at the step's start ``p0`` (the torch path's
    :meth:`rtg.sim.problem.StepProblem._lag_friction`) into the rows of ``fric``; returns their count."""
    verts, nverts, pairs, pair_mu = model.vertices, model.num_vertices, model.pairs, model.pair_friction
    kappa, s_hat = model.contact_stiffness, model.squared_distance
    count = 0
    stencils = np.empty((2 * pairs.shape[0] * verts.shape[1], 4), dtype=np.int64)
    for k in range(contact_candidates_compiled(p0, model, stencils)):
        a, b, v, q = stencils[k, 0], stencils[k, 1], stencils[k, 2], stencils[k, 3]
        if pair_mu[q] <= 0:
            continue
        ca, sa = math.cos(p0[a, 2]), math.sin(p0[a, 2])
        cb, sb = math.cos(p0[b, 2]), math.sin(p0[b, 2])
        vx, vy = verts[a, v, 0], verts[a, v, 1]
        wx, wy = ca * vx - sa * vy + p0[a, 0], sa * vx + ca * vy + p0[a, 1]
        qx, qy = cb * (wx - p0[b, 0]) + sb * (wy - p0[b, 1]), -sb * (wx - p0[b, 0]) + cb * (wy - p0[b, 1])
        dx, dy, s, on_edge, nx, ny, inside = closest_point_compiled(qx, qy, verts[b], nverts[b])
        if s >= s_hat:
            continue
        _, b1, _ = barrier_compiled(s, s_hat)
        d = math.sqrt(s)
        nlx, nly = dx / d, dy / d
        tlx, tly = -nly, nlx  # perp of the local normal, rotated to the world
        fric[count, 0], fric[count, 1] = a, b
        fric[count, 2], fric[count, 3] = vx, vy
        fric[count, 4], fric[count, 5] = qx - dx, qy - dy
        fric[count, 6], fric[count, 7] = cb * tlx - sb * tly, sb * tlx + cb * tly
        fric[count, 8] = kappa * (-b1) * 2 * d
        fric[count, 9] = pair_mu[q]
        count += 1
    return count
