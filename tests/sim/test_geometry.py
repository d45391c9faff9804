"""Polygon validation, exact mass properties and the separating-axis overlap test."""

import math

import numpy as np
import pytest
import torch

from rtg.sim import Polygon, polygons_overlap, rectangle, regular_polygon
from rtg.sim.geometry import polygons_overlap_compiled
from rtg.sim.terms.body import inertia


def random_convex_polygon(rng: np.random.Generator, k: int, scale: float = 1.0) -> np.ndarray:
    """CCW vertices of a random strictly convex polygon (sorted angles on a perturbed ellipse)."""
    ang = np.sort(rng.uniform(0, 2 * np.pi, k))
    while np.min(np.diff(np.concatenate([ang, ang[:1] + 2 * np.pi]))) < 0.3:
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
    a, b = rng.uniform(0.5, 1.5, 2) * scale
    pts = np.stack([a * np.cos(ang), b * np.sin(ang)], 1)
    return pts + rng.uniform(-2, 2, 2)  # body origin away from the centroid


def triangle_quadrature(vertices: np.ndarray, f) -> float:
    """∫ f over a convex polygon: fan triangulation, edge-midpoint rule (exact for quadratics)."""
    total = 0.0
    v0 = vertices[0]
    for a, b in zip(vertices[1:-1], vertices[2:]):
        area = 0.5 * abs((a[0] - v0[0]) * (b[1] - v0[1]) - (b[0] - v0[0]) * (a[1] - v0[1]))
        mids = [(v0 + a) / 2, (a + b) / 2, (b + v0) / 2]
        total += area / 3 * sum(f(m) for m in mids)
    return total


@pytest.mark.parametrize(
    "vertices, message",
    [
        ([[0, 0], [0, 1], [1, 1], [1, 0]], "counter-clockwise"),
        ([[0, 0], [2, 0], [1, 0.2], [2, 2], [0, 2]], "not convex"),
        ([[0, 0], [1, 0], [2, 0], [1, 1]], "collinear"),
        ([[0, 0], [1, 0], [1, 0], [0, 1]], "repeated"),
        ([[0, 0], [1e-4, 0], [0, 1e-4]], "too small"),
        ([[0, 0], [1, 0]], "shape"),
        ([[0, 0], [1, 0], [float("nan"), 1]], "finite"),
    ],
)
def test_invalid_polygons_are_rejected(vertices, message):
    with pytest.raises(ValueError, match=message):
        Polygon(vertices)


def test_invalid_density_is_rejected():
    with pytest.raises(ValueError, match="density"):
        Polygon([[0, 0], [1, 0], [0, 1]], density=0.0)


def test_known_mass_properties():
    box = rectangle(2.0, 1.0, density=3.0)
    assert box.mass == pytest.approx(6.0)
    assert box.moment == pytest.approx(6.0 * (4.0 + 1.0) / 12)
    disk = regular_polygon(64, 1.0)
    assert disk.moment == pytest.approx(0.5 * disk.mass, rel=2e-3)  # a 64-gon is nearly a disk


def test_mass_properties_match_quadrature_on_random_polygons():
    rng = np.random.default_rng(0)
    for _ in range(20):
        v = random_convex_polygon(rng, int(rng.integers(3, 9)))
        poly = Polygon(v, density=2.7)
        area = triangle_quadrature(v, lambda x: 1.0)
        cx = triangle_quadrature(v, lambda x: x[0]) / area
        cy = triangle_quadrature(v, lambda x: x[1]) / area
        polar_c = triangle_quadrature(v, lambda x: (x[0] - cx) ** 2 + (x[1] - cy) ** 2)
        assert poly.mass == pytest.approx(2.7 * area, rel=1e-12)
        assert poly.offset == pytest.approx((cx, cy), rel=1e-12, abs=1e-12)
        assert poly.moment == pytest.approx(2.7 * polar_c, rel=1e-12)
        assert Polygon(poly.vertices).offset == pytest.approx((0.0, 0.0), abs=1e-12)  # body frame at the centroid


