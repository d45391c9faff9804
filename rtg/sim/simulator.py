"""The optimisation-based simulator: one time step is ``p₁ = argmin Ψ(p₁; p₀, p₋₁, c)``."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from rtg.sim.geometry import transform_points
from rtg.sim.newton import NewtonInfo, NewtonOptions, feasible_start, newton_solve
from rtg.sim.problem import PhysicsParams, StepProblem
from rtg.sim.scene import Scene
from rtg.sim.terms.barrier import BARRIERS, barrier

__all__ = ["Simulator", "MODES", "ResidualJacobians"]

MODES = ("quasi_static", "dynamic")


class ResidualJacobians(NamedTuple):
    """Derivatives of the step residual ``Λ = ∇_{p₁}Ψ (B, 3N)`` (dofs ordered body-major)."""

    residual: torch.Tensor  # (B, 3N)
    d_next: torch.Tensor  # (B, 3N, 3N) ∂Λ/∂p₁ (the exact Hessian of Ψ)
    d_current: torch.Tensor  # (B, 3N, 3N) ∂Λ/∂p₀ (inertia, damping and lagged friction)
    d_previous: torch.Tensor  # (B, 3N, 3N) ∂Λ/∂p₋₁ (inertia; zero in quasi-static mode)
    d_control: torch.Tensor  # (B, 3N, 3) ∂Λ/∂c


class Simulator:
    """Batched 2D rigid-body simulator over a :class:`~rtg.sim.Scene` (body 0 is the pusher).

    Args:
        scene: the static scene.
        dt: time step Δt (> 0).
        mode: ``"quasi_static"`` (no inertia: bodies stop when pushing stops; the paper's
            generation mode) or ``"dynamic"`` (exact rigid inertia).
        damping: table-friction coefficient k_D of the damping term (>= 0; quasi-static needs > 0).
        friction: Coulomb coefficient between touching bodies (>= 0).
        barrier: ``"ipc"`` (clamped, default) or ``"log"`` (the paper's plain log barrier).
        contact_distance: barrier activation distance d̂ (> 0).
        contact_stiffness: barrier stiffness κ; by default the barrier holds the full pusher force
            at a gap of d̂ / 10.
        friction_slip: slip (a displacement) over which friction is mollified (> 0; IPC's ε_v Δt).
        force_bound, torque_bound: B_f and B_τ of the tanh-bounded pusher control (> 0).
        joint_stiffness: hinge penalty stiffness; by default the full pusher force stretches a
            hinge by 1e-4.
        newton: :class:`~rtg.sim.NewtonOptions`.
        device, dtype: where and in which precision to simulate (float64 by default).

    Example:
        >>> import torch
        >>> from rtg.sim import Scene, Simulator, regular_polygon, rectangle
        >>> sim = Simulator(Scene([regular_polygon(12, 0.2, density=50.0), rectangle(1.0, 1.0)]))
        >>> state = torch.zeros(2, 6, dtype=torch.float64)
        >>> state[0, 0] = -2.0                                       # pusher left of the box
        >>> nxt = sim.step(state, torch.zeros(3, dtype=torch.float64))  # no force: nothing moves
        >>> bool(torch.equal(nxt, state))
        True
    """

    def __init__(
        self,
        scene: Scene,
        dt: float = 0.1,
        mode: str = "quasi_static",
        damping: float = 1.0,
        friction: float = 0.3,
        barrier: str = "ipc",
        contact_distance: float = 0.02,
        contact_stiffness: float | None = None,
        friction_slip: float = 1e-3,
        force_bound: float = 500.0,
        torque_bound: float = 100.0,
        joint_stiffness: float | None = None,
        newton: NewtonOptions | None = None,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float64,
    ):
        if not isinstance(scene, Scene):
            raise TypeError(f"scene must be an rtg.sim.Scene, got {type(scene).__name__}")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if barrier not in BARRIERS:
            raise ValueError(f"barrier must be one of {BARRIERS}, got {barrier!r}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        _positive(dt=dt, contact_distance=contact_distance, friction_slip=friction_slip,
                  force_bound=force_bound, torque_bound=torque_bound)
        _non_negative(damping=damping, friction=friction)
        if mode == "quasi_static" and damping <= 0:
            raise ValueError("damping must be > 0 in quasi_static mode (it is the only resistance to motion)")
        if contact_stiffness is None:
            d = 0.1 * contact_distance
            _, b1, _ = _barrier_at(d, contact_distance, barrier)
            contact_stiffness = force_bound / (2 * d * abs(b1))
        if joint_stiffness is None:
            joint_stiffness = force_bound / 1e-4
        _positive(contact_stiffness=contact_stiffness, joint_stiffness=joint_stiffness)
        self.scene = scene
        self.mode = mode
        self.device = torch.device(device)
        self.dtype = dtype
        self.params = PhysicsParams(
            dt=float(dt), dynamic=mode == "dynamic", damping=float(damping), barrier=barrier,
            contact_distance=float(contact_distance), contact_stiffness=float(contact_stiffness),
            friction_slip=float(friction_slip), force_bound=float(force_bound), torque_bound=float(torque_bound),
            joint_stiffness=float(joint_stiffness),
        )
        self.friction = float(friction)
        self.newton = newton or NewtonOptions()
        self.tensors = scene.tensors(friction, self.device, dtype)
        self.last_info: NewtonInfo | None = None

    @property
    def dt(self) -> float:
        return self.params.dt

    @property
    def num_bodies(self) -> int:
        return self.scene.num_bodies

    # ----------------------------------------------------------------------------------------
    def step(self, state: torch.Tensor, control: torch.Tensor, return_info: bool = False):
        """Advance ``state (..., N, 6)`` by one time step under the raw pusher ``control (..., 3)``.

        Returns the next state (same shape) and, with ``return_info``, a
        :class:`~rtg.sim.NewtonInfo` over the flattened batch. The info of the last call is also
        kept in ``self.last_info``.

        Raises:
            ValueError: for wrong shapes, non-finite inputs or a state whose bodies overlap.
            RuntimeError: if a returned state had overlapping bodies (checked by separating axes
                on every step; the solver's invariants rule it out).
        """
        state, control, lead = self._check(state, control)
        problem, p_init = self.begin_step(state, control)
        p1, info = newton_solve(problem, p_init, self.newton)
        nxt = self.end_step(problem, p1).reshape(*lead, self.num_bodies, 6)
        self.last_info = info
        return (nxt, info) if return_info else nxt

    def begin_step(self, state: torch.Tensor, control: torch.Tensor) -> tuple[StepProblem, torch.Tensor]:
        """The step problem for flat ``state (B, N, 6)``, ``control (B, 3)`` and a feasible Newton start.

        Raises:
            ValueError: if bodies overlap in ``state``.
        """
        p0 = state[..., :3]
        pm = p0 - self.dt * state[..., 3:]
        problem = StepProblem(self.tensors, self.params, p0, pm, control)
        bad = problem.overlapping(p0, problem.active_pairs(p0, 0.0))
        if bad.any():
            raise ValueError(f"state has overlapping bodies in batch elements {bad.nonzero().flatten().tolist()}")
        return problem, feasible_start(problem, p0, 2 * p0 - pm)

    def end_step(self, problem: StepProblem, p_next: torch.Tensor) -> torch.Tensor:
        """The next state ``(B, N, 6)`` from solved poses, after an exact overlap check.

        Raises:
            RuntimeError: if bodies overlap (every Newton iterate is feasible by construction, so
                this would be a bug; it is never hidden).
        """
        bad = problem.overlapping(p_next, problem.active_pairs(p_next, 0.0))
        if bad.any():
            raise RuntimeError(f"Newton returned overlapping bodies in batch elements {bad.nonzero().flatten().tolist()}")
        return torch.cat([p_next, (p_next - problem.p0) / self.dt], -1)

    def world_vertices(self, state: torch.Tensor) -> torch.Tensor:
        """World-frame polygon vertices ``(..., N, V, 2)``; padded entries repeat a real vertex."""
        return transform_points(self.tensors.vertices.to(state.dtype), state[..., :3])

    def energy(self, p_next, p_current, p_previous, control) -> torch.Tensor:
        """Ψ ``(B,)`` at poses ``(B, N, 3)``, every pair within d̂ included (differentiable)."""
        problem = StepProblem(self.tensors, self.params, p_current, p_previous, control)
        return problem.evaluate(p_next, problem.active_pairs(p_next, 0.0), order=0).value

    def residual(self, p_next, p_current, p_previous, control, hessian: str | None = None):
        """``Λ = ∇_{p₁}Ψ (B, 3N)`` in closed form and, optionally, its Hessian ``(B, 3N, 3N)``.

        Args:
            hessian: None, ``"exact"`` or ``"projected"`` (what Newton uses).
        """
        if hessian not in (None, "exact", "projected"):
            raise ValueError(f"hessian must be None, 'exact' or 'projected', got {hessian!r}")
        problem = StepProblem(self.tensors, self.params, p_current, p_previous, control)
        ev = problem.evaluate(p_next, problem.active_pairs(p_next, 0.0), order=1 if hessian is None else 2,
                              project=hessian == "projected")
        return ev.grad if hessian is None else (ev.grad, ev.hess)

    def residual_jacobians(self, p_next, p_current, p_previous, control) -> ResidualJacobians:
        """``Λ`` and its Jacobians with respect to ``p₁, p₀, p₋₁, c`` (for the reverse simulator).

        Batched over the leading dim of ``(B, N, 3)`` poses and ``(B, 3)`` controls. The
        Jacobians differentiate the closed-form residual with reverse-mode autodiff, so they
        include the dependence of the lagged friction on ``p₀``.

        Example:
            >>> import torch
            >>> from rtg.sim import Scene, Simulator, rectangle
            >>> sim = Simulator(Scene([rectangle(0.3, 0.3, 50.0), rectangle(1.0, 1.0)]))
            >>> p = torch.tensor([[[-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]], dtype=torch.float64)
            >>> jac = sim.residual_jacobians(p, p, p, torch.zeros(1, 3, dtype=torch.float64))
            >>> tuple(jac.d_next.shape), tuple(jac.d_control.shape)
            ((1, 6, 6), (1, 6, 3))
        """
        inputs = [t.detach().clone().requires_grad_(True) for t in (p_next, p_current, p_previous, control)]
        with torch.enable_grad():
            lam = self.residual(*inputs)
            n = lam.shape[-1]
            eye = torch.eye(n, dtype=lam.dtype, device=lam.device)[:, None, :].expand(n, *lam.shape)
            grads = torch.autograd.grad(lam, inputs, grad_outputs=eye, is_grads_batched=True, allow_unused=True)
        jac = [
            torch.zeros(n, *x.shape, dtype=lam.dtype, device=lam.device) if g is None else g
            for g, x in zip(grads, inputs)
        ]
        B = lam.shape[0]
        return ResidualJacobians(
            lam.detach(), *(j.reshape(n, B, -1).transpose(0, 1).contiguous() for j in jac)
        )

    # ----------------------------------------------------------------------------------------
    def _check(self, state: torch.Tensor, control: torch.Tensor):
        if not isinstance(state, torch.Tensor) or state.ndim < 2 or state.shape[-2:] != (self.num_bodies, 6):
            shape = tuple(state.shape) if isinstance(state, torch.Tensor) else type(state).__name__
            raise ValueError(f"state must have shape (..., {self.num_bodies}, 6), got {shape}")
        lead = state.shape[:-2]
        if not isinstance(control, torch.Tensor) or control.shape[-1:] != (3,):
            raise ValueError(f"control must have shape (..., 3), got {tuple(getattr(control, 'shape', ()))}")
        control = control.to(self.device, self.dtype).expand(*lead, 3)
        state = state.to(self.device, self.dtype)
        if not torch.isfinite(state).all() or not torch.isfinite(control).all():
            raise ValueError("state and control must be finite")
        B = math.prod(lead)
        return state.reshape(B, self.num_bodies, 6), control.reshape(B, 3), lead


def _barrier_at(d: float, d_hat: float, kind: str):
    return [float(t) for t in barrier(torch.tensor(d * d, dtype=torch.float64), d_hat * d_hat, kind)]


def _positive(**values: float) -> None:
    for name, v in values.items():
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {v!r}")


def _non_negative(**values: float) -> None:
    for name, v in values.items():
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
