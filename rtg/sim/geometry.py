"""Convex polygons, their exact mass properties, and exact overlap tests.

Everything here is plain geometry: no energies, no solver. The separating-axis overlap test is
written independently of the contact barrier so that tests can use it as a referee.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba as nb
import numpy as np
import torch

__all__ = [
    "Polygon",
    "regular_polygon",
    "rectangle",
    "rotation",
    "wrap_angle",
    "transform_points",
    "polygons_overlap",
    "polygons_overlap_compiled",
    "overlaps_compiled",
    "edge_normals",
]

_MIN_AREA = 1e-6
_MIN_EDGE = 1e-6


def rotation(theta: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``R(theta)`` of shape ``(..., 2, 2)``.

    Example:
        >>> import torch
        >>> rotation(torch.tensor(0.0)).tolist()
        [[1.0, -0.0], [0.0, 1.0]]
    """
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """``angle`` wrapped into ``[-π, π]`` by exact arithmetic (no atan2).

    ``atan2(sin a, cos a)`` would do the same, but torch evaluates ``atan2`` with SIMD code in the
    body of a tensor and scalar code in its tail, which differ in the last bit, so a row's result
    would depend on the batch it sits in; division, rounding and subtraction do not.

    Example:
        >>> import torch
        >>> [round(x, 6) for x in wrap_angle(torch.tensor([3 * math.pi / 2, -0.5], dtype=torch.float64)).tolist()]
        [-1.570796, -0.5]
    """
    return angle - (2 * math.pi) * torch.round(angle / (2 * math.pi))


