"""The batched TorchRL environment: a thin shell around a task and the push dynamics.

``_step`` is a function of the input TensorDict (its ``"state"``, ``"step_count"`` and
``"action"``), so stepping any batch of states, as forward replay does, is exactly what a rollout
does; TorchRL's partial-step mask ``"_step"`` pushes only its rows (evaluation steps only the
episodes still running). The env owns its random generator and its reset pool: collectors never pass states into
``reset``, so the share of episodes that start from given states (RTG, RCG, Backplay) is decided
here.
"""

from __future__ import annotations

import math
import numbers

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from rtg.envs.dynamics import DIRECTIONS, DYNAMICS_BACKENDS, decode_discrete, make_dynamics
from rtg.envs.render import render_state
from rtg.envs.tasks import Task
from rtg.sim import Simulator

__all__ = ["ACTION_MODES", "PushEnv"]

ACTION_MODES = ("discrete", "continuous")


class PushEnv(EnvBase):
    """Sparse-reward pushing over a batch of ``num_envs`` scenes (paper §5.1).

    Keys: ``"observation"`` (float32, :meth:`Task.observation`), ``"state"`` (float64
    ``(N, 6)`` simulator state, body 0 the pusher), ``"step_count"``, ``"object_displacement"``
    (float32, how far each object moved in the last push) and ``"push_valid"``; reward 1.0 on
    success, when the episode terminates; truncation at ``horizon`` steps.

    Args:
        task: the task (see :mod:`rtg.envs.tasks`).
        num_envs: batch size.
        seed: seed of the env's generator (initial states, reset pool draws).
        device: where the TensorDicts live; the physics runs on the simulator's device (the
            CPU by default, where the compiled push applies).
        action_mode: ``"discrete"`` (``8 · n_objects`` pushes) or ``"continuous"``
            (``(x, y, Δx, Δy)``: pusher start and displacement, bounded by ``workspace`` and
            ``push_stride``).
        horizon: steps before truncation (paper: 60).
        push_stride: pusher travel of a discrete push (paper: 2.0).
        substeps: simulator time steps per push.
        backend: ``"native"`` (rtg.sim), ``"box2d"`` (the pybox2d twin, same semantics) or
            ``"box2d-viscous"`` (the twin with this simulator's viscous table friction).
        workspace: half width of the square the continuous pusher start is bounded to.
        terminate_outside: end an episode (terminated, reward 0) when a push leaves some object's
            centre outside the ``workspace`` square, as an object falling off the table would (off
            by default: the paper's tasks have no table edge).
        physics: keyword arguments for :class:`rtg.sim.Simulator`.

    Example:
        >>> import torch, rtg
        >>> env = rtg.make_env("gathering", num_envs=2, seed=0)
        >>> td = env.reset()
        >>> td["action"] = torch.tensor([3, 17])
        >>> out = env.step(td)
        >>> out["next", "reward"].shape, out["next", "state"].dtype
        (torch.Size([2, 1]), torch.float64)
    """

    batch_locked = True
    _supports_set_state = True

    def __init__(
        self,
        task: Task,
        num_envs: int = 1,
        seed: int | None = None,
        device: torch.device | str = "cpu",
        action_mode: str = "discrete",
        horizon: int = 60,
        push_stride: float = 2.0,
        substeps: int = 10,
        backend: str = "native",
        workspace: float = 6.0,
        terminate_outside: bool = False,
        physics: dict | None = None,
    ):
        if not isinstance(task, Task):
            raise TypeError(f"task must be an rtg.envs.tasks.Task, got {type(task).__name__}")
        _integer_at_least(num_envs=(num_envs, 1), horizon=(horizon, 1), substeps=(substeps, 1))
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {action_mode!r}")
        if backend not in DYNAMICS_BACKENDS:
            raise ValueError(f"backend must be one of {DYNAMICS_BACKENDS}, got {backend!r}")
        for name, value in (("push_stride", push_stride), ("workspace", workspace)):
            if not isinstance(value, numbers.Real) or not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        _check_seed(seed)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.task, self.num_envs, self.action_mode, self.backend = task, int(num_envs), action_mode, backend
        self.horizon, self.push_stride, self.workspace = int(horizon), float(push_stride), float(workspace)
        self.terminate_outside = bool(terminate_outside)
        self.sim = Simulator(task.scene, **(physics or {}))
        self.dynamics = make_dynamics(backend, self.sim, push_stride, substeps)
        self._current = task.sample_initial_states(self.num_envs, torch.Generator().manual_seed(0))
        self._pool: torch.Tensor | None = None
        self._pool_fraction = 0.0
        self._make_specs()
        self.set_seed(0 if seed is None else seed)

    @property
    def num_actions(self) -> int:
        """Number of discrete actions: 8 directions × objects (48 for six objects)."""
        return DIRECTIONS * self.task.num_objects

    def _make_specs(self) -> None:
        n, dev = self.num_envs, self.device
        bodies, objects = self.task.scene.num_bodies, self.task.num_objects
        state = Unbounded(shape=(n, bodies, 6), dtype=torch.float64, device=dev)
        self.observation_spec = Composite(
            observation=Unbounded(shape=(n, self.task.observation_size), dtype=torch.float32, device=dev),
            state=state.clone(),
            step_count=Bounded(low=0, high=self.horizon, shape=(n, 1), dtype=torch.int64, device=dev),
            object_displacement=Unbounded(shape=(n, objects), dtype=torch.float32, device=dev),
            push_valid=Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev),
            shape=(n,), device=dev)
        # the reset-state key also goes in state_spec so that transforms forward it into reset
        self.state_spec = Composite(state=state.clone(), shape=(n,), device=dev)
        if self.action_mode == "discrete":
            self.action_spec = Categorical(self.num_actions, shape=(n,), dtype=torch.int64, device=dev)
        else:
            w, s = self.workspace, self.push_stride
            self.action_spec = Bounded(low=torch.tensor([-w, -w, -s, -s]).expand(n, 4),
                                       high=torch.tensor([w, w, s, s]).expand(n, 4),
                                       shape=(n, 4), dtype=torch.float32, device=dev)
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32, device=dev)
        flag = Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev)
        self.full_done_spec = Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(),
                                        shape=(n,), device=dev)

    def _set_seed(self, seed: int | None) -> None:
        _check_seed(seed)
        self.rng = torch.Generator().manual_seed(int(seed) if seed is not None else 0)

    # ------------------------------------------------------------------ reset pool
    def set_reset_pool(self, states: torch.Tensor | None, fraction: float = 0.5) -> None:
        """Start a ``fraction`` of automatic resets from ``states (M, N, 6)`` (drawn uniformly).

        The rest draw from the task's p(s0). ``states=None`` removes the pool. RTG uses its dataset
        states with ``fraction=0.5``; curricula (RCG, Backplay) call this again as they advance.

        Example:
            >>> import torch, rtg
            >>> env = rtg.make_env("gathering", num_envs=4, seed=0)
            >>> start = env.task.sample_initial_states(1)
            >>> env.set_reset_pool(start, fraction=1.0)
            >>> bool((env.reset()["state"] == start).all())
            True
        """
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"fraction must be in [0, 1], got {fraction!r}")
        if states is not None:
            states = self._checked_states(states, "states", batch=None)
            if states.shape[0] == 0:
                raise ValueError("states must hold at least one state (or pass None to remove the pool)")
        self._pool, self._pool_fraction = states, float(fraction)

    def _initial_states(self, count: int) -> torch.Tensor:
        states = self.task.sample_initial_states(count, self.rng)
        if self._pool is not None and count:
            use = torch.rand(count, generator=self.rng) < self._pool_fraction
            pick = torch.randint(self._pool.shape[0], (int(use.sum()),), generator=self.rng)
            states[use] = self._pool[pick]
        return states

    # ------------------------------------------------------------------ EnvBase
    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        n = self.num_envs
        mask = torch.ones(n, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(n).cpu()
        if kwargs.get("set_state", False):
            if tensordict is None or "state" not in tensordict.keys():
                raise ValueError("reset(..., set_state=True) needs a TensorDict with a 'state' entry")
            given = self._checked_states(tensordict.get("state"), "state", batch=n)
            state = self._current.clone()
            state[mask] = given[mask]
        else:
            state = self._current.clone()
            if tensordict is not None and "state" in tensordict.keys():
                state = tensordict.get("state").to("cpu", torch.float64).clone()
            state[mask] = self._initial_states(int(mask.sum()))
        self._current = state
        zeros = torch.zeros(n, 1, dtype=torch.bool)
        return self._output(state, torch.zeros(n, 1, dtype=torch.int64), torch.zeros(n, self.task.num_objects),
                            torch.ones(n, 1, dtype=torch.bool), zeros, zeros)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get("state").to("cpu", torch.float64)
        if not torch.isfinite(state).all():
            bad = (~torch.isfinite(state)).flatten(1).any(1).nonzero().flatten().tolist()
            raise ValueError(f"'state' must be finite; NaN or inf in batch elements {bad}")
        n = self.num_envs
        action = tensordict.get("action").cpu()
        # TorchRL's partial step: only the rows of "_step" push; the others keep their state and flags
        rows = tensordict.get("_step", torch.ones(n, dtype=torch.bool)).reshape(n).cpu()
        if self.action_mode == "discrete":
            body, angle = decode_discrete(action.reshape(n), self.task.num_objects)  # (every row's action checked)
            out = self.dynamics.discrete(state[rows], body[rows], angle[rows])
        else:
            action = self._checked_continuous(action)[rows]
            out = self.dynamics.continuous(state[rows], action[:, :2].double(), action[:, 2:].double())
        next_state, valid = state.clone(), torch.ones(n, 1, dtype=torch.bool)
        next_state[rows], valid[rows, 0] = out.state, out.valid
        moved = (next_state[:, 1:, :2] - state[:, 1:, :2]).norm(dim=-1)
        success = self.task.reward(next_state)[:, None] & rows[:, None]
        terminated = success | self.outside(next_state)[:, None] if self.terminate_outside else success
        steps = tensordict.get("step_count").cpu() + rows[:, None]
        kept = lambda key: tensordict.get(key, torch.zeros(n, 1, dtype=torch.bool)).cpu()  # noqa: E731
        terminated = torch.where(rows[:, None], terminated, kept("terminated"))
        truncated = torch.where(rows[:, None], (steps >= self.horizon) & ~terminated, kept("truncated"))
        self._current = next_state
        return self._output(next_state, steps, moved, valid, terminated, truncated, reward=success.to(torch.float32))

    def _output(self, state, steps, moved, valid, terminated, truncated, reward=None) -> TensorDict:
        data = {
            "observation": self.task.observation(state), "state": state, "step_count": steps,
            "object_displacement": moved.to(torch.float32), "push_valid": valid,
            "done": terminated | truncated, "terminated": terminated, "truncated": truncated,
        }
        if reward is not None:
            data["reward"] = reward
        return TensorDict(data, batch_size=self.batch_size).to(self.device)

    # ------------------------------------------------------------------ helpers
    def outside(self, state: torch.Tensor) -> torch.Tensor:
        """``(...)`` bool: some object centre of ``state (..., N, 6)`` lies outside the workspace square."""
        return (state[..., 1:, :2].abs() > self.workspace).any(-1).any(-1)

    def render(self, index: int = 0, size: int = 256) -> np.ndarray:
        """RGB ``(size, size, 3)`` uint8 image of env ``index``'s current state (no OpenGL needed)."""
        if not 0 <= index < self.num_envs:
            raise ValueError(f"index must be in 0..{self.num_envs - 1}, got {index}")
        return render_state(self.task, self._current[index], size=size, extent=self.workspace)

    def _checked_states(self, states: torch.Tensor, name: str, batch: int | None) -> torch.Tensor:
        expected = (self.task.scene.num_bodies, 6)
        states = torch.as_tensor(states)
        if states.ndim != 3 or tuple(states.shape[1:]) != expected or (batch is not None and states.shape[0] != batch):
            lead = "M" if batch is None else str(batch)
            raise ValueError(f"{name} must have shape ({lead}, {expected[0]}, {expected[1]}), got {tuple(states.shape)}")
        states = states.to("cpu", torch.float64)
        if not torch.isfinite(states).all():
            raise ValueError(f"{name} must be finite")
        if not self.task.admissible(states).all():
            raise ValueError(f"{name} holds states whose bodies overlap or whose hinges are open "
                             "(task.admissible)")
        return states

    def _checked_continuous(self, action: torch.Tensor) -> torch.Tensor:
        action = action.reshape(self.num_envs, 4).to(torch.float64)
        bound = torch.tensor([self.workspace, self.workspace, self.push_stride, self.push_stride], dtype=torch.float64)
        if not torch.isfinite(action).all() or (action.abs() > bound * (1 + 1e-6)).any():
            raise ValueError(f"continuous actions (x, y, dx, dy) must lie in ±{bound.tolist()}")
        return action


def _integer_at_least(**values: tuple[int, int]) -> None:
    for name, (v, low) in values.items():
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")


def _check_seed(seed) -> None:
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0):
        raise ValueError(f"seed must be None or an integer >= 0, got {seed!r}")

