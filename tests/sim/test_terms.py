"""Every energy term's gradient and Hessian against torch.func and finite differences."""

import math

import pytest
import torch
from torch.func import hessian, jacrev

from rtg.sim import Scene, Simulator, rectangle, regular_polygon
from rtg.sim.problem import StepProblem, edge_data
from rtg.sim.terms.barrier import barrier
from rtg.sim.terms.body import damping, external_force, inertia
from rtg.sim.terms.contact import contact_stencils
from rtg.sim.terms.mollifier import friction_mollifier
from rtg.sim.terms.two_point import friction_stencils, hinge_stencils

from rtg.sim.catalog import hinged_chain, mixed_scene

f64 = torch.float64


def central_difference(f, x: torch.Tensor, h: float = 1e-6) -> torch.Tensor:
    """Central differences of ``f: R^n -> R^m`` at ``x``, shape (m, n)."""
    cols = []
    for k in range(x.numel()):
        e = torch.zeros_like(x).reshape(-1)
        e[k] = h
        e = e.reshape(x.shape)
        cols.append(((f(x + e) - f(x - e)) / (2 * h)).reshape(-1))
    return torch.stack(cols, -1)


@pytest.mark.parametrize("kind", ["ipc", "log"])
def test_barrier_derivatives_match_finite_differences(kind):
    s_hat = 0.04**2
    s = torch.linspace(0.05, 0.98, 40, dtype=f64) * s_hat
    b, d1, d2 = barrier(s, s_hat, kind)
    h = 1e-10
    fd1 = (barrier(s + h, s_hat, kind)[0] - barrier(s - h, s_hat, kind)[0]) / (2 * h)
    fd2 = (barrier(s + h, s_hat, kind)[1] - barrier(s - h, s_hat, kind)[1]) / (2 * h)
    assert torch.allclose(d1, fd1, rtol=1e-6)
    assert torch.allclose(d2, fd2, rtol=1e-6)
    if kind == "ipc":  # C² clamp: value and derivatives vanish at and beyond d̂
        z = barrier(torch.tensor([s_hat, 2 * s_hat], dtype=f64), s_hat, kind)
        assert all(torch.count_nonzero(t) == 0 for t in z)
        assert (d1 < 0).all() and (d2 > 0).all()


def test_mollifier_derivatives_match_finite_differences():
    y = torch.linspace(1e-4, 3e-3, 50, dtype=f64)
    eps = 1e-3
    f0, f1, f2 = friction_mollifier(y, eps)
    h = 1e-9
    assert torch.allclose(f1, (friction_mollifier(y + h, eps)[0] - friction_mollifier(y - h, eps)[0]) / (2 * h), atol=1e-6)
    mid = (y - eps).abs() > 2 * h  # f0'' jumps at ε
    fd2 = (friction_mollifier(y + h, eps)[1] - friction_mollifier(y - h, eps)[1]) / (2 * h)
    assert torch.allclose(f2[mid], fd2[mid], atol=1e-3)


def _pair_configs(n: int, gen: torch.Generator):
    """Random poses of a square (i) near a triangle (j): vertex-to-edge and vertex-to-corner cases."""
    pose_j = torch.zeros(n, 3, dtype=f64)
    pose_j[:, 2] = torch.rand(n, generator=gen, dtype=f64) * 2 * math.pi
    ang = torch.rand(n, generator=gen, dtype=f64) * 2 * math.pi
    pose_i = torch.stack([0.55 * torch.cos(ang) * 1.9, 0.55 * torch.sin(ang) * 1.9,
                          torch.rand(n, generator=gen, dtype=f64) * 2 * math.pi], -1)
    return pose_i, pose_j


def _contact_setup():
    square, tri = rectangle(0.5, 0.5), regular_polygon(3, 0.6)
    vi = square.vertices
    start, vec, normal, valid = edge_data(tri.vertices[None])
    return vi, (start[0], vec[0], normal[0], valid[0])


def _square_vs_triangle(x, order, project=False, kappa=1e3, d_hat=0.5):
    """The four vertex stencils of a square (pose x[:3]) against a triangle (pose x[3:])."""
    vi, edges = _contact_setup()
    k = vi.shape[0]
    return contact_stencils(x[:3].expand(k, 3), vi, x[3:].expand(k, 3), tuple(t.expand(k, *t.shape) for t in edges),
                            kappa, d_hat**2, order=order, project=project)


