"""Data for the paper's baselines (§5.2, App. D): random-exploration transitions, I-HER relabelling."""

from __future__ import annotations

import torch
from tensordict import TensorDict

import rtg

__all__ = ["iher_rewards", "random_transitions"]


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
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    env = rtg.make_env(task, num_envs=num_envs, seed=seed, action_mode=action_mode)
    gen = torch.Generator().manual_seed(seed)
    td, parts, total = env.reset(), [], 0
    box = env.action_spec_unbatched.space if action_mode == "continuous" else None
    while total < count:
        if box is None:
            td["action"] = torch.randint(env.num_actions, (num_envs,), generator=gen)
        else:  # uniform in the action box
            td["action"] = box.low + (box.high - box.low) * torch.rand(num_envs, box.low.shape[-1], generator=gen)
        out, td = env.step_and_maybe_reset(td)
        parts.append(out.exclude("step_count", "object_displacement", "push_valid", "done", "terminated", "truncated"))
        total += num_envs
    return torch.cat(parts)[:count]


def iher_rewards(env, data: TensorDict) -> TensorDict:
    """``data`` with ``("next", "reward")`` replaced by the implicit-HER reward of the next state.

    ``terminated`` stays the true success, so episodes end only on true success (paper App. D).
    """
    data.set(("next", "reward"), env.task.reward_iher(data["next", "state"]).to(torch.float32)[:, None])
    return data
