"""Batched SQP over stage-structured equality constraints, with a block-tridiagonal KKT solve.

Solves ``min J(v) s.t. E(v) = 0`` for a batch of problems whose variables and constraints come in
stages (``v_k``, ``E_k(v_{k-1}, v_k)``), as the paper's Appendix A.2–A.3: each iteration solves the
KKT system of the QP sub-problem, ordered by stage as ``(Δv_k, μ_k)`` so that it is block
tridiagonal, with :func:`rtg.linalg.block_tridiag_solve` (quasi-definite shift plus iterative
refinement); then a backtracking line search on the ℓ₁ merit ``Θ = J + η‖E‖₁`` (η > ‖μ‖∞, the
Armijo rule of Eq. 11) with the feasibility safeguard: a step may not raise ‖E‖₁ above
``max(ε_c, ‖E‖₁)``, and every iterate must pass the problem's validity test (collision-free poses).

The objective is linear here (``J = gᵀv``). The KKT matrix is regularised to the quasi-definite
``[[ρI, Aᵀ], [A, −ρI]]``: eliminating μ gives ``(AᵀA + ρ²I)Δv = −AᵀE − ρg``, a
Levenberg–Marquardt step on the constraints (a stabilised SQP step). As ρ → 0 it is the exact SQP
(Newton) step and the bias ``E ≈ −ρA⁻ᵀg`` of the elastic constraints vanishes; ρ adapts like
Marquardt's damping, which keeps the iteration robust where the contact linearisation is poor, and
quasi-definiteness makes the block elimination safe without pivoting.
The merit's directional derivative uses the linearised constraints, ``gᵀΔv + η(‖E + AΔv‖₁ − ‖E‖₁)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import torch

from rtg.linalg import block_tridiag_solve

__all__ = ["SQP_STATUS", "SQPOptions", "SQPResult", "StagedProblem", "solve_sqp"]

SQP_STATUS = ("converged", "infeasible", "iteration_cap")


@dataclass(frozen=True)
class SQPOptions:
    """Settings of :func:`solve_sqp`.

    Args:
        max_iterations: iteration cap (reported as status ``"iteration_cap"``).
        tolerance: converged when ``‖E‖∞ <= tolerance``, or when the iteration stalls (see
            ``stall_iterations``) with ``‖E‖₁ <= feasibility_bound``: stiff rows (hinges) stop
            improving at their rounding floor, which can lie above ``tolerance``.
        feasibility_bound: ε_c of the feasibility safeguard.
        max_step: largest change of any stage variable in one iteration (a trust region that keeps
            the contact linearisation valid).
        max_line_search: step halvings before a line search fails.
        stall_iterations: a problem whose ‖E‖₁ has not dropped by 10 % in this many iterations, or
            whose line search failed 3 times in a row, is declared infeasible (converged if ‖E‖₁ ≤ ε_c).
        damping: initial proximal weight ρ of the primal block (see the module notes); it shrinks
            after full steps and grows after rejected ones, within ``damping_range``.
        damping_range: bounds of ρ.
        refine: iterative-refinement steps of the KKT solve.
        method: ``rtg.linalg`` method (``"auto"``, ``"thomas"``, ``"cyclic"``).
        polish: undamped Newton steps taken after convergence, each kept only if it lowers ‖E‖∞
            and stays admissible (the violation of a converged problem then ends near rounding level).
    """

    max_iterations: int = 100
    tolerance: float = 1e-9
    feasibility_bound: float = 1e-6
    max_step: float = 0.1
    max_line_search: int = 12
    stall_iterations: int = 4
    damping: float = 1e-2
    damping_range: tuple[float, float] = (1e-12, 1e6)
    refine: int = 1
    method: str = "auto"
    polish: int = 2


class SQPResult(NamedTuple):
    v: torch.Tensor  # (B, S, n) solution (or last iterate)
    status: torch.Tensor  # (B,) index into SQP_STATUS
    iterations: torch.Tensor  # (B,)
    violation: torch.Tensor  # (B,) ‖E‖∞ at the returned iterate
    history: list[torch.Tensor]  # ‖E‖∞ per iteration, (B,) each


class StagedProblem(NamedTuple):
    """What :func:`solve_sqp` needs; every callable takes stage variables ``v`` and the indices
    ``idx`` of the batch problems they belong to (see :class:`rtg.reverse.trajectory.PushTrajectory`)."""

    jacobians: Callable  # (v, idx) -> (value (b,S,n), own (b,S,n,n), previous (b,S-1,n,n))
    constraints: Callable  # (v, idx) -> value (b, S, n)
    valid: Callable  # (v, idx) -> (b,) bool: the iterate is admissible (e.g. collision-free)
    gradient: torch.Tensor  # (B, S, n) objective gradient g
    pinned: torch.Tensor  # (S, n) bool: entries that are not variables
    rows: torch.Tensor  # (S, n) bool: constraint slots in use


def solve_sqp(problem: StagedProblem, v0: torch.Tensor, options: SQPOptions = SQPOptions(),
              active: torch.Tensor | None = None) -> SQPResult:
    """Run SQP on every problem of the batch from ``v0``; ``active`` False skips a problem.

    Returns the last iterate, a status per problem, iteration counts and ‖E‖∞.
    """
    B = v0.shape[0]
    v = v0.clone()
    status = torch.full((B,), SQP_STATUS.index("iteration_cap"), dtype=torch.long)
    iterations = torch.zeros(B, dtype=torch.long)
    running = torch.ones(B, dtype=torch.bool) if active is None else active.clone()
    status[~running] = SQP_STATUS.index("infeasible")
    eta = torch.ones(B, dtype=v.dtype)
    rho = torch.full((B,), options.damping, dtype=v.dtype)
    best = torch.full((B,), torch.inf, dtype=v.dtype)
    since_best = torch.zeros(B, dtype=torch.long)
    failures = torch.zeros(B, dtype=torch.long)
    everyone = torch.arange(B)
    violation = torch.full((B,), torch.inf, dtype=v.dtype)
    if running.any():
        violation[running] = problem.constraints(v[running], everyone[running]).abs().amax((-1, -2))
    # ρ ≲ ‖E‖ from the start: a larger ρ biases the damped step's fixed point to E ≈ −ρA⁻ᵀg, which
    # a nearly feasible start (an exact shooting guess) would be pushed up to and then stall at
    rho = torch.minimum(rho, violation).clamp(*options.damping_range)
    history = []
    free = (~problem.pinned).to(v.dtype)
    for _ in range(options.max_iterations):
        done = running & (violation <= options.tolerance)
        status[done], running = SQP_STATUS.index("converged"), running & ~done
        if not running.any():
            break
        idx = running.nonzero().squeeze(-1)
        jac = problem.jacobians(v[idx], idx)
        step, mu = _kkt_step(jac, problem.gradient[idx], problem.pinned, problem.rows, rho[idx], options)
        step = step * free
        scale = (options.max_step / step.abs().amax((-1, -2)).clamp_min(1e-300)).clamp(max=1.0)
        step = step * scale[:, None, None]
        c_norm = jac.value.abs().sum((-1, -2))
        c_lin = (jac.value + _apply(jac, step)) * problem.rows
        eta[idx] = torch.maximum(eta[idx], 2 * mu.abs().amax((-1, -2)) + 1.0)
        accepted, alpha, v_new, c_new = _line_search(problem, idx, v[idx], step, jac.value, c_norm,
                                                     c_lin.abs().sum((-1, -2)), eta[idx], options)
        lo, hi = options.damping_range
        full = accepted & (alpha == 1) & (scale == 1)
        v[idx] = torch.where(accepted[:, None, None], v_new, v[idx])
        iterations[idx] += 1
        violation[idx] = torch.where(accepted, c_new.abs().amax((-1, -2)), violation[idx])
        shrunk = torch.minimum(rho[idx] / 3, violation[idx])  # ρ ≲ ‖E‖: the damped step converges quadratically
        rho[idx] = torch.where(full, shrunk, torch.where(accepted, rho[idx], rho[idx] * 10)).clamp(lo, hi)
        history.append(violation.clone())
        failures[idx] = torch.where(accepted, 0, failures[idx] + 1)
        c1 = torch.where(accepted, c_new.abs().sum((-1, -2)), c_norm)
        improved = c1 < 0.9 * best[idx]
        best[idx] = torch.where(improved, c1, best[idx])
        since_best[idx] = torch.where(improved, 0, since_best[idx] + 1)
        stalled = ((failures[idx] >= 3) | (since_best[idx] >= options.stall_iterations)) & (
            violation[idx] > options.tolerance)
        # stalled within ε_c: stiff rows stop improving at their rounding floor, which is not infeasibility
        at_floor = c1 <= options.feasibility_bound
        status[idx[stalled]] = torch.where(at_floor[stalled], SQP_STATUS.index("converged"), SQP_STATUS.index("infeasible"))
        running[idx[stalled]] = False
    done = running & (violation <= options.tolerance)
    status[done] = SQP_STATUS.index("converged")
    _polish(problem, v, violation, (status == SQP_STATUS.index("converged")).nonzero().squeeze(-1), options)
    return SQPResult(v, status, iterations, violation, history)


def _polish(problem: StagedProblem, v: torch.Tensor, violation: torch.Tensor, idx: torch.Tensor,
            options: SQPOptions) -> None:
    """Undamped Newton steps on the converged problems ``idx``, in place, each kept where it lowers ‖E‖∞."""
    free = (~problem.pinned).to(v.dtype)
    rho = torch.full((idx.numel(),), options.damping_range[0], dtype=v.dtype)
    for _ in range(options.polish if idx.numel() else 0):
        jac = problem.jacobians(v[idx], idx)
        step, _ = _kkt_step(jac, torch.zeros_like(problem.gradient[idx]), problem.pinned, problem.rows, rho, options)
        trial = v[idx] + step * free
        ok = problem.valid(trial, idx)
        c = torch.full_like(violation[idx], torch.inf)
        if ok.any():
            c[ok] = problem.constraints(trial[ok], idx[ok]).abs().amax((-1, -2))
        better = c < violation[idx]
        v[idx[better]], violation[idx[better]] = trial[better], c[better]
        idx, rho = idx[better], rho[better]


def _kkt_step(jac, gradient: torch.Tensor, pinned: torch.Tensor, rows: torch.Tensor, rho: torch.Tensor,
              options: SQPOptions) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve the stage-ordered KKT system ``[[ρI, Aᵀ], [A, −ρI]] (Δv, μ) = (−g, −E)``.

    Pinned entries get a unit diagonal and a zero right-hand side (Δ = 0); unused constraint slots
    have zero rows, so their multipliers are 0.
    """
    value, own, prev = jac
    B, S, n = value.shape
    dt = value.dtype
    pinned, rows = pinned.to(dt), rows.to(dt)
    primal = torch.where(pinned.bool(), torch.ones_like(pinned), rho[:, None, None].expand(B, S, n))
    diag = value.new_zeros(B, S, 2 * n, 2 * n)
    diag[..., :n, :n] = torch.diag_embed(primal)
    diag[..., n:, :n] = own
    diag[..., :n, n:] = own.transpose(-1, -2)
    diag[..., n:, n:] = -torch.diag_embed(rho[:, None, None].expand(B, S, n))
    lower = value.new_zeros(B, S - 1, 2 * n, 2 * n)
    lower[..., n:, :n] = prev  # block (k, k-1): rows μ_k, columns v_{k-1}
    rhs = torch.cat([-gradient * (1 - pinned), -value * rows], -1)
    x = block_tridiag_solve(diag, lower, rhs, method=options.method, refine=options.refine,
                            coupling=(slice(n, None), slice(0, n)))  # stages couple through ∂E_k/∂v_{k-1} only
    return x[..., :n], x[..., n:]


