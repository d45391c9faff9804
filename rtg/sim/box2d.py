"""A pybox2d twin of a scene and of the push action (needs the ``box2d`` extra).

Top-down world without gravity; table friction is a friction joint to the ground
(``maxForce = μ m g``, ``maxTorque = μ m g sqrt(I/m)``); the pusher is a kinematic body driven at
constant speed along the push; hinges are revolute joints. Box2D polygons have at most 8
vertices, so larger convex polygons are split into a fan of convex pieces (exact shape).
"""

from __future__ import annotations

import math

import torch

from rtg.sim.scene import Scene

__all__ = ["Box2DWorld"]


def _import_box2d():
    try:
        import Box2D  # noqa: F401
    except ImportError as err:  # pragma: no cover - exercised only without the extra
        raise ImportError("the Box2D twin needs pybox2d: pip install 'rtg[box2d]'") from err
    return Box2D


def _convex_pieces(vertices: list[tuple[float, float]], max_vertices: int = 8) -> list[list[tuple[float, float]]]:
    """Split a convex CCW polygon into fan pieces of at most ``max_vertices`` vertices."""
    if len(vertices) <= max_vertices:
        return [vertices]
    pieces, k = [], 1
    while k < len(vertices) - 1:
        end = min(k + max_vertices - 2, len(vertices) - 1)
        pieces.append([vertices[0]] + vertices[k:end + 1])
        k = end
    return pieces


class Box2DWorld:
    """One Box2D world mirroring ``scene`` at a given state.

    Args:
        scene: the scene (body 0 the pusher).
        state: ``(N, 6)`` state to start from.
        friction: body-body Coulomb coefficient.
        table_friction: μ g of the friction joints (force per unit mass; 0: no friction joints).
        hz: simulation rate; velocity and position iterations are Box2D's usual 8 and 3.
        damping: Box2D's linear and angular damping of the objects (1/s): a viscous table friction,
            the kind this project's simulator has (its damping term is ``damping / dt`` per unit mass).

    Example:
        >>> import torch
        >>> from rtg.sim import mixed_scene
        >>> world = Box2DWorld(mixed_scene(), torch.zeros(7, 6))
        >>> tuple(world.state().shape)
        (7, 6)
    """

    def __init__(self, scene: Scene, state: torch.Tensor, friction: float = 0.3, table_friction: float = 1.0,
                 hz: float = 60.0, damping: float = 0.0):
        b2 = _import_box2d()
        self.hz = hz
        self.world = b2.b2World(gravity=(0, 0), doSleep=True)
        ground = self.world.CreateStaticBody(position=(0, 0))
        self.bodies = []
        state = state.detach().to(torch.float64).cpu()
        for k, poly in enumerate(scene.bodies):
            verts = [tuple(map(float, v)) for v in poly.vertices]
            fixtures = [
                b2.b2FixtureDef(shape=b2.b2PolygonShape(vertices=piece), density=poly.density, friction=friction,
                                restitution=0.0)
                for piece in _convex_pieces(verts)
            ]
            x, y, th = (float(v) for v in state[k, :3])
            if k == 0:
                body = self.world.CreateKinematicBody(position=(x, y), angle=th, fixtures=fixtures)
                body.bullet = True
            else:
                body = self.world.CreateDynamicBody(position=(x, y), angle=th, fixtures=fixtures,
                                                    linearDamping=damping, angularDamping=damping)
                m = body.mass
                if table_friction > 0:
                    self.world.CreateFrictionJoint(bodyA=ground, bodyB=body, localAnchorA=(x, y),
                                                   localAnchorB=(0, 0), maxForce=table_friction * m,
                                                   maxTorque=table_friction * m * math.sqrt(body.inertia / m),
                                                   collideConnected=False)
            self.bodies.append(body)
        for joint in scene.joints:
            self.world.CreateRevoluteJoint(bodyA=self.bodies[joint.body_a], bodyB=self.bodies[joint.body_b],
                                           anchor=self._world_anchor(scene, joint, state), collideConnected=False)

    @staticmethod
    def _world_anchor(scene: Scene, joint, state: torch.Tensor) -> tuple[float, float]:
        a = scene.joint_anchors[scene.joints.index(joint), 0]
        x, y, th = (float(v) for v in state[joint.body_a, :3])
        c, s = math.cos(th), math.sin(th)
        return (x + c * float(a[0]) - s * float(a[1]), y + s * float(a[0]) + c * float(a[1]))

    def push(self, start: tuple[float, float], displacement: tuple[float, float], duration: float = 1.0) -> None:
        """Teleport the pusher to ``start`` and drive it by ``displacement`` at constant speed."""
        pusher = self.bodies[0]
        pusher.transform = (start, 0.0)
        steps = max(1, round(duration * self.hz))
        pusher.linearVelocity = (displacement[0] / duration, displacement[1] / duration)
        pusher.angularVelocity = 0.0
        for body in self.bodies[1:]:
            body.awake = True
        for _ in range(steps):
            self.world.Step(1.0 / self.hz, 8, 3)
        pusher.linearVelocity = (0.0, 0.0)

    def state(self) -> torch.Tensor:
        """``(N, 6)`` poses and velocities of every body."""
        return torch.tensor(
            [[b.position[0], b.position[1], b.angle, b.linearVelocity[0], b.linearVelocity[1], b.angularVelocity]
             for b in self.bodies], dtype=torch.float64)
