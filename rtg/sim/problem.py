"""The incremental potential Ψ(p₁; p₀, p₋₁, c) of one time step, assembled from its terms.

:class:`StepProblem` fixes everything a step holds constant (the previous poses, the control, the
lagged friction data) and evaluates Ψ, ∇Ψ and ∇²Ψ (exact or PSD-projected) at candidate poses
``p₁ (B, N, 3)``. Contacts are evaluated only on the pairs a broad phase marks active, so the cost
follows the number of touching bodies, not the all-pairs count; :meth:`StepProblem.active_pairs`
guarantees that a pair left out contributes exactly zero while every body moves less than half the
margin (the Newton trust region).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from rtg.sim.geometry import polygons_overlap, transform_points
from rtg.sim.scene import SceneTensors
from rtg.sim.terms.barrier import barrier
from rtg.sim.terms.body import damping, external_force, inertia
from rtg.sim.terms.contact import contact_stencils
from rtg.sim.terms.kinematics import perp, rotate, world_offset
from rtg.sim.terms.two_point import friction_stencils, hinge_stencils

__all__ = ["PhysicsParams", "ContactSet", "FrictionStencils", "Evaluation", "StepProblem", "edge_data"]


@dataclass(frozen=True)
class PhysicsParams:
    """Physical constants of Ψ (see :class:`rtg.sim.Simulator` for their meaning)."""

    dt: float
    dynamic: bool
    damping: float
    barrier: str
    contact_distance: float
    contact_stiffness: float
    friction_slip: float
    force_bound: float
    torque_bound: float
    joint_stiffness: float


class ContactSet(NamedTuple):
    """What the broad phase keeps: body pairs and vertex stencils that can touch during a step.

    Pairs are collision pairs whose bounding circles are within ``d̂ + margin``; a stencil is a
    vertex of body ``i`` within ``d̂ + margin`` of the bounding circle of body ``j`` (both ways).
    """

    pair_b: torch.Tensor  # (P,) batch element of each kept pair
    pair_i: torch.Tensor  # (P,) body indices, i < j
    pair_j: torch.Tensor
    pair_index: torch.Tensor  # (P,) index into the scene's collision_pairs
    b: torch.Tensor  # (S,) batch element of each vertex stencil
    i: torch.Tensor  # (S,) body owning the vertex
    j: torch.Tensor  # (S,) body it may touch
    vertex: torch.Tensor  # (S,) vertex index in body i
    pair: torch.Tensor  # (S,) index into the pair list


class FrictionStencils(NamedTuple):
    """Lagged friction data of every vertex within d̂ of a body at the start of the step."""

    b: torch.Tensor
    i: torch.Tensor
    j: torch.Tensor
    vertex: torch.Tensor  # (F, 2) vertex of body i, its frame
    point: torch.Tensor  # (F, 2) contact point on body j, its frame
    tangent: torch.Tensor  # (F, 2) world tangent
    force: torch.Tensor  # (F,) normal force λ
    mu: torch.Tensor  # (F,) friction coefficient


class Evaluation(NamedTuple):
    """Ψ and its derivatives at a batch of poses."""

    value: torch.Tensor  # (B,)
    grad: torch.Tensor | None  # (B, 3N)
    hess: torch.Tensor | None  # (B, 3N, 3N)

    def rows(self, index: torch.Tensor) -> "Evaluation":
        return Evaluation(*(None if t is None else t[index] for t in self))


def edge_data(vertices: torch.Tensor):
    """Edge starts, vectors, outward unit normals and validity of padded CCW polygons ``(N, V, 2)``."""
    vec = vertices.roll(-1, -2) - vertices
    length = vec.norm(dim=-1)
    valid = length > 0
    normal = torch.stack([vec[..., 1], -vec[..., 0]], -1) / length.clamp_min(torch.finfo(vec.dtype).tiny)[..., None]
    return vertices, vec, normal, valid


class StepProblem:
    """Ψ for one time step of a batch of scenes, with everything but ``p₁`` held fixed.

    Args:
        scene: padded scene tensors.
        params: physical constants.
        p0, pm: ``(B, N, 3)`` poses at the current and the previous step.
        control: ``(B, 3)`` raw pusher control.
    """

    def __init__(self, scene: SceneTensors, params: PhysicsParams, p0, pm, control,
                 friction: FrictionStencils | None = None):
        self.scene, self.params = scene, params
        self.p0, self.pm, self.control = p0, pm, control
        self.batch, self.n_bodies = p0.shape[0], p0.shape[1]
        self.edges = edge_data(scene.vertices)
        self.s_hat = params.contact_distance**2
        self.friction = self._lag_friction() if friction is None else friction

    def select(self, index: torch.Tensor) -> "StepProblem":
        """The problem of the batch elements ``index`` (a LongTensor; repeats allowed)."""
        fr = self.friction
        e, f = (fr.b[None, :] == index[:, None]).nonzero(as_tuple=True)
        fr = FrictionStencils(e, *(t[f] for t in fr[1:]))
        return StepProblem(self.scene, self.params, self.p0[index], self.pm[index], self.control[index], fr)

    # ----------------------------------------------------------------------------------------
    def active_pairs(self, p: torch.Tensor, margin: float | torch.Tensor) -> ContactSet:
        """The contact set at ``p`` for motions of at most ``margin / 2`` per vertex (all for ``log``).

        ``margin`` is a number or a per-element ``(B,)`` tensor. A vertex left out is farther than
        ``d̂ + margin`` from the other body's bounding circle, so its barrier stays exactly zero.
        """
        sc = self.scene
        cp = sc.collision_pairs
        margin = torch.as_tensor(margin, dtype=p.dtype, device=p.device).expand(self.batch)
        reach = self.params.contact_distance + margin  # (B,)
        if self.params.barrier == "log":
            reach = torch.full_like(reach, torch.inf)
        ci, cj = p[:, cp[:, 0], :2], p[:, cp[:, 1], :2]
        gap = (ci - cj).norm(dim=-1) - sc.radius[cp[:, 0]] - sc.radius[cp[:, 1]]
        pb, pk = (gap < reach[:, None]).nonzero(as_tuple=True)
        pi, pj = cp[pk, 0], cp[pk, 1]
        n_pairs = pb.shape[0]
        ob, oi, oj = torch.cat([pb, pb]), torch.cat([pi, pj]), torch.cat([pj, pi])
        world = rotate(p[ob, oi, 2, None], sc.vertices[oi]) + p[ob, oi, None, :2]  # (2P, V, 2)
        to_centre = (world - p[ob, oj, None, :2]).norm(dim=-1) - sc.radius[oj, None]
        k, v = ((to_centre < reach[ob, None]) & sc.vertex_mask[oi]).nonzero(as_tuple=True)
        pair = torch.arange(n_pairs, device=p.device).repeat(2)
        return ContactSet(pb, pi, pj, pk, ob[k], oi[k], oj[k], v, pair[k])

    def evaluate(self, p: torch.Tensor, pairs: ContactSet, order: int = 2, project: bool = True) -> Evaluation:
        """Ψ at ``p (B, N, 3)`` (+inf where a vertex is inside a body) and its derivatives.

        Args:
            p: candidate poses.
            pairs: from :meth:`active_pairs` (must cover every vertex within d̂ at ``p``).
            order: 0 value, 1 value and gradient, 2 value, gradient and Hessian.
            project: PSD-project the Hessian (for Newton) instead of the exact one.
        """
        sc, prm = self.scene, self.params
        B, N = self.batch, self.n_bodies
        body_terms = [damping(p, self.p0, sc.mass, sc.moment, prm.dt, prm.damping, project)] if prm.damping > 0 else []
        if prm.dynamic:
            body_terms.append(inertia(p, self.p0, self.pm, sc.mass, sc.moment, prm.dt, project))
        body_terms.append(external_force(p, self.control, prm.force_bound, prm.torque_bound))
        value = sum(t[0] for t in body_terms)
        grad = sum(t[1] for t in body_terms).reshape(B, 3 * N) if order >= 1 else None
        hess = None
        if order >= 2:
            hess = torch.diag_embed(sum(t[2] for t in body_terms).reshape(B, 3 * N))

        value, grad, hess = self._add_contacts(p, pairs, value, grad, hess, order, project)
        fr = self.friction
        if fr.b.numel():
            f = friction_stencils(
                p[fr.b, fr.i], fr.vertex, p[fr.b, fr.j], fr.point, fr.tangent, fr.force, fr.mu,
                prm.friction_slip, order, project,
            )
            value, grad, hess = self._scatter(value, grad, hess, f, fr.b, fr.i, fr.j)
        if sc.joint_bodies.numel():
            jb, (ja, jc) = self._joint_index()
            hv, hg, hh, _ = hinge_stencils(
                p[jb, ja], sc.joint_anchors[:, 0].repeat(B, 1), p[jb, jc], sc.joint_anchors[:, 1].repeat(B, 1),
                prm.joint_stiffness, order, project,
            )
            value, grad, hess = self._scatter(value, grad, hess, (hv, hg, hh), jb, ja, jc)
        return Evaluation(value, grad, hess)

    def overlapping(self, p: torch.Tensor, pairs: ContactSet) -> torch.Tensor:
        """``(B,)`` True where some pair of the contact set overlaps at ``p`` (separating axes).

        Only pairs whose bounding circles intersect at ``p`` are tested (the others cannot overlap).
        """
        hit = torch.zeros(self.batch, dtype=torch.bool, device=p.device)
        sc = self.scene
        b, i, j = pairs.pair_b, pairs.pair_i, pairs.pair_j
        near = (p[b, i, :2] - p[b, j, :2]).norm(dim=-1) < sc.radius[i] + sc.radius[j]
        if not near.any():
            return hit
        b, i, j = b[near], i[near], j[near]
        wi = transform_points(sc.vertices[i], p[b, i])
        wj = transform_points(sc.vertices[j], p[b, j])
        pair_hit = polygons_overlap(wi, sc.vertex_mask[i], wj, sc.vertex_mask[j])
        return hit.index_put((b,), pair_hit, accumulate=True)

    def trial_point(self, p: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        """``p + step`` with the hinges' second-order correction (Nocedal & Wright, §18.3).

        A Newton step is exact for the stiff hinge penalty only to first order: turning a link by
        Δθ moves its anchor off the step's tangent by ~|a| Δθ²/2, which the penalty prices at k
        times its square, so uncorrected steps zig-zag along the hinge valley (``bench/forward.py``
        counts the Newton iterations with and without). The correction is the smallest move, in the
        metric of the bodies' masses and moments, that brings the anchor offsets from ``r(p + step)`` to their
        linearisation ``r(p) + J step``; it is skipped where some vertex would move further than
        the step itself moves one (so the broad phase's margin still covers the trial point) and
        where the hinges' Jacobian is rank deficient.
        """
        cand = p + step
        sc = self.scene
        if not sc.joint_bodies.numel():
            return cand
        B, N, H = self.batch, self.n_bodies, sc.joint_bodies.shape[0]
        jb, (ja, jc) = self._joint_index()
        anchor_a, anchor_b = sc.joint_anchors[:, 0].repeat(B, 1), sc.joint_anchors[:, 1].repeat(B, 1)
        r0, jac0, _ = world_offset(p[jb, ja], anchor_a, p[jb, jc], anchor_b)
        target = r0 + (jac0 @ torch.cat([step[jb, ja], step[jb, jc]], -1)[..., None])[..., 0]
        r, jac, _ = world_offset(cand[jb, ja], anchor_a, cand[jb, jc], anchor_b)
        h = torch.arange(H, device=p.device).repeat(B)
        full = p.new_zeros(B, H, 2, N, 3)
        full[jb, h, :, ja] = jac[..., :3]
        full[jb, h, :, jc] += jac[..., 3:]
        full = full.reshape(B, 2 * H, 3 * N)
        inverse = 1.0 / torch.stack([sc.mass, sc.mass, sc.moment], -1).reshape(3 * N)
        chol, info = torch.linalg.cholesky_ex((full * inverse) @ full.transpose(1, 2))
        y = torch.cholesky_solve((r - target).reshape(B, 2 * H, 1), chol)
        delta = (-inverse * (full.transpose(1, 2) @ y)[..., 0]).reshape(B, N, 3)
        moves = lambda d: (d[..., :2].norm(dim=-1) + sc.radius * d[..., 2].abs()).amax(-1)
        ok = (info == 0) & (moves(delta) <= moves(step))
        return torch.where(ok[:, None, None], cand + delta, cand)

    # ----------------------------------------------------------------------------------------
    def _joint_index(self):
        B = self.batch
        jbodies = self.scene.joint_bodies
        jb = torch.arange(B, device=jbodies.device).repeat_interleave(jbodies.shape[0])
        return jb, jbodies.repeat(B, 1).unbind(-1)

    def _contact_eval(self, p, pairs: ContactSet, order: int, project: bool):
        sc, prm = self.scene, self.params
        start, vec, normal, valid = self.edges
        j = pairs.j
        return contact_stencils(
            p[pairs.b, pairs.i], sc.vertices[pairs.i, pairs.vertex], p[pairs.b, j],
            (start[j], vec[j], normal[j], valid[j]), prm.contact_stiffness, self.s_hat, prm.barrier, order, project,
        )

    def _add_contacts(self, p, pairs: ContactSet, value, grad, hess, order, project):
        if pairs.b.numel() == 0:
            return value, grad, hess
        cv, cg, ch, _ = self._contact_eval(p, pairs, order, project)
        return self._scatter(value, grad, hess, (cv, cg, ch), pairs.b, pairs.i, pairs.j)

    def _scatter(self, value, grad, hess, terms, b, i, j):
        """Add pair-stencil values ``(S,)``, gradients ``(S, 6)``, Hessians ``(S, 6, 6)`` into the scene."""
        sv, sg, sh = terms
        n3 = 3 * self.n_bodies
        value = value.index_add(0, b, sv)
        if grad is None:
            return value, grad, hess
        three = torch.arange(3, device=b.device)
        dof = torch.cat([3 * i[:, None] + three, 3 * j[:, None] + three], 1)  # (S, 6)
        grad = grad.reshape(-1).index_add(0, (b[:, None] * n3 + dof).reshape(-1), sg.reshape(-1)).reshape(grad.shape)
        if hess is not None:
            flat = b[:, None, None] * n3 * n3 + dof[:, :, None] * n3 + dof[:, None, :]
            hess = hess.reshape(-1).index_add(0, flat.reshape(-1), sh.reshape(-1)).reshape(hess.shape)
        return value, grad, hess

    def _lag_friction(self) -> FrictionStencils:
        """Normal forces, tangents and contact points at ``p₀`` of every vertex within d̂."""
        sc, prm, p0 = self.scene, self.params, self.p0
        long0 = torch.zeros(0, dtype=torch.long, device=p0.device)
        vec0 = p0.new_zeros(0, 2)
        none = FrictionStencils(long0, long0, long0, vec0, vec0, vec0, p0.new_zeros(0), p0.new_zeros(0))
        if not (sc.pair_friction > 0).any():
            return none
        pairs = self.active_pairs(p0, margin=0.0)
        if pairs.b.numel() == 0:
            return none
        _, _, _, cp = self._contact_eval(p0, pairs, order=0, project=True)
        s = cp.sq_dist
        mu = sc.pair_friction[pairs.pair_index[pairs.pair]]
        k = ((s < self.s_hat) & (mu > 0)).nonzero(as_tuple=True)[0]
        s_k = s[k]
        _, b1, _ = barrier(s_k, self.s_hat, prm.barrier)
        d_k = s_k.sqrt()
        normal_local = cp.diff[k] / d_k[:, None]
        b, i, j = pairs.b[k], pairs.i[k], pairs.j[k]
        return FrictionStencils(
            b, i, j, sc.vertices[i, pairs.vertex[k]], cp.point[k], rotate(p0[b, j, 2], perp(normal_local)),
            prm.contact_stiffness * (-b1) * 2 * d_k, mu[k],
        )
