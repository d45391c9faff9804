"""Static scene description: bodies, joints and the padded tensors the physics functions use.

A :class:`Scene` is the model (as in MuJoCo's ``mjModel``); poses and velocities live in separate
state tensors of shape ``(..., n_bodies, 6)``. Body 0 is the pusher by convention.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import torch

from rtg.sim.geometry import Polygon

__all__ = ["Hinge", "Scene", "SceneTensors"]


@dataclass(frozen=True)
class Hinge:
    """A revolute joint pinning ``body_a`` and ``body_b`` together at ``anchor``.

    Args:
        body_a, body_b: body indices (distinct; body 0 is the pusher and cannot be jointed).
        anchor: the joint position in world coordinates when both bodies sit at the rest poses
            given to :class:`Scene` (``rest_poses``).

    Example:
        >>> Hinge(1, 2, (0.5, 0.0))
        Hinge(body_a=1, body_b=2, anchor=(0.5, 0.0))
    """

    body_a: int
    body_b: int
    anchor: tuple[float, float]


class SceneTensors(NamedTuple):
    """Padded per-body tensors on one device and dtype (what the pure physics functions take)."""

    vertices: torch.Tensor  # (N, V, 2) body-frame vertices, padding repeats the last real vertex
    vertex_mask: torch.Tensor  # (N, V) bool
    mass: torch.Tensor  # (N,)
    moment: torch.Tensor  # (N,) polar moment about the centroid
    radius: torch.Tensor  # (N,) circumradius about the centroid
    inradius: torch.Tensor  # (N,) distance from the centroid to the nearest edge
    collision_pairs: torch.Tensor  # (P, 2) long, i < j
    pair_friction: torch.Tensor  # (P,) friction coefficient of each collision pair
    joint_bodies: torch.Tensor  # (J, 2) long
    joint_anchors: torch.Tensor  # (J, 2, 2) anchor in the frame of body_a and of body_b


class Scene:
    """Bodies (convex polygons), hinge joints and which pairs collide.

    Args:
        bodies: the rigid bodies; body 0 is the pusher.
        joints: hinge joints; jointed neighbours are excluded from ``collision_pairs``.
        rest_poses: ``(n_bodies, 3)`` poses at which joint anchors are given (needed only with
            joints; defaults to all zeros).
        pusher_friction: friction coefficient between the pusher and other bodies (defaults to
            the simulator's ``friction``).

    Example:
        >>> from rtg.sim.geometry import regular_polygon, rectangle
        >>> scene = Scene([regular_polygon(12, 0.2), rectangle(1, 1), rectangle(1, 0.5)])
        >>> scene.collision_pairs.tolist()
        [[0, 1], [0, 2], [1, 2]]
        >>> scene.vertex_mask.sum(1).tolist()
        [12, 4, 4]
    """

    def __init__(
        self,
        bodies: Sequence[Polygon],
        joints: Sequence[Hinge] = (),
        rest_poses: torch.Tensor | Sequence[Sequence[float]] | None = None,
        pusher_friction: float | None = None,
    ):
        bodies = tuple(bodies)
        if len(bodies) < 1 or not all(isinstance(b, Polygon) for b in bodies):
            raise ValueError("bodies must be a non-empty sequence of rtg.sim.Polygon")
        n = len(bodies)
        self.bodies = bodies
        self.joints = tuple(joints)
        self.pusher_friction = pusher_friction
        rest = torch.zeros(n, 3, dtype=torch.float64) if rest_poses is None else torch.as_tensor(
            rest_poses, dtype=torch.float64
        )
        if rest.shape != (n, 3):
            raise ValueError(f"rest_poses must have shape ({n}, 3), got {tuple(rest.shape)}")
        self.rest_poses = rest

        vmax = max(b.num_vertices for b in bodies)
        verts = torch.zeros(n, vmax, 2, dtype=torch.float64)
        mask = torch.zeros(n, vmax, dtype=torch.bool)
        for i, b in enumerate(bodies):
            k = b.num_vertices
            verts[i, :k] = b.vertices
            verts[i, k:] = b.vertices[-1]
            mask[i, :k] = True
        self.vertices, self.vertex_mask = verts, mask
        self.mass = torch.tensor([b.mass for b in bodies], dtype=torch.float64)
        self.moment = torch.tensor([b.moment for b in bodies], dtype=torch.float64)
        self.radius = torch.tensor([b.radius for b in bodies], dtype=torch.float64)
        self.inradius = torch.tensor([b.inradius for b in bodies], dtype=torch.float64)

        jointed = set()
        anchors = []
        for jt in self.joints:
            a, b = jt.body_a, jt.body_b
            if not (0 < a < n and 0 < b < n) or a == b:
                raise ValueError(
                    f"Hinge bodies must be distinct indices in 1..{n - 1} (body 0 is the pusher), "
                    f"got ({a}, {b})"
                )
            jointed.add((min(a, b), max(a, b)))
            w = torch.tensor(jt.anchor, dtype=torch.float64)
            anchors.append(torch.stack([_to_body_frame(w, rest[a]), _to_body_frame(w, rest[b])]))
        self.joint_bodies = torch.tensor(
            [[j.body_a, j.body_b] for j in self.joints], dtype=torch.long
        ).reshape(-1, 2)
        self.joint_anchors = (
            torch.stack(anchors) if anchors else torch.zeros(0, 2, 2, dtype=torch.float64)
        )
        pairs = [p for p in itertools.combinations(range(n), 2) if p not in jointed]
        self.collision_pairs = torch.tensor(pairs, dtype=torch.long).reshape(-1, 2)

    @property
    def num_bodies(self) -> int:
        return len(self.bodies)

    @property
    def max_vertices(self) -> int:
        return int(self.vertices.shape[1])

    def tensors(
        self, friction: float, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float64
    ) -> SceneTensors:
        """The padded tensors on ``device`` in ``dtype``; ``friction`` is the body-body coefficient."""
        pusher_mu = friction if self.pusher_friction is None else self.pusher_friction
        mu = torch.where(self.collision_pairs[:, 0] == 0, pusher_mu, friction).to(dtype)
        f = lambda t: t.to(device=device, dtype=dtype)  # noqa: E731
        return SceneTensors(
            vertices=f(self.vertices),
            vertex_mask=self.vertex_mask.to(device),
            mass=f(self.mass),
            moment=f(self.moment),
            radius=f(self.radius),
            inradius=f(self.inradius),
            collision_pairs=self.collision_pairs.to(device),
            pair_friction=mu.to(device),
            joint_bodies=self.joint_bodies.to(device),
            joint_anchors=f(self.joint_anchors),
        )


def _to_body_frame(world_point: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(pose[2]), torch.sin(pose[2])
    d = world_point - pose[:2]
    return torch.stack([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
