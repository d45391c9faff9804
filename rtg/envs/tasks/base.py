"""What every pushing task provides: a scene, a sparse reward, its implicit-HER form, and samplers.

A task is a small dataclass of geometric parameters (what ``rtg.make_env(task, **overrides)``
overrides) that builds its :class:`~rtg.sim.Scene` and answers questions about batches of states
``(..., N, 6)`` (body 0 the pusher, bodies 1.. the objects). It knows nothing of TorchRL.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from typing import NamedTuple

import torch

from rtg.sim import Scene, Simulator
from rtg.sim.catalog import mixed_scene
from rtg.sim.placement import PARKED, hinge_separation, overlapping_pairs, random_placements

__all__ = ["HINGE_TOLERANCE", "GoalRegion", "ScatteredObjects", "Task", "uniform_in_disc"]

# largest hinge anchor separation of a state a task admits: pushes leave ~1e-6 (the stiff penalty's
# stretch under the pusher force), a torn chain 0.1–1
HINGE_TOLERANCE = 1e-3


class GoalRegion(NamedTuple):
    """A disc drawn by the renderer: ``centre (2,)``, ``radius``, and which label it belongs to."""

    centre: tuple[float, float]
    radius: float
    label: int


@dataclasses.dataclass(kw_only=True)
class Task(ABC):
    """Base class of the pushing tasks.

    Args:
        domain_randomization: half width of a uniform perturbation added to every object's
            position in the initial states (paper App. D: 0.5 / 1.0 / 0.5); 0 disables it.
        clearance: minimum gap between bodies in sampled states.
    """

    name = "task"
    domain_randomization: float = 0.0
    clearance: float = 0.05

    def __post_init__(self) -> None:
        _non_negative(domain_randomization=self.domain_randomization, clearance=self.clearance)
        self.scene = self.build_scene()
        self.geometry = Simulator(self.scene)  # for exact overlap tests and placements only

    @property
    def num_objects(self) -> int:
        """Objects the robot can push (every body except the pusher)."""
        return self.scene.num_bodies - 1

    @property
    def labels(self) -> tuple[int, ...]:
        """Per-object label (Sorting's groups; 0 everywhere else), used by rewards and the renderer."""
        return (0,) * self.num_objects

    @abstractmethod
    def build_scene(self) -> Scene:
        """The scene: body 0 the pusher, then the objects."""

    @abstractmethod
    def reward(self, state: torch.Tensor) -> torch.Tensor:
        """``(...)`` bool: whether each state is in the goal set (the sparse reward)."""

    @abstractmethod
    def reward_iher(self, state: torch.Tensor) -> torch.Tensor:
        """``(...)`` bool: the implicit-HER reward, the reward maximised over goal placements."""

    @abstractmethod
    def goal_regions(self) -> list[GoalRegion]:
        """The goal discs, for drawing."""

    @abstractmethod
    def _sample_initial(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """``n`` collision-free states from the nominal p(s0) (before domain randomisation)."""

    @abstractmethod
    def _sample_goal(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """``n`` collision-free candidate states inside the goal set."""

    def sample_initial_states(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``(n, N, 6)`` float64 states drawn from p(s0): collision-free, at rest, not already solved.

        Example:
            >>> import torch, rtg
            >>> task = rtg.make_env("gathering").task
            >>> s = task.sample_initial_states(4, torch.Generator().manual_seed(0))
            >>> tuple(s.shape), bool(task.reward(s).any())
            ((4, 7, 6), False)
        """
        return self._rejection(n, generator, self._initial_with_randomization, lambda s: ~self.reward(s))

    def sample_goal_states(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``(n, N, 6)`` float64 collision-free states at rest with reward 1 (where RTG starts).

        Example:
            >>> import torch, rtg
            >>> task = rtg.make_env("sorting").task
            >>> bool(task.reward(task.sample_goal_states(3, torch.Generator().manual_seed(0))).all())
            True
        """
        return self._rejection(n, generator, self._sample_goal, self.reward)

    def observation(self, state: torch.Tensor) -> torch.Tensor:
        """``(..., 4 · n_objects)`` float32 policy input: ``(x, y, cos θ, sin θ)`` per object."""
        obj = state[..., 1:, :]
        feats = torch.stack([obj[..., 0], obj[..., 1], torch.cos(obj[..., 2]), torch.sin(obj[..., 2])], -1)
        return feats.flatten(-2).to(torch.float32)

    @property
    def observation_size(self) -> int:
        return 4 * self.num_objects

    def overlaps(self, state: torch.Tensor) -> torch.Tensor:
        """``(B,)`` bool: whether any collision pair of each state overlaps (exact test)."""
        return overlapping_pairs(self.geometry, state).any(-1)

    def hinge_separation(self, state: torch.Tensor) -> torch.Tensor:
        """``(B, J)`` distance between the two anchors of each hinge (``J = 0`` without hinges)."""
        return hinge_separation(self.scene, state)

    def admissible(self, state: torch.Tensor) -> torch.Tensor:
        """``(B,)`` bool: whether each state is one the task's episodes can be in: no two bodies
        overlap and every hinge is closed within :data:`HINGE_TOLERANCE`.

        Example:
            >>> import torch, rtg
            >>> task = rtg.make_env("artmanip").task
            >>> s = task.sample_goal_states(2, torch.Generator().manual_seed(0))
            >>> torn = s.clone(); torn[:, 1, 0] -= 0.5                 # the first link pulled off the chain
            >>> task.admissible(torch.cat([s, torn])).tolist()
            [True, True, False, False]
        """
        return ~self.overlaps(state) & (self.hinge_separation(state) <= HINGE_TOLERANCE).all(-1)

    def _initial_with_randomization(self, n: int, generator: torch.Generator) -> torch.Tensor:
        states = self._sample_initial(n, generator)
        if self.domain_randomization > 0:
            states = self._randomize(states, generator)
        return states

    def _randomize(self, states: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """Shift each object by U(−δ, δ)² (redrawn where the shift makes bodies overlap)."""
        out, todo = states.clone(), torch.arange(states.shape[0])
        for _ in range(1000):
            shift = (torch.rand(todo.numel(), self.num_objects, 2, generator=generator, dtype=states.dtype) * 2 - 1)
            cand = states[todo].clone()
            cand[:, 1:, :2] += self.domain_randomization * shift
            ok = ~self.overlaps(cand)
            out[todo[ok]] = cand[ok]
            todo = todo[~ok]
            if todo.numel() == 0:
                return out
        raise ValueError(f"domain_randomization={self.domain_randomization} keeps producing overlaps")

    def _rejection(self, n: int, generator, sample, accept) -> torch.Tensor:
        if int(n) != n or n < 0:
            raise ValueError(f"n must be a non-negative integer, got {n!r}")
        generator = torch.default_generator if generator is None else generator
        out = torch.empty(0, self.scene.num_bodies, 6, dtype=torch.float64)
        for _ in range(1000):
            if out.shape[0] >= n:
                return out[:n]
            cand = sample(max(n - out.shape[0], 1), generator)
            out = torch.cat([out, cand[accept(cand) & ~self.overlaps(cand)]])
        raise RuntimeError(f"{self.name}: rejection sampling accepted too few states; check the task parameters")

    @staticmethod
    def _at_rest(poses: torch.Tensor) -> torch.Tensor:
        """States ``(B, N, 6)`` from object poses ``(B, N-1, 3)``, the pusher parked."""
        b, k = poses.shape[:2]
        state = torch.zeros(b, k + 1, 6, dtype=torch.float64)
        state[:, 0, :2] = torch.tensor(PARKED, dtype=torch.float64)
        state[:, 1:, :3] = poses
        return state


@dataclasses.dataclass(kw_only=True)
class ScatteredObjects(Task, ABC):
    """Free objects of the mixed scene; p(s0) places them uniformly in a square of half width
    ``spawn_half_width`` (collision-free, random angles)."""

    spawn_half_width: float = 4.0

    def __post_init__(self) -> None:
        positive(spawn_half_width=self.spawn_half_width)
        super().__post_init__()

    def build_scene(self) -> Scene:
        return mixed_scene()

    def _sample_initial(self, n: int, generator: torch.Generator) -> torch.Tensor:
        return random_placements(self.geometry, n, generator, self.spawn_half_width, self.clearance)


def uniform_in_disc(count: int, centre: tuple[float, float], radius: float, generator: torch.Generator) -> torch.Tensor:
    """``(count, 2)`` points uniform in a disc."""
    r = radius * torch.sqrt(torch.rand(count, generator=generator, dtype=torch.float64))
    a = 2 * math.pi * torch.rand(count, generator=generator, dtype=torch.float64)
    return torch.stack([centre[0] + r * torch.cos(a), centre[1] + r * torch.sin(a)], -1)


def _non_negative(**values: float) -> None:
    for name, v in values.items():
        if not v >= 0:
            raise ValueError(f"{name} must be >= 0, got {v!r}")


def positive(**values: float) -> None:
    """Raise a ValueError naming the first argument that is not > 0."""
    for name, v in values.items():
        if not v > 0:
            raise ValueError(f"{name} must be > 0, got {v!r}")
