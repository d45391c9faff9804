"""Compiled (numba) stage constraints of the reverse push, from the forward push's own kernels.

:class:`rtg.reverse.trajectory.PushTrajectory` needs, for every candidate and sub-step k, the
forward step's optimality condition ``Λ_k = ∇Ψ(p_k; p_{k-1}, c_k)``, its Jacobians in p_k, p_{k-1}
and the pusher start q, and a collision test of every stage. This module evaluates them with the
very functions the compiled forward push runs (``energy_compiled`` and ``tracking_force`` of
:mod:`rtg.sim.fast_push`, ``lagged_friction_compiled``, ``overlaps_compiled``), in parallel over
candidates × sub-steps, so the constraints are literally what forward replay solves. The torch implementation in
:mod:`rtg.reverse.trajectory` stays the reference; ``tests/reverse`` checks the two agree.

Derivatives: ∂Λ/∂p_k is the exact Hessian of Ψ; ∂Λ/∂p_{k-1} is minus the damping's Hessian (a
function of p_k − p_{k−1}), plus the tracking force's derivative (``tracking_force_jacobian``,
which also gives ∂Λ/∂q) and the friction term's dependence on its lagged data (normal force,
tangent, contact point, all functions of p_{k-1}), differentiated by central differences of the
stencils (step 1e-6; agrees with autograd to ~1e-5 of the largest entry, the truncation error of
the stiff stick zone of the mollifier; it slows the last SQP iterations, not what they converge to).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from rtg.sim.fast_push import (compiled_model, energy_compiled, max_friction_stencils, tracking_force,
                                tracking_force_jacobian)
from rtg.sim.geometry import overlaps_compiled
from rtg.sim.terms.body import damping_compiled
from rtg.sim.terms.two_point import friction_compiled, lagged_friction_compiled

__all__ = ["compiled_model", "stage_residuals", "trajectory_overlaps"]

_FD_STEP = 1e-6


@nb.njit(parallel=True, nogil=True, cache=True)
def _stages(poses, q, disp, model, params, order, value, d_next, d_cur, d_q):
    """Λ_k (and with ``order`` 2 its Jacobians) of every candidate e and sub-step k = 1..h.

    Shapes: poses ``(B, h+1, N, 3)``, q ``(B, h+1, 2)``, disp ``(B, 2)``; outputs indexed
    ``[e, k-1]``: value ``(3N,)``, d_next and d_cur ``(3N, 3N)``, d_q ``(3N, 2)``.
    """
    bsz, h, n = poses.shape[0], poses.shape[1] - 1, poses.shape[2]
    dt, kd = params[0], params[1]
    mass, moment, slip = model.mass, model.moment, model.friction_slip
    max_fric = max_friction_stencils(model)
    for t in nb.prange(bsz * h):
        e, k = t // h, t % h
        p0 = poses[e, k].copy()
        p1 = poses[e, k + 1].copy()
        frac = (k + 1) / h
        grad = np.zeros(3 * n)
        hess = np.zeros((3 * n, 3 * n))
        force = np.empty(3)
        fric = np.zeros((max_fric, 10))
        saturated = tracking_force(p0, q[e, k, 0] + frac * disp[e, 0], q[e, k, 1] + frac * disp[e, 1], params,
                                   mass[0], moment[0], force)
        nfric = lagged_friction_compiled(p0, model, fric)
        if energy_compiled(p1, p0, force, model, fric, nfric, grad, hess, order) == np.inf:
            value[e, k] = np.inf  # a vertex inside a body: no forward step ends here
            continue
        value[e, k] = grad
        if order < 2:
            continue
        d_next[e, k] = hess
        unused = np.zeros(3 * n)  # (the damping's gradient)
        for b in range(n):  # a function of p1 - p0: its Jacobian in p0 is its Hessian in p1 with -k_D
            damping_compiled(p1, p0, b, mass[b], moment[b], dt, -kd, unused, d_cur[e, k], 2)
        tracking_force_jacobian(p0, params, mass[0], moment[0], saturated, d_cur[e, k], d_q[e, k])
        if nfric == 0:  # a stencil appearing within the step has a vanishing normal force
            continue
        g6, h6 = np.empty(6), np.zeros((6, 6))
        plus, minus = np.zeros(3 * n), np.zeros(3 * n)
        for m in range(3 * n):  # friction through its lagged data, by central differences
            for sign, out in ((1.0, plus), (-1.0, minus)):
                shifted = p0.copy()
                shifted[m // 3, m % 3] += sign * _FD_STEP
                count = lagged_friction_compiled(shifted, model, fric)
                out[:] = 0.0
                friction_compiled(p1, fric, count, slip, out, hess, 1, g6, h6)
            for r in range(3 * n):
                d_cur[e, k, r, m] += (plus[r] - minus[r]) / (2 * _FD_STEP)


@nb.njit(parallel=True, nogil=True, cache=True)
def _overlaps(poses, model, out):
    bsz, stages = poses.shape[0], poses.shape[1]
    for e in nb.prange(bsz):
        hit = False
        for k in range(stages):
            if overlaps_compiled(poses[e, k].copy(), model):
                hit = True
                break
        out[e] = hit


def stage_residuals(model, params, poses: np.ndarray, q: np.ndarray, disp: np.ndarray, jacobians: bool):
    """Λ of sub-steps 1..h for poses ``(B, h+1, N, 3)``, starts ``(B, h+1, 2)``, displacements ``(B, 2)``.

    Returns ``value (B, h, 3N)``, and with ``jacobians`` also ``d_next``, ``d_cur`` ``(B, h, 3N, 3N)``
    and ``d_q (B, h, 3N, 2)`` (else ``None``).
    """
    bsz, h, n = poses.shape[0], poses.shape[1] - 1, poses.shape[2]
    value = np.zeros((bsz, h, 3 * n))
    shape = (bsz, h, 3 * n, 3 * n) if jacobians else (1, 1, 1, 1)
    d_next, d_cur = np.zeros(shape), np.zeros(shape)
    d_q = np.zeros((bsz, h, 3 * n, 2) if jacobians else (1, 1, 1, 2))
    _stages(np.ascontiguousarray(poses), np.ascontiguousarray(q), np.ascontiguousarray(disp), model, params,
            2 if jacobians else 1, value, d_next, d_cur, d_q)
    return (value, d_next, d_cur, d_q) if jacobians else (value, None, None, None)


def trajectory_overlaps(model, poses: np.ndarray) -> np.ndarray:
    """``(B,)`` bool: whether some stage of poses ``(B, S, N, 3)`` has two overlapping bodies."""
    out = np.zeros(poses.shape[0], dtype=np.bool_)
    _overlaps(np.ascontiguousarray(poses), model, out)
    return out
