"""Per-body terms: exact rigid inertia, damping and the tanh-bounded force on the pusher.

With the body frame at the centroid (Pan & Manocha 2018, the paper's Eq. 8):

- inertia ``I = m/(2Δt²)|c₁ - 2c₀ + c₋₁|² + I_c/(2Δt²)(6 - 4cos(θ₁-θ₀) - 4cos(θ₀-θ₋₁) + 2cos(θ₁-θ₋₁))``
  (the exact integral ``ρ/(2Δt²)∫‖X(x,p₁) - 2X(x,p₀) + X(x,p₋₁)‖²``);
- damping ``k_D/(2Δt²)(m|c₁ - c₀|² + I_c(2 - 2cos(θ₁-θ₀)))`` (the same integral of ``X(p₁) - X(p₀)``);
- external force ``-B_f tanh(f_x) x - B_f tanh(f_y) y - B_τ tanh(τ) θ`` on body 0.

Each function returns the value ``(B,)``, the gradient ``(B, N, 3)`` and the diagonal of the Hessian
``(B, N, 3)`` with respect to ``p₁`` (these terms do not couple bodies or dofs). The rotational
diagonal can be negative for per-step rotations beyond 60° (inertia) or 90° (damping); the
projected variant clamps it at 0.
"""

from __future__ import annotations

import math

import numba as nb
import torch

__all__ = ["inertia", "damping", "damping_compiled", "external_force", "bounded_force"]


def inertia(p1, p0, pm, mass, moment, dt: float, project: bool = True):
    """Exact inertia energy of every body (see module docstring).

    The rotational part is evaluated in a cancellation-free form: with ``a = θ₁ - θ₀`` and
    ``b = θ₀ - θ₋₁``, ``6 - 4cos a - 4cos b + 2cos(a+b) = 4(sin²(a/2) + sin²(b/2))² +
    4cos²((a+b)/2) sin²((a-b)/2)``, so Ψ keeps its relative precision at small rotations.
    """
    acc = p1[..., :2] - 2 * p0[..., :2] + pm[..., :2]
    a, b = p1[..., 2] - p0[..., 2], p0[..., 2] - pm[..., 2]
    sa, sb = torch.sin(a / 2), torch.sin(b / 2)
    half_sum, half_diff = (a + b) / 2, (a - b) / 2
    k_lin, k_rot = mass / dt**2, moment / (2 * dt**2)
    rot = 4 * (sa * sa + sb * sb) ** 2 + 4 * (torch.cos(half_sum) * torch.sin(half_diff)) ** 2
    value = (0.5 * k_lin * (acc * acc).sum(-1) + k_rot * rot).sum(-1)
    # d/da [6 - 4cos a - 4cos b + 2cos(a+b)] = 4 sin a - 2 sin(a+b), written without cancellation
    g_rot = k_rot * (4 * torch.cos(half_sum) * torch.sin(half_diff) + 8 * sa * sb * torch.sin(half_sum))
    grad = torch.cat([k_lin[..., None] * acc, g_rot[..., None]], -1)
    h_rot = k_rot * (4 * torch.cos(a) - 2 * torch.cos(a + b))
    if project:
        h_rot = h_rot.clamp_min(0)
    hess = torch.cat([k_lin.expand_as(h_rot)[..., None].expand(*h_rot.shape, 2), h_rot[..., None]], -1)
    return value, grad, hess


def damping(p1, p0, mass, moment, dt: float, coefficient: float, project: bool = True):
    """Damping (table friction) energy of every body (see module docstring)."""
    dc, dth = p1[..., :2] - p0[..., :2], p1[..., 2] - p0[..., 2]
    k_lin, k_rot = coefficient * mass / dt**2, coefficient * moment / dt**2
    half = torch.sin(dth / 2)
    value = (0.5 * k_lin * (dc * dc).sum(-1) + 2 * k_rot * half * half).sum(-1)  # 1 - cos = 2 sin²(·/2)
    grad = torch.cat([k_lin[..., None] * dc, (k_rot * torch.sin(dth))[..., None]], -1)
    h_rot = k_rot * torch.cos(dth)
    if project:
        h_rot = h_rot.clamp_min(0)
    hess = torch.cat([k_lin.expand_as(h_rot)[..., None].expand(*h_rot.shape, 2), h_rot[..., None]], -1)
    return value, grad, hess


def bounded_force(control: torch.Tensor, force_bound: float, torque_bound: float) -> torch.Tensor:
    """``(B_f tanh f_x, B_f tanh f_y, B_τ tanh τ)`` from the raw control ``(..., 3)``."""
    bound = control.new_tensor([force_bound, force_bound, torque_bound])
    return bound * torch.tanh(control)


def external_force(p1, control, force_bound: float, torque_bound: float):
    """``-F · p₁⁰`` on the pusher (body 0) with the bounded force ``F``; linear in ``p₁``."""
    force = bounded_force(control, force_bound, torque_bound)
    value = -(force * p1[..., 0, :]).sum(-1)
    grad = torch.zeros_like(p1)
    grad[..., 0, :] = -force
    return value, grad, torch.zeros_like(p1)


@nb.njit(cache=True)
def damping_compiled(p, p0, k, mass, moment, dt, coefficient, grad, hess, order):
    """The compiled :func:`damping` of body ``k`` (its ``mass`` and ``moment``): returns its value
    and accumulates its gradient and exact Hessian when ``order`` asks."""
    kl, kr = coefficient * mass / dt**2, coefficient * moment / dt**2
    dcx, dcy, dth = p[k, 0] - p0[k, 0], p[k, 1] - p0[k, 1], p[k, 2] - p0[k, 2]
    half = math.sin(dth / 2)
    if order >= 1:
        grad[3 * k] += kl * dcx
        grad[3 * k + 1] += kl * dcy
        grad[3 * k + 2] += kr * math.sin(dth)
    if order >= 2:
        hess[3 * k, 3 * k] += kl
        hess[3 * k + 1, 3 * k + 1] += kl
        hess[3 * k + 2, 3 * k + 2] += kr * math.cos(dth)
    return 0.5 * kl * (dcx * dcx + dcy * dcy) + 2 * kr * half * half
