"""Gathering (paper §5.1): push every object's centre into one goal disc."""

from __future__ import annotations

import dataclasses

import torch

from rtg.envs.goal_geometry import min_enclosing_circle
from rtg.envs.tasks.base import GoalRegion, ScatteredObjects, positive, uniform_in_disc
from rtg.sim.placement import place_bodies

__all__ = ["Gathering"]


@dataclasses.dataclass(kw_only=True)
class Gathering(ScatteredObjects):
    """All six mixed objects (square, disk, triangle, bar, pentagon, quad) into one disc.

    Reward: every object centre within ``goal_radius`` of ``goal_centre``. I-HER: the smallest
    circle holding every centre has radius <= ``goal_radius`` (the goal moved to fit).
    p(s0): collision-free uniform placements with centres in a square of half width ``spawn_half_width``.

    Example:
        >>> import torch
        >>> task = Gathering()
        >>> s = task.sample_goal_states(2, torch.Generator().manual_seed(0))
        >>> task.reward(s).tolist(), task.reward_iher(s).tolist()
        ([True, True], [True, True])
    """

    name = "gathering"
    goal_centre: tuple[float, float] = (0.0, 0.0)
    goal_radius: float = 1.6

    def __post_init__(self) -> None:
        positive(goal_radius=self.goal_radius)
        super().__post_init__()

    def reward(self, state: torch.Tensor) -> torch.Tensor:
        centre = state.new_tensor(self.goal_centre)
        return ((state[..., 1:, :2] - centre).norm(dim=-1) <= self.goal_radius).all(-1)

    def reward_iher(self, state: torch.Tensor) -> torch.Tensor:
        return min_enclosing_circle(state[..., 1:, :2])[1] <= self.goal_radius

    def goal_regions(self) -> list[GoalRegion]:
        return [GoalRegion(self.goal_centre, self.goal_radius, 0)]

    def _sample_goal(self, n: int, generator: torch.Generator) -> torch.Tensor:
        def disc(body: int, m: int, gen: torch.Generator) -> torch.Tensor:
            return uniform_in_disc(m, self.goal_centre, self.goal_radius, gen)

        return place_bodies(self.geometry, n, generator, disc, self.clearance)
