"""The compiled forms of the physics (``*_compiled`` beside each term, and :mod:`rtg.sim.fast_push`) against
the torch forms they restate, one function at a time on random inputs: the barrier, the mollifier, each
energy term, the Newton direction, the overlap test, the lagged friction, Ψ with its gradient and exact
Hessian, the tracking force and the hinges' second-order correction (the end-to-end comparison is
``test_fast_push.py``; the reverse step's Jacobians are compared in ``tests/reverse/test_reverse.py``)."""

import math

import numpy as np
import pytest
import torch

from rtg.sim import Simulator, push, rectangle
from rtg.sim import fast_push as fp
from rtg.sim.catalog import hinged_chain, mixed_scene
from rtg.sim.newton import _newton_direction
from rtg.sim.placement import overlapping_pairs, random_placements
from rtg.sim.problem import StepProblem, edge_data
from rtg.sim.geometry import overlaps_compiled, transform_points
from rtg.sim.terms.barrier import barrier, barrier_compiled
from rtg.sim.terms.body import bounded_force, damping, damping_compiled
from rtg.sim.terms.contact import contact_stencil_compiled, contact_stencils
from rtg.sim.terms.kinematics import rotate
from rtg.sim.terms.mollifier import friction_mollifier, friction_mollifier_compiled
from rtg.sim.terms.two_point import (friction_compiled, friction_stencils, hinge_compiled, hinge_stencils,
                                     lagged_friction_compiled)

f64 = torch.float64


def test_barrier_and_mollifier_values_and_derivatives_match():
    gen = torch.Generator().manual_seed(0)
    s_hat, eps = 4e-4, 1e-3
    s = torch.rand(400, generator=gen, dtype=f64) * 2 * s_hat + 1e-9  # inside and beyond the activation distance
    y = torch.rand(400, generator=gen, dtype=f64) * 3 * eps
    for reference, kernel, x, scale in ((barrier(s, s_hat), barrier_compiled, s, s_hat),
                                        (friction_mollifier(y, eps), friction_mollifier_compiled, y, eps)):
        compiled = torch.tensor([kernel(float(v), scale) for v in x], dtype=f64)  # (400, 3)
        for k in range(3):
            torch.testing.assert_close(compiled[:, k], reference[k], rtol=1e-12, atol=1e-12 * reference[k].abs().max())



def _pair_poses(gen: torch.Generator, count: int, spread: float) -> torch.Tensor:
    """``(count, 2, 3)`` poses of a body pair: body 1 within ``spread`` of body 0, any orientations."""
    pose = torch.randn(count, 2, 3, generator=gen, dtype=f64)
    pose[:, 1, :2] = pose[:, 0, :2] + spread * torch.randn(count, 2, generator=gen, dtype=f64)
    return pose


def _stencil(kernel, pose: torch.Tensor, *args) -> tuple[float, torch.Tensor, torch.Tensor]:
    """Value, gradient (6,) and Hessian (6, 6) of a compiled pair kernel for bodies 0 and 1 of ``pose (2, 3)``."""
    grad, hess, g6, h6 = np.zeros(6), np.zeros((6, 6)), np.empty(6), np.zeros((6, 6))
    value = kernel(pose.numpy(), *args, grad, hess, 2, g6, h6)
    return value, torch.from_numpy(grad), torch.from_numpy(hess)


def _assert_stencils_close(compiled: list, value, grad, hess):
    torch.testing.assert_close(torch.tensor([c[0] for c in compiled], dtype=f64), value, rtol=1e-12, atol=1e-12)
    for name, k, reference in (("gradient", 1, grad), ("Hessian", 2, hess)):
        got = torch.stack([c[k] for c in compiled])
        torch.testing.assert_close(got, reference, rtol=1e-11, atol=1e-11 * float(reference.abs().max()), msg=name)


