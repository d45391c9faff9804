"""Start-state curricula of the reset-to-state baselines: RCG and Backplay (paper §5.2, Fig. 8).

Both are a sequence of reset pools, easiest first. The env starts every episode from the current
stage's pool until the recent episodes succeed often enough, then moves on to the next stage; after
the last stage it starts from the task's p(s0). What differs is where the pools come from:

- Reverse Curriculum Generation (Florensa et al., 2017): Brownian starts, i.e. states visited by
  uniformly random pushes from goal states (the random actions are our discrete pushes); stage i holds those
  with ``r(s) < ε_i``, r the beam search's ranking function measured to the goal state the walk began at.
- Backplay (Resnick et al., 2018): one demonstration, here an RTG chain into the goal; stage j starts
  from its states j … j + width − 1 pushes before the goal, so the start window moves back one push
  per stage.
"""

from __future__ import annotations

from collections import deque

import torch
from tensordict import TensorDict

from rtg.envs.push_env import PushEnv
from rtg.search.beam import rank

__all__ = ["StartCurriculum", "backplay_stages", "rcg_stages"]


class StartCurriculum:
    """Reset pools used one after another, advanced on the success of recent training episodes.

    Args:
        env: the training env; its reset pool is set to the current stage (fraction 1), and removed
            after the last stage.
        stages: reset pools ``(M_i, N, 6)``, easiest first.
        threshold: success rate over the last ``window`` finished episodes that advances a stage.
        window: finished episodes the success rate is taken over (counted afresh in each stage).

    Episodes still running when a stage advances count towards the next stage.

    Example:
        >>> import torch, rtg
        >>> env = rtg.make_env("gathering", num_envs=2, seed=0)
        >>> near, far = env.task.sample_goal_states(3), env.task.sample_initial_states(3)
        >>> cur = StartCurriculum(env, [near, far], threshold=0.5, window=2)
        >>> cur.record(torch.tensor([True, True]), torch.tensor([True, False]))   # 1 of 2 succeeded
        True
        >>> cur.stage
        1
    """

    def __init__(self, env: PushEnv, stages: list[torch.Tensor], threshold: float = 0.5, window: int = 100):
        if not stages:
            raise ValueError("stages must hold at least one reset pool")
        if not 0.0 < threshold <= 1.0:
            raise ValueError(f"threshold must be in (0, 1], got {threshold!r}")
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window!r}")
        self.env, self.stages, self.threshold = env, stages, float(threshold)
        self.stage = 0
        self._results: deque[bool] = deque(maxlen=window)
        self._apply()

    @property
    def finished(self) -> bool:
        """Whether every stage is passed (the env now starts from p(s0))."""
        return self.stage >= len(self.stages)

    def record(self, done: torch.Tensor, success: torch.Tensor) -> bool:
        """Count the episodes that ended (``done``, ``(num_envs,)`` bool) and which succeeded;
        returns whether this advanced the stage."""
        if self.finished:
            return False
        self._results.extend(success[done].tolist())
        full = len(self._results) == self._results.maxlen
        if not (full and sum(self._results) >= self.threshold * len(self._results)):
            return False
        self.stage += 1
        self._results.clear()
        self._apply()
        return True

    def _apply(self) -> None:
        self.env.set_reset_pool(None if self.finished else self.stages[self.stage], fraction=1.0)

    def state_dict(self) -> dict:
        return {"stage": self.stage, "results": list(self._results)}

    def load_state_dict(self, state: dict) -> None:
        self.stage = state["stage"]
        self._results.clear()
        self._results.extend(state["results"])
        self._apply()


def rcg_stages(env: PushEnv, epsilons: tuple[float, ...] = (2.0, 4.0, 6.0, 8.0), walks: int = 64,
               walk_length: int = 20, seed: int = 0) -> list[torch.Tensor]:
    """RCG's start pools: Brownian starts from goal states, stage i those with ``r(s) < ε_i``.

    ``walks`` random walks of ``walk_length`` uniformly random pushes start from sampled goal states
    (in ``env``, which is reset and stepped); every visited state that is not already a success
    is a candidate start, and its r is measured to the goal state its walk began at.

    Raises:
        ValueError: if the epsilons are not increasing and positive, or a stage would be empty.
    """
    if not epsilons or any(b <= a for a, b in zip(epsilons, epsilons[1:])) or epsilons[0] <= 0:
        raise ValueError(f"epsilons must be positive and increasing, got {epsilons!r}")
    if walks < 1 or walk_length < 1:
        raise ValueError(f"walks and walk_length must be >= 1, got {walks}, {walk_length}")
    gen = torch.Generator().manual_seed(seed)
    goals = env.task.sample_goal_states(env.num_envs * -(-walks // env.num_envs), gen)
    visited, origin = [], []
    for chunk in goals.split(env.num_envs):
        td = env.reset(TensorDict({"state": chunk}, [env.num_envs]), set_state=True)
        for _ in range(walk_length):
            td["action"] = torch.randint(env.num_actions, (env.num_envs,), generator=gen)
            td = env.step(td)["next"]
            visited.append(td["state"])
            origin.append(chunk)
    states, start = torch.cat(visited), torch.cat(origin)
    keep = ~env.task.reward(states)
    states, r = states[keep], rank(states[keep], start[keep])
    stages = [states[r < eps] for eps in epsilons]
    for eps, pool in zip(epsilons, stages):
        if pool.shape[0] == 0:
            raise ValueError(f"no Brownian start has r(s) < {eps}; raise epsilons or walk_length")
    return stages


def backplay_stages(demonstration: torch.Tensor, width: int = 2) -> list[torch.Tensor]:
    """Backplay's start pools from one demonstration ``(T + 1, N, 6)`` that ends in the goal.

    Stage j (j = 1 … T) holds the states j … j + width − 1 pushes before the end (the goal itself
    is never a start).

    Example:
        >>> demo = torch.arange(5.0)[:, None, None].expand(5, 2, 6)   # states 0 … 4, 4 is the goal
        >>> [s[:, 0, 0].tolist() for s in backplay_stages(demo, width=2)]
        [[2.0, 3.0], [1.0, 2.0], [0.0, 1.0], [0.0]]
    """
    if demonstration.ndim != 3 or demonstration.shape[0] < 2:
        raise ValueError(f"demonstration must be (T + 1, N, 6) with T >= 1, got {tuple(demonstration.shape)}")
    if width < 1:
        raise ValueError(f"width must be >= 1, got {width!r}")
    end = demonstration.shape[0] - 1
    return [demonstration[max(end - j - width + 1, 0):end - j + 1] for j in range(1, end + 1)]
