"""What the reverse step needs of a push environment: its physics, its push and its action box, no RL layer."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from rtg.envs.dynamics import NativeDynamics
from rtg.envs.push_env import ACTION_MODES, PushEnv
from rtg.sim import Simulator

__all__ = ["PushModel"]


@dataclass(frozen=True)
class PushModel:
    """The push a :class:`~rtg.reverse.ReverseSimulator` reverses and replays.

    Attributes:
        dynamics: the forward push (:class:`~rtg.envs.dynamics.NativeDynamics` or a twin): its
            simulator (quasi-static), stride and sub-steps, and the replay of discrete and
            continuous pushes.
        admissible: ``(B, N, 6) -> (B,)`` bool: the states an episode can be in (a predecessor
            that is not one is never returned as usable).
        action_mode: ``"discrete"`` or ``"continuous"``: which actions
            :meth:`~rtg.reverse.ReverseSimulator.reverse` takes.
        action_box: ``(low, high)``, each ``(4,)``: the bounds of the continuous action (x, y, Δx, Δy);
            needed with ``"continuous"``.
        action_dtype: the dtype a continuous action is stored in (it is replayed exactly as stored).

    Example:
        >>> import rtg
        >>> model = PushModel.from_env(rtg.make_env("gathering"))
        >>> model.sim.num_bodies, model.stride, model.action_mode
        (7, 2.0, 'discrete')
    """

    dynamics: NativeDynamics
    admissible: Callable[[torch.Tensor], torch.Tensor]
    action_mode: str = "discrete"
    action_box: tuple[torch.Tensor, torch.Tensor] | None = None
    action_dtype: torch.dtype = torch.float32

    def __post_init__(self):
        if self.action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {self.action_mode!r}")
        if self.action_mode == "continuous" and self.action_box is None:
            raise ValueError("a continuous PushModel needs action_box=(low, high)")
        if self.sim.mode != "quasi_static":
            raise ValueError("the reverse step needs a quasi_static simulator")

    @classmethod
    def from_env(cls, env: PushEnv) -> PushModel:
        """The push of an rtg :class:`~rtg.envs.PushEnv`: its dynamics, its task's admissible states, its action box."""
        if not isinstance(env, PushEnv):
            raise TypeError(f"env must be an rtg PushEnv, got {type(env).__name__}")
        box = env.action_spec_unbatched.space
        bounds = (box.low, box.high) if env.action_mode == "continuous" else None
        return cls(env.dynamics, env.task.admissible, env.action_mode, bounds, env.action_spec.dtype)

    @property
    def sim(self) -> Simulator:
        return self.dynamics.sim

    @property
    def stride(self) -> float:
        return self.dynamics.stride

    @property
    def substeps(self) -> int:
        return self.dynamics.substeps
