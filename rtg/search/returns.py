"""What each RTG transition is worth: replay its chain of pushes forward and count the pushes to the goal.

Every transition of :func:`rtg.search.beam_search` was generated while reversing from a node whose
own chain of pushes (its ``parent`` links) leads to the goal. Replaying that open-loop sequence of
pushes from the transition's true next state, through the env's own dynamics, says exactly whether,
and after how many pushes, it reaches the goal. The dynamics are deterministic, so a transition
``(s, a)`` that reaches the goal in ``k`` pushes (its own included) has ``Q*(s, a) >= γ^(k-1)``
under the sparse 0/1 reward: a lower bound that Q learning can use from its first step instead of
waiting for the value to back up ``k`` target updates (``recipes/train.py --return-bound``).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from tqdm import tqdm

from rtg.envs.dynamics import decode_discrete
from rtg.envs.push_env import PushEnv

__all__ = ["pushes_to_goal", "return_lower_bound"]


@torch.no_grad()
def pushes_to_goal(env: PushEnv, data: TensorDict, chunk: int = 8192, progress: bool = False,
                   rows: torch.Tensor | None = None) -> torch.Tensor:
    """``(n,)`` int64: pushes from ``data["state"]`` to the goal along each transition's chain, or -1.

    Row i's own push comes first (1 when its next state is rewarded); then the pushes of
    ``parent[i]``, ``parent[parent[i]]``, … are replayed from the true next state through
    ``env.dynamics`` until the task's reward fires (the count so far) or the chain ends (-1).

    Args:
        env: an env of the dataset's task (only its dynamics and task are used); the actions are replayed as
            their dtype says (an index: discrete; floats: the continuous push).
        data: transitions with ``state``, ``action``, ``parent``, ``("next", "state")``, ``("next", "reward")``.
        chunk: states stepped per batched dynamics call.
        progress: show a progress bar over chain steps.
        rows: only these rows' chains (indices into ``data``; their ancestors are read from all of it);
            the result then has one entry per row given.

    Example:
        >>> import torch, rtg
        >>> from rtg.search import beam_search
        >>> env = rtg.make_env("gathering", seed=0)
        >>> g = torch.Generator().manual_seed(0)
        >>> data = beam_search(env, env.task.sample_goal_states(1, g), env.task.sample_initial_states(1, g),
        ...                    breadth=2, depth=2)
        >>> k = pushes_to_goal(env, data)
        >>> bool(((k == 1) == (data["next", "reward"][:, 0] > 0)).all())
        True
    """
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    parent, action = data["parent"], data["action"]
    rows = torch.arange(data.batch_size[0]) if rows is None else rows
    pushes = torch.where(data["next", "reward"].reshape(-1)[rows] > 0, 1, -1)
    state = data["next", "state"][rows].clone()
    ancestor = parent[rows].clone()
    count = 1
    bar = tqdm(desc="replaying RTG chains", unit="push", disable=not progress)
    while True:
        active = ((pushes < 0) & (ancestor >= 0)).nonzero().squeeze(-1)
        if not len(active):
            break
        count += 1
        for part in active.split(chunk):
            out = _push(env, state[part], action[ancestor[part]])
            state[part] = out.state
            pushes[part[env.task.reward(out.state)]] = count
            ancestor[part] = parent[ancestor[part]]
        bar.update(1)
    bar.close()
    return pushes


def return_lower_bound(pushes: torch.Tensor, gamma: float) -> torch.Tensor:
    """``(n,)`` float32: ``γ^(k-1)`` for rows that reach the goal in ``k >= 1`` pushes, 0 for the others (-1)."""
    if not 0.0 < gamma < 1.0:
        raise ValueError(f"gamma must be in (0, 1), got {gamma}")
    return torch.where(pushes > 0, gamma ** (pushes.clamp_min(1) - 1).double(), 0.0).float()


def _push(env: PushEnv, state: torch.Tensor, action: torch.Tensor):
    """``env.dynamics``' push of ``action`` from ``state``: a discrete action's index, or a continuous
    ``(x, y, Δx, Δy)``."""
    if action.dtype.is_floating_point:
        return env.dynamics.continuous(state, action[:, :2].double(), action[:, 2:].double())
    return env.dynamics.discrete(state, *decode_discrete(action, env.task.num_objects))
