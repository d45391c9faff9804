"""Optimisation-based, differentiable 2D rigid-body simulation over batched tensors.

The static :class:`Scene` (bodies, joints) is separate from the state tensors
``(..., n_bodies, 6) = (x, y, θ, ẋ, ẏ, θ̇)``; :class:`Simulator` advances a state by minimising the
incremental potential Ψ with a batched Newton solver, and :func:`push` is the push action.
"""

from rtg.sim.geometry import Polygon, polygons_overlap, rectangle, regular_polygon, transform_points
from rtg.sim.newton import NewtonInfo, NewtonOptions
from rtg.sim.push import PushResult, drive_pusher, push, pusher_start
from rtg.sim.scene import Hinge, Scene
from rtg.sim.catalog import hinged_chain, mixed_scene
from rtg.sim.placement import random_placements
from rtg.sim.simulator import MODES, ResidualJacobians, Simulator

__all__ = [
    "MODES",
    "Hinge",
    "NewtonInfo",
    "NewtonOptions",
    "Polygon",
    "PushResult",
    "ResidualJacobians",
    "Scene",
    "Simulator",
    "drive_pusher",
    "hinged_chain",
    "mixed_scene",
    "polygons_overlap",
    "push",
    "pusher_start",
    "random_placements",
    "rectangle",
    "regular_polygon",
    "transform_points",
]