def test_damping_and_hinge_terms_match_with_exact_hessians():
    gen = torch.Generator().manual_seed(4)
    p, p0 = torch.randn(32, 5, 3, generator=gen, dtype=f64), torch.randn(32, 5, 3, generator=gen, dtype=f64)
    mass, moment = torch.rand(5, generator=gen, dtype=f64) + 0.5, torch.rand(5, generator=gen, dtype=f64) + 0.1
    value, grad, hess_diag = damping(p, p0, mass, moment, dt=0.1, coefficient=0.7, project=False)
    for b in range(32):
        g, h, total = np.zeros(15), np.zeros((15, 15)), 0.0
        for k in range(5):
            total += damping_compiled(p[b].numpy(), p0[b].numpy(), k, float(mass[k]), float(moment[k]), 0.1, 0.7, g, h, 2)
        assert total == pytest.approx(float(value[b]), rel=1e-12)
        torch.testing.assert_close(torch.from_numpy(g), grad[b].reshape(-1), rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(torch.from_numpy(h), torch.diag(hess_diag[b].reshape(-1)), rtol=1e-12, atol=1e-12)
    pose = _pair_poses(gen, 32, 0.5)
    a, b = torch.randn(32, 2, generator=gen, dtype=f64), torch.randn(32, 2, generator=gen, dtype=f64)
    value, grad, hess, _ = hinge_stencils(pose[:, 0], a, pose[:, 1], b, stiffness=5e6, project=False)
    compiled = [_stencil(hinge_compiled, pose[e], 0, *a[e].tolist(), 1, *b[e].tolist(), 5e6) for e in range(32)]
    _assert_stencils_close(compiled, value, grad, hess)


def test_friction_and_contact_stencils_match_with_exact_hessians():
    gen = torch.Generator().manual_seed(5)
    pose = _pair_poses(gen, 64, 0.5)
    vertex, point = torch.randn(64, 2, generator=gen, dtype=f64), torch.randn(64, 2, generator=gen, dtype=f64)
    angle = torch.rand(64, generator=gen, dtype=f64) * 2 * math.pi
    tangent = torch.stack([torch.cos(angle), torch.sin(angle)], -1)
    normal_force, mu, eps = torch.rand(64, generator=gen, dtype=f64) * 100, torch.full((64,), 0.3, dtype=f64), 0.5
    value, grad, hess = friction_stencils(pose[:, 0], vertex, pose[:, 1], point, tangent, normal_force, mu, eps,
                                          project=False)  # eps wide enough that stick and slip both occur
    fric = torch.cat([torch.tensor([[0.0, 1.0]], dtype=f64).expand(64, 2), vertex, point, tangent,
                      normal_force[:, None], mu[:, None]], -1)
    compiled = [_stencil(lambda pe, *rest: friction_compiled(pe, fric[e:e + 1].numpy(), 1, eps, *rest), pose[e])
                for e in range(64)]
    _assert_stencils_close(compiled, value, grad, hess)

    box = rectangle(0.8, 0.5)  # body j; the vertex of body i comes within the barrier's reach of it
    verts = torch.zeros(2, 4, 2, dtype=f64)
    verts[1] = box.vertices.to(f64)
    edges = [e[None].expand(64, *e.shape) for e in edge_data(verts[1])]
    s_hat, kappa = 0.04, 1e3
    corner = torch.randint(4, (64,), generator=gen)
    along = torch.rand(64, 1, generator=gen, dtype=f64) * (torch.arange(64) % 2)[:, None]  # half exactly at a corner
    on_box = verts[1, corner] + along * (verts[1, (corner + 1) % 4] - verts[1, corner])
    outward = on_box / on_box.norm(dim=-1, keepdim=True) * (0.02 + 0.15 * torch.rand(64, 1, generator=gen, dtype=f64))
    pose = _pair_poses(gen, 64, 1.0)
    world = transform_points((on_box + outward)[:, None], pose[:, 1])[:, 0]  # a point near body j, world frame
    vertex = rotate(-pose[:, 0, 2], world - pose[:, 0, :2])  # that point as a vertex of body i
    value, grad, hess, closest = contact_stencils(pose[:, 0], vertex, pose[:, 1], edges, kappa, s_hat, project=False)
    assert (closest.sq_dist < s_hat).float().mean() > 0.5 and closest.on_edge.any() and (~closest.on_edge).any()
    nverts = np.array([4, 4])
    compiled = [_stencil(lambda pe, g, h, order, g6, h6: contact_stencil_compiled(
        pe, 0, 1, float(vertex[e, 0]), float(vertex[e, 1]), verts.numpy(), nverts, kappa, s_hat, g, h, order, g6, h6,
        np.empty((2, 6))), pose[e]) for e in range(64)]
    _assert_stencils_close(compiled, value, grad, hess)

def test_newton_direction_matches_on_positive_definite_and_indefinite_hessians():
    """Dense, indefinite and block-sparse Hessians (a few touching bodies: the envelope Cholesky's case,
    and the fallback's per group)."""
    gen = torch.Generator().manual_seed(1)
    n = 21  # 7 bodies
    a = torch.randn(6, n, n, generator=gen, dtype=f64)
    spd = a @ a.transpose(-1, -2) + 1e-3 * torch.eye(n, dtype=f64)
    indefinite = (a + a.transpose(-1, -2)) / 2
    touching = torch.rand(6, 7, 7, generator=gen) < 0.2  # body pairs in contact
    blocks = (touching | touching.transpose(-1, -2) | torch.eye(7, dtype=torch.bool)).repeat_interleave(3, -1)
    mask = blocks.repeat_interleave(3, -2)
    sparse = spd * mask + n * spd.abs().amax((-1, -2), keepdim=True) * torch.eye(n, dtype=f64)
    sparse_indefinite = indefinite * mask  # the fallback, one group of touching bodies at a time
    groups = [fp._touching_bodies(h.numpy(), np.empty(7, dtype=np.int64)) for h in sparse_indefinite]
    assert (sparse[..., 3:, :3] != 0).any() and min(groups) == 1 and 1 < max(groups) < 7  # (one group: whole eigh)
    grad = torch.randn(24, n, generator=gen, dtype=f64)
    hess = torch.cat([spd, indefinite, sparse, sparse_indefinite])
    reference = _newton_direction(hess, grad)
    compiled = torch.stack([torch.from_numpy(fp._direction(h.numpy(), g.numpy(), fp._solver_scratch(n)))
                            for h, g in zip(hess, grad)])
    torch.testing.assert_close(compiled, reference, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("scene", [mixed_scene(), hinged_chain(6)], ids=["mixed", "hinged"])
def test_overlap_test_agrees_with_the_exact_separating_axis_check(scene):
    sim = Simulator(scene)
    model, _ = fp.compiled_model(sim)
    gen = torch.Generator().manual_seed(2)
    if scene.joints:
        state = torch.zeros(64, sim.num_bodies, 6, dtype=f64)
        state[:, :, :3] = scene.rest_poses
    else:
        state = random_placements(sim, 64, gen, half_width=1.6)
    state[:, 1:, :3] += torch.randn(64, sim.num_bodies - 1, 3, generator=gen, dtype=f64) * torch.tensor([0.3, 0.3, 0.5])
    reference = overlapping_pairs(sim, state).any(-1)
    compiled = torch.tensor([overlaps_compiled(s[:, :3].numpy(), model) for s in state])
    assert torch.equal(compiled, reference)
    assert 0 < int(reference.sum()) < 64  # both outcomes are exercised


def _contact_states(sim: Simulator, gen: torch.Generator, count: int) -> torch.Tensor:
    """States at the end of pushes: the pusher and the pushed bodies within the barrier's reach."""
    if sim.scene.joints:
        state = torch.zeros(count, sim.num_bodies, 6, dtype=f64)
        state[:, :, :3] = sim.scene.rest_poses
    else:
        state = random_placements(sim, count, gen, half_width=1.6)
    body = torch.randint(1, sim.num_bodies, (count,), generator=gen)
    angle = torch.randint(0, 8, (count,), generator=gen).to(f64) * math.pi / 4
    return push(sim, state, body, angle, backend="torch").state


@pytest.mark.parametrize("scene", [mixed_scene(), hinged_chain(6)], ids=["mixed", "hinged"])
def test_energy_gradient_exact_hessian_and_lagged_friction_match(scene):
    sim = Simulator(scene)
    model, _ = fp.compiled_model(sim)
    gen = torch.Generator().manual_seed(3)
    p0 = _contact_states(sim, gen, 16)[:, :, :3].contiguous()
    p = p0 + torch.randn(p0.shape, generator=gen, dtype=f64) * 2e-4  # near p0, inside the barrier's reach
    control = torch.randn(16, 3, generator=gen, dtype=f64)
    problem = StepProblem(sim.tensors, sim.params, p0, p0, control)
    reference = problem.evaluate(p, problem.active_pairs(p, 0.0), order=2, project=False)
    force = bounded_force(control, sim.params.force_bound, sim.params.torque_bound)
    n = 3 * sim.num_bodies
    compared, frictions = 0, []
    for b in range(16):
        fric = np.zeros((fp.max_friction_stencils(model), 10))
        count = lagged_friction_compiled(p0[b].numpy(), model, fric)
        frictions.append(count)
        grad, hess = np.zeros(n), np.zeros((n, n))
        value = fp.energy_compiled(p[b].numpy(), p0[b].numpy(), force[b].numpy(), model, fric, count, grad, hess, 2)
        if not math.isfinite(reference.value[b]):  # (a vertex inside a body: both say so)
            assert value == math.inf
            continue
        compared += 1
        assert value == pytest.approx(float(reference.value[b]), rel=1e-10, abs=1e-9)
        torch.testing.assert_close(torch.from_numpy(grad), reference.grad[b], rtol=1e-9,
                                   atol=1e-9 * float(reference.grad[b].abs().max()))
        torch.testing.assert_close(torch.from_numpy(hess), reference.hess[b], rtol=1e-9,
                                   atol=1e-9 * float(reference.hess[b].abs().max()))
    assert compared >= 12
    assert sum(frictions) == int(problem.friction.b.numel()) > 0  # the same lagged friction stencils


def test_tracking_force_matches_the_tracking_control_through_its_bound():
    from rtg.sim.push import tracking_control

    sim = Simulator(mixed_scene())
    model, params = fp.compiled_model(sim)
    gen = torch.Generator().manual_seed(4)
    state = torch.zeros(64, sim.num_bodies, 6, dtype=f64)
    state[:, 0, :3] = torch.randn(64, 3, generator=gen, dtype=f64)
    reach = torch.logspace(-4, 0, 64, dtype=f64)[:, None]  # from tracked exactly to far past the force bound
    target = state[:, 0, :3] + torch.randn(64, 3, generator=gen, dtype=f64) * reach
    target[:, 2] = 0.0  # (the tracking law drives the pusher's angle to 0)
    reference = bounded_force(tracking_control(sim, state, target), sim.params.force_bound, sim.params.torque_bound)
    compiled, saturated = np.zeros((64, 3)), []
    for b in range(64):
        saturated.append(fp.tracking_force(state[b, :, :3].numpy(), float(target[b, 0]), float(target[b, 1]), params,
                                           float(model.mass[0]), float(model.moment[0]), compiled[b]))
    torch.testing.assert_close(torch.from_numpy(compiled), reference, rtol=1e-12, atol=1e-9)
    assert 0 < sum(s != 0 for s in saturated) < 64  # small steps track exactly, large ones hit the bound


def test_hinge_correction_matches_the_trial_point_of_the_torch_path():
    sim = Simulator(hinged_chain(6))
    model, _ = fp.compiled_model(sim)
    gen = torch.Generator().manual_seed(5)
    p = sim.scene.rest_poses.expand(32, -1, -1).clone()
    p[:, 1:] += torch.randn(32, sim.num_bodies - 1, 3, generator=gen, dtype=f64) * 1e-3  # hinges slightly open
    step = torch.randn(p.shape, generator=gen, dtype=f64) * torch.logspace(-4, -1, 32, dtype=f64)[:, None, None]
    reference = StepProblem(sim.tensors, sim.params, p, p, torch.zeros(32, 3, dtype=f64)).trial_point(p, step)
    hinges = model.joints.shape[0]
    r0, jr0, along = np.empty(2 * hinges), np.empty((hinges, 2, 6)), np.empty(2 * hinges)
    r, jr, gram = np.empty(2 * hinges), np.empty((hinges, 2, 6)), np.empty((2 * hinges, 2 * hinges))
    radius = sim.tensors.radius.double()
    compiled = []
    for b in range(32):
        pb, sb = p[b].numpy(), step[b].numpy()
        fp._hinge_stencils(pb, model, r0, jr0)
        fp._hinge_along(jr0, model, sb, along)
        reach = float((step[b, :, :2].norm(dim=-1) + radius * step[b, :, 2].abs()).max())
        compiled.append(torch.from_numpy(fp._hinge_correction(pb + sb, r0 + along, model, reach, r, jr, gram,
                                                                   fp._solver_scratch(gram.shape[0]))))
    compiled = torch.stack(compiled)
    torch.testing.assert_close(compiled, reference, rtol=1e-10, atol=1e-12)
    assert (reference - (p + step)).abs().amax((1, 2)).gt(1e-9).sum() > 16  # the correction acted on most
