"""The compiled kernels of :mod:`rtg.sim.fast_push` against the torch terms they restate, one function at a
time on random inputs: the barrier, the mollifier, the Newton direction, the overlap test, the lagged
friction, Ψ with its gradient and exact Hessian, the tracking force and the hinges' second-order
correction (the end-to-end comparison is ``test_fast_push.py``; the reverse step's Jacobians are
compared in ``tests/reverse/test_reverse.py``)."""

import math

import numpy as np
import pytest
import torch

from rtg.sim import Simulator, push
from rtg.sim import fast_push as fp
from rtg.sim.catalog import hinged_chain, mixed_scene
from rtg.sim.newton import _newton_direction
from rtg.sim.placement import overlapping_pairs, random_placements
from rtg.sim.problem import StepProblem
from rtg.sim.terms.barrier import barrier
from rtg.sim.terms.body import bounded_force
from rtg.sim.terms.mollifier import friction_mollifier

f64 = torch.float64


def test_barrier_and_mollifier_values_and_derivatives_match():
    gen = torch.Generator().manual_seed(0)
    s_hat, eps = 4e-4, 1e-3
    s = torch.rand(400, generator=gen, dtype=f64) * 2 * s_hat + 1e-9  # inside and beyond the activation distance
    y = torch.rand(400, generator=gen, dtype=f64) * 3 * eps
    for reference, kernel, x, scale in ((barrier(s, s_hat), fp._barrier, s, s_hat),
                                        (friction_mollifier(y, eps), fp._mollifier, y, eps)):
        compiled = torch.tensor([kernel(float(v), scale) for v in x], dtype=f64)  # (400, 3)
        for k in range(3):
            torch.testing.assert_close(compiled[:, k], reference[k], rtol=1e-12, atol=1e-12 * reference[k].abs().max())


def test_newton_direction_matches_on_positive_definite_and_indefinite_hessians():
    gen = torch.Generator().manual_seed(1)
    n = 21  # 7 bodies
    a = torch.randn(6, n, n, generator=gen, dtype=f64)
    spd = a @ a.transpose(-1, -2) + 1e-3 * torch.eye(n, dtype=f64)
    indefinite = (a + a.transpose(-1, -2)) / 2
    grad = torch.randn(12, n, generator=gen, dtype=f64)
    hess = torch.cat([spd, indefinite])
    reference = _newton_direction(hess, grad)
    compiled = torch.stack([torch.from_numpy(fp._direction(h.numpy(), g.numpy())) for h, g in zip(hess, grad)])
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
    compiled = torch.tensor([fp._overlap(s[:, :3].numpy(), model) for s in state])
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
        count = fp._lag_friction(p0[b].numpy(), model, fric)
        frictions.append(count)
        grad, hess = np.zeros(n), np.zeros((n, n))
        value = fp._energy(p[b].numpy(), p0[b].numpy(), force[b].numpy(), model, fric, count, grad, hess, 2)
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
        compiled.append(torch.from_numpy(fp._hinge_correction(pb + sb, r0 + along, model, reach, r, jr, gram)))
    compiled = torch.stack(compiled)
    torch.testing.assert_close(compiled, reference, rtol=1e-10, atol=1e-12)
    assert (reference - (p + step)).abs().amax((1, 2)).gt(1e-9).sum() > 16  # the correction acted on most
