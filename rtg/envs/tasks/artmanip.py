"""ArtManip (paper §5.1): push a chain of hinged links into an S-shaped target pose."""

from __future__ import annotations

import dataclasses
import math

import torch

from rtg.envs.goal_geometry import rigid_align
from rtg.envs.tasks.base import GoalRegion, Task, positive, uniform_in_disc
from rtg.sim import Scene
from rtg.sim.catalog import hinged_chain

__all__ = ["ArtManip", "chain_poses"]


def chain_poses(centroid: torch.Tensor, heading: torch.Tensor, joint_angles: torch.Tensor, length: float) -> torch.Tensor:
    """Poses ``(B, L, 3)`` of a hinged chain from its centroid ``(B, 2)``, the first link's angle
    ``(B,)`` and the relative joint angles ``(B, L-1)``; consecutive links meet end to end.

    Example:
        >>> import torch
        >>> p = chain_poses(torch.zeros(1, 2), torch.zeros(1), torch.zeros(1, 2), 1.0)
        >>> p[0, :, 0].tolist()                                    # a straight chain of 3 links
        [-1.0, 0.0, 1.0]
    """
    angles = torch.cat([heading[:, None], heading[:, None] + torch.cumsum(joint_angles, -1)], -1)
    half = 0.5 * length * torch.stack([torch.cos(angles), torch.sin(angles)], -1)  # (B, L, 2)
    steps = half[:, :-1] + half[:, 1:]
    centres = torch.cat([torch.zeros_like(steps[:, :1]), torch.cumsum(steps, 1)], 1)
    centres = centres - centres.mean(1, keepdim=True) + centroid[:, None]
    return torch.cat([centres, angles[..., None]], -1)


@dataclasses.dataclass(kw_only=True)
class ArtManip(Task):
    """A chain of ``links`` hinged boxes (free hinges) to be pushed into an S-shaped pose.

    Reward: every link centre within ``tolerance`` of its target. I-HER: the same test after the
    target is moved by the least-squares rigid transform onto the link centres (Kabsch), i.e. the
    pose matters up to where and how the S lies. The target S bends the first joints by
    ``+bend`` and the last by ``-bend`` about the centroid ``target_centroid``, heading 0.
    p(s0): a gently bent chain (joint angles uniform in ±``spawn_bend``), centroid uniform in a
    disc of radius ``spawn_radius``, heading uniform in ±``spawn_heading``; domain randomisation
    shifts the whole chain (each link by the same offset, so the hinges hold).

    Example:
        >>> import torch
        >>> task = ArtManip()
        >>> s = task.sample_goal_states(2, torch.Generator().manual_seed(0))
        >>> task.reward(s).tolist(), task.reward_iher(s).tolist()
        ([True, True], [True, True])
    """

    name = "artmanip"
    links: int = 6
    link_length: float = 0.9
    link_width: float = 0.4
    bend: float = 1.1
    tolerance: float = 0.35
    target_centroid: tuple[float, float] = (0.0, 0.0)
    spawn_radius: float = 1.5
    spawn_heading: float = math.pi / 4
    spawn_bend: float = 0.3

    def __post_init__(self) -> None:
        if int(self.links) != self.links or self.links < 2:
            raise ValueError(f"links must be an integer >= 2, got {self.links!r}")
        positive(link_length=self.link_length, link_width=self.link_width, tolerance=self.tolerance,
                 spawn_radius=self.spawn_radius)
        super().__post_init__()
        self.target = chain_poses(torch.tensor([self.target_centroid], dtype=torch.float64),
                                  torch.zeros(1, dtype=torch.float64), self._target_joints()[None],
                                  self.link_length)[0]  # (L, 3)
        if self.overlaps(self._at_rest(self.target[None])).any():
            raise ValueError(f"bend={self.bend} folds the target chain onto itself")

    def _target_joints(self) -> torch.Tensor:
        middle = (self.links - 2) / 2  # joints before the middle bend one way, after it the other
        signs = torch.tensor([float(middle > k) - float(k > middle) for k in range(self.links - 1)],
                             dtype=torch.float64)
        return self.bend * signs

    def build_scene(self) -> Scene:
        return hinged_chain(self.links, self.link_length, self.link_width)

    def reward(self, state: torch.Tensor) -> torch.Tensor:
        target = self.target[:, :2].to(state)
        return ((state[..., 1:, :2] - target).norm(dim=-1) <= self.tolerance).all(-1)

    def reward_iher(self, state: torch.Tensor) -> torch.Tensor:
        centres = state[..., 1:, :2]
        moved = rigid_align(centres, self.target[:, :2].to(state).expand_as(centres))
        return ((centres - moved).norm(dim=-1) <= self.tolerance).all(-1)

    def goal_regions(self) -> list[GoalRegion]:
        return [GoalRegion(tuple(c.tolist()), self.tolerance, 0) for c in self.target[:, :2]]

    def _sample_initial(self, n: int, generator: torch.Generator) -> torch.Tensor:
        f64 = torch.float64
        centroid = uniform_in_disc(n, (0.0, 0.0), self.spawn_radius, generator)
        heading = (torch.rand(n, generator=generator, dtype=f64) * 2 - 1) * self.spawn_heading
        joints = (torch.rand(n, self.links - 1, generator=generator, dtype=f64) * 2 - 1) * self.spawn_bend
        return self._at_rest(chain_poses(centroid, heading, joints, self.link_length))

    def _sample_goal(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """The target S, jittered (shift, turn, joint angles) and kept where every link is within tolerance."""
        f64 = torch.float64
        centroid = uniform_in_disc(n, self.target_centroid, 0.5 * self.tolerance, generator)
        heading = (torch.rand(n, generator=generator, dtype=f64) * 2 - 1) * 0.1
        noise = (torch.rand(n, self.links - 1, generator=generator, dtype=f64) * 2 - 1) * 0.1
        return self._at_rest(chain_poses(centroid, heading, self._target_joints() + noise, self.link_length))

    def _randomize(self, states: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        shift = (torch.rand(states.shape[0], 1, 2, generator=generator, dtype=states.dtype) * 2 - 1)
        out = states.clone()
        out[:, 1:, :2] += self.domain_randomization * shift
        return out
