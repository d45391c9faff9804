"""Data for the paper's baselines (§5.2, App. D): random-exploration transitions, I-HER relabelling;
and a scripted reference policy that calibrates the tasks from above."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict

import rtg
from rtg.envs.dynamics import DIRECTIONS
from rtg.envs.tasks import Task

__all__ = ["home_directions", "iher_rewards", "push_home", "random_transitions", "scripted_transitions"]


def home_directions(task: Task, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per object of ``state (B, N, 6)``: the discrete push direction nearest to its goal disc's
    centre ``(B, n_objects)`` and how far its centre lies outside that disc ``(B, n_objects)``.

    For tasks whose goal is one disc per object label (Gathering, Sorting).
    """
    regions = {r.label: r for r in task.goal_regions()}
    if any(label not in regions for label in task.labels):
        raise ValueError(f"{task.name} has no goal disc for every object label")
    centre = state.new_tensor([regions[label].centre for label in task.labels])
    radius = state.new_tensor([regions[label].radius for label in task.labels])
    offset = centre - state[..., 1:, :2]
    angle = torch.atan2(offset[..., 1], offset[..., 0]) % (2 * math.pi)
    return torch.round(angle / (2 * math.pi / DIRECTIONS)).long() % DIRECTIONS, offset.norm(dim=-1) - radius


def push_home(task: Task, state: torch.Tensor) -> torch.Tensor:
    """``(B,)`` discrete actions of the scripted reference policy: push the object farthest outside
    its goal disc along the direction nearest to the disc's centre (Gathering, Sorting).

    Example:
        >>> import torch, rtg
        >>> task = rtg.make_env("gathering").task
        >>> s = task.sample_goal_states(1, torch.Generator().manual_seed(0))
        >>> s[0, 3, :2] = torch.tensor([5.0, 0.0])     # object 2 far out along +x
        >>> push_home(task, s).tolist()                # object 2 (actions 16..23), direction 4 (-x)
        [20]
    """
    direction, outside = home_directions(task, state)
    obj = outside.argmax(-1)
    return obj * DIRECTIONS + direction.gather(-1, obj[:, None])[:, 0]


def random_transitions(task: str, count: int, seed: int = 0, num_envs: int = 64,
                       action_mode: str = "discrete") -> TensorDict:
    """``count`` transitions of the uniform random policy from p(s0), in the layout ``env.step`` writes
    (discrete actions, or uniform (x, y, Δx, Δy) in the action box with ``action_mode="continuous"``).

    The "equal-size random-exploration offline dataset" baseline: the same mixer and reset pool
    as RTG, with these transitions in place of the RTG dataset.

    Example:
        >>> data = random_transitions("gathering", 10, num_envs=4)
        >>> data.batch_size, bool(data["next", "reward"].sum() == 0)
        (torch.Size([10]), True)
    """
    env = rtg.make_env(task, num_envs=num_envs, seed=seed, action_mode=action_mode)
    gen = torch.Generator().manual_seed(seed)
    box = env.action_spec_unbatched.space if action_mode == "continuous" else None

    def choose(td: TensorDict) -> torch.Tensor:
        if box is None:
            return torch.randint(env.num_actions, (num_envs,), generator=gen)
        return box.low + (box.high - box.low) * torch.rand(num_envs, box.low.shape[-1], generator=gen)

    return _rollouts(env, count, choose)


def scripted_transitions(task: str, count: int, seed: int = 0, num_envs: int = 64,
                         epsilon: float = 0.3) -> TensorDict:
    """``count`` transitions of :func:`push_home` from p(s0), each action replaced by a uniform random
    one with probability ``epsilon``, in the layout ``env.step`` writes.

    An ablation of the data, not of the method: demonstrations that cover the whole way from the
    start states to the goal, used like the RTG dataset (mixer and reset pool). What a learner
    makes of them bounds what better RTG coverage can buy.

    Example:
        >>> data = scripted_transitions("gathering", 10, num_envs=4, epsilon=0.0)
        >>> data.batch_size
        torch.Size([10])
    """
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
    env = rtg.make_env(task, num_envs=num_envs, seed=seed)
    gen = torch.Generator().manual_seed(seed)

    def choose(td: TensorDict) -> torch.Tensor:
        action = push_home(env.task, td["state"])
        explore = torch.rand(num_envs, generator=gen) < epsilon
        return torch.where(explore, torch.randint(env.num_actions, (num_envs,), generator=gen), action)

    return _rollouts(env, count, choose)


def _rollouts(env, count: int, choose) -> TensorDict:
    """The first ``count`` transitions of ``env`` (resetting finished episodes) under ``choose(td)``."""
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    td, parts, total = env.reset(), [], 0
    while total < count:
        td["action"] = choose(td)
        out, td = env.step_and_maybe_reset(td)
        parts.append(out.exclude("step_count", "object_displacement", "push_valid", "done", "terminated", "truncated"))
        total += env.num_envs
    return torch.cat(parts)[:count]


def iher_rewards(env, data: TensorDict) -> TensorDict:
    """``data`` with ``("next", "reward")`` replaced by the implicit-HER reward of the next state.

    ``terminated`` stays the true success, so episodes end only on true success (paper App. D).
    """
    data.set(("next", "reward"), env.task.reward_iher(data["next", "state"]).to(torch.float32)[:, None])
    return data
