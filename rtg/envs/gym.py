"""Gymnasium adapter: one env of a :class:`~rtg.envs.PushEnv` behind the ``gymnasium.Env`` API.

Registered as ``rtg/Gathering-v0``, ``rtg/Sorting-v0`` and ``rtg/ArtManip-v0`` (and their
``-continuous`` variants) when :mod:`rtg` is imported; ``gymnasium.make("rtg:rtg/Gathering-v0")``
imports it on demand.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict

from rtg.envs.factory import make_env

__all__ = ["GYM_IDS", "PushGymEnv", "register_envs"]

GYM_IDS = {"gathering": "rtg/Gathering-v0", "sorting": "rtg/Sorting-v0", "artmanip": "rtg/ArtManip-v0"}


class PushGymEnv(gymnasium.Env):
    """A single pushing env with ``Discrete`` (or ``Box``) actions.

    ``info`` carries ``"is_success"`` (the sparse reward), ``"state"`` (the simulator state) and
    ``"push_valid"``; ``reset(options={"state": s})`` starts from a given ``(N, 6)`` state.
    Episodes terminate on success and truncate at the horizon (60).

    Example:
        >>> import gymnasium, rtg
        >>> env = gymnasium.make("rtg/Gathering-v0")
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, env.action_space
        ((24,), Discrete(48))
    """

    metadata = {"render_modes": ("rgb_array",), "render_fps": 4}  # noqa: RUF012 (gymnasium reads a dict)

    def __init__(self, task: str = "gathering", render_mode: str | None = None, action_mode: str = "discrete",
                 **overrides):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.env = make_env(task, num_envs=1, action_mode=action_mode, **overrides)
        self.render_mode = render_mode
        size = self.env.task.observation_size
        self.observation_space = spaces.Box(-np.inf, np.inf, (size,), np.float32)
        if action_mode == "discrete":
            self.action_space = spaces.Discrete(self.env.num_actions)
        else:
            spec = self.env.action_spec
            self.action_space = spaces.Box(spec.space.low[0].numpy(), spec.space.high[0].numpy(), (4,), np.float32)
        self._td: TensorDict | None = None
        self._ended = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.set_seed(seed)
        options = options or {}
        unknown = set(options) - {"state"}
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; allowed: ['state']")
        if "state" in options:
            state = torch.as_tensor(np.asarray(options["state"]), dtype=torch.float64)[None]
            self._td = self.env.reset(TensorDict({"state": state}, [1]), set_state=True)
        else:
            self._td = self.env.reset()
        self._ended = False
        return self._obs(self._td), self._info(self._td)

    def step(self, action):
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        if self._ended:
            raise RuntimeError("the episode has ended (terminated or truncated); call reset() before step()")
        discrete = isinstance(self.action_space, spaces.Discrete)
        given = np.asarray(action) if discrete else np.asarray(action, dtype=self.action_space.dtype)
        if not self.action_space.contains(given):  # (a discrete action must be an integer: 3.7 is not 3)
            raise ValueError(f"action must lie in {self.action_space}, got {action!r}")
        dtype = torch.int64 if discrete else torch.float32
        self._td["action"] = torch.as_tensor(np.asarray(action), dtype=dtype).reshape(self.env.action_spec.shape)
        out = self.env.step(self._td)["next"]
        self._td = out
        self._ended = bool(out["done"][0, 0])
        reward = float(out["reward"][0, 0])
        return (self._obs(out), reward, bool(out["terminated"][0, 0]), bool(out["truncated"][0, 0]),
                self._info(out))

    def render(self):
        return self.env.render(0) if self.render_mode == "rgb_array" else None

    @staticmethod
    def _obs(td: TensorDict) -> np.ndarray:
        return td["observation"][0].cpu().numpy()

    def _info(self, td: TensorDict) -> dict:
        state = td["state"][0].cpu()
        return {"is_success": bool(self.env.task.reward(state)), "state": state.numpy(),
                "push_valid": bool(td["push_valid"][0, 0])}


def register_envs() -> None:
    """Register the Gymnasium ids (idempotent)."""
    for task, env_id in GYM_IDS.items():
        for suffix, mode in (("", "discrete"), ("-continuous", "continuous")):
            name = env_id.replace("-v0", f"{suffix}-v0")
            if name not in gymnasium.registry:
                gymnasium.register(name, entry_point=PushGymEnv, kwargs={"task": task, "action_mode": mode},
                                   max_episode_steps=None)