def test_closed_form_inertia_matches_quadrature_of_the_paper_integral():
    """Eq. 8: ρ/(2Δt²) ∫ ‖X(x,p₁) − 2X(x,p₀) + X(x,p₋₁)‖² dx, in the body frame at the centroid."""
    rng = np.random.default_rng(1)
    dt, rho = 0.05, 1.3
    worst = 0.0
    for _ in range(20):
        poly = Polygon(random_convex_polygon(rng, int(rng.integers(3, 9))), density=rho)
        v = poly.vertices.numpy()
        p1, p0, pm = (rng.normal(size=3) * [1, 1, 2] for _ in range(3))

        def X(x, p):
            c, s = math.cos(p[2]), math.sin(p[2])
            return np.array([c * x[0] - s * x[1] + p[0], s * x[0] + c * x[1] + p[1]])

        ref = rho / (2 * dt**2) * triangle_quadrature(v, lambda x: np.sum((X(x, p1) - 2 * X(x, p0) + X(x, pm)) ** 2))
        t = lambda p: torch.tensor(p, dtype=torch.float64)[None, None]  # noqa: E731
        val, _, _ = inertia(t(p1), t(p0), t(pm), torch.tensor([poly.mass], dtype=torch.float64),
                            torch.tensor([poly.moment], dtype=torch.float64), dt)
        worst = max(worst, abs(float(val) - ref) / ref)
    assert worst < 1e-12, worst


def _segments_intersect(p1, p2, q1, q2) -> bool:
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    return (d1 * d2 < 0) and (d3 * d4 < 0)


def _inside(point, poly) -> bool:
    n = len(poly)
    return all(
        (poly[(k + 1) % n][0] - poly[k][0]) * (point[1] - poly[k][1])
        - (poly[(k + 1) % n][1] - poly[k][1]) * (point[0] - poly[k][0]) > 0
        for k in range(n)
    )


def test_overlap_matches_brute_force_reference():
    """SAT against edge-crossing + containment, on random pairs including padded vertex lists."""
    rng = np.random.default_rng(2)
    agree, hits = 0, 0
    for _ in range(400):
        a = random_convex_polygon(rng, int(rng.integers(3, 8)), 0.7)
        b = random_convex_polygon(rng, int(rng.integers(3, 8)), 0.7)
        ref = any(
            _segments_intersect(a[i], a[(i + 1) % len(a)], b[j], b[(j + 1) % len(b)])
            for i in range(len(a)) for j in range(len(b))
        ) or _inside(a[0], b) or _inside(b[0], a)
        pad = lambda v: torch.tensor(np.concatenate([v, np.repeat(v[-1:], 8 - len(v), 0)]))  # noqa: E731
        mask = lambda v: torch.arange(8) < len(v)  # noqa: E731
        got = bool(polygons_overlap(pad(a), mask(a), pad(b), mask(b)))
        agree += got == ref == bool(polygons_overlap_compiled(pad(a), mask(a), pad(b), mask(b)))
        hits += ref
    assert agree == 400
    assert 50 < hits < 350  # the sample exercises both outcomes


@pytest.mark.parametrize("tol", [0.0, 0.05])
def test_compiled_overlap_gives_the_torch_answer_on_every_pair_and_clearance(tol):
    """The numba twin against the torch test on batches of padded polygons, and broadcast as its callers do."""
    rng = np.random.default_rng(3)
    def padded(k: int) -> np.ndarray:
        v = random_convex_polygon(rng, k, 0.7)
        return np.concatenate([v, np.repeat(v[-1:], 8 - k, 0)])
    counts = rng.integers(3, 8, (2, 600))
    a = torch.tensor(np.stack([padded(k) for k in counts[0]]))
    b = torch.tensor(np.stack([padded(k) for k in counts[1]]))
    mask_a, mask_b = (torch.arange(8) < torch.tensor(counts[0])[:, None]), (torch.arange(8) < torch.tensor(counts[1])[:, None])
    want = polygons_overlap(a, mask_a, b, mask_b, tol=tol)
    assert torch.equal(polygons_overlap_compiled(a, mask_a, b, mask_b, tol=tol), want)
    assert 100 < int(want.sum()) < 500
    # broadcasting as the callers use it: one polygon against a (rows, others) block, one mask for all
    block = b[:60].view(10, 6, 8, 2)
    one = a[0].expand_as(block)
    torch.testing.assert_close(polygons_overlap_compiled(one, mask_a[0], block, mask_b[:60].view(10, 6, 8), tol=tol),
                               polygons_overlap(one, mask_a[0], block, mask_b[:60].view(10, 6, 8), tol=tol))
