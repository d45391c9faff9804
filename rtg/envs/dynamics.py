"""What one action does to a batch of states: the native simulator's push, or its Box2D twin.

Both backends share one action semantics (docs/environments.md, *Actions*): the discrete action ``8·i + j`` places
the pusher behind object i (body i + 1) by the α rule (:func:`rtg.sim.pusher_start`, the same
code for both) and drives it ``stride`` along angle ``2πj/8``; the continuous action
``(x, y, Δx, Δy)`` places it at (x, y) and drives it by (Δx, Δy). A start that overlaps a body is
an invalid push: nothing moves. Bodies are at rest afterwards (quasi-static), so the MDP state is
the object poses.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from rtg.sim import Simulator, drive_pusher, pusher_start
from rtg.sim.box2d import Box2DWorld
from rtg.sim.push import pusher_overlaps

__all__ = ["DYNAMICS_BACKENDS", "Box2DDynamics", "NativeDynamics", "PushOutcome", "decode_discrete", "make_dynamics"]

DYNAMICS_BACKENDS = ("native", "box2d", "box2d-viscous")
DIRECTIONS = 8


class PushOutcome(NamedTuple):
    """Next states ``(B, N, 6)`` and ``(B,)`` bool: whether the pusher start was collision-free."""

    state: torch.Tensor
    valid: torch.Tensor


def decode_discrete(action: torch.Tensor, num_objects: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(body, angle)`` of discrete actions: ``8·i + j`` pushes body i + 1 along ``2πj/8``.

    Example:
        >>> import torch
        >>> body, angle = decode_discrete(torch.tensor([0, 10]), 6)
        >>> body.tolist(), [round(a, 4) for a in angle.tolist()]
        ([1, 2], [0.0, 1.5708])
    """
    if action.dtype.is_floating_point or action.dtype == torch.bool:
        raise ValueError(f"discrete actions must be integers, got dtype {action.dtype}")
    action = action.long()  # (a uint8 tensor would index as a mask)
    limit = DIRECTIONS * num_objects
    if ((action < 0) | (action >= limit)).any():
        raise ValueError(f"discrete actions must be in 0..{limit - 1}, got {action.unique().tolist()}")
    return action // DIRECTIONS + 1, (action % DIRECTIONS).to(torch.float64) * (2 * math.pi / DIRECTIONS)


class NativeDynamics:
    """Pushes through :func:`rtg.sim.drive_pusher` (the compiled kernel where it applies)."""

    def __init__(self, sim: Simulator, stride: float, substeps: int):
        self.sim, self.stride, self.substeps = sim, float(stride), int(substeps)

    def discrete(self, state: torch.Tensor, body: torch.Tensor, angle: torch.Tensor) -> PushOutcome:
        direction = torch.stack([torch.cos(angle), torch.sin(angle)], -1).to(state)
        start = pusher_start(self.sim, state, body, direction)
        return self.continuous(state, start, self.stride * direction)

    def continuous(self, state: torch.Tensor, start: torch.Tensor, displacement: torch.Tensor) -> PushOutcome:
        out = drive_pusher(self.sim, state, start, displacement, self.substeps)
        return PushOutcome(out.state, out.valid)


class Box2DDynamics(NativeDynamics):
    """The same pushes on pybox2d (one world per push; needs the ``box2d`` extra).

    The pusher is kinematic and travels the displacement at constant speed over ``duration``
    seconds; every body is stopped when the push ends (quasi-static semantics, as natively).
    """

    def __init__(self, sim: Simulator, stride: float, substeps: int, duration: float = 1.0, hz: float = 60.0,
                 table_friction: float = 1.0, damping: float = 0.0):
        super().__init__(sim, stride, substeps)
        self.duration, self.hz = float(duration), float(hz)
        self.table_friction, self.damping = float(table_friction), float(damping)  # (see Box2DWorld)

    def continuous(self, state: torch.Tensor, start: torch.Tensor, displacement: torch.Tensor) -> PushOutcome:
        state = state.to(torch.float64)
        placed = state.clone()
        placed[:, 0, :2], placed[:, 0, 2:] = start.to(state), 0.0
        valid = ~pusher_overlaps(self.sim, placed)
        out = state.clone()
        for b in valid.nonzero().flatten().tolist():
            world = Box2DWorld(self.sim.scene, placed[b], friction=self.sim.friction, hz=self.hz,
                               table_friction=self.table_friction, damping=self.damping)
            world.push(tuple(start[b].tolist()), tuple(displacement[b].tolist()), self.duration)
            out[b] = world.state()
        out[:, :, 3:] = 0.0
        return PushOutcome(out, valid)


def make_dynamics(backend: str, sim: Simulator, stride: float, substeps: int) -> NativeDynamics:
    """The pushes of ``backend`` (one of :data:`DYNAMICS_BACKENDS`) for the scene of ``sim``.

    ``"box2d-viscous"`` is the Box2D twin with this simulator's table friction: no Coulomb friction
    joints, Box2D's linear and angular damping at ``damping / dt`` (the viscous term of
    :mod:`rtg.sim.terms.body`), to tell how much of the gap between the two simulators is that model.

    Example:
        >>> import rtg
        >>> sim = rtg.make_env("artmanip").sim
        >>> dyn = make_dynamics("box2d-viscous", sim, 2.0, 10)
        >>> dyn.table_friction, dyn.damping == sim.params.damping / sim.params.dt
        (0.0, True)
    """
    if backend not in DYNAMICS_BACKENDS:
        raise ValueError(f"backend must be one of {DYNAMICS_BACKENDS}, got {backend!r}")
    if backend == "native":
        return NativeDynamics(sim, stride, substeps)
    if backend == "box2d":
        return Box2DDynamics(sim, stride, substeps)
    return Box2DDynamics(sim, stride, substeps, table_friction=0.0, damping=sim.params.damping / sim.params.dt)
