"""Goal-region geometry against brute-force references (dense grids over candidate centres)."""

import math

import torch

from rtg.envs.goal_geometry import max_centre_separation, min_enclosing_circle, rigid_align
from rtg.sim.geometry import rotation

f64 = torch.float64


def _grid(lo, hi, n=801):
    g = torch.linspace(lo, hi, n, dtype=f64)
    return torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)


def test_min_enclosing_circle_matches_a_dense_grid_search():
    gen = torch.Generator().manual_seed(0)
    pts = torch.rand(20, 6, 2, generator=gen, dtype=f64) * 4 - 2
    centre, radius = min_enclosing_circle(pts)
    grid = _grid(-2.5, 2.5)
    for k in range(20):
        need = (grid[:, None] - pts[k][None]).norm(dim=-1).amax(-1)  # radius needed at each grid centre
        assert float(need.min()) >= float(radius[k]) - 1e-12  # nothing beats the exact circle
        assert float(need.min()) <= float(radius[k]) + 5e-3  # and the grid gets within its spacing
        assert float((pts[k] - centre[k]).norm(dim=-1).max()) <= float(radius[k]) + 1e-9


def test_min_enclosing_circle_collinear_and_single_points():
    line = torch.tensor([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]], dtype=f64)
    c, r = min_enclosing_circle(line)
    assert c.tolist() == [1.5, 0.0] and float(r) == 1.5
    c, r = min_enclosing_circle(torch.tensor([[2.0, 1.0]], dtype=f64))
    assert c.tolist() == [2.0, 1.0] and float(r) == 0.0


def test_max_centre_separation_matches_dense_sampling_of_the_feasible_centres():
    gen = torch.Generator().manual_seed(1)
    grid = _grid(-4.0, 4.0, 401)
    radius = 1.2
    checked = 0
    for _ in range(12):
        a = torch.rand(3, 2, generator=gen, dtype=f64) * 1.5 - 2.5
        b = torch.rand(3, 2, generator=gen, dtype=f64) * 1.5 + 0.5
        exact = float(max_centre_separation(a, b, radius))
        ca = grid[(grid[:, None] - a[None]).norm(dim=-1).amax(-1) <= radius]
        cb = grid[(grid[:, None] - b[None]).norm(dim=-1).amax(-1) <= radius]
        if len(ca) == 0 or len(cb) == 0:
            assert exact == -math.inf
            continue
        sampled = float(torch.cdist(ca, cb).max())
        assert sampled <= exact + 1e-9 and exact - sampled < 0.06, (exact, sampled)
        checked += 1
    assert checked >= 6


def test_max_centre_separation_of_groups_that_do_not_fit_is_minus_infinity():
    a = torch.tensor([[0.0, 0.0], [3.0, 0.0]], dtype=f64)  # needs radius 1.5
    b = torch.tensor([[5.0, 0.0]], dtype=f64)
    assert float(max_centre_separation(a, b, 1.0)) == -math.inf
    assert float(max_centre_separation(a, b, 1.5)) == 5.0 - 1.5 + 1.5


def test_rigid_align_recovers_a_rotation_and_translation_and_never_reflects():
    gen = torch.Generator().manual_seed(2)
    q = torch.randn(6, 2, generator=gen, dtype=f64)
    for angle in (0.3, -2.5, math.pi):
        p = q @ rotation(torch.tensor(angle, dtype=f64)).T + torch.tensor([1.0, 2.0], dtype=f64)
        assert torch.allclose(rigid_align(p, q), p, atol=1e-12)
    mirrored = q * torch.tensor([1.0, -1.0], dtype=f64)
    assert not torch.allclose(rigid_align(mirrored, q), mirrored, atol=1e-3)
