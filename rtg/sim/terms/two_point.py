"""Energies of the world offset ``r = X(a, p_i) - X(b, p_j)`` between two body-attached points.

Hinges (``k/2 |r|²``) and lagged friction (``μ λ f0(|τ·r|)``) are both functions of such an offset,
so both share this chain rule: ``∇ = Jᵀ g_r``, ``∇² = Jᵀ H_r J + Σ_k (g_r)_k ∇² r_k``; the
projected Hessian clamps the negative eigenvalues of each 6×6 stencil Hessian to 0.
"""

from __future__ import annotations

import torch

from rtg.sim.terms.kinematics import psd_project, pull_back_gradient, pull_back_hessian, world_offset
from rtg.sim.terms.mollifier import friction_mollifier

__all__ = ["hinge_stencils", "friction_stencils"]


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