def test_contact_stencil_derivatives_match_torch_func():
    gen = torch.Generator().manual_seed(0)
    pose_i, pose_j = _pair_configs(64, gen)  # a wide activation d̂ puts random configurations in contact
    checked = 0
    for k in range(64):
        x = torch.cat([pose_i[k], pose_j[k]])
        energy = lambda z: _square_vs_triangle(z, order=0)[0].sum()  # noqa: E731
        val, g, h, cp = _square_vs_triangle(x, order=2)
        if not torch.isfinite(val).all() or val.sum().item() == 0:
            continue
        checked += 1
        assert torch.allclose(g.sum(0), jacrev(energy)(x), rtol=1e-8, atol=1e-8)
        assert torch.allclose(h.sum(0), hessian(energy)(x), rtol=1e-7, atol=1e-6)
        assert torch.allclose(g.sum(0), central_difference(energy, x)[0], rtol=1e-5, atol=1e-5)
    assert checked >= 20


def test_projected_contact_hessian_is_psd_and_exact_one_is_not_always():
    gen = torch.Generator().manual_seed(1)
    pose_i, pose_j = _pair_configs(256, gen)
    x = torch.cat([pose_i, pose_j], -1)
    hp = torch.stack([_square_vs_triangle(z, order=2, project=True)[2] for z in x])
    he = torch.stack([_square_vs_triangle(z, order=2, project=False)[2] for z in x])
    assert torch.linalg.eigvalsh(hp).min() > -1e-8 * hp.abs().max()
    assert torch.linalg.eigvalsh(he).min() < 0


def test_hinge_and_friction_stencils_match_torch_func():
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(6, generator=gen, dtype=f64)
    a, b = torch.randn(2, generator=gen, dtype=f64), torch.randn(2, generator=gen, dtype=f64)
    tangent = torch.nn.functional.normalize(torch.randn(2, generator=gen, dtype=f64), dim=0)

    def hinge(z):
        return hinge_stencils(z[None, :3], a[None], z[None, 3:], b[None], 7.0, order=0)[0][0]

    _, g, h, _ = hinge_stencils(x[None, :3], a[None], x[None, 3:], b[None], 7.0, project=False)
    assert torch.allclose(g[0], jacrev(hinge)(x)) and torch.allclose(h[0], hessian(hinge)(x))

    for eps in (1e-3, 10.0):  # sliding and mollified (sticking) regimes
        def friction(z):
            return friction_stencils(z[None, :3], a[None], z[None, 3:], b[None], tangent[None],
                                     torch.tensor([3.0], dtype=f64), torch.tensor([0.4], dtype=f64), eps, order=0)[0][0]

        _, g, h = friction_stencils(x[None, :3], a[None], x[None, 3:], b[None], tangent[None],
                                    torch.tensor([3.0], dtype=f64), torch.tensor([0.4], dtype=f64), eps, project=False)
        assert torch.allclose(g[0], jacrev(friction)(x), atol=1e-10)
        assert torch.allclose(h[0], hessian(friction)(x), atol=1e-9)


def test_body_terms_match_torch_func():
    gen = torch.Generator().manual_seed(3)
    p1, p0, pm = (torch.randn(1, 3, 3, generator=gen, dtype=f64) for _ in range(3))
    mass, moment = torch.tensor([1.0, 2.0, 0.5], dtype=f64), torch.tensor([0.3, 0.7, 0.1], dtype=f64)
    control = torch.randn(1, 3, generator=gen, dtype=f64)
    terms = {
        "inertia": lambda p: inertia(p, p0, pm, mass, moment, 0.1, project=False),
        "damping": lambda p: damping(p, p0, mass, moment, 0.1, 2.0, project=False),
        "external": lambda p: external_force(p, control, 5.0, 2.0),
    }
    for name, term in terms.items():
        val, g, hdiag = term(p1)
        f = lambda z: term(z.reshape(1, 3, 3))[0][0]  # noqa: E731
        assert torch.allclose(g.reshape(-1), jacrev(f)(p1.reshape(-1))), name
        assert torch.allclose(torch.diag_embed(hdiag.reshape(-1)), hessian(f)(p1.reshape(-1))), name


