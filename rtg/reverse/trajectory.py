"""The push trajectory as a constrained problem: stage variables, constraints and their Jacobians.

A push of h sub-steps is the sequence of poses p_0 … p_h ``(N, 3)`` of all bodies plus the pusher
start q ``(2,)``. To keep the KKT system block tridiagonal, q is carried by every stage (q_k) and
tied by copy constraints, so stage k holds ``v_k = (p_k, q_k)`` with ``n_v = 3N + 2`` entries.
The constraints are exactly what the forward push solves (:func:`rtg.sim.drive_pusher`):

- stage 0 (5 rows): the pusher sits at q_0 with angle 0, and q_0 is the action's start — the α rule
  :func:`rtg.sim.pusher_start` at p_0 for a discrete push, the given (x, y) for a continuous one;
  with hinges, 2 more rows per hinge: its anchors coincide at p_0 (the predecessor is a closed chain);
- stage k = 1..h (n_v rows): ``Λ_k = ∇Ψ(p_k; p_{k-1}, c_k) = 0`` with the control ``c_k`` of the
  forward tracking law (:func:`rtg.sim.push.tracking_control`, target ``q + (k/h)·displacement``),
  and ``q_k − q_{k-1} = 0``;
- the objects of p_h are the given end state: those entries are pinned, not variables, except the
  position of each hinge's second body, which may move by the hinge's elastic stretch.

Why the hinge rows. The forward step closes an open hinge almost completely (its stretch shrinks by
about damping/(dt · stiffness) ≈ 2e-6 a sub-step), turning the opening into a rigid motion of the
links. So without them p_0 is fixed only up to 2 directions per hinge, and the solve settles in
any point of that family: measured on ArtManip goal states, converged predecessors had hinges
open by 0.6–1.2, chains torn apart that the first sub-step snaps shut. Their replays are true
transitions, but from states no episode visits, and a torn chain has no predecessor in turn (the
beams ended at depth 2). Closing the hinges at p_0 picks the closed chain out of the family; the 2
freed end coordinates per hinge keep the system square and absorb the stretch the push leaves
(~1e-10 in forward replays).

Quasi-static only (the mode the paper generates with): Λ_k then couples p_k and p_{k-1} alone.

Two backends evaluate the sub-step rows: ``"torch"`` (the reference: the simulator's own residual,
cross Jacobians by reverse-mode autodiff) and ``"compiled"`` (:mod:`rtg.reverse.compiled`: the
compiled forward push's kernels; measured 3–4× faster per evaluation of 48 candidates); ``"auto"``
picks ``"compiled"`` where the compiled forward push applies, so the constraints are then exactly
the equations forward replay solves.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from rtg.reverse.compiled import compiled_model, stage_residuals, trajectory_overlaps
from rtg.sim import Simulator, pusher_start
from rtg.sim.push import PUSH_BACKENDS, compiled_applies, tracking_control
from rtg.sim.placement import overlapping_pairs
from rtg.sim.terms.kinematics import world_offset

__all__ = ["PushTrajectory", "StageJacobians"]

START_ROWS = 5  # stage-0 constraints: pusher (x, y, θ) at (q, 0), and q at the action's start


class StageJacobians(NamedTuple):
    """Constraints and their Jacobians, by stage (``(B, h+1, n_v)`` rows, unused rows zero)."""

    value: torch.Tensor  # (B, h+1, n_v) constraint values
    own: torch.Tensor  # (B, h+1, n_v, n_v) ∂E_k/∂v_k
    previous: torch.Tensor  # (B, h, n_v, n_v) ∂E_k/∂v_{k-1}, k = 1..h


class PushTrajectory:
    """The constraint function of a batch of pushes that must end at given object poses.

    Args:
        sim: the env's simulator (quasi-static).
        end_state: ``(B, N, 6)`` states the pushes must produce.
        displacement: ``(B, 2)`` pusher displacement of each push.
        substeps: h.
        body: ``(B,)`` pushed body of a discrete action (its start follows the α rule), or None.
        start: ``(B, 2)`` fixed pusher start of a continuous action, or None.
        backend: ``"auto"``, ``"torch"`` or ``"compiled"`` (see the module notes).
        precondition: express each sub-step's rows as the forward Newton step ``(∇²Ψ)⁻¹ Λ_k``
            instead of the force ``Λ_k`` (a left preconditioner by stage; same solutions). None:
            where the scene has hinges, whose stiff penalty spreads the force rows over ~5e5.
    """

    def __init__(self, sim: Simulator, end_state: torch.Tensor, displacement: torch.Tensor, substeps: int,
                 body: torch.Tensor | None = None, start: torch.Tensor | None = None, backend: str = "auto",
                 precondition: bool | None = None):
        if sim.mode != "quasi_static":
            raise ValueError("the reverse push trajectory needs a quasi_static simulator (paper App. E)")
        if (body is None) == (start is None):
            raise ValueError("give exactly one of body (discrete push) or start (continuous push)")
        if backend not in PUSH_BACKENDS:
            raise ValueError(f"backend must be one of {PUSH_BACKENDS}, got {backend!r}")
        if backend == "compiled" and not compiled_applies(sim):
            raise ValueError("backend 'compiled' needs what the compiled forward push needs (quasi_static, "
                             "float64, CPU, 'ipc' barrier, exact Hessian)")
        self.compiled = compiled_model(sim) if backend != "torch" and compiled_applies(sim) else None
        self.sim, self.h = sim, int(substeps)
        self.precondition = bool(sim.scene.joint_bodies.numel()) if precondition is None else bool(precondition)
        self.bodies = sim.num_bodies
        self.nv = 3 * self.bodies + 2
        self.end = end_state[..., :3].to(sim.dtype)
        self.displacement = displacement.to(sim.dtype)
        self.direction = self.displacement / self.displacement.norm(dim=-1, keepdim=True)
        self.body, self.start = body, None if start is None else start.to(sim.dtype)
        scene = sim.scene
        self.joints, self.anchors = scene.joint_bodies, scene.joint_anchors.to(sim.dtype)  # (J, 2), (J, 2, 2)
        pinned = torch.zeros(self.h + 1, self.nv, dtype=torch.bool)
        pinned[self.h, 3:3 * self.bodies] = True  # the objects' end poses are given ...
        for b in self.joints[:, 1].tolist():  # ... up to the hinges' stretch
            pinned[self.h, 3 * b:3 * b + 2] = False
        self.pinned = pinned
        rows = torch.ones(self.h + 1, self.nv, dtype=torch.bool)
        rows[0, START_ROWS + 2 * self.joints.shape[0]:] = False
        self.rows = rows  # which constraint slots are real

    # ------------------------------------------------------------------ layout
    def poses(self, v: torch.Tensor) -> torch.Tensor:
        """``(B, h+1, N, 3)`` poses of stage variables ``v (B, h+1, n_v)``."""
        return v[..., :3 * self.bodies].unflatten(-1, (self.bodies, 3))

    def pack(self, poses: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """Stage variables from poses ``(B, h+1, N, 3)`` and a start ``(B, 2)`` copied to every stage."""
        return torch.cat([poses.flatten(-2), q[:, None].expand(-1, self.h + 1, 2)], -1)

    def action_start(self, p0: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """``(b, 2)`` where the actions ``idx`` start the pusher, given the poses ``p0 (b, N, 3)``."""
        if self.start is not None:
            return self.start[idx]
        state = torch.cat([p0, torch.zeros_like(p0)], -1)
        return pusher_start(self.sim, state, self.body[idx], self.direction[idx])

    def valid(self, v: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """``(b,)`` whether every stage of ``v`` is collision-free (exact separating-axis test)."""
        p = self.poses(v)
        finite = torch.isfinite(v).all(-1).all(-1)
        if self.compiled is not None:
            hit = torch.from_numpy(trajectory_overlaps(self.compiled[0], p.detach().numpy()))
            return ~hit & finite
        state = torch.cat([p, torch.zeros_like(p)], -1).flatten(0, 1)
        hit = overlapping_pairs(self.sim, state).any(-1).reshape(v.shape[0], -1).any(-1)
        return ~hit & finite

    # ------------------------------------------------------------------ constraints
    def constraints(self, v: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """``(b, h+1, n_v)`` constraint values of problems ``idx`` (zeros in unused slots)."""
        return self._evaluate(v, idx, jacobians=False).value

    def jacobians(self, v: torch.Tensor, idx: torch.Tensor) -> StageJacobians:
        """Constraint values and their stage Jacobians at ``v`` for problems ``idx``."""
        return self._evaluate(v, idx, jacobians=True)

    def _evaluate(self, v: torch.Tensor, idx: torch.Tensor, jacobians: bool) -> StageJacobians:
        B, h, N, nv = v.shape[0], self.h, self.bodies, self.nv
        p, q = self.poses(v), v[..., 3 * N:]
        value = v.new_zeros(B, h + 1, nv)
        own = v.new_zeros(B, h + 1, nv, nv) if jacobians else None
        prev = v.new_zeros(B, h, nv, nv) if jacobians else None

        # stage 0: pusher at (q0, 0) and q0 at the action's start
        start, d_start = self._start_and_jacobian(p[:, 0], idx, jacobians)
        value[:, 0, :2] = p[:, 0, 0, :2] - q[:, 0]
        value[:, 0, 2] = p[:, 0, 0, 2]
        value[:, 0, 3:5] = q[:, 0] - start
        if jacobians:
            eye2 = torch.eye(2, dtype=v.dtype)
            own[:, 0, :3, :3] = torch.eye(3, dtype=v.dtype)
            own[:, 0, :2, 3 * N:] = -eye2
            own[:, 0, 3:5, 3 * N:] = eye2
            own[:, 0, 3:5, :3 * N] = -d_start
        if self.joints.numel():  # the hinges are closed at p_0
            J = self.joints.shape[0]
            a, b = self.joints.unbind(-1)
            r, d_r, _ = world_offset(p[:, 0, a], self.anchors[:, 0], p[:, 0, b], self.anchors[:, 1])
            value[:, 0, START_ROWS:START_ROWS + 2 * J] = r.flatten(1)
            if jacobians:
                rows = START_ROWS + torch.arange(2 * J).reshape(J, 2, 1)
                cols_a, cols_b = (3 * a[:, None, None] + torch.arange(3)), (3 * b[:, None, None] + torch.arange(3))
                own[:, 0, rows, cols_a] = d_r[..., :3]
                own[:, 0, rows, cols_b] = d_r[..., 3:]

        # stages 1..h: the forward step's optimality conditions and the copied start
        lam, d_next, d_cur, d_q = self._stage_rows(p, q, idx, jacobians or self.precondition)
        if self.precondition:  # rows in length units: the forward Newton step (∇²Ψ)⁻¹ Λ_k of each sub-step
            n = 3 * N
            hessian = d_next.reshape(B, h, n, n)
            rhs = [lam.reshape(B, h, n, 1)]
            if jacobians:
                rhs += [d_cur.reshape(B, h, n, n), d_q.reshape(B, h, n, 2)]
            solved, info = torch.linalg.solve_ex(hessian, torch.cat(rhs, -1))
            solved = solved.masked_fill((info != 0)[..., None, None], torch.nan)  # a singular stage: not a solution
            lam = solved[..., 0]
            if jacobians:
                d_next = torch.eye(n, dtype=v.dtype).expand(B, h, n, n)
                d_cur, d_q = solved[..., 1:1 + n], solved[..., 1 + n:]
        if jacobians:
            own[:, 1:, :3 * N, :3 * N] = d_next.reshape(B, h, 3 * N, 3 * N)
            prev[:, :, :3 * N, :3 * N] = d_cur.reshape(B, h, 3 * N, 3 * N)
            prev[:, :, :3 * N, 3 * N:] = d_q.reshape(B, h, 3 * N, 2)
            eye2 = torch.eye(2, dtype=v.dtype)
            own[:, 1:, 3 * N:, 3 * N:] = eye2
            prev[:, :, 3 * N:, 3 * N:] = -eye2
        value[:, 1:, :3 * N] = lam.reshape(B, h, 3 * N)
        value[:, 1:, 3 * N:] = q[:, 1:] - q[:, :-1]
        if jacobians:  # pinned entries are not variables
            own = own.masked_fill(self.pinned[None, :, None, :], 0.0)
            prev = prev.masked_fill(self.pinned[None, :-1, None, :], 0.0)
        return StageJacobians(value, own, prev)

    def push_sensitivity(self, v: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """``(b, 3N, 3(N-1))`` ∂p_h/∂p_0 of the forward push along trajectory ``v``, for the objects'
        start poses, with the pusher placed by the action's start rule as they move.

        Each sub-step's conditions Λ_k(p_k; p_{k-1}, q) = 0 define p_k implicitly, so
        dp_k = −(∂Λ_k/∂p_k)⁻¹ (∂Λ_k/∂p_{k-1} dp_{k-1} + ∂Λ_k/∂q dq), chained from dp_0 (the objects'
        identity, and the pusher at q). Exact where ``v`` satisfies the conditions (a simulated push).
        """
        B, h, N = v.shape[0], self.h, self.bodies
        p, q = self.poses(v), v[..., 3 * N:]
        _, d_start = self._start_and_jacobian(p[:, 0], idx, True)
        d_q = d_start[:, :, 3:]  # (b, 2, 3(N-1)): the start moves with the objects, not with the pusher
        _, d_next, d_cur, d_ctrl = self._stage_rows(p, q, idx, True)
        n = 3 * N
        d_next, d_cur, d_ctrl = d_next.reshape(B, h, n, n), d_cur.reshape(B, h, n, n), d_ctrl.reshape(B, h, n, 2)
        dp = v.new_zeros(B, n, n - 3)
        dp[:, 3:] = torch.eye(n - 3, dtype=v.dtype)
        dp[:, :2] = d_q
        for k in range(h):
            dp = -torch.linalg.solve(d_next[:, k], d_cur[:, k] @ dp + d_ctrl[:, k] @ d_q)
        return dp

    def _stage_rows(self, p: torch.Tensor, q: torch.Tensor, idx: torch.Tensor, jacobians: bool):
        """Λ_k of sub-steps 1..h and (with ``jacobians``) ∂Λ_k/∂p_k, ∂Λ_k/∂p_{k-1}, ∂Λ_k/∂q."""
        if self.compiled is not None:
            out = stage_residuals(*self.compiled, p.detach().numpy(), q.detach().numpy(),
                                  self.displacement[idx].numpy(), jacobians)
            return tuple(None if a is None else torch.from_numpy(a) for a in out)
        B, h, N = p.shape[0], self.h, self.bodies
        p_next, p_cur = p[:, 1:].reshape(B * h, N, 3), p[:, :-1].reshape(B * h, N, 3)
        q_cur = q[:, :-1].reshape(B * h, 2)
        frac = (torch.arange(1, h + 1, dtype=p.dtype) / h).repeat(B)[:, None]
        disp = self.displacement[idx].repeat_interleave(h, 0)
        if jacobians:
            return self._residual_jacobians(p_next, p_cur, q_cur, frac, disp)
        return self._residual(p_next, p_cur, q_cur, frac, disp), None, None, None

    def _control(self, p_cur, q_cur, frac, disp):
        target = torch.cat([q_cur + frac * disp, torch.zeros_like(q_cur[:, :1])], -1)
        state = torch.cat([p_cur, torch.zeros_like(p_cur)], -1)
        return tracking_control(self.sim, state, target)

    def _residual(self, p_next, p_cur, q_cur, frac, disp):
        control = self._control(p_cur, q_cur, frac, disp)
        return self.sim.residual(p_next, p_cur, p_cur, control)

    def _residual_jacobians(self, p_next, p_cur, q_cur, frac, disp):
        """Λ, its exact Hessian in p_next (closed form), and ∂Λ/∂(p_cur, q) by reverse-mode autodiff,
        from one evaluation of the residual."""
        pc, qc = p_cur.detach().clone().requires_grad_(True), q_cur.detach().clone().requires_grad_(True)
        with torch.enable_grad():
            control = self._control(pc, qc, frac, disp)
            lam, d_next = self.sim.residual(p_next.detach(), pc, pc, control, hessian="exact")
            n = lam.shape[-1]
            eye = torch.eye(n, dtype=lam.dtype)[:, None, :].expand(n, *lam.shape)
            g_p, g_q = torch.autograd.grad(lam, (pc, qc), grad_outputs=eye, is_grads_batched=True)
        rows = lam.shape[0]
        return (lam.detach(), d_next.detach(), g_p.reshape(n, rows, n).transpose(0, 1),
                g_q.reshape(n, rows, 2).transpose(0, 1))

    def _start_and_jacobian(self, p0: torch.Tensor, idx: torch.Tensor, jacobians: bool):
        if not jacobians or self.start is not None:
            return self.action_start(p0, idx), p0.new_zeros(p0.shape[0], 2, 3 * self.bodies)
        state = torch.cat([p0, torch.zeros_like(p0)], -1)
        return pusher_start(self.sim, state, self.body[idx], self.direction[idx], jacobian=True)
