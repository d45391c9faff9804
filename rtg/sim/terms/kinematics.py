"""Derivatives of body-attached points with respect to the 6 pose dofs of a body pair.

A pair stencil orders its dofs as ``(x_i, y_i, θ_i, x_j, y_j, θ_j)``. Two maps are used:

- the *world offset* ``r = X(a, p_i) - X(b, p_j)`` between a point ``a`` fixed in body i and a
  point ``b`` fixed in body j (hinges, friction slip), with ``X(x, p) = R(θ) x + c``;
- the *relative position* ``q = R(θ_j)ᵀ (X(v, p_i) - c_j)`` of a vertex ``v`` of body i in the
  frame of body j (contact).

Each returns the Jacobian ``(..., 2, 6)`` and the curvature contraction ``Σ_k g_k ∂²x_k / ∂p²``
``(..., 6, 6)`` for a given covector ``g (..., 2)``, which together give exact Hessians by the chain
rule: ``∇²φ(x(p)) = Jᵀ ∇²φ J + Σ_k (∇φ)_k ∇²x_k``.
"""

from __future__ import annotations

import math

import numba as nb
import torch

__all__ = [
    "perp", "pull_back_gradient", "pull_back_hessian", "psd_project", "rotate", "world_offset", "relative_position",
    "scatter_stencil_compiled", "world_offset_compiled", "world_offset_jacobian_compiled",
]


def perp(v: torch.Tensor) -> torch.Tensor:
    """``J v`` with ``J`` the 90° rotation [[0, -1], [1, 0]]."""
    return torch.stack([-v[..., 1], v[..., 0]], -1)