def _apply(jac, step: torch.Tensor) -> torch.Tensor:
    """The linearised constraint change ``A Δv`` by stage."""
    out = torch.einsum("bkij,bkj->bki", jac.own, step)
    out[:, 1:] += torch.einsum("bkij,bkj->bki", jac.previous, step[:, :-1])
    return out


def _line_search(problem: StagedProblem, idx, v, step, c, c_norm, c_lin_norm, eta, options: SQPOptions):
    """Backtracking on the ℓ₁ merit with the feasibility safeguard and the validity test."""
    g = problem.gradient[idx]
    merit = (g * v).sum((-1, -2)) + eta * c_norm
    slope = (g * step).sum((-1, -2)) + eta * (c_lin_norm - c_norm)  # DΘ with the linearised constraints
    alpha = torch.ones(v.shape[0], dtype=v.dtype)
    accepted = torch.zeros(v.shape[0], dtype=torch.bool)
    v_new, c_new = v.clone(), c.clone()
    searching = torch.ones_like(accepted)
    for _ in range(options.max_line_search):
        rows = searching.nonzero().squeeze(-1)
        if rows.numel() == 0:
            break
        trial = v[rows] + alpha[rows, None, None] * step[rows]
        ok = problem.valid(trial, idx[rows])
        c_trial = torch.full_like(c[rows], torch.inf)
        if ok.any():
            c_trial[ok] = problem.constraints(trial[ok], idx[rows[ok]])
        c1 = c_trial.abs().sum((-1, -2))
        merit_trial = (g[rows] * trial).sum((-1, -2)) + eta[rows] * c1
        armijo = merit_trial <= merit[rows] + 1e-4 * alpha[rows] * slope[rows]
        safe = c1 <= torch.maximum(c_norm[rows], torch.full_like(c1, options.feasibility_bound))
        take = ok & torch.isfinite(c1) & armijo & safe
        took = rows[take]
        accepted[took], v_new[took], c_new[took] = True, trial[take], c_trial[take]
        searching[took] = False
        alpha[rows[~take]] *= 0.5
    return accepted, alpha, v_new, c_new
