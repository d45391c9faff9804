"""The Reverse Rigid-Body Simulator: predecessors of states under push actions (paper §4.1–4.2).

For each (state s_{t+1}, action a) it finds a trajectory p_0 … p_h that satisfies, sub-step by
sub-step, the optimality conditions the forward simulator solves (:mod:`rtg.reverse.trajectory`),
by batched SQP (:mod:`rtg.reverse.sqp`), and then replays the action forward from the optimised
predecessor through the push's own dynamics (:class:`~rtg.reverse.PushModel`, an env's by
:meth:`~rtg.reverse.PushModel.from_env`): the returned transition (``prev_state`` →
``replayed_state``) is a true transition of the environment whatever the optimiser did, and
``gap`` says how far the replay landed from the requested state.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict

from rtg.envs.dynamics import decode_discrete
from rtg.envs.push_env import PushEnv
from rtg.reverse.guesses import ChainShot, ChainShotOptions, InitialGuess, Priority, StraightPush
from rtg.reverse.push_model import PushModel
from rtg.reverse.sqp import SQP_STATUS, SQPOptions, StagedProblem, solve_sqp
from rtg.reverse.trajectory import PushTrajectory
from rtg.sim import pusher_start
from rtg.sim.placement import PARKED

__all__ = ["STATUS", "ReverseSimulator", "replay_gap"]

# replay(prev (b, N, 6), rows (b,)) -> {"prev_state", "replayed_state", "push_valid", ...}: the forward
# replay of candidates `rows` of a reverse call from predecessors `prev`
Replay = Callable[[torch.Tensor, torch.Tensor], dict]

# the solver's statuses, plus "saddle": the constraints hold, but some sub-step sits at a saddle of the
# incremental potential, which the forward minimisation slides off (the replay then lands elsewhere);
# and "shot_missed": the shot that starts a hinged scene's SQP missed the state by more than the
# SQP's basin, so the SQP was not run (the predecessor is the shot's start, a true push that lands
# as close as its replay gap says)
STATUS = (*SQP_STATUS, "saddle", "shot_missed")


def replay_gap(replayed: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The replay gap: the mean distance between the object centres (body 0, the pusher, left out) of
    ``replayed`` and ``target`` states ``(..., N + 1, 6)``, broadcast over the leading dimensions.

    Example:
        >>> import torch
        >>> a = torch.zeros(1, 3, 6); b = a.clone(); b[0, 1, 0] = 0.3
        >>> replay_gap(a, b)
        tensor([0.1500])
    """
    return (replayed[..., 1:, :2] - target[..., 1:, :2]).norm(dim=-1).mean(-1)


