"""The Reverse Rigid-Body Simulator: predecessors of states under push actions (paper §4.1–4.2).

For each (state s_{t+1}, action a) it finds a trajectory p_0 … p_h that satisfies, sub-step by
sub-step, the optimality conditions the forward simulator solves (:mod:`rtg.reverse.trajectory`),
by batched SQP (:mod:`rtg.reverse.sqp`), and then replays the action forward from the optimised
predecessor through the env's own dynamics: the returned transition (``prev_state`` →
``replayed_state``) is a true transition of the environment whatever the optimiser did, and
``gap`` says how far the replay landed from the requested state.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict

from rtg.envs.dynamics import decode_discrete
from rtg.envs.push_env import PushEnv
from rtg.reverse.sqp import SQP_STATUS, SQPOptions, StagedProblem, solve_sqp
from rtg.reverse.shooting import HingeCoordinates, shoot
from rtg.reverse.trajectory import PushTrajectory
from rtg.sim import drive_pusher, pusher_start
from rtg.sim.geometry import wrap_angle
from rtg.sim.placement import PARKED, overlapping_pairs

__all__ = ["STATUS", "ReverseSimulator"]

# replay(prev (b, N, 6), rows (b,)) -> {"prev_state", "replayed_state", "push_valid", ...}: the forward
# replay of candidates `rows` of a reverse call from predecessors `prev`
Replay = Callable[[torch.Tensor, torch.Tensor], dict]
# priority(start (b, N, 6), rows (b,)) -> (b,) bool: which shots, starting at `start`, of candidates `rows`
# of a reverse call are worth the full chain shot (see ReverseSimulator.reverse)
Priority = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

# the solver's statuses, plus "saddle": the constraints hold, but some sub-step sits at a saddle of the
# incremental potential, which the forward minimisation slides off (the replay then lands elsewhere);
# and "shot_missed": the shot that starts a hinged scene's SQP missed the state by more than the
# SQP's basin, so the SQP was not run (the predecessor is the shot's start, a true push that lands
# as close as its replay gap says)
STATUS = (*SQP_STATUS, "saddle", "shot_missed")


class ReverseSimulator:
    """Reverse pushes of an env's task (quasi-static), batched over any number of candidates.

    Args:
        env: the :class:`~rtg.envs.PushEnv` whose push dynamics are reversed and replayed.
        options: :class:`~rtg.reverse.sqp.SQPOptions` (iteration cap, tolerances, KKT method).
        objective_weight: weight of the paper's Eq. 6 term ``Σ_i x_0^i · d`` (bodies moved back
            along the push); with as many constraints as unknowns it only breaks ties in the merit.
            None: 1e-3, and 0 where the scene has hinges: there the damped step's bias
            ``E ≈ −ρA⁻ᵀg`` stalls the solve (measured on 16 ArtManip pushes restarted from their
            true trajectory perturbed by 1e-4: 15 converge without the term, none with it).
        backend: how the constraints are evaluated: ``"auto"``, ``"torch"`` (the differentiable
            reference) or ``"compiled"`` (the forward push's numba kernels; see
            :mod:`rtg.reverse.trajectory`).
        settle: shooting rounds that refine the straight-push initial guess by simulating the push
            forward with only the pushed bodies (see ``_settled``); 0 keeps the straight guess.
            Where the scene has hinges, the guess is shot in hinge coordinates instead
            (:func:`rtg.reverse.shooting.shoot`, see ``_shot_chains``), for up to
            ``chain_iterations`` Levenberg–Marquardt iterations from each of ``chain_slides``
            (fractions of the pusher travel by which the chain is slid back to start; may be empty
            with the back push) and, with ``chain_back_push`` (discrete pushes), from where pushing
            the given state back (the same body, the opposite direction) leaves the chain. The
            back push alone (``chain_slides=()``, what :func:`rtg.search.beam_search` uses) takes
            48 % of the time on 96 ArtManip forward pushes from p(s0) and recovers 53 of them
            within the gap tolerance, against 80 (23 converged against 54). Only shots that miss
            by at most ``chain_polish_miss`` go on to the SQP (status ``"shot_missed"``
            otherwise): measured on 8 ArtManip goal states, every converged SQP started from a shot that missed by < 1e-5,
            and 84 % of the SQP's iterations went to shots whose own replay landed > 0.05 away, from
            which none converged.
            ``chain_give_up``: ``(iteration, miss)`` pairs; a shot still missing by more than
            ``miss`` after ``iteration`` LM iterations stops there. Measured on 16 held-out
            ArtManip goal states (768 candidates, one thread, ``bench/chain_shot.py``): the
            default takes 3.81 instead of 9.09 s per 48-candidate expansion, and 70 instead of 83
            candidates replay within the gap tolerance (``()``: every shot runs until it lands
            or stalls). ``chain_quick_give_up``: the rule for the
            shots that a call's ``priority`` leaves out (see :meth:`reverse`).

    Example:
        >>> import torch, rtg
        >>> from rtg.reverse import ReverseSimulator
        >>> env = rtg.make_env("gathering", seed=0)
        >>> rs = ReverseSimulator(env)
        >>> out = rs.reverse(env.reset()["state"], torch.tensor([0]))
        >>> sorted(k for k in out.keys() if k != "controls")[:4]
        ['constraint_violation', 'converged', 'gap', 'iterations']
    """

    def __init__(self, env: PushEnv, options: SQPOptions | None = None, objective_weight: float | None = None,
                 backend: str = "auto", settle: int = 6, chain_iterations: int = 60,
                 chain_slides: tuple[float, ...] = (1.0, 0.6), chain_back_push: bool = True,
                 chain_polish_miss: float = 1e-3,
                 chain_give_up: tuple[tuple[int, float], ...] = ((5, 1.5), (10, 1.0), (20, 0.5)),
                 chain_quick_give_up: tuple[tuple[int, float], ...] = ((1, 1.0), (3, 0.5), (6, 0.1))):
        if not isinstance(env, PushEnv):
            raise TypeError(f"env must be an rtg PushEnv, got {type(env).__name__}")
        if env.sim.mode != "quasi_static":
            raise ValueError("ReverseSimulator needs an env whose simulator is quasi_static")
        self.env, self.sim = env, env.sim
        self.options = options or SQPOptions()
        if objective_weight is None:
            objective_weight = 0.0 if env.sim.scene.joint_bodies.numel() else 1e-3
        self.objective_weight = float(objective_weight)
        self.substeps = env.dynamics.substeps
        if not isinstance(settle, int) or settle < 0:
            raise ValueError(f"settle must be an integer >= 0, got {settle!r}")
        self.backend, self.settle = backend, int(settle)
        if not isinstance(chain_iterations, int) or chain_iterations < 0:
            raise ValueError(f"chain_iterations must be an integer >= 0, got {chain_iterations!r}")
        if any(not 0 <= f <= 1 for f in chain_slides) or not (chain_slides or chain_back_push):
            raise ValueError(f"chain_slides must be a tuple of fractions in [0, 1], non-empty unless chain_back_push, "
                             f"got {chain_slides!r}")
        self.chain_iterations, self.chain_slides = chain_iterations, tuple(float(f) for f in chain_slides)
        self.chain_back_push = bool(chain_back_push)
        if not chain_polish_miss > 0:
            raise ValueError(f"chain_polish_miss must be > 0 (math.inf: polish every shot), got {chain_polish_miss!r}")
        self.chain_polish_miss = float(chain_polish_miss)
        self.chain_give_up = self._give_up_rule("chain_give_up", chain_give_up)
        self.chain_quick_give_up = self._give_up_rule("chain_quick_give_up", chain_quick_give_up)
        self.coordinates = HingeCoordinates(env.sim.scene) if env.sim.scene.joint_bodies.numel() else None

    @staticmethod
    def _give_up_rule(name: str, rule: tuple) -> tuple[tuple[int, float], ...]:
        if any(not isinstance(pair, (tuple, list)) or len(pair) != 2 or not (
                isinstance(pair[0], int) and pair[0] > 0 and isinstance(pair[1], (int, float)) and pair[1] > 0)
               for pair in rule):
            raise ValueError(f"{name} must hold (iteration > 0, miss > 0) pairs, got {rule!r}")
        return tuple((int(k), float(m)) for k, m in rule)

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
        flattened batch), get the full shot (``chain_give_up``); the others stop by
        ``chain_quick_give_up``. :func:`rtg.search.beam_search` gives the full shot to the
        candidates whose shot starts closer to its target than their node: those are the
        predecessors that move a beam on, and they are also the shots that land late.
        """
        flat, lead = self._flat(state)
        action = torch.as_tensor(action)
        if self.env.action_mode == "discrete":
            _broadcasts("action", action.shape, lead)
            action = action.expand(lead).reshape(-1)
            body, angle = decode_discrete(action, self.sim.num_bodies - 1)
            direction = torch.stack([torch.cos(angle), torch.sin(angle)], -1)
            problem = PushTrajectory(self.sim, flat, self.env.push_stride * direction, self.substeps, body=body,
                                     backend=self.backend)

            def replay(prev: torch.Tensor, rows: torch.Tensor) -> dict:
                replayed, valid = self.env.dynamics.discrete(prev, body[rows], angle[rows])
                return {"prev_state": prev, "replayed_state": replayed, "push_valid": valid}
        else:
            _broadcasts("action", action.shape, (*lead, 4))
            action = action.to(torch.float64).expand(*lead, 4).reshape(-1, 4)
            if not torch.isfinite(action).all():
                raise ValueError("action must be finite")
            body, problem = None, PushTrajectory(self.sim, flat, action[:, 2:], self.substeps, start=action[:, :2],
                                                 backend=self.backend)

            def replay(prev: torch.Tensor, rows: torch.Tensor) -> dict:
                replayed, valid = self.env.dynamics.continuous(prev, action[rows, :2], action[rows, 2:])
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
        if self.env.action_mode != "continuous":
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
        stride = self.env.push_stride
        if not torch.isfinite(displacement).all() or (displacement.abs() > stride).any() or (
                displacement.norm(dim=-1) == 0).any():
            raise ValueError(f"displacement must be nonzero with coordinates within ±{stride} (env.push_stride)")
        problem = PushTrajectory(self.sim, flat, displacement, self.substeps, body=body, backend=self.backend)
        box = self.env.action_spec_unbatched.space

        def replay(prev: torch.Tensor, rows: torch.Tensor) -> dict:
            start = pusher_start(self.sim, prev, body[rows], problem.direction[rows])
            action = torch.cat([start, displacement[rows]], -1).to(self.env.action_spec.dtype)
            inside = ((action >= box.low) & (action <= box.high)).all(-1)
            stored = action.double()  # the stored action, exactly as env.step reads it
            replayed, valid = self.env.dynamics.continuous(prev, stored[:, :2], stored[:, 2:])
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
        v0, plausible, polish = self._initial_guess(problem, flat, body, priority)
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
        out["gap"] = self._gap(out["replayed_state"], flat)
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

    @staticmethod
    def _gap(replayed: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """``(b,)`` mean object-centre distance between replayed and requested states."""
        return (replayed[:, 1:, :2] - target[:, 1:, :2]).norm(dim=-1).mean(-1)

    def _replay_score(self, replayed: dict, target: torch.Tensor) -> torch.Tensor:
        """The replay gap, ∞ where the push was invalid or its start is not an admissible state."""
        usable = replayed["push_valid"] & self.env.task.admissible(replayed["prev_state"])
        return torch.where(usable, self._gap(replayed["replayed_state"], target), torch.inf)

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

    def _initial_guess(self, problem: PushTrajectory, end: torch.Tensor, body: torch.Tensor | None,
                       priority: Priority | None = None):
        """A collision-free straight push ending at ``end``, whether one was found, and which
        candidates the SQP should start from it (all found ones, except hinged scenes' shots that
        missed by more than ``chain_polish_miss``).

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
        if self.coordinates is not None and self.chain_iterations:
            shot, landed, miss = self._shot_chains(problem, end, pushed, priority)
            v[landed] = shot[landed]
            return v, plausible | landed, landed & (miss <= self.chain_polish_miss)
        if self.settle:
            settled, better = self._settled(problem, end, poses, pushed)
            v[better] = settled[better]
            plausible |= better
        return v, plausible, plausible

    def _shot_chains(self, problem: PushTrajectory, end: torch.Tensor, pushed: torch.Tensor,
                     priority: Priority | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The guess for scenes with hinges: the push shot from a closed chain (:mod:`rtg.reverse.shooting`).

        The pushed bodies (with their chains) start slid back along the push by each fraction of
        ``chain_slides`` of the pusher travel, and (``chain_back_push``) where the push reversed
        leaves them; the shot with the smallest miss is kept: its
        simulated trajectory, with the last stage set to the given end (the difference is the miss).
        Returns the stage variables, whether a collision-free shot was found, and its miss.
        """
        B, h, n = end.shape[0], problem.h, problem.bodies
        pushed = self._with_chains(pushed)
        travel = problem.displacement.norm(dim=-1)[:, None, None]
        starts = []
        for fraction in self.chain_slides:
            slid = end[:, :, :3].clone()
            slid[..., :2] -= fraction * travel * problem.direction[:, None] * pushed[..., None]
            starts.append(slid)
        if self.chain_back_push and problem.body is not None:
            resting = end.clone()
            resting[..., 3:] = 0.0
            start = pusher_start(self.sim, resting, problem.body, -problem.direction)
            starts.append(drive_pusher(self.sim, resting, start, -problem.displacement, h).state[..., :3])
        if not starts:
            raise ValueError("chain_slides=() leaves no start for pushes given by their pusher start (continuous "
                             "actions in reverse()): the back-push start needs the pushed body")
        K, poses = len(starts), torch.cat(starts)
        candidate = torch.arange(B).repeat(K)
        template = end[:, :, :3].repeat(K, 1, 1)

        def forward(z: torch.Tensor, rows: torch.Tensor):
            p0 = self.coordinates.poses(z, template[rows])
            b = candidate[rows]
            state = torch.cat([p0, torch.zeros_like(p0)], -1)
            q = problem.action_start(p0, b)
            placed = state.clone()
            placed[:, 0, :2] = q
            clear = ~overlapping_pairs(self.sim, placed).any(-1)
            traj = p0[:, None].expand(-1, h + 1, -1, -1).clone()
            if clear.any():
                traj[clear] = drive_pusher(self.sim, state[clear], q[clear], problem.displacement[b[clear]], h).trajectory
            return traj, q, clear

        def jacobian(z: torch.Tensor, traj: torch.Tensor, start: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
            d_end = problem.push_sensitivity(problem.pack(traj, start), candidate[rows])[:, 3:]  # (b, 3(N-1), 3(N-1))
            return (d_end @ self.coordinates.object_jacobian(z, template[rows])).unflatten(1, (n - 1, 3))

        give_up = self.chain_give_up
        if priority is not None:
            full = priority(torch.cat([poses, torch.zeros_like(poses)], -1), candidate)
            give_up = self._either_rule(full, self.chain_give_up, self.chain_quick_give_up)
        shot = shoot(forward, self.coordinates.reduce(poses), end[:, :, :3].repeat(K, 1, 1), self.chain_iterations,
                     jacobian=jacobian, give_up=give_up)
        best = shot.miss.reshape(K, B).argmin(0) * B + torch.arange(B)
        traj, start = shot.trajectory[best], shot.start[best]
        miss = end[:, 1:, :3] - traj[:, -1, 1:]
        miss[..., 2] = wrap_angle(miss[..., 2])
        traj[:, :, 1:] += (torch.arange(h + 1, dtype=end.dtype) / h)[None, :, None, None] * miss[:, None]
        v = problem.pack(traj, start)
        return v, torch.isfinite(shot.miss[best]) & problem.valid(v, torch.arange(B)), shot.miss[best]

    @staticmethod
    def _either_rule(first: torch.Tensor, rule: tuple, other: tuple) -> tuple[tuple[int, torch.Tensor], ...]:
        """One give-up rule with per-row thresholds: ``rule``'s where ``first``, ``other``'s elsewhere
        (an iteration that a rule does not name has no threshold in it)."""
        def threshold(pairs: tuple, iteration: int) -> torch.Tensor:
            return torch.tensor(dict(pairs).get(iteration, torch.inf), dtype=torch.float64)

        iterations = sorted({k for k, _ in rule} | {k for k, _ in other})
        return tuple((k, torch.where(first, threshold(rule, k), threshold(other, k))) for k in iterations)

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
            offset[..., 2] = wrap_angle(offset[..., 2])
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


def _broadcasts(name: str, shape: torch.Size, target: tuple) -> None:
    """Raise a ValueError naming ``name`` unless ``shape`` broadcasts to ``target`` (the states' batch)."""
    try:
        ok = torch.broadcast_shapes(shape, target) == torch.Size(target)
    except RuntimeError:
        ok = False
    if not ok:
        raise ValueError(f"{name} of shape {tuple(shape)} does not match the states' batch: expected {tuple(target)} "
                         "or a shape that broadcasts to it")
