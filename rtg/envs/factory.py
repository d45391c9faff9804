"""``rtg.make_env``: build a task from its name and overrides, and the batched env around it."""

from __future__ import annotations

import dataclasses
import inspect

import torch

from rtg.envs.push_env import PushEnv
from rtg.envs.tasks import TASK_CLASSES

__all__ = ["TASKS", "make_env", "task_options"]

TASKS = tuple(TASK_CLASSES)
_ENV_OPTIONS = tuple(p for p in inspect.signature(PushEnv.__init__).parameters if p not in ("self", "task", "num_envs", "seed",
                                                                                    "device", "action_mode"))


def task_options(task: str) -> tuple[str, ...]:
    """The overridable parameters of ``task`` (its dataclass fields).

    Example:
        >>> task_options("gathering")
        ('domain_randomization', 'clearance', 'spawn_half_width', 'goal_centre', 'goal_radius')
    """
    _check_task(task)
    return tuple(f.name for f in dataclasses.fields(TASK_CLASSES[task]))


def make_env(
    task: str,
    num_envs: int = 1,
    seed: int | None = None,
    device: torch.device | str = "cpu",
    action_mode: str = "discrete",
    **overrides,
) -> PushEnv:
    """A batched TorchRL env for ``task`` (one of :data:`TASKS`), horizon 60, sparse reward.

    Args:
        task: ``"gathering"``, ``"sorting"`` or ``"artmanip"``.
        num_envs: batch size of the env.
        seed: seed of the env's generator.
        device: device of the TensorDicts.
        action_mode: ``"discrete"`` (48 pushes) or ``"continuous"`` (x, y, Δx, Δy).
        **overrides: task parameters (:func:`task_options`, e.g. ``goal_radius=2.0``,
            ``domain_randomization=0.5``) and env parameters of :class:`PushEnv` (``horizon``,
            ``push_stride``, ``substeps``, ``backend``, ``workspace``, ``physics``).

    Example:
        >>> import rtg
        >>> env = rtg.make_env("artmanip", num_envs=4, seed=0)
        >>> env.batch_size, env.num_actions
        (torch.Size([4]), 48)
    """
    _check_task(task)
    allowed = task_options(task)
    unknown = sorted(set(overrides) - set(allowed) - set(_ENV_OPTIONS))
    if unknown:
        raise ValueError(f"unknown override(s) {unknown} for task {task!r}; allowed: "
                         f"{sorted(allowed + _ENV_OPTIONS)}")
    task_kwargs = {k: v for k, v in overrides.items() if k in allowed}
    env_kwargs = {k: v for k, v in overrides.items() if k in _ENV_OPTIONS}
    return PushEnv(TASK_CLASSES[task](**task_kwargs), num_envs=num_envs, seed=seed, device=device,
                   action_mode=action_mode, **env_kwargs)


def _check_task(task: str) -> None:
    if task not in TASK_CLASSES:
        raise ValueError(f"task must be one of {TASKS}, got {task!r}")
