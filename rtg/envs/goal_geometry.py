"""Exact planar geometry behind the goal tests and the implicit-HER rewards (paper §5.2).

- :func:`min_enclosing_circle`: the smallest circle holding a set of points (Gathering's I-HER:
  some circle of radius R holds every object centre iff this radius is <= R).
- :func:`max_centre_separation`: how far apart two circles of radius R can be while the first holds
  one group of points and the second the other (Sorting's I-HER needs >= 2R).
- :func:`rigid_align`: the least-squares rotation and translation of one point set onto another
  (Kabsch in 2D; ArtManip's I-HER).

All are batched over leading dimensions and enumerate the finitely many candidates that the optimum
must be one of, so they are exact up to floating point.
"""

from __future__ import annotations

import itertools

import torch

__all__ = ["max_centre_separation", "min_enclosing_circle", "rigid_align"]

_TOL = 1e-9


def min_enclosing_circle(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Centre ``(..., 2)`` and radius ``(...)`` of the smallest circle containing ``points (..., n, 2)``.

    The minimal circle is determined by two points (a diameter) or three (a circumcircle); all such
    circles are enumerated and the smallest one containing every point is kept.

    Example:
        >>> import torch
        >>> c, r = min_enclosing_circle(torch.tensor([[0.0, 0.0], [2.0, 0.0], [1.0, 0.5]]))
        >>> c.tolist(), float(r)
        ([1.0, 0.0], 1.0)
    """
    n = points.shape[-2]
    if n == 1:
        return points[..., 0, :], points.new_zeros(points.shape[:-2])
    pairs = torch.tensor(list(itertools.combinations(range(n), 2)), device=points.device)
    a, b = points[..., pairs[:, 0], :], points[..., pairs[:, 1], :]
    centres, radii = [(a + b) / 2], [(a - b).norm(dim=-1) / 2]
    if n >= 3:
        triples = torch.tensor(list(itertools.combinations(range(n), 3)), device=points.device)
        c, r = _circumcircle(*(points[..., triples[:, k], :] for k in range(3)))
        centres.append(c)
        radii.append(r)
    centre, radius = torch.cat(centres, -2), torch.cat(radii, -1)  # (..., C, 2), (..., C)
    dist = (points[..., None, :, :] - centre[..., :, None, :]).norm(dim=-1).amax(-1)  # (..., C)
    holds = dist <= radius * (1 + _TOL) + _TOL
    radius = torch.where(holds, radius, torch.inf)
    best = radius.argmin(-1, keepdim=True)
    return centre.gather(-2, best[..., None].expand(*best.shape, 2)).squeeze(-2), radius.gather(-1, best).squeeze(-1)


def max_centre_separation(group_a: torch.Tensor, group_b: torch.Tensor, radius: float) -> torch.Tensor:
    """``max |c_a − c_b|`` over centres with every point of ``group_a`` within ``radius`` of ``c_a``
    and every point of ``group_b`` within ``radius`` of ``c_b``; ``-inf`` where a group does not fit.

    The feasible centres of a group form C = ∩ discs(p, R), a convex set bounded by circular arcs
    meeting at vertices. The maximum distance between two such sets is attained at boundary points
    that are (vertex, vertex), (vertex, the point of an arc farthest from it) or (arc, arc) with both
    points on the line through the two arc centres; all three kinds are enumerated.

    Args:
        group_a: ``(..., n_a, 2)`` points.
        group_b: ``(..., n_b, 2)`` points.
        radius: the circle radius R (> 0).

    Example:
        >>> import torch
        >>> a = torch.tensor([[0.0, 0.0]], dtype=torch.float64)
        >>> b = torch.tensor([[3.0, 0.0]], dtype=torch.float64)
        >>> float(max_centre_separation(a, b, 1.0))   # 3 + 1 + 1: both circles slide outwards
        5.0
    """
    if radius <= 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    va, ok_a = _lens_vertices(group_a, radius)  # (..., Ka, 2), (..., Ka)
    vb, ok_b = _lens_vertices(group_b, radius)
    inside_a = lambda x: _inside_all(x, group_a, radius)
    inside_b = lambda x: _inside_all(x, group_b, radius)
    cands = []
    # vertex - vertex
    d = (va[..., :, None, :] - vb[..., None, :, :]).norm(dim=-1)
    cands.append(torch.where(ok_a[..., :, None] & ok_b[..., None, :], d, -torch.inf).flatten(-2))
    # vertex - farthest arc point, both ways
    for v, ok, centres, inside in ((va, ok_a, group_b, inside_b), (vb, ok_b, group_a, inside_a)):
        away = centres[..., None, :, :] - v[..., :, None, :]  # (..., K, n, 2)
        far = centres[..., None, :, :] + radius * away / away.norm(dim=-1, keepdim=True).clamp_min(1e-300)
        valid = ok[..., :, None] & inside(far.flatten(-3, -2)).unflatten(-1, away.shape[-3:-1])
        cands.append(torch.where(valid, (far - v[..., :, None, :]).norm(dim=-1), -torch.inf).flatten(-2))
    # arc - arc along the line of centres
    diff = group_b[..., None, :, :] - group_a[..., :, None, :]  # (..., na, nb, 2)
    length = diff.norm(dim=-1, keepdim=True)
    e = torch.where(length > 0, diff / length.clamp_min(1e-300), torch.tensor([1.0, 0.0], dtype=diff.dtype))
    xa = group_a[..., :, None, :] - radius * e
    xb = group_b[..., None, :, :] + radius * e
    valid = (inside_a(xa.flatten(-3, -2)) & inside_b(xb.flatten(-3, -2))).unflatten(-1, diff.shape[-3:-1])
    cands.append(torch.where(valid, length[..., 0] + 2 * radius, -torch.inf).flatten(-2))
    best = torch.cat(cands, -1).amax(-1)
    fits = (min_enclosing_circle(group_a)[1] <= radius * (1 + _TOL)) & (
        min_enclosing_circle(group_b)[1] <= radius * (1 + _TOL))
    return torch.where(fits, best, -torch.inf)


def rigid_align(points: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``target (..., n, 2)`` moved by the rotation and translation that best fit it to ``points``.

    Least squares (Kabsch): with centred sets P, Q the optimal angle is
    ``atan2(Σ q × p, Σ q · p)``; no reflection is allowed.

    Example:
        >>> import math, torch
        >>> from rtg.sim.geometry import rotation
        >>> q = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]], dtype=torch.float64)
        >>> p = q @ rotation(torch.tensor(0.7, dtype=torch.float64)).T + torch.tensor([3.0, -1.0], dtype=torch.float64)
        >>> bool(torch.allclose(rigid_align(p, q), p))
        True
    """
    pc, qc = points.mean(-2, keepdim=True), target.mean(-2, keepdim=True)
    p, q = points - pc, target - qc
    cross = (q[..., 0] * p[..., 1] - q[..., 1] * p[..., 0]).sum(-1)
    dot = (q * p).sum((-2, -1))
    angle = torch.atan2(cross, dot)
    c, s = torch.cos(angle)[..., None], torch.sin(angle)[..., None]
    rotated = torch.stack([c * q[..., 0] - s * q[..., 1], s * q[..., 0] + c * q[..., 1]], -1)
    return rotated + pc


def _circumcircle(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Circumcentre and radius of triangles; collinear triangles get an infinite radius."""
    ab, ac = b - a, c - a
    den = 2 * (ab[..., 0] * ac[..., 1] - ab[..., 1] * ac[..., 0])
    ab2, ac2 = (ab * ab).sum(-1), (ac * ac).sum(-1)
    ok = den.abs() > 1e-12 * (ab2 + ac2).clamp_min(1e-300)
    safe = torch.where(ok, den, torch.ones_like(den))
    ux = (ac[..., 1] * ab2 - ab[..., 1] * ac2) / safe
    uy = (ab[..., 0] * ac2 - ac[..., 0] * ab2) / safe
    offset = torch.stack([ux, uy], -1)
    return a + offset, torch.where(ok, offset.norm(dim=-1), torch.inf)


def _lens_vertices(points: torch.Tensor, radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Pairwise intersections of the radius-R circles around ``points`` that lie in every disc."""
    n = points.shape[-2]
    if n < 2:
        empty = points.new_zeros(*points.shape[:-2], 0, 2)
        return empty, empty[..., 0].bool()
    pairs = torch.tensor(list(itertools.combinations(range(n), 2)), device=points.device)
    a, b = points[..., pairs[:, 0], :], points[..., pairs[:, 1], :]
    mid, half = (a + b) / 2, (b - a) / 2
    h2 = half.norm(dim=-1) ** 2
    meet = (h2 > 0) & (h2 <= radius**2)
    t = torch.sqrt((radius**2 - h2).clamp_min(0) / h2.clamp_min(1e-300))[..., None]
    perp = torch.stack([-half[..., 1], half[..., 0]], -1)
    verts = torch.cat([mid + t * perp, mid - t * perp], -2)
    ok = torch.cat([meet, meet], -1) & _inside_all(verts, points, radius)
    return verts, ok


def _inside_all(x: torch.Tensor, points: torch.Tensor, radius: float) -> torch.Tensor:
    """``(..., K)`` whether each of ``x (..., K, 2)`` lies within ``radius`` of every point."""
    d = (x[..., :, None, :] - points[..., None, :, :]).norm(dim=-1).amax(-1)
    return d <= radius * (1 + _TOL) + _TOL
