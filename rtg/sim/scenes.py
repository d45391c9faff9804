"""Ready-made scenes and collision-free random placements (used by the demo, benchmarks and tests).

Example:
    >>> import torch
    >>> from rtg.sim import Simulator
    >>> sim = Simulator(mixed_scene())
    >>> s = random_placements(sim, 4, torch.Generator().manual_seed(0))
    >>> tuple(s.shape)
    (4, 7, 6)
"""

from __future__ import annotations

import math

import torch

from rtg.sim.geometry import Polygon, polygons_overlap, rectangle, regular_polygon
from rtg.sim.scene import Hinge, Scene

__all__ = ["pusher_polygon", "mixed_scene", "hinged_chain", "random_placements", "overlapping_pairs"]


def pusher_polygon(radius: float = 0.25, density: float = 50.0) -> Polygon:
    """The pusher: a heavy 12-gon (heavy so that it tracks its path when it meets resistance)."""
    return regular_polygon(12, radius, density=density)


def mixed_scene() -> Scene:
    """The pusher and six mixed convex objects: square, 12-gon disk, triangle, bar, pentagon, quad."""
    return Scene([
        pusher_polygon(),
        rectangle(1.0, 1.0),
        regular_polygon(12, 0.55),
        regular_polygon(3, 0.7),
        rectangle(1.4, 0.7),
        regular_polygon(5, 0.6),
        Polygon([[-0.5, -0.3], [0.6, -0.4], [0.4, 0.5], [-0.4, 0.35]]),
    ])


def hinged_chain(links: int = 6, length: float = 0.9, width: float = 0.4) -> Scene:
    """The pusher and ``links`` boxes hinged end to end along the x axis (rest poses given)."""
    bodies = [pusher_polygon()] + [rectangle(length, width) for _ in range(links)]
    rest = torch.zeros(links + 1, 3, dtype=torch.float64)
    rest[0, :2] = torch.tensor([0.0, 5.0])
    rest[1:, 0] = torch.arange(links, dtype=torch.float64) * length
    joints = [Hinge(k, k + 1, ((k - 0.5) * length, 0.0)) for k in range(1, links)]
    return Scene(bodies, joints, rest_poses=rest)


def overlapping_pairs(sim, state: torch.Tensor, clearance: float = 0.0) -> torch.Tensor:
    """``(B, P)`` True where collision pair p is closer than ``clearance`` (exact SAT)."""
    world = sim.world_vertices(state)
    mask = sim.scene.vertex_mask
    i, j = sim.scene.collision_pairs.unbind(-1)
    return polygons_overlap(world[:, i], mask[i], world[:, j], mask[j], tol=clearance)


def random_placements(
    sim, batch: int, generator: torch.Generator, half_width: float = 3.2, clearance: float = 0.05
) -> torch.Tensor:
    """Collision-free states ``(batch, N, 6)``: objects uniform in a square, random angles, at rest.

    Rejection sampling of whole scenes (every pair at least ``clearance`` apart); the pusher is
    parked far away, since every push places it anew.
    """
    n = sim.num_bodies
    out = torch.zeros(batch, n, 6, dtype=torch.float64)
    out[:, 0, :2] = 50.0
    filled = torch.zeros(batch, dtype=torch.bool)
    for _ in range(10_000):
        cand = out.clone()
        cand[:, 1:, :2] = (torch.rand(batch, n - 1, 2, generator=generator, dtype=torch.float64) * 2 - 1) * half_width
        cand[:, 1:, 2] = torch.rand(batch, n - 1, generator=generator, dtype=torch.float64) * 2 * math.pi
        take = ~overlapping_pairs(sim, cand, clearance).any(-1) & ~filled
        out[take] = cand[take]
        filled |= take
        if filled.all():
            return out
    raise ValueError(f"could not place the bodies without overlap in a square of half width {half_width}")
