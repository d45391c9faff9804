"""Ready-made scenes: the pusher, the mixed six-object scene and the hinged chain of the tasks.

Example:
    >>> from rtg.sim import Simulator
    >>> Simulator(hinged_chain()).num_bodies  # the pusher and six links
    7
"""

from __future__ import annotations

import torch

from rtg.sim.geometry import Polygon, rectangle, regular_polygon
from rtg.sim.scene import Hinge, Scene

__all__ = ["hinged_chain", "mixed_scene", "pusher_polygon"]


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
