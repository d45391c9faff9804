"""Scenes and random collision-free states shared by the simulator tests."""

from __future__ import annotations

import math

import torch

from rtg.sim import Hinge, Polygon, Scene, Simulator, polygons_overlap, rectangle, regular_polygon


def mixed_bodies() -> list[Polygon]:
    """The pusher (a heavy 12-gon) and six mixed convex objects."""
    return [
        regular_polygon(12, 0.25, density=50.0),
        rectangle(1.0, 1.0),
        regular_polygon(12, 0.55),
        regular_polygon(3, 0.7),
        rectangle(1.4, 0.7),
        regular_polygon(5, 0.6),
        Polygon([[-0.5, -0.3], [0.6, -0.4], [0.4, 0.5], [-0.4, 0.35]]),
    ]


def chain_scene(links: int = 6, length: float = 0.9, width: float = 0.4) -> Scene:
    """A pusher and ``links`` boxes hinged end to end along the x axis (rest poses given)."""
    bodies = [regular_polygon(12, 0.25, density=50.0)] + [rectangle(length, width) for _ in range(links)]
    rest = torch.zeros(links + 1, 3, dtype=torch.float64)
    rest[0, :2] = torch.tensor([0.0, 5.0])
    rest[1:, 0] = torch.arange(links, dtype=torch.float64) * length
    joints = [Hinge(k, k + 1, ((k - 0.5) * length, 0.0)) for k in range(1, links)]
    return Scene(bodies, joints, rest_poses=rest)


def any_overlap(sim: Simulator, state: torch.Tensor) -> torch.Tensor:
    """``(B,)`` True where some collision pair overlaps (exact separating-axis test)."""
    world = sim.world_vertices(state)
    mask = sim.scene.vertex_mask
    i, j = sim.scene.collision_pairs.unbind(-1)
    return polygons_overlap(world[:, i], mask[i], world[:, j], mask[j]).any(-1)


def random_states(sim: Simulator, batch: int, generator: torch.Generator, half_width: float = 3.2) -> torch.Tensor:
    """Collision-free object placements in a square (rejection sampling); the pusher parked far away."""
    n = sim.num_bodies
    out = torch.zeros(batch, n, 6, dtype=torch.float64)
    out[:, 0, :2] = 50.0
    filled = torch.zeros(batch, dtype=torch.bool)
    while not filled.all():
        cand = out.clone()
        cand[:, 1:, :2] = (torch.rand(batch, n - 1, 2, generator=generator, dtype=torch.float64) * 2 - 1) * half_width
        cand[:, 1:, 2] = torch.rand(batch, n - 1, generator=generator, dtype=torch.float64) * 2 * math.pi
        world = sim.world_vertices(cand)
        mask = sim.scene.vertex_mask
        i, j = sim.scene.collision_pairs.unbind(-1)
        # keep a margin so that sampled states start with no active contact
        gap_ok = ~polygons_overlap(world[:, i], mask[i], world[:, j], mask[j], tol=0.05).any(-1)
        take = gap_ok & ~filled
        out[take] = cand[take]
        filled |= take
    return out