def transform_points(points: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """Map body-frame points ``(..., K, 2)`` to the world with poses ``(..., 3)`` = (x, y, θ).

    Example:
        >>> import torch
        >>> transform_points(torch.tensor([[1.0, 0.0]]), torch.tensor([2.0, 0.0, math.pi / 2])).round(decimals=6)
        tensor([[2., 1.]])
    """
    rot = rotation(pose[..., 2])
    return points @ rot.transpose(-1, -2) + pose[..., None, :2]


@dataclass(frozen=True)
class Polygon:
    """A convex rigid body: vertices counter-clockwise, body frame at the centroid.

    The vertices given are re-expressed relative to the centroid, so ``vertices`` always has its
    centroid at the origin; ``offset`` is the centroid in the frame the user gave.

    Args:
        vertices: ``(K, 2)`` counter-clockwise vertices of a strictly convex polygon, K >= 3.
        density: mass per unit area, > 0.

    Raises:
        ValueError: for fewer than 3 vertices, non-finite values, a clockwise, non-convex,
            degenerate (collinear or repeated vertices) or too-small polygon, or density <= 0.

    Example:
        >>> square = Polygon([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], density=2.0)
        >>> round(square.mass, 6), round(square.moment, 6)   # m = 2, I_c = m (a^2 + b^2) / 12
        (2.0, 0.333333)
    """

    vertices: torch.Tensor
    density: float = 1.0
    offset: tuple[float, float] = field(default=(0.0, 0.0))
    mass: float = field(init=False)
    moment: float = field(init=False)
    radius: float = field(init=False)
    inradius: float = field(init=False)

    def __init__(self, vertices, density: float = 1.0):
        v = torch.as_tensor(vertices, dtype=torch.float64).detach().clone()
        if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3:
            raise ValueError(f"vertices must have shape (K, 2) with K >= 3, got {tuple(v.shape)}")
        if not torch.isfinite(v).all():
            raise ValueError("vertices must be finite")
        if not (isinstance(density, (int, float)) and math.isfinite(density) and density > 0):
            raise ValueError(f"density must be a finite number > 0, got {density!r}")
        edges = v.roll(-1, 0) - v
        if edges.norm(dim=1).min() < _MIN_EDGE:
            raise ValueError("degenerate polygon: repeated vertices (an edge shorter than 1e-6)")
        cross = edges[:, 0] * edges.roll(-1, 0)[:, 1] - edges[:, 1] * edges.roll(-1, 0)[:, 0]
        scale = edges.norm(dim=1) * edges.roll(-1, 0).norm(dim=1)
        area = 0.5 * (v[:, 0] * v.roll(-1, 0)[:, 1] - v.roll(-1, 0)[:, 0] * v[:, 1]).sum()
        if area < 0:
            raise ValueError("vertices must be counter-clockwise (the signed area is negative)")
        if (cross.abs() <= 1e-9 * scale).any():
            raise ValueError("degenerate polygon: three consecutive vertices are collinear")
        if (cross < 0).any():
            raise ValueError("polygon is not convex (a turn between consecutive edges is clockwise)")
        if area < _MIN_AREA:
            raise ValueError(f"polygon too small: area {float(area):.3g} < {_MIN_AREA}")
        # A convex polygon winds exactly once: total turning equals 2π.
        turning = torch.atan2(cross, (edges * edges.roll(-1, 0)).sum(1)).sum()
        if abs(float(turning) - 2 * math.pi) > 1e-6:
            raise ValueError("polygon is not simple (its boundary winds more than once)")
        area_m, centroid, polar = polygon_moments(v)
        mass = density * area_m
        moment = density * polar - mass * float(centroid.square().sum())
        local = v - centroid
        object.__setattr__(self, "vertices", local)
        object.__setattr__(self, "density", float(density))
        object.__setattr__(self, "offset", (float(centroid[0]), float(centroid[1])))
        object.__setattr__(self, "mass", float(mass))
        object.__setattr__(self, "moment", float(moment))
        object.__setattr__(self, "radius", float(local.norm(dim=1).max()))
        normals = torch.stack([edges[:, 1], -edges[:, 0]], 1) / edges.norm(dim=1, keepdim=True)
        object.__setattr__(self, "inradius", float((normals * local).sum(1).min()))  # centroid to nearest edge

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def area(self) -> float:
        return self.mass / self.density


def polygon_moments(v: torch.Tensor) -> tuple[float, torch.Tensor, float]:
    """Exact area, centroid and polar second moment ∫(x² + y²) about the origin (unit density).

    Uses the shoelace-type formulas valid for any simple counter-clockwise polygon.
    """
    x, y = v[:, 0], v[:, 1]
    xn, yn = x.roll(-1), y.roll(-1)
    w = x * yn - xn * y
    area = 0.5 * w.sum()
    cx = ((x + xn) * w).sum() / (6 * area)
    cy = ((y + yn) * w).sum() / (6 * area)
    ixx = ((x * x + x * xn + xn * xn) * w).sum() / 12
    iyy = ((y * y + y * yn + yn * yn) * w).sum() / 12
    return float(area), torch.stack([cx, cy]), float(ixx + iyy)


def regular_polygon(n: int, radius: float, density: float = 1.0, phase: float = 0.0) -> Polygon:
    """A regular n-gon of circumradius ``radius`` (a 12-gon stands in for a disk).

    Example:
        >>> regular_polygon(12, 0.5).num_vertices
        12
    """
    if n < 3:
        raise ValueError(f"n must be >= 3, got {n}")
    ang = phase + 2 * math.pi * torch.arange(n, dtype=torch.float64) / n
    return Polygon(torch.stack([radius * torch.cos(ang), radius * torch.sin(ang)], 1), density)


def rectangle(width: float, height: float, density: float = 1.0) -> Polygon:
    """An axis-aligned rectangle centred at the origin.

    Example:
        >>> round(rectangle(2.0, 1.0).mass, 6)
        2.0
    """
    w, h = width / 2, height / 2
    return Polygon([[-w, -h], [w, -h], [w, h], [-w, h]], density)


def polygons_overlap(
    verts_a: torch.Tensor,
    mask_a: torch.Tensor,
    verts_b: torch.Tensor,
    mask_b: torch.Tensor,
    tol: float = 0.0,
) -> torch.Tensor:
    """Exact separating-axis test for pairs of convex polygons given in world coordinates.

    Two convex polygons overlap iff no edge normal of either separates their projections.
    Padded vertices (``mask`` False) are ignored.

    Args:
        verts_a: ``(..., K, 2)`` vertices of the first polygons, counter-clockwise.
        mask_a: ``(..., K)`` or ``(K,)`` bool mask of real vertices.
        verts_b, mask_b: the same for the second polygons.
        tol: polygons closer than ``tol`` on every axis count as overlapping (``tol = 0`` means
            interiors intersect; touching at exactly zero distance is not an overlap).

    Returns:
        ``(...,)`` bool, True where the polygons overlap.

    Example:
        >>> import torch
        >>> sq = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
        >>> m = torch.ones(4, dtype=torch.bool)
        >>> bool(polygons_overlap(sq, m, sq + 0.5, m)), bool(polygons_overlap(sq, m, sq + 1.5, m))
        (True, False)
    """
    mask_a = mask_a.expand(verts_a.shape[:-1])
    mask_b = mask_b.expand(verts_b.shape[:-1])
    axes = torch.cat([edge_normals(verts_a, mask_a), edge_normals(verts_b, mask_b)], -2)
    axis_valid = torch.cat([mask_a, mask_b], -1)
    proj_a = torch.einsum("...kd,...ad->...ak", verts_a, axes)
    proj_b = torch.einsum("...kd,...ad->...ak", verts_b, axes)
    big = torch.finfo(proj_a.dtype).max
    ma, mb = mask_a[..., None, :], mask_b[..., None, :]
    a_min = torch.where(ma, proj_a, big).amin(-1)
    a_max = torch.where(ma, proj_a, -big).amax(-1)
    b_min = torch.where(mb, proj_b, big).amin(-1)
    b_max = torch.where(mb, proj_b, -big).amax(-1)
    separated = (a_max + tol <= b_min) | (b_max + tol <= a_min)
    return ~(separated & axis_valid).any(-1)


def edge_normals(verts: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Outward unit edge normals ``(..., K, 2)`` from each real vertex to the next real one.

    Padded vertices (which repeat the last real vertex) get the closing edge's normal again.
    """
    nxt = _next_real_vertex(verts, mask)
    e = nxt - verts
    n = torch.stack([e[..., 1], -e[..., 0]], -1)
    return n / n.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(n.dtype).tiny)


def _next_real_vertex(verts: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The successor of each vertex among the real ones (real vertices come first, as in Scene)."""
    k = verts.shape[-2]
    idx = torch.arange(k, device=verts.device).expand(mask.shape)
    count = mask.sum(-1, keepdim=True)
    nxt_idx = torch.where(idx + 1 < count, idx + 1, torch.zeros_like(idx))
    return torch.gather(verts, -2, nxt_idx[..., None].expand(verts.shape))


def polygons_overlap_compiled(
    verts_a: torch.Tensor,
    mask_a: torch.Tensor,
    verts_b: torch.Tensor,
    mask_b: torch.Tensor,
    tol: float = 0.0,
) -> torch.Tensor:
    """:func:`polygons_overlap` in numba, the same arguments and answer: one call instead of a dozen torch
    operations, for the many small CPU batches of placements and pusher checks.

    Example:
        >>> import torch
        >>> sq = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], dtype=torch.float64)
        >>> m = torch.ones(4, dtype=torch.bool)
        >>> polygons_overlap_compiled(torch.stack([sq, sq]), m, torch.stack([sq + 0.5, sq + 1.5]), m).tolist()
        [True, False]
    """
    lead = np.broadcast_shapes(verts_a.shape[:-2], verts_b.shape[:-2], mask_a.shape[:-1], mask_b.shape[:-1])

    def rows(verts: torch.Tensor, mask: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        flat = verts.detach().expand(*lead, *verts.shape[-2:]).reshape(-1, *verts.shape[-2:])
        count = mask.expand(*lead, mask.shape[-1]).sum(-1).reshape(-1)
        return flat.to("cpu", torch.float64).numpy(), count.cpu().numpy()

    hit = _overlap_rows(*rows(verts_a, mask_a), *rows(verts_b, mask_b), float(tol))
    return torch.from_numpy(hit).reshape(lead).to(verts_a.device)


@nb.njit(cache=True)
def _overlap_rows(verts_a, count_a, verts_b, count_b, tol):  # pragma: no cover (compiled)
    """Row r: whether polygons ``verts_a[r, :count_a[r]]`` and ``verts_b[r, :count_b[r]]`` overlap."""
    hit = np.empty(verts_a.shape[0], np.bool_)
    for r in range(verts_a.shape[0]):
        a, na, b, nb_ = verts_a[r], count_a[r], verts_b[r], count_b[r]
        hit[r] = not (_separates(a, na, a, na, b, nb_, tol) or _separates(b, nb_, a, na, b, nb_, tol))
    return hit


@nb.njit(cache=True)
def _separates(edges, ne, a, na, b, nb_, tol):  # pragma: no cover (compiled)
    """Whether a unit edge normal of polygon ``edges`` separates polygons a and b by at least ``tol``."""
    tiny = np.finfo(np.float64).tiny
    for e in range(ne):
        e1 = e + 1 if e + 1 < ne else 0
        nx, ny = edges[e1, 1] - edges[e, 1], edges[e, 0] - edges[e1, 0]
        norm = max(math.sqrt(nx * nx + ny * ny), tiny)
        nx, ny = nx / norm, ny / norm
        a_min, a_max, b_min, b_max = np.inf, -np.inf, np.inf, -np.inf
        for v in range(na):
            d = a[v, 0] * nx + a[v, 1] * ny
            a_min, a_max = min(a_min, d), max(a_max, d)
        for v in range(nb_):
            d = b[v, 0] * nx + b[v, 1] * ny
            b_min, b_max = min(b_min, d), max(b_max, d)
        if a_max + tol <= b_min or b_max + tol <= a_min:
            return True
    return False


@nb.njit(cache=True)
def overlaps_compiled(p, model):
    """The compiled :func:`polygons_overlap` over a scene's collision pairs at poses ``p (N, 3)`` (those whose
    bounding circles intersect): whether any pair overlaps. ``model``: :class:`rtg.sim.fast_push.CompiledModel`."""
    verts, nverts, radius, pairs = model.vertices, model.num_vertices, model.radius, model.pairs
    for q in range(pairs.shape[0]):
        i, j = pairs[q, 0], pairs[q, 1]
        cx, cy, reach = p[i, 0] - p[j, 0], p[i, 1] - p[j, 1], radius[i] + radius[j]
        if cx * cx + cy * cy >= reach * reach:
            continue
        wi = np.empty((nverts[i], 2))
        wj = np.empty((nverts[j], 2))
        for w, k in ((wi, i), (wj, j)):
            c, s = math.cos(p[k, 2]), math.sin(p[k, 2])
            for v in range(nverts[k]):
                w[v, 0] = c * verts[k, v, 0] - s * verts[k, v, 1] + p[k, 0]
                w[v, 1] = s * verts[k, v, 0] + c * verts[k, v, 1] + p[k, 1]
        if not (_separates(wi, nverts[i], wi, nverts[i], wj, nverts[j], 0.0)
                or _separates(wj, nverts[j], wi, nverts[i], wj, nverts[j], 0.0)):
            return True
    return False
