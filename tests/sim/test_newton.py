"""The Newton step's hinge correction: exact to second order, same minimiser, fewer iterations."""

import math

import torch

from rtg.sim import NewtonOptions, Simulator, push
from rtg.sim.problem import StepProblem
from rtg.sim.catalog import hinged_chain
from rtg.sim.placement import hinge_separation
from rtg.sim.terms.kinematics import world_offset

f64 = torch.float64


def _chain_problem(links: int = 4) -> tuple[Simulator, StepProblem, torch.Tensor]:
    scene = hinged_chain(links)
    sim = Simulator(scene)
    p = scene.rest_poses[None].clone()
    p[0, 2:, 2] += 0.1 * torch.arange(1, links, dtype=f64)  # a bent chain
    control = torch.zeros(1, 3, dtype=f64)
    return sim, StepProblem(sim.tensors, sim.params, p, p.clone(), control), p


def _linearisation_error(sim: Simulator, p: torch.Tensor, step: torch.Tensor, trial: torch.Tensor) -> float:
    """max |r(trial) − (r(p) + J(p) step)| over the hinges: what the penalty sees beyond the Newton model."""
    jb = sim.tensors.joint_bodies
    a, b = sim.tensors.joint_anchors[:, 0], sim.tensors.joint_anchors[:, 1]
    r0, jac0, _ = world_offset(p[0, jb[:, 0]], a, p[0, jb[:, 1]], b)
    lin = r0 + (jac0 @ torch.cat([step[0, jb[:, 0]], step[0, jb[:, 1]]], -1)[..., None])[..., 0]
    r, _, _ = world_offset(trial[0, jb[:, 0]], a, trial[0, jb[:, 1]], b)
    return float((r - lin).abs().max())


def test_hinge_correction_cancels_the_second_order_anchor_error():
    sim, problem, p = _chain_problem()
    direction = torch.randn(p.shape, generator=torch.Generator().manual_seed(0), dtype=f64)
    direction[0, 0] = 0.0
    plain, corrected = [], []
    for t in (0.04, 0.02, 0.01):
        step = t * direction
        plain.append(_linearisation_error(sim, p, step, p + step))
        corrected.append(_linearisation_error(sim, p, step, problem.trial_point(p, step)))
    for k in range(2):  # halving the step: the plain error falls ~4× (O(t²)), the corrected one ≥ 8× (O(t³))
        assert 3.0 < plain[k] / plain[k + 1] < 5.0
        assert corrected[k] / corrected[k + 1] > 7.0
    assert corrected[-1] < 1e-2 * plain[-1]


def test_hinge_correction_leaves_translations_and_hinge_free_scenes_alone():
    sim, problem, p = _chain_problem()
    step = torch.zeros_like(p)
    step[0, 1:, :2] = torch.tensor([0.03, -0.02], dtype=f64)  # the chain slides rigidly: r is linear
    assert torch.allclose(problem.trial_point(p, step), p + step, atol=1e-15)


def test_corrected_newton_reaches_the_same_pushes_in_fewer_iterations():
    """From bent chains (a straight chain pushed end-on buckles either way, see test_fast_push), the
    pushes agree to the Newton tolerance; together they need markedly fewer Newton iterations."""
    scene = hinged_chain(6)
    gen = torch.Generator().manual_seed(3)
    s = torch.zeros(32, 7, 6, dtype=f64)
    s[:, :, :3] = scene.rest_poses
    actions = lambda: (torch.randint(1, 7, (32,), generator=gen),  # noqa: E731
                       torch.randint(0, 8, (32,), generator=gen).to(f64) * math.pi / 4)
    s = push(Simulator(scene), s, *actions()).state  # bent by a first push
    body, angle = actions()
    out = {flag: push(Simulator(scene, newton=NewtonOptions(hinge_correction=flag)), s, body, angle)
           for flag in (True, False)}
    gap = (out[True].state - out[False].state)[..., :3].abs().amax((1, 2))
    print(f"largest difference: {float(gap.max()):.1e}; below 1e-6: {int((gap < 1e-6).sum())} of 32")
    assert (gap < 1e-6).float().mean() >= 0.9
    assert out[True].converged.all() and out[False].converged.all()
    iterations = {flag: int(o.newton_iterations.sum()) for flag, o in out.items()}
    print(f"Newton iterations for 32 chain pushes: corrected {iterations[True]}, plain {iterations[False]}")
    assert iterations[True] < 0.8 * iterations[False]
    assert hinge_separation(scene, out[True].state).max() < 1e-3
