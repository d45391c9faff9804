"""Collision-free random placements of a scene's bodies and the overlap and hinge checks they rest on.

Example:
    >>> import torch
    >>> from rtg.sim import Simulator, mixed_scene
    >>> sim = Simulator(mixed_scene())
    >>> s = random_placements(sim, 4, torch.Generator().manual_seed(0))
    >>> tuple(s.shape)
    (4, 7, 6)
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from rtg.sim.geometry import polygons_overlap_compiled, transform_points
from rtg.sim.scene import Scene
from rtg.sim.terms.kinematics import world_offset

__all__ = ["PARKED", "hinge_separation", "overlapping_pairs", "place_bodies", "random_placements"]

PARKED = (50.0, 50.0)  # where the pusher waits between pushes: far from every object


def hinge_separation(scene: Scene, state: torch.Tensor) -> torch.Tensor:
    """``(B, J)`` distance between the two anchors of each hinge of ``scene`` at ``state (B, N, ≥3)``
    (``J = 0`` without hinges)."""
    joints, anchors = scene.joint_bodies, scene.joint_anchors.to(state.dtype)
    p = state[..., :3]
    r, _, _ = world_offset(p[:, joints[:, 0]], anchors[:, 0], p[:, joints[:, 1]], anchors[:, 1])
    return r.norm(dim=-1)


def overlapping_pairs(sim, state: torch.Tensor, clearance: float = 0.0) -> torch.Tensor:
    """``(B, P)`` True where collision pair p is closer than ``clearance`` (exact SAT).

    Only pairs whose bounding circles come within ``clearance`` are tested; the others cannot overlap.
    """
    scene = sim.scene
    i, j = scene.collision_pairs.unbind(-1)
    centres = state[..., :2].to(torch.float64)
    reach = (scene.radius[i] + scene.radius[j] + clearance).to(centres)
    near = (centres[:, i] - centres[:, j]).norm(dim=-1) < reach  # (B, P)
    hit = torch.zeros_like(near)
    b, k = near.nonzero(as_tuple=True)
    if b.numel():
        vi = transform_points(scene.vertices[i[k]].to(centres), state[b, i[k], :3].to(centres))
        vj = transform_points(scene.vertices[j[k]].to(centres), state[b, j[k], :3].to(centres))
        hit[b, k] = polygons_overlap_compiled(vi, scene.vertex_mask[i[k]], vj, scene.vertex_mask[j[k]],
                                              tol=clearance)
    return hit


def random_placements(
    sim, batch: int, generator: torch.Generator, half_width: float = 3.2, clearance: float = 0.05
) -> torch.Tensor:
    """Collision-free states ``(batch, N, 6)``: objects uniform in a square, random angles, at rest.

    The pusher is parked far away, since every push places it anew. See :func:`place_bodies`.
    """
    def square(body: int, count: int, gen: torch.Generator) -> torch.Tensor:
        return (torch.rand(count, 2, generator=gen, dtype=torch.float64) * 2 - 1) * half_width

    return place_bodies(sim, batch, generator, square, clearance=clearance)


CentreSampler = Callable[[int, int, torch.Generator], torch.Tensor]


def place_bodies(
    sim,
    batch: int,
    generator: torch.Generator,
    centres: CentreSampler,
    clearance: float = 0.05,
    tries_per_body: int = 200,
    max_rounds: int = 200,
) -> torch.Tensor:
    """Collision-free states ``(batch, N, 6)`` built body by body (random sequential placement).

    Body k (k >= 1) gets a centre from ``centres(k, count, generator) -> (count, 2)`` and a uniform
    angle, redrawn until it is at least ``clearance`` from bodies 1..k-1; a scene in which some
    body finds no place within ``tries_per_body`` draws is started again. Bodies are at rest and the
    pusher is parked far away (every push places it anew). Jointed scenes need poses that satisfy
    their joints, so they are not placed here.

    Raises:
        ValueError: if ``max_rounds`` restarts do not fill every scene (the region is too small).

    Example:
        >>> import torch
        >>> from rtg.sim import Simulator, mixed_scene
        >>> sim = Simulator(mixed_scene())
        >>> disc = lambda k, m, g: torch.randn(m, 2, generator=g, dtype=torch.float64)
        >>> s = place_bodies(sim, 3, torch.Generator().manual_seed(0), disc)
        >>> bool(overlapping_pairs(sim, s).any())
        False
    """
    if sim.scene.joints:
        raise ValueError("place_bodies cannot place jointed scenes; build their poses from the joints")
    n = sim.num_bodies
    out = torch.zeros(batch, n, 6, dtype=torch.float64)
    out[:, 0, :2] = torch.tensor(PARKED, dtype=torch.float64)
    todo = torch.arange(batch)
    for _ in range(max_rounds):
        placed = _place_rows(sim, out[todo].clone(), generator, centres, clearance, tries_per_body)
        ok = placed[:, 1:, :2].isfinite().all(-1).all(-1)
        out[todo[ok]] = placed[ok]
        todo = todo[~ok]
        if todo.numel() == 0:
            return out
    raise ValueError(f"could not place the bodies without overlap in {max_rounds} rounds; enlarge the region")


def _place_rows(sim, rows: torch.Tensor, generator, centres: CentreSampler, clearance: float, tries: int):
    """One placement round; scenes where a body found no place get NaN centres."""
    world = sim.world_vertices(rows)
    mask = sim.scene.vertex_mask
    for k in range(1, sim.num_bodies):
        pending = torch.arange(rows.shape[0])
        for _ in range(tries):
            m = pending.numel()
            cand = torch.zeros(m, 3, dtype=torch.float64)
            cand[:, :2] = centres(k, m, generator)
            cand[:, 2] = torch.rand(m, generator=generator, dtype=torch.float64) * 2 * math.pi
            verts = transform_points(sim.tensors.vertices[k], cand)
            hit = torch.zeros(m, dtype=torch.bool)
            if k > 1:
                others = world[pending, 1:k]
                hit = polygons_overlap_compiled(verts[:, None].expand_as(others), mask[k], others, mask[1:k],
                                                tol=clearance).any(-1)
            take = pending[~hit]
            rows[take, k, :3] = cand[~hit]
            world[take, k] = verts[~hit]
            pending = pending[hit]
            if pending.numel() == 0:
                break
        rows[pending, 1:, :2] = torch.nan
    return rows