def rotate(theta: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``R(θ) v`` for angles ``(...)`` and vectors ``(..., 2)``."""
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def world_offset(pose_i: torch.Tensor, a: torch.Tensor, pose_j: torch.Tensor, b: torch.Tensor):
    """``r = X(a, p_i) - X(b, p_j)``, its Jacobian and its curvature contraction.

    Args:
        pose_i, pose_j: ``(..., 3)`` poses.
        a, b: ``(..., 2)`` body-frame points of body i and body j.

    Returns:
        ``(r (..., 2), jac (..., 2, 6), curvature)`` where ``curvature(g)`` maps ``(..., 2)`` to
        ``(..., 6, 6)``.
    """
    ra, rb = rotate(pose_i[..., 2], a), rotate(pose_j[..., 2], b)
    r = ra + pose_i[..., :2] - rb - pose_j[..., :2]
    eye = torch.eye(2, dtype=r.dtype, device=r.device).expand(*r.shape[:-1], 2, 2)
    jac = torch.cat([eye, perp(ra)[..., None], -eye, -perp(rb)[..., None]], -1)

    def curvature(g: torch.Tensor) -> torch.Tensor:
        out = g.new_zeros(*g.shape[:-1], 6, 6)
        out[..., 2, 2] = -(g * ra).sum(-1)
        out[..., 5, 5] = (g * rb).sum(-1)
        return out

    return r, jac, curvature


def relative_position(pose_i: torch.Tensor, v: torch.Tensor, pose_j: torch.Tensor):
    """``q = R(θ_j)ᵀ (R(θ_i) v + c_i - c_j)``, its Jacobian and its curvature contraction.

    Args:
        pose_i, pose_j: ``(..., 3)`` poses.
        v: ``(..., 2)`` body-frame vertex of body i.
    """
    rv = rotate(pose_i[..., 2] - pose_j[..., 2], v)  # R_ij v
    q = rv + rotate(-pose_j[..., 2], pose_i[..., :2] - pose_j[..., :2])
    c, s = torch.cos(pose_j[..., 2]), torch.sin(pose_j[..., 2])
    rjt = torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], -2)  # R_jᵀ
    jac = torch.cat([rjt, perp(rv)[..., None], -rjt, -perp(q)[..., None]], -1)
    jrjt = torch.stack([-rjt[..., 1, :], rjt[..., 0, :]], -2)  # J R_jᵀ

    def curvature(g: torch.Tensor) -> torch.Tensor:
        out = g.new_zeros(*g.shape[:-1], 6, 6)
        grv, gq = (g * rv).sum(-1), (g * q).sum(-1)
        out[..., 2, 2] = -grv
        out[..., 2, 5] = grv
        out[..., 5, 2] = grv
        out[..., 5, 5] = -gq
        gj = (g[..., :, None] * jrjt).sum(-2)  # gᵀ J R_jᵀ, shape (..., 2)
        out[..., 0:2, 5] = -gj
        out[..., 5, 0:2] = -gj
        out[..., 3:5, 5] = gj
        out[..., 5, 3:5] = gj
        return out

    return q, jac, curvature


def psd_project(hess: torch.Tensor) -> torch.Tensor:
    """Nearest PSD matrices (Frobenius): clamp the eigenvalues of symmetric ``(..., n, n)`` at 0."""
    if hess.shape[0] == 0:
        return hess
    evals, evecs = torch.linalg.eigh(hess)
    return (evecs * evals.clamp_min(0)[..., None, :]) @ evecs.transpose(-1, -2)


def pull_back_gradient(jac: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """``Jᵀ g`` for ``jac (..., 2, 6)`` and ``g (..., 2)``, as broadcast arithmetic.

    (Batched matmul of 2-row matrices is dominated by per-matrix overhead on CPU.)
    """
    return jac[..., 0, :] * g[..., 0, None] + jac[..., 1, :] * g[..., 1, None]


def pull_back_hessian(jac: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """``Jᵀ H J`` for ``jac (..., 2, 6)`` and symmetric ``h (..., 2, 2)``, as broadcast arithmetic."""
    j0, j1 = jac[..., 0, :], jac[..., 1, :]
    a0 = j0 * h[..., 0, 0, None] + j1 * h[..., 1, 0, None]  # (Jᵀ H)[:, 0]
    a1 = j0 * h[..., 0, 1, None] + j1 * h[..., 1, 1, None]
    return a0[..., :, None] * j0[..., None, :] + a1[..., :, None] * j1[..., None, :]


@nb.njit(cache=True)
def scatter_stencil_compiled(grad, hess, i, j, g6, h6, order):
    """Add a pair stencil's gradient ``g6`` (and, with ``order`` 2, Hessian ``h6``) into the dofs of bodies i and j."""
    dofs = (3 * i, 3 * i + 1, 3 * i + 2, 3 * j, 3 * j + 1, 3 * j + 2)
    for a in range(6):
        grad[dofs[a]] += g6[a]
        if order >= 2:
            for b in range(6):
                hess[dofs[a], dofs[b]] += h6[a, b]


@nb.njit(cache=True)
def world_offset_compiled(p, i, ax, ay, j, bx, by):
    """The compiled :func:`world_offset` ``r = X(a, p_i) - X(b, p_j)`` of one pair, as two numbers."""
    ci, si = math.cos(p[i, 2]), math.sin(p[i, 2])
    cj, sj = math.cos(p[j, 2]), math.sin(p[j, 2])
    return (ci * ax - si * ay + p[i, 0] - (cj * bx - sj * by + p[j, 0]),
            si * ax + ci * ay + p[i, 1] - (sj * bx + cj * by + p[j, 1]))


@nb.njit(cache=True)
def world_offset_jacobian_compiled(p, i, ax, ay, j, bx, by, jr):
    """Writes ``∂r/∂(p_i, p_j)`` of r = X(a, p_i) - X(b, p_j) into ``jr (2, 6)`` (stencil order);
    returns the rotated anchors ``(R_i a, R_j b)`` as four numbers."""
    ci, si = math.cos(p[i, 2]), math.sin(p[i, 2])
    cj, sj = math.cos(p[j, 2]), math.sin(p[j, 2])
    rax, ray = ci * ax - si * ay, si * ax + ci * ay
    rbx, rby = cj * bx - sj * by, sj * bx + cj * by
    jr[:, :] = 0.0
    jr[0, 0], jr[1, 1], jr[0, 3], jr[1, 4] = 1.0, 1.0, -1.0, -1.0
    jr[0, 2], jr[1, 2] = -ray, rax
    jr[0, 5], jr[1, 5] = rby, -rbx
    return rax, ray, rbx, rby
