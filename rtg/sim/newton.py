"""Batched Newton for the per-step minimisation of Ψ, with every iterate intersection-free.

Each iteration: a Newton direction from the exact Hessian (batched Cholesky; an eigenvalue-fixed
PSD projection where it is indefinite), a trust region on the vertex displacement (which keeps
the broad phase valid), then backtracking until Ψ decreases (Armijo) with no vertex inside a body
(Ψ is +inf there) and no pair overlapping under the exact separating-axis test: the vertex
barrier alone misses two corners slipping past each other within one step, whose edges then
cross with no vertex inside either body. The trust region caps a vertex's travel per iteration
at half the thinnest body's inradius, so no vertex can pass through a body between two iterates.
Convergence is scale-aware: the Newton step's largest vertex displacement ``|Δc| + r|Δθ|`` falls
below ``tolerance`` (a length). Every batch element carries its own step size, iteration count,
final gradient norm and converged flag.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from rtg.sim.problem import Evaluation, StepProblem

_HALVINGS_PER_BATCH = 8

__all__ = ["NewtonOptions", "NewtonInfo", "newton_solve", "feasible_start"]


@dataclass(frozen=True)
class NewtonOptions:
    """Newton solver settings.

    Attributes:
        max_iterations: iteration cap; elements that hit it come back with ``converged=False``.
            A sub-step of a push that jams a hinged chain can need a few hundred; stopped at 100,
            the returned poses tear a hinge open by up to 15× the tolerance and the chain stays
            jammed (``bench/push_convergence.py``).
        tolerance: convergence threshold on the largest vertex displacement of a Newton step
            (length units; raised to ``1e-5`` in float32).
        max_step: trust region on every vertex's displacement per iteration, further capped at
            half the smallest body inradius so that no vertex can pass through a body between
            two iterates.
        max_rotation: trust region on each body's rotation per iteration (radians).
        hessian: ``"projected"``: each contact, friction and hinge stencil Hessian projected to
            PSD (IPC's choice; with damping or inertia the sum is positive definite); or
            ``"exact"``: the exact Hessian of Ψ, replaced by its eigenvalue-clamped projection
            only where it is not positive definite.
        max_line_search: backtracking halvings before an element is declared stalled.
        hinge_correction: correct every trial step for the hinges' curvature
            (:meth:`~rtg.sim.problem.StepProblem.trial_point`); the minimiser is the same, reached
            in about half the iterations on hinged chains. False: plain Newton steps.

    Example:
        >>> from rtg.sim import Simulator, mixed_scene
        >>> sim = Simulator(mixed_scene(), newton=NewtonOptions(tolerance=1e-7, max_iterations=50))
        >>> sim.newton.hessian
        'exact'
    """

    max_iterations: int = 1000
    tolerance: float = 1e-9
    max_step: float = 0.2
    max_rotation: float = 0.5
    hessian: str = "exact"
    max_line_search: int = 40
    hinge_correction: bool = True

    def __post_init__(self):
        for name in ("max_iterations", "max_line_search"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("tolerance", "max_step", "max_rotation"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.hessian not in ("projected", "exact"):
            raise ValueError(f"hessian must be 'projected' or 'exact', got {self.hessian!r}")


class NewtonInfo(NamedTuple):
    """Per-element solver statistics."""

    iterations: torch.Tensor  # (B,) long
    grad_norm: torch.Tensor  # (B,) ∞-norm of ∇Ψ at the returned poses
    converged: torch.Tensor  # (B,) bool


class IterationResult(NamedTuple):
    """One Newton iteration over the rows of a problem."""

    q: torch.Tensor  # (R, N, 3) poses after the iteration
    ev: Evaluation  # Ψ and its derivatives at q (stale on failed rows)
    converged: torch.Tensor  # (R,) the Newton step was below tolerance (q unchanged)
    stepped: torch.Tensor  # (R,) a step was attempted (counts as an iteration)
    failed: torch.Tensor  # (R,) the line search found no acceptable step (q unchanged)
    grad_norm: torch.Tensor  # (R,) ∞-norm of ∇Ψ at the iteration's start


def newton_iteration(problem: StepProblem, q: torch.Tensor, ev: Evaluation, options: NewtonOptions,
                     step: bool = True) -> IterationResult:
    """Test convergence at ``q`` (with ``ev`` its evaluation) and, where needed and ``step``, take
    one safeguarded Newton step. Rows are independent; the caller decides which continue."""
    radius = problem.scene.radius
    tiny = torch.finfo(q.dtype).tiny
    tol = options.tolerance if q.dtype == torch.float64 else max(options.tolerance, 1e-5)
    grad_norm = ev.grad.abs().amax(-1)
    dx = _newton_direction(ev.hess, ev.grad).reshape(q.shape)
    disp = (dx[..., :2].norm(dim=-1) + radius * dx[..., 2].abs()).amax(-1)
    running = (disp > tol) & step
    converged = disp <= tol
    if not running.any():
        return IterationResult(q, ev, converged, running, torch.zeros_like(running), grad_norm)
    dx = torch.where(running[:, None, None], dx, torch.zeros_like(dx))
    max_travel = min(options.max_step, 0.5 * float(problem.scene.inradius.min()))
    travel = torch.where(running, disp, torch.zeros_like(disp))  # farthest any vertex moves
    alpha = torch.minimum(max_travel / travel.clamp_min(tiny),
                          options.max_rotation / dx[..., 2].abs().amax(-1).clamp_min(tiny)).clamp(max=1.0)
    reach = alpha * travel
    pairs = problem.active_pairs(q, 2 * reach)
    project = options.hessian == "projected"
    q, accepted, ev = _line_search(problem, pairs, q, dx, alpha, ev, running, 2 * reach, project, options)
    return IterationResult(q, ev, converged, running, running & ~accepted, grad_norm)


def newton_solve(problem: StepProblem, p_init: torch.Tensor, options: NewtonOptions) -> tuple[torch.Tensor, NewtonInfo]:
    """Minimise ``problem``'s Ψ from the feasible start ``p_init (B, N, 3)``.

    Returns:
        The poses and a :class:`NewtonInfo`. The poses are always finite and intersection-free
        (every accepted iterate is); elements that did not converge are flagged, never hidden.
    """
    p = p_init.clone()
    B = p.shape[0]
    iterations = torch.zeros(B, dtype=torch.long, device=p.device)
    converged = torch.zeros(B, dtype=torch.bool, device=p.device)
    grad_norm = torch.zeros(B, dtype=p.dtype, device=p.device)
    idx = torch.arange(B, device=p.device)  # the elements still iterating
    sub, q = problem, p.clone()
    ev = sub.evaluate(q, sub.active_pairs(q, 0.0), order=2, project=options.hessian == "projected")
    for it in range(options.max_iterations + 1):
        r = newton_iteration(sub, q, ev, options, step=it < options.max_iterations)
        grad_norm[idx], p[idx] = r.grad_norm, r.q
        converged[idx[r.converged]] = True
        iterations[idx] += r.stepped.long()
        keep = r.stepped & ~r.failed
        if not keep.any():
            break
        rows = keep.nonzero(as_tuple=True)[0]
        idx, sub, q, ev = idx[rows], sub.select(rows), r.q[rows], r.ev.rows(rows)
    return p, NewtonInfo(iterations, grad_norm, converged)


def feasible_start(problem: StepProblem, p0: torch.Tensor, guess: torch.Tensor, tries: int = 4) -> torch.Tensor:
    """The point nearest ``guess`` on the segment from the feasible ``p0`` that is still feasible.

    Tries ``p0 + t (guess - p0)`` for ``t = 1, 1/2, 1/4, ...`` (``tries`` values, then 0), accepting
    the first with a finite Ψ and no overlapping pair. Used to warm-start Newton from a predictor
    (``2 p₀ - p₋₁``: constant velocity) without ever starting from an infeasible point.
    """
    step = guess - p0
    reach = (step[..., :2].norm(dim=-1) + problem.scene.radius * step[..., 2].abs()).amax(-1)
    pairs = problem.active_pairs(p0, 2 * reach)
    out = p0.clone()
    pending = reach > 0
    t = torch.ones_like(reach)
    for _ in range(tries):
        if not pending.any():
            break
        cand = p0 + t[:, None, None] * step
        ok = pending & torch.isfinite(problem.evaluate(cand, pairs, order=0).value) & ~problem.overlapping(cand, pairs)
        out = torch.where(ok[:, None, None], cand, out)
        pending &= ~ok
        t = 0.5 * t
    return out


def _newton_direction(hess: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """Solve ``H dx = -g``; where ``H`` is not positive definite, use its PSD projection.

    The projection replaces the eigenvalues of the whole step Hessian by their absolute values
    (floored at ``1e-8`` of the mean diagonal), so negative-curvature directions get a descent
    step of sensible length; only the elements whose Cholesky factorisation failed pay for it.
    """
    scale = hess.diagonal(dim1=-2, dim2=-1).abs().mean(-1)
    eye = torch.eye(hess.shape[-1], dtype=hess.dtype, device=hess.device)
    floor = 1e-8 * scale
    chol, info = torch.linalg.cholesky_ex(hess + (1e-14 * scale)[:, None, None] * eye)
    dx = torch.cholesky_solve(-grad[..., None], chol).squeeze(-1)
    bad = (info > 0) | ~torch.isfinite(dx).all(-1)
    if bad.any():
        evals, evecs = torch.linalg.eigh(hess[bad])
        evals = torch.maximum(evals.abs(), floor[bad, None])
        proj = (evecs.transpose(-1, -2) @ -grad[bad][..., None]).squeeze(-1) / evals
        dx[bad] = (evecs @ proj[..., None]).squeeze(-1)
    return dx


def _trial_point(problem: StepProblem, p: torch.Tensor, step: torch.Tensor, options: NewtonOptions) -> torch.Tensor:
    return problem.trial_point(p, step) if options.hinge_correction else p + step


def _line_search(problem, pairs, p, dx, alpha, ev, running, margin, project, options: NewtonOptions):
    """Backtracking on Ψ (Armijo, c = 1e-4) and feasibility, over trial points that carry the
    hinges' second-order correction where ``options.hinge_correction`` asks.

    The full step is tried for the whole batch with the value, gradient and Hessian evaluated at
    once, so that an accepted step already carries the next Newton iteration's derivatives. The
    elements that reject it try further halvings several at a time in one batched evaluation.

    Returns:
        The poses, per-element success flags and the evaluation at the returned poses (rows of
        elements that failed are stale).
    """
    value, grad = ev.value, ev.grad
    slope = (grad * dx.reshape(grad.shape)).sum(-1)
    noise = 64 * torch.finfo(p.dtype).eps * value.abs()

    def acceptable(prob, prs, cand, trial, a, v, sl, nz):
        ok = torch.isfinite(trial) & (trial <= v + 1e-4 * a * sl + nz)
        if ok.any():
            ok &= ~prob.overlapping(cand, prs)
        return ok

    cand = _trial_point(problem, p, alpha[:, None, None] * dx, options)
    trial = problem.evaluate(cand, pairs, order=2, project=project)
    ok = running & acceptable(problem, pairs, cand, trial.value, alpha, value, slope, noise)
    p = torch.where(ok[:, None, None], cand, p)
    pending = running & ~ok
    if not pending.any():
        return p, running, trial
    accepted = running & ~pending
    value_out, grad_out, hess_out = trial.value.clone(), trial.grad.clone(), trial.hess.clone()
    tried = 0
    while pending.any() and tried < options.max_line_search:
        idx = pending.nonzero(as_tuple=True)[0]
        k = min(_HALVINGS_PER_BATCH, options.max_line_search - tried)
        rep = idx.repeat(k)  # halving h of element idx[m] sits at h * len(idx) + m
        halvings = torch.arange(tried + 1, tried + k + 1, dtype=p.dtype, device=p.device)
        a = alpha[rep] * (0.5**halvings).repeat_interleave(idx.numel())
        sub = problem.select(rep)
        cand = _trial_point(sub, p[rep], a[:, None, None] * dx[rep], options)
        prs = sub.active_pairs(p[rep], margin[rep])
        ev_k = sub.evaluate(cand, prs, order=2, project=project)
        ok_k = acceptable(sub, prs, cand, ev_k.value, a, value[rep], slope[rep], noise[rep]).reshape(k, idx.numel())
        found = ok_k.any(0)
        row = ok_k.float().argmax(0) * idx.numel() + torch.arange(idx.numel(), device=p.device)  # largest step
        win, got = row[found], idx[found]
        p[got] = cand[win]
        value_out[got], grad_out[got], hess_out[got] = ev_k.value[win], ev_k.grad[win], ev_k.hess[win]
        accepted[got] = True
        pending[got] = False
        tried += k
    return p, accepted, Evaluation(value_out, grad_out, hess_out)