class ReverseSimulator:
    """Reverse pushes of a scene (quasi-static), batched over any number of candidates.

    Args:
        env: the push to reverse and replay: a :class:`~rtg.reverse.PushModel` (the physics alone),
            or an rtg :class:`~rtg.envs.PushEnv`, whose :meth:`PushModel.from_env` is taken.
        options: :class:`~rtg.reverse.sqp.SQPOptions` (iteration cap, tolerances, KKT method).
        objective_weight: weight of the paper's Eq. 6 term ``Σ_i x_0^i · d`` (bodies moved back
            along the push); with as many constraints as unknowns it only breaks ties in the merit.
            None: 1e-3, and 0 where the scene has hinges: there the damped step's bias
            ``E ≈ −ρA⁻ᵀg`` stalls the solve (measured on 16 ArtManip pushes restarted from their
            true trajectory perturbed by 1e-4: 15 converge without the term, none with it).
        backend: how the constraints are evaluated: ``"auto"``, ``"torch"`` (the differentiable
            reference) or ``"compiled"`` (the forward push's numba kernels; see
            :mod:`rtg.reverse.trajectory`).
        settle: rounds of shooting that refine the straight-push guess in scenes without hinges
            (:class:`~rtg.reverse.guesses.StraightPush`; 0 keeps the straight push).
        chain: how scenes with hinges shoot the guess in hinge coordinates
            (:class:`~rtg.reverse.guesses.ChainShotOptions`; default: its defaults).
        guess: an :class:`~rtg.reverse.guesses.InitialGuess` to use instead of the two above.

    Example:
        >>> import torch, rtg
        >>> from rtg.reverse import ReverseSimulator
        >>> env = rtg.make_env("gathering", seed=0)
        >>> rs = ReverseSimulator(env)
        >>> out = rs.reverse(env.reset()["state"], torch.tensor([0]))
        >>> sorted(k for k in out.keys() if k != "controls")[:4]
        ['constraint_violation', 'converged', 'gap', 'iterations']
    """

    def __init__(self, env: PushModel | PushEnv, options: SQPOptions | None = None,
                 objective_weight: float | None = None, backend: str = "auto", settle: int = 6,
                 chain: ChainShotOptions | None = None, guess: InitialGuess | None = None):
        if not isinstance(env, PushModel | PushEnv):
            raise TypeError(f"env must be a PushModel or an rtg PushEnv, got {type(env).__name__}")
        self.push = env if isinstance(env, PushModel) else PushModel.from_env(env)
        self.sim, self.substeps = self.push.sim, self.push.substeps
        self.options = options or SQPOptions()
        hinged = bool(self.sim.scene.joint_bodies.numel())
        if objective_weight is None:
            objective_weight = 0.0 if hinged else 1e-3
        self.objective_weight = float(objective_weight)
        self.backend = backend
        chain = chain or ChainShotOptions()
        if guess is None:
            guess = ChainShot(self.sim, chain) if hinged and chain.iterations else StraightPush(self.sim, settle)
        self.guess = guess

    def reverse(self, state: torch.Tensor, action: torch.Tensor, diagnostics: bool = False,
                priority: Priority | None = None) -> TensorDict:
        """Predecessors of ``state (..., N, 6)`` under ``action`` (``(...)`` discrete or ``(..., 4)`` continuous).

        Returns a TensorDict with the leading shape: ``prev_state``, ``replayed_state``,
        ``push_valid`` (whether the action's pusher start was collision-free at ``prev_state``), ``gap``
        (mean object-centre distance between replay and ``state``), ``converged``, ``status``
        (index into :data:`STATUS`), ``iterations``, ``constraint_violation`` (‖E‖∞) and
        ``controls`` (the tracking controls of the optimised trajectory, ``(h, 3)``); with
        ``diagnostics`` also ``trajectory`` ``(h+1, N, 3)`` and ``violation_history``. Where the SQP
        does not converge, ``prev_state`` is whichever of its last iterate and its initial guess
        replays closer to ``state`` (and ``controls``, ``constraint_violation`` and ``trajectory``
        are those of that one).

        A continuous action fixes the pusher start in the world, and few such steps converge; the
        sampled candidates of the continuous variant go through :meth:`reverse_pushes` instead.

        ``priority`` (hinged scenes; ignored elsewhere): ``priority(start, rows)`` says which chain
        shots, starting at states ``start (b, N, 6)`` for candidates ``rows`` (indices into the
        flattened batch), get the full shot (``ChainShotOptions.give_up``); the others stop by
        ``ChainShotOptions.quick_give_up``. :func:`rtg.search.beam_search` gives the full shot to the
        candidates whose shot starts closer to its target than their node: those are the
        predecessors that move a beam on, and they are also the shots that land late.
        """
        flat, lead = self._flat(state)
        action = torch.as_tensor(action)
        if self.push.action_mode == "discrete":
            _broadcasts("action", action.shape, lead)
            action = action.expand(lead).reshape(-1)
            body, angle = decode_discrete(action, self.sim.num_bodies - 1)
            direction = torch.stack([torch.cos(angle), torch.sin(angle)], -1)
            problem = PushTrajectory(self.sim, flat, self.push.stride * direction, self.substeps, body=body,
                                     backend=self.backend)

            def replay(prev: torch.Tensor, rows: torch.Tensor) -> dict:
                replayed, valid = self.push.dynamics.discrete(prev, body[rows], angle[rows])
                return {"prev_state": prev, "replayed_state": replayed, "push_valid": valid}
        else:
            _broadcasts("action", action.shape, (*lead, 4))
            action = action.to(torch.float64).expand(*lead, 4).reshape(-1, 4)
            if not torch.isfinite(action).all():
                raise ValueError("action must be finite")
            body, problem = None, PushTrajectory(self.sim, flat, action[:, 2:], self.substeps, start=action[:, :2],
                                                 backend=self.backend)

            def replay(prev: torch.Tensor, rows: torch.Tensor) -> dict:
                replayed, valid = self.push.dynamics.continuous(prev, action[rows, :2], action[rows, 2:])
                return {"prev_state": prev, "replayed_state": replayed, "push_valid": valid}
        return self._result(self._solve(problem, flat, body, replay, diagnostics, priority), lead)

    def reverse_pushes(self, state: torch.Tensor, body: torch.Tensor, displacement: torch.Tensor,
                       diagnostics: bool = False, priority: Priority | None = None) -> TensorDict:
        """Predecessors of ``state (..., N, 6)`` under object-relative pushes, for a continuous-action env.

        Body ``body`` is pushed by ``displacement (..., 2)`` from where the α rule puts the pusher
        behind it (:func:`rtg.sim.pusher_start`, as a discrete push does): these are the sampled
        candidate actions with which the reverse step of the continuous variant discretises the
        action space (paper §5.3). The pusher start then follows the predecessor, so the SQP is the
        one of the discrete push, and the output holds, besides what :meth:`reverse` returns,
        ``action``: the continuous action ``(x, y, Δx, Δy)`` (in the env's action dtype) whose
        forward replay gave ``replayed_state``. ``push_valid`` is False where that action lies
        outside the env's action box.

        Args:
            state: ``(..., N, 6)`` states to find predecessors of.
            body: ``(...)`` pushed bodies, integers in ``1..N-1`` (body 0 is the pusher).
            displacement: ``(..., 2)`` pusher displacements, nonzero, each coordinate within
                ``±env.push_stride``.
            diagnostics, priority: as in :meth:`reverse`.

        Example:
            >>> import torch, rtg
            >>> from rtg.reverse import ReverseSimulator
            >>> env = rtg.make_env("gathering", seed=0, action_mode="continuous")
            >>> out = ReverseSimulator(env).reverse_pushes(env.reset()["state"], torch.tensor([1]),
            ...                                            torch.tensor([[1.5, 0.0]]))
            >>> out["action"].shape, out["action"].dtype
            (torch.Size([1, 4]), torch.float32)
        """
        if self.push.action_mode != "continuous":
            raise ValueError("reverse_pushes needs a continuous-action env (action_mode='continuous'); "
                             "a discrete env reverses its own actions with reverse()")
        flat, lead = self._flat(state)
        n = self.sim.num_bodies
        body = torch.as_tensor(body)
        displacement = torch.as_tensor(displacement)
        _broadcasts("body", body.shape, lead)
        _broadcasts("displacement", displacement.shape, (*lead, 2))
        if body.dtype.is_floating_point or body.dtype == torch.bool or ((body < 1) | (body >= n)).any():
            raise ValueError(f"body must hold integers in 1..{n - 1}, got {body.unique().tolist()}")
        body = body.expand(lead).reshape(-1)
        displacement = torch.as_tensor(displacement, dtype=torch.float64).expand(*lead, 2).reshape(-1, 2)
        stride = self.push.stride
        if not torch.isfinite(displacement).all() or (displacement.abs() > stride).any() or (
                displacement.norm(dim=-1) == 0).any():
            raise ValueError(f"displacement must be nonzero with coordinates within ±{stride} (the push stride)")
        problem = PushTrajectory(self.sim, flat, displacement, self.substeps, body=body, backend=self.backend)
        low, high = self.push.action_box

        def replay(prev: torch.Tensor, rows: torch.Tensor) -> dict:
            start = pusher_start(self.sim, prev, body[rows], problem.direction[rows])
            action = torch.cat([start, displacement[rows]], -1).to(self.push.action_dtype)
            inside = ((action >= low) & (action <= high)).all(-1)
            stored = action.double()  # the stored action, exactly as env.step reads it
            replayed, valid = self.push.dynamics.continuous(prev, stored[:, :2], stored[:, 2:])
            return {"prev_state": prev, "replayed_state": replayed, "push_valid": valid & inside, "action": action}

        return self._result(self._solve(problem, flat, body, replay, diagnostics, priority), lead)

    def _flat(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Size]:
        state = torch.as_tensor(state).to(torch.float64)
        n = self.sim.num_bodies
        if state.shape[-2:] != (n, 6):
            raise ValueError(f"state must have shape (..., {n}, 6), got {tuple(state.shape)}")
        if state.numel() == 0:
            raise ValueError(f"state holds no states (shape {tuple(state.shape)})")
        if not torch.isfinite(state).all():
            raise ValueError("state must be finite (it holds NaN or inf)")
        return state.reshape(-1, n, 6), state.shape[:-2]

    def _solve(self, problem: PushTrajectory, flat: torch.Tensor, body: torch.Tensor | None, replay: Replay,
               diagnostics: bool, priority: Priority | None = None) -> dict:
        """The SQP from the initial guess, and the forward replay of the predecessor it gives.

        Where the SQP does not converge, its last iterate is no better a start than the initial guess
        (often worse: measured on 8 ArtManip goal states, the shots' own starts replay within the gap
        tolerance for 45 of 384 candidates, the failed SQP iterates for 19), so both are replayed
        and the predecessor is the one whose replay lands closer (a valid push at an admissible
        state first). Returns the outputs of :meth:`reverse`, ``gap`` included.
        """
        v0, plausible, polish = self.guess(problem, flat, body, priority)
        gradient = self.objective_gradient(problem)
        staged = StagedProblem(problem.jacobians, problem.constraints, problem.valid, gradient,
                               problem.pinned, problem.rows)
        result = solve_sqp(staged, v0, self.options, active=polish)
        status = result.status.clone()
        status[plausible & ~polish] = STATUS.index("shot_missed")
        rows = (status == STATUS.index("converged")).nonzero().squeeze(-1)
        if rows.numel():
            status[rows[self._at_saddle(problem, result.v[rows], rows)]] = STATUS.index("saddle")
        v, violation = result.v.clone(), result.violation.clone()
        everyone = torch.arange(flat.shape[0])
        out = replay(self._predecessor(problem, v, flat), everyone)
        score = self._replay_score(out, flat)
        retry = (polish & (status != STATUS.index("converged"))).nonzero().squeeze(-1)
        if retry.numel():
            alternative = replay(self._predecessor(problem, v0[retry], flat[retry]), retry)
            closer = self._replay_score(alternative, flat[retry]) < score[retry]
            rows = retry[closer]
            v[rows] = v0[rows]
            violation[rows] = problem.constraints(v0[rows], rows).abs().amax((-1, -2))
            for key, value in alternative.items():
                out[key][rows] = value[closer]
        out["gap"] = replay_gap(out["replayed_state"], flat)
        out.update({"converged": status == STATUS.index("converged"), "status": status,
                    "iterations": result.iterations, "constraint_violation": violation,
                    "controls": self._controls(problem, v)})
        if diagnostics:
            out["trajectory"] = problem.poses(v)
            out["violation_history"] = torch.stack(result.history, -1) if result.history else result.violation[:, None]
        return out

    @staticmethod
    def _predecessor(problem: PushTrajectory, v: torch.Tensor, flat: torch.Tensor) -> torch.Tensor:
        """The predecessor states ``(b, N, 6)`` of stage variables ``v``: first-stage poses, at rest,
        the pusher parked."""
        prev = torch.zeros_like(flat)
        prev[:, :, :3] = problem.poses(v)[:, 0]
        prev[:, 0, :3] = torch.tensor([*PARKED, 0.0], dtype=prev.dtype)
        return prev

    def _replay_score(self, replayed: dict, target: torch.Tensor) -> torch.Tensor:
        """The replay gap, ∞ where the push was invalid or its start is not an admissible state."""
        usable = replayed["push_valid"] & self.push.admissible(replayed["prev_state"])
        return torch.where(usable, replay_gap(replayed["replayed_state"], target), torch.inf)

    @staticmethod
    def _result(out: dict, lead: torch.Size) -> TensorDict:
        if lead:
            return TensorDict(out, batch_size=[out["gap"].shape[0]]).reshape(*lead)
        return TensorDict({k: v[0] for k, v in out.items()}, batch_size=[])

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

    def _controls(self, problem: PushTrajectory, v: torch.Tensor) -> torch.Tensor:
        B, h, N = v.shape[0], problem.h, problem.bodies
        p, q = problem.poses(v), v[..., 3 * N:]
        frac = (torch.arange(1, h + 1, dtype=v.dtype) / h).repeat(B)[:, None]
        return problem._control(p[:, :-1].reshape(B * h, N, 3), q[:, :-1].reshape(B * h, 2), frac,
                                problem.displacement.repeat_interleave(h, 0)).reshape(B, h, 3)


def _broadcasts(name: str, shape: torch.Size, target: tuple) -> None:
    """Raise a ValueError naming ``name`` unless ``shape`` broadcasts to ``target`` (the states' batch)."""
    try:
        ok = torch.broadcast_shapes(shape, target) == torch.Size(target)
    except RuntimeError:
        ok = False
    if not ok:
        raise ValueError(f"{name} of shape {tuple(shape)} does not match the states' batch: expected {tuple(target)} "
                         "or a shape that broadcasts to it")