def _contact_rich_problem(dynamic: bool, scene=None, seed=4):
    """A pusher pressed into a box that touches a second body, with a lagged contact state."""
    sim = Simulator(scene or Scene(mixed_scene().bodies[:3]), mode="dynamic" if dynamic else "quasi_static",
                    damping=0.5 if dynamic else 1.0, contact_distance=0.05)
    gen = torch.Generator().manual_seed(seed)
    if scene is None:
        p0 = torch.tensor([[[-0.78, 0.05, 0.0], [0.0, 0.0, 0.02], [1.1, 0.1, 0.3]]], dtype=f64)
    else:
        p0 = scene.rest_poses[None].clone()
        p0[0, 0] = torch.tensor([0.0, 0.48, 0.0])
    pm = p0 + 0.001 * torch.randn(p0.shape, generator=gen, dtype=f64)
    p1 = p0 + 0.004 * torch.randn(p0.shape, generator=gen, dtype=f64)
    control = torch.tensor([[2.0, -0.3, 0.1]], dtype=f64)
    return sim, p1, p0, pm, control


@pytest.mark.parametrize("dynamic", [False, True])
def test_assembled_gradient_and_hessian_match_autodiff(dynamic):
    sim, p1, p0, pm, control = _contact_rich_problem(dynamic)
    problem = StepProblem(sim.tensors, sim.params, p0, pm, control)
    assert problem.friction.b.numel() > 0  # friction is active in this configuration
    pairs = problem.active_pairs(p1, 0.0)
    ev = problem.evaluate(p1, pairs, order=2, project=False)
    assert torch.isfinite(ev.value).all()
    energy = lambda z: problem.evaluate(z.reshape(p1.shape), pairs, order=0).value[0]  # noqa: E731
    x = p1.reshape(-1)
    assert torch.allclose(ev.grad[0], jacrev(energy)(x), rtol=1e-9, atol=1e-7)
    assert torch.allclose(ev.grad[0], central_difference(energy, x, 1e-7)[0], rtol=1e-5, atol=1e-3)
    grad_fn = lambda z: problem.evaluate(z.reshape(p1.shape), pairs, order=1).grad[0]  # noqa: E731
    assert torch.allclose(ev.hess[0], jacrev(grad_fn)(x), rtol=1e-8, atol=1e-6)
    proj = problem.evaluate(p1, pairs, order=2, project=True).hess[0]
    assert torch.linalg.eigvalsh(proj).min() > 0  # damping makes the projected Hessian definite


def test_hinged_chain_hessian_matches_autodiff():
    sim, p1, p0, pm, control = _contact_rich_problem(False, hinged_chain(3))
    problem = StepProblem(sim.tensors, sim.params, p0, pm, control)
    pairs = problem.active_pairs(p1, 0.0)
    ev = problem.evaluate(p1, pairs, order=2, project=False)
    x = p1.reshape(-1)
    grad_fn = lambda z: problem.evaluate(z.reshape(p1.shape), pairs, order=1).grad[0]  # noqa: E731
    assert torch.allclose(ev.hess[0], jacrev(grad_fn)(x), rtol=1e-8, atol=1e-5)


@pytest.mark.parametrize("dynamic", [False, True])
def test_residual_jacobians_match_finite_differences(dynamic):
    sim, p1, p0, pm, control = _contact_rich_problem(dynamic)
    jac = sim.residual_jacobians(p1, p0, pm, control)
    exact = sim.residual(p1, p0, pm, control, hessian="exact")[1]
    assert torch.allclose(jac.d_next, exact, rtol=1e-9, atol=1e-6)
    res = lambda **kw: sim.residual(kw.get("p1", p1), kw.get("p0", p0), kw.get("pm", pm), kw.get("c", control))  # noqa: E731
    for name, x, j in [("p0", p0, jac.d_current), ("pm", pm, jac.d_previous), ("c", control, jac.d_control)]:
        fd = central_difference(lambda z: res(**{name: z}), x, 1e-7)
        scale = fd.abs().max().clamp_min(1.0)
        assert (j[0] - fd).abs().max() / scale < 1e-5, name
    if not dynamic:
        assert torch.count_nonzero(jac.d_previous) == 0


def test_simulator_energy_gradient_is_the_residual():
    sim, p1, p0, pm, control = _contact_rich_problem(False)
    x = p1.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(sim.energy(x, p0, pm, control).sum(), x)
    assert torch.allclose(g.reshape(1, -1), sim.residual(p1, p0, pm, control), rtol=1e-10, atol=1e-8)
