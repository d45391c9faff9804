"""The Reverse Rigid-Body Simulator: predecessors of states under push actions (paper §4.1–4.2).

For each (state s_{t+1}, action a) it finds a trajectory p_0 … p_h that satisfies, sub-step by
sub-step, the optimality conditions the forward simulator solves (:mod:`rtg.reverse.trajectory`),
by batched SQP (:mod:`rtg.reverse.sqp`), and then replays the action forward from the optimised
predecessor through the env's own dynamics: the returned transition (``prev_state`` →
``replayed_state``) is a true transition of the environment whatever the optimiser did, and
``gap`` says how far the replay landed from the requested state.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from rtg.envs.dynamics import decode_discrete
from rtg.envs.push_env import PushEnv
from rtg.reverse.sqp import STATUS as SQP_STATUS
from rtg.reverse.sqp import SQPOptions, StagedProblem, solve_sqp
from rtg.reverse.trajectory import PushTrajectory
from rtg.sim import drive_pusher
from rtg.sim.scenes import PARKED, overlapping_pairs

__all__ = ["STATUS", "ReverseSimulator"]

# the solver's statuses, plus "saddle": the constraints hold, but some sub-step sits at a saddle of the
# incremental potential, which the forward minimisation slides off (the replay then lands elsewhere)
STATUS = (*SQP_STATUS, "saddle")


class ReverseSimulator:
    """Reverse pushes of an env's task (quasi-static), batched over any number of candidates.

    Args:
        env: the :class:`~rtg.envs.PushEnv` whose push dynamics are reversed and replayed.
        options: :class:`~rtg.reverse.sqp.SQPOptions` (iteration cap, tolerances, KKT method).
        objective_weight: weight of the paper's Eq. 6 term ``Σ_i x_0^i · d`` (bodies moved back
            along the push); with as many constraints as unknowns it only breaks ties in the merit.
        backend: how the constraints are evaluated: ``"auto"``, ``"torch"`` (the differentiable
            reference) or ``"compiled"`` (the forward push's numba kernels; see
            :mod:`rtg.reverse.trajectory`).
        settle: shooting rounds that refine the straight-push initial guess by simulating the push
            forward with only the pushed bodies (see ``_settled``); 0 keeps the straight guess.

    Example:
        >>> import torch, rtg
        >>> from rtg.reverse import ReverseSimulator
        >>> env = rtg.make_env("gathering", seed=0)
        >>> rs = ReverseSimulator(env)
        >>> out = rs.reverse(env.reset()["state"], torch.tensor([0]))
        >>> sorted(k for k in out.keys() if k != "controls")[:4]
        ['constraint_violation', 'converged', 'gap', 'iterations']
    """

    def __init__(self, env: PushEnv, options: SQPOptions | None = None, objective_weight: float = 1e-3,
                 backend: str = "auto", settle: int = 6):
        if not isinstance(env, PushEnv):
            raise TypeError(f"env must be an rtg PushEnv, got {type(env).__name__}")
        if env.sim.mode != "quasi_static":
            raise ValueError("ReverseSimulator needs an env whose simulator is quasi_static")
        self.env, self.sim = env, env.sim
        self.options = options or SQPOptions()
        self.objective_weight = float(objective_weight)
        self.substeps = env.dynamics.substeps
        if not isinstance(settle, int) or settle < 0:
            raise ValueError(f"settle must be an integer >= 0, got {settle!r}")
        self.backend, self.settle = backend, int(settle)

    def reverse(self, state: torch.Tensor, action: torch.Tensor, diagnostics: bool = False) -> TensorDict:
        """Predecessors of ``state (..., N, 6)`` under ``action`` (``(...)`` discrete or ``(..., 4)`` continuous).

        Returns a TensorDict with the leading shape: ``prev_state``, ``replayed_state``,
        ``push_valid`` (whether the action's pusher start was collision-free at ``prev_state``), ``gap``
        (mean object-centre distance between replay and ``state``), ``converged``, ``status``
        (index into :data:`STATUS`), ``iterations``, ``constraint_violation`` (‖E‖∞) and
        ``controls`` (the tracking controls of the optimised trajectory, ``(h, 3)``); with
        ``diagnostics`` also ``trajectory`` ``(h+1, N, 3)`` and ``violation_history``.
        """
        state = torch.as_tensor(state).to(torch.float64)
        n = self.sim.num_bodies
        if state.shape[-2:] != (n, 6):
            raise ValueError(f"state must have shape (..., {n}, 6), got {tuple(state.shape)}")
        lead = state.shape[:-2]
        flat = state.reshape(-1, n, 6)
        discrete = self.env.action_mode == "discrete"
        if discrete:
            action = torch.as_tensor(action).expand(lead).reshape(-1)
            body, angle = decode_discrete(action, n - 1)
            direction = torch.stack([torch.cos(angle), torch.sin(angle)], -1)
            disp = self.env.push_stride * direction
            problem = PushTrajectory(self.sim, flat, disp, self.substeps, body=body, backend=self.backend)
        else:
            action = torch.as_tensor(action, dtype=torch.float64).expand(*lead, 4).reshape(-1, 4)
            body, disp = None, action[:, 2:]
            problem = PushTrajectory(self.sim, flat, disp, self.substeps, start=action[:, :2],
                                     backend=self.backend)
        v0, plausible = self._initial_guess(problem, flat, body)
        gradient = self.objective_gradient(problem)
        staged = StagedProblem(problem.jacobians, problem.constraints, problem.valid, gradient,
                               problem.pinned, problem.rows)
        result = solve_sqp(staged, v0, self.options, active=plausible)
        status = result.status.clone()
        rows = (status == STATUS.index("converged")).nonzero().squeeze(-1)
        if rows.numel():
            status[rows[self._at_saddle(problem, result.v[rows], rows)]] = STATUS.index("saddle")
        converged = status == STATUS.index("converged")
        p = problem.poses(result.v)
        prev = torch.zeros_like(flat)
        prev[:, :, :3] = p[:, 0]
        prev[:, 0, :3] = torch.tensor([*PARKED, 0.0], dtype=prev.dtype)
        replayed, push_valid = self._replay(prev, action, discrete)
        gap = (replayed[:, 1:, :2] - flat[:, 1:, :2]).norm(dim=-1).mean(-1)
        out = {
            "prev_state": prev, "replayed_state": replayed, "push_valid": push_valid, "gap": gap,
            "converged": converged,
            "status": status, "iterations": result.iterations, "constraint_violation": result.violation,
            "controls": self._controls(problem, result.v),
        }
        if diagnostics:
            out["trajectory"] = p
            hist = torch.stack(result.history, -1) if result.history else result.violation[:, None]
            out["violation_history"] = hist
        return TensorDict(out, batch_size=[flat.shape[0]]).reshape(*lead) if lead else TensorDict(
            {k: v[0] for k, v in out.items()}, batch_size=[])

    @staticmethod
    def _at_saddle(problem: PushTrajectory, v: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """``(b,)`` whether some sub-step of each (converged) trajectory is a saddle of Ψ.

        Λ_k = ∇Ψ(p_k) = 0 holds there, but ∂Λ_k/∂p_k = ∇²Ψ has a negative eigenvalue, so the forward
        push, which minimises Ψ, does not stay on the trajectory: typically a flat face pushed
        head-on, whose straight path is an unstable equilibrium that the replay turns away from.
        The last sub-step is left out (its object poses are given, not variables).
        """
        n = 3 * problem.bodies
        hessian = problem.jacobians(v, idx).own[:, 1:-1, :n, :n]
        return torch.linalg.eigvalsh(0.5 * (hessian + hessian.transpose(-1, -2))).amin((-1, -2)) < 0

    def objective_gradient(self, problem: PushTrajectory) -> torch.Tensor:
        """``g`` of the linear objective ``gᵀv`` (paper Eq. 6): the objects' start poses, weighted along
        the push direction, so the merit prefers bodies that came from further back along the push."""
        B, n = problem.direction.shape[0], problem.bodies
        gradient = torch.zeros(B, problem.h + 1, problem.nv, dtype=problem.end.dtype)
        gradient[:, 0, 3:3 * n] = self.objective_weight * torch.cat(
            [problem.direction, torch.zeros_like(problem.direction[:, :1])], -1).repeat(1, n - 1)
        return gradient

    def _replay(self, prev, action, discrete):
        """The env's own push from ``prev``: decoded exactly as ``PushEnv._step`` decodes it."""
        dyn = self.env.dynamics
        if discrete:
            return dyn.discrete(prev, *decode_discrete(action, self.sim.num_bodies - 1))
        return dyn.continuous(prev, action[:, :2], action[:, 2:])

    def _controls(self, problem: PushTrajectory, v: torch.Tensor) -> torch.Tensor:
        B, h, N = v.shape[0], problem.h, problem.bodies
        p, q = problem.poses(v), v[..., 3 * N:]
        frac = (torch.arange(1, h + 1, dtype=v.dtype) / h).repeat(B)[:, None]
        return problem._control(p[:, :-1].reshape(B * h, N, 3), q[:, :-1].reshape(B * h, 2), frac,
                                problem.displacement.repeat_interleave(h, 0)).reshape(B, h, 3)

    def _initial_guess(self, problem: PushTrajectory, end: torch.Tensor, body: torch.Tensor | None):
        """A collision-free straight push ending at ``end``, and whether one was found.

        The pushed body (and every body its swept path runs into, transitively) slides back along
        the push by the pusher travel, keeping a gap of d̂/2 to the pusher so that the contact
        is active in the first linearisation; the other bodies stay put. A candidate whose guess
        overlaps anyway — the pushed object would have had to come from inside a neighbour — is
        reported infeasible without iterating.
        """
        B, h, n = end.shape[0], problem.h, problem.bodies
        d = problem.direction
        travel = problem.displacement.norm(dim=-1)
        d_hat = self.sim.params.contact_distance
        frac = torch.arange(h + 1, dtype=end.dtype) / h  # (h+1,)
        back = travel[:, None] * (1 - frac[None]) - d_hat / 2 * (frac[None] == 0)  # pusher gap d̂ then d̂/2
        pushed = torch.zeros(B, n, dtype=torch.bool)
        if body is not None:
            pushed[torch.arange(B), body] = True
        else:  # continuous: the bodies the pusher touches where its path ends
            probe = end.clone()
            probe[:, 0, :2] = problem.start + problem.displacement + 2 * d_hat * d
            probe[:, 0, 2:] = 0.0
            i, j = self.sim.scene.collision_pairs.unbind(-1)
            touching = overlapping_pairs(self.sim, probe) & (i == 0)
            pushed[:, j[(i == 0)]] = touching[:, i == 0]
        for _ in range(n):
            pushed = self._with_chains(pushed)
            poses = end[:, None, :, :3].expand(B, h + 1, n, 3).clone()
            shift = -(back[:, :, None, None] * d[:, None, None, :]) * pushed[:, None, :, None]
            poses[..., :2] += shift
            hits = self._hit_bodies(poses, pushed)
            if not (hits & ~pushed).any():
                break
            pushed |= hits
        q = problem.action_start(poses[:, 0], torch.arange(B))
        path = q[:, None] + frac[None, :, None] * problem.displacement[:, None]
        poses[:, :, 0, :2], poses[:, :, 0, 2] = path, 0.0
        v = problem.pack(poses, q)
        plausible = problem.valid(v, torch.arange(B))
        if self.settle:
            settled, better = self._settled(problem, end, poses, pushed)
            v[better] = settled[better]
            plausible |= better
        return v, plausible

    def _settled(self, problem: PushTrajectory, end: torch.Tensor, poses: torch.Tensor, pushed: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """The straight-push guess made dynamically consistent, by shooting: the push is simulated
        forward with only the pushed bodies present (the others parked far away), and each pushed
        body's simulated path, with the pusher's, is translated and turned so that it ends at its
        given pose. Every sub-step then satisfies the forward conditions up to the turn and the
        bodies left out. Further rounds (``settle``) shoot again from a corrected start: translated
        by the position miss (exact for a push in free space) and turned by a secant step on the
        angle miss (the push turns the body, so the start angle is a root of a 1-D equation).

        Returns the stage variables of the round with the smallest miss, and whether some round gave
        a collision-free guess.
        """
        B, n = end.shape[0], problem.bodies
        pushed = self._with_chains(pushed)
        far = torch.tensor(PARKED, dtype=end.dtype) + 10.0 * torch.arange(1, n + 1, dtype=end.dtype)[:, None]
        lead = torch.where(pushed.any(-1), pushed.float().argmax(-1), torch.zeros(B, dtype=torch.long))
        start = poses[:, 0].clone()
        best_v = end.new_zeros(B, problem.h + 1, problem.nv)
        best_miss = torch.full((B,), torch.inf, dtype=end.dtype)
        last_angle, last_miss = start[..., 2].clone(), torch.full_like(start[..., 2], torch.nan)
        rows = torch.arange(B)
        for _ in range(self.settle):
            q = problem.action_start(start[rows], rows)
            alone = torch.zeros_like(end[rows])
            alone[:, :, :3] = start[rows]
            alone[:, :, :2] = torch.where(pushed[rows, :, None], alone[:, :, :2], far)
            alone[:, 0, :2], alone[:, 0, 2] = q, 0.0
            clear = ~overlapping_pairs(self.sim, alone).any(-1)
            rows, q, alone = rows[clear], q[clear], alone[clear]
            if rows.numel() == 0:
                break
            traj = drive_pusher(self.sim, alone, q, problem.displacement[rows], problem.h).trajectory
            offset = end[rows, :, :3] - traj[:, -1]  # traj: (b, h+1, n, 3)
            offset[..., 2] = torch.atan2(torch.sin(offset[..., 2]), torch.cos(offset[..., 2]))
            mine = pushed[rows]
            lead_shift = offset[torch.arange(rows.numel()), lead[rows], :2]  # the pusher follows the first pushed body
            settled = torch.where(mine[:, None, :, None], traj + offset[:, None], end[rows, None, :, :3].expand_as(traj))
            settled[:, :, 0] = traj[:, :, 0]
            settled[:, :, 0, :2] += lead_shift[:, None]
            v = problem.pack(settled, q + lead_shift)
            miss = (offset.abs() * mine[..., None]).amax((-1, -2))
            better = problem.valid(v, rows) & (miss < best_miss[rows])
            best_v[rows[better]], best_miss[rows[better]] = v[better], miss[better]
            going = miss > 1e-10  # a shot that lands is done
            # the next start: translated by the position miss, turned by a secant step on the angle miss
            angle, g = start[rows, :, 2], -offset[..., 2]
            slope = (g - last_miss[rows]) / (angle - last_angle[rows])
            step = torch.where(torch.isfinite(slope) & (slope.abs() > 1e-3), -g / slope, -g)
            step = step.clamp(-0.5, 0.5)  # at most ~30° a round: the secant is only trusted locally
            last_angle[rows], last_miss[rows] = angle, g
            new = start[rows].clone()
            new[..., :2] += offset[..., :2]
            new[..., 2] += step
            start[rows] = torch.where(mine[..., None], new, start[rows])
            rows = rows[going]
        return best_v, torch.isfinite(best_miss)

    def _with_chains(self, pushed: torch.Tensor) -> torch.Tensor:
        """``pushed (B, N)`` grown by every body hinged to a pushed one, transitively: a chain moves
        as a whole (moving one link alone would open its hinges by the push stride)."""
        joints = self.sim.scene.joint_bodies
        pushed = pushed.clone()
        for _ in range(joints.shape[0]):
            linked = pushed[:, joints[:, 0]] | pushed[:, joints[:, 1]]
            pushed[:, joints[:, 0]] |= linked
            pushed[:, joints[:, 1]] |= linked
        return pushed

    def _hit_bodies(self, poses: torch.Tensor, pushed: torch.Tensor) -> torch.Tensor:
        """``(B, N)`` bodies overlapping a pushed body at some stage (and ahead of it)."""
        B, S, n, _ = poses.shape
        state = torch.cat([poses, torch.zeros_like(poses)], -1).flatten(0, 1)
        hit_pairs = overlapping_pairs(self.sim, state).reshape(B, S, -1).any(1)  # (B, P)
        i, j = self.sim.scene.collision_pairs.unbind(-1)
        hits = torch.zeros(B, n, dtype=torch.bool)
        objects = (i > 0) & (j > 0)
        ii, jj = i[objects], j[objects]
        hp = hit_pairs[:, objects]
        for col, (a, b) in enumerate(zip(ii.tolist(), jj.tolist())):
            hits[:, b] |= hp[:, col] & pushed[:, a]
            hits[:, a] |= hp[:, col] & pushed[:, b]
        return hits
