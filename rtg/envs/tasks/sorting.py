"""Sorting (paper §5.1): push two labelled groups of objects into their own goal discs."""

from __future__ import annotations

import dataclasses

import torch

from rtg.envs.goal_geometry import max_centre_separation
from rtg.envs.tasks.base import GoalRegion, ScatteredObjects, positive, uniform_in_disc
from rtg.sim.placement import place_bodies

__all__ = ["Sorting"]


@dataclasses.dataclass(kw_only=True)
class Sorting(ScatteredObjects):
    """The six mixed objects in two groups (``group_labels``), each into its own disc.

    Reward: every object of group g within ``goal_radius`` of ``goal_centres[g]``. I-HER: two
    circles of radius R, centres at least 2R apart, hold the two groups (both goals moved to fit).
    p(s0): collision-free uniform placements in a square of half width ``spawn_half_width``.

    Example:
        >>> import torch
        >>> task = Sorting()
        >>> s = task.sample_goal_states(2, torch.Generator().manual_seed(0))
        >>> s[:, 1:, 0] *= -1                          # mirror: each group lands in the other's disc
        >>> task.reward(s).tolist(), task.reward_iher(s).tolist()
        ([False, False], [True, True])
    """

    name = "sorting"
    group_labels: tuple[int, ...] = (0, 1, 0, 1, 0, 1)
    goal_centres: tuple[tuple[float, float], tuple[float, float]] = ((-2.5, 0.0), (2.5, 0.0))
    goal_radius: float = 1.25

    def __post_init__(self) -> None:
        positive(goal_radius=self.goal_radius)
        if sorted(set(self.group_labels)) != [0, 1]:
            raise ValueError(f"group_labels must use both labels 0 and 1 and nothing else, got {self.group_labels}")
        super().__post_init__()
        if len(self.group_labels) != self.num_objects:
            raise ValueError(f"group_labels must have one label per object ({self.num_objects}), "
                             f"got {len(self.group_labels)}")

    @property
    def labels(self) -> tuple[int, ...]:
        return tuple(self.group_labels)

    def _groups(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        labels = torch.tensor(self.group_labels, device=state.device)
        centres = state[..., 1:, :2]
        return centres[..., labels == 0, :], centres[..., labels == 1, :]

    def reward(self, state: torch.Tensor) -> torch.Tensor:
        goals = state.new_tensor(self.goal_centres)[torch.tensor(self.group_labels, device=state.device)]
        return ((state[..., 1:, :2] - goals).norm(dim=-1) <= self.goal_radius).all(-1)

    def reward_iher(self, state: torch.Tensor) -> torch.Tensor:
        a, b = self._groups(state)
        return max_centre_separation(a, b, self.goal_radius) >= 2 * self.goal_radius

    def goal_regions(self) -> list[GoalRegion]:
        return [GoalRegion(c, self.goal_radius, g) for g, c in enumerate(self.goal_centres)]

    def _sample_goal(self, n: int, generator: torch.Generator) -> torch.Tensor:
        def own_disc(body: int, m: int, gen: torch.Generator) -> torch.Tensor:
            return uniform_in_disc(m, self.goal_centres[self.group_labels[body - 1]], self.goal_radius, gen)

        return place_bodies(self.geometry, n, generator, own_disc, self.clearance)
