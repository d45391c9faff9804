"""Physical behaviour of the simulator: free flight, momentum, quasi-static rest, errors, determinism."""

import math

import pytest
import torch

from rtg.sim import NewtonOptions, Scene, Simulator, rectangle, regular_polygon

from rtg.sim.catalog import mixed_scene
from rtg.sim.placement import overlapping_pairs, random_placements

f64 = torch.float64


def _collision_run(dt: float, duration: float = 1.0):
    """A box and a pentagon collide off-centre: dynamic, no damping, no friction."""
    scene = Scene([regular_polygon(12, 0.2, density=50.0), rectangle(1.0, 0.6), regular_polygon(5, 0.5)])
    sim = Simulator(scene, dt=dt, mode="dynamic", damping=0.0, friction=0.0)
    s = torch.zeros(3, 6, dtype=f64)
    s[0, :2] = 20.0
    s[1] = torch.tensor([-1.5, 0.0, 0.2, 2.0, 0.0, 0.5])
    s[2] = torch.tensor([0.5, 0.3, 0.0, -1.0, 0.0, 0.0])
    m, inertia = sim.tensors.mass, sim.tensors.moment

    def momenta(x):
        lin = (m[:, None] * x[:, 3:5]).sum(0)
        ang = (m * (x[:, 0] * x[:, 4] - x[:, 1] * x[:, 3]) + inertia * x[:, 5]).sum()
        return lin, ang

    p_start, l_start = momenta(s)
    touched = False
    for _ in range(round(duration / dt)):
        s, info = sim.step(s, torch.zeros(3, dtype=f64), return_info=True)
        assert info.converged.all() and not overlapping_pairs(sim, s[None]).any()
        touched |= bool(s[2, 3] > -0.99)
    p_end, l_end = momenta(s)
    assert touched, "the bodies must actually collide"
    return float((p_end - p_start).norm() / p_start.norm()), abs(float(l_end - l_start)) / abs(float(l_start))


def test_collision_conserves_linear_momentum_and_angular_momentum_to_first_order():
    """Backward-Euler IPC conserves linear momentum exactly (internal forces cancel) but angular
    momentum only to O(Δt): the contact torque is evaluated at the end of the step."""
    lin_coarse, ang_coarse = _collision_run(0.02)
    lin_fine, ang_fine = _collision_run(0.01)
    print(f"relative momentum error: linear {lin_coarse:.2e} / {lin_fine:.2e}, "
          f"angular {ang_coarse:.3f} / {ang_fine:.3f} (dt 0.02 / 0.01)")
    assert lin_coarse < 1e-6 and lin_fine < 1e-6
    assert 1.6 < ang_coarse / ang_fine < 2.4  # first-order convergence, not an O(1) torque error


def test_free_body_moves_at_constant_velocity():
    scene = Scene([regular_polygon(12, 0.2), rectangle(1.0, 0.5)])
    sim = Simulator(scene, dt=0.01, mode="dynamic", damping=0.0, friction=0.0)
    s = torch.zeros(2, 6, dtype=f64)
    s[0, :2] = 30.0
    s[1] = torch.tensor([0.0, 0.0, 0.3, 1.5, -0.7, 1.0])
    for _ in range(100):
        s = sim.step(s, torch.zeros(3, dtype=f64))
    assert torch.allclose(s[1, 3:5], torch.tensor([1.5, -0.7], dtype=f64), atol=1e-9)
    assert torch.allclose(s[1, :2], torch.tensor([1.5, -0.7], dtype=f64), atol=1e-8)
    # the exact rigid inertia lets a spinning body's rate drift by O((ω Δt)²) per step
    assert s[1, 5].item() == pytest.approx(1.0, rel=100 * (1.0 * 0.01) ** 2)


def test_quasi_static_untouched_body_does_not_move():
    sim = Simulator(mixed_scene())
    s = torch.zeros(7, 6, dtype=f64)
    s[1:, 0] = torch.arange(6, dtype=f64) * 2.0
    s[0, :2] = torch.tensor([-3.0, 3.0])
    control = torch.tensor([3.0, 0.0, 0.0], dtype=f64)  # the pusher moves, far from everything
    out = sim.step(s, control)
    assert torch.equal(out[1:], s[1:])
    assert out[0, 0] > s[0, 0]


@pytest.mark.parametrize("mode", ["quasi_static", "dynamic"])
def test_float32_and_batching_over_leading_dims(mode):
    sim = Simulator(Scene(mixed_scene().bodies[:3]), mode=mode, dtype=torch.float32)
    s = torch.zeros(2, 3, 3, 6)
    s[..., 1, 0], s[..., 2, 0], s[..., 0, 0] = 0.0, 2.0, -1.0
    out = sim.step(s, torch.zeros(2, 3, 3))
    assert out.shape == s.shape and out.dtype == torch.float32 and torch.isfinite(out).all()


def test_bad_arguments_are_rejected_with_names():
    scene = Scene(mixed_scene().bodies[:2])
    with pytest.raises(ValueError, match="mode must be one of"):
        Simulator(scene, mode="fast")
    with pytest.raises(ValueError, match="barrier must be one of"):
        Simulator(scene, barrier="quadratic")
    with pytest.raises(ValueError, match="dt must be"):
        Simulator(scene, dt=0.0)
    with pytest.raises(ValueError, match="damping must be > 0 in quasi_static"):
        Simulator(scene, damping=0.0)
    with pytest.raises(ValueError, match="hessian must be"):
        NewtonOptions(hessian="bfgs")
    sim = Simulator(scene)
    with pytest.raises(ValueError, match=r"state must have shape \(\.\.\., 2, 6\)"):
        sim.step(torch.zeros(3, 6), torch.zeros(3))
    with pytest.raises(ValueError, match="control must have shape"):
        sim.step(torch.zeros(2, 6), torch.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        sim.step(torch.full((2, 6), float("nan")), torch.zeros(3))


def test_identical_inputs_give_bit_identical_outputs_and_batching_changes_only_the_last_bits():
    """Bit-identical for identical calls. Across batch compositions torch's CPU kernels evaluate
    sin/cos/atanh with SIMD code for the body of a tensor and scalar libm for its tail, which
    differ in the last ulp, so batched and one-by-one runs agree to round-off, not bit for bit."""
    from rtg.sim import push

    sim = Simulator(mixed_scene())
    gen = torch.Generator().manual_seed(5)
    s = random_placements(sim, 6, gen)
    body = torch.tensor([1, 2, 3, 4, 5, 6])
    angle = torch.arange(6, dtype=f64) * math.pi / 4
    batched = push(sim, s, body, angle).state
    again = push(sim, s, body, angle).state
    assert torch.equal(batched, again)
    alone = [push(sim, s[k], body[k], angle[k]) for k in range(6)]
    assert torch.allclose(batched, torch.stack([a.state for a in alone]), rtol=0, atol=1e-11)
    assert torch.equal(push(sim, s, body, angle).newton_iterations, torch.stack([a.newton_iterations for a in alone]))


@pytest.mark.parametrize(
    "options",
    [dict(barrier="log"), dict(newton=NewtonOptions(hessian="projected"))],
    ids=["log-barrier", "projected-hessian"],
)
def test_solver_variants_push_without_overlap(options):
    from rtg.sim import push

    sim = Simulator(mixed_scene(), **options)
    gen = torch.Generator().manual_seed(7)
    s = random_placements(sim, 8, gen, half_width=2.6)
    body = torch.randint(1, 7, (8,), generator=gen)
    angle = torch.randint(0, 8, (8,), generator=gen).to(f64) * math.pi / 4
    out = push(sim, s, body, angle)
    assert torch.isfinite(out.state).all() and not overlapping_pairs(sim, out.state).any()
    # these variants are slower to converge than the default exact Hessian: the projected one can
    # hit the iteration cap in a tight contact, which is then reported (converged False), not hidden
    assert out.converged.float().mean() >= 0.75
    moved = (out.state[torch.arange(8), body, :2] - s[torch.arange(8), body, :2]).norm(dim=-1)
    assert (moved > 0.3).float().mean() > 0.5  # most pushes move their object


def test_log_barrier_acts_at_any_distance_and_ipc_barrier_does_not():
    scene = Scene(mixed_scene().bodies[:3])
    p0 = torch.tensor([[[-20.0, 0.0, 0.0], [0.0, 0.0, 0.0], [3.0, 0.0, 0.0]]], dtype=f64)
    zero = torch.zeros(1, 3, dtype=f64)
    far_ipc = Simulator(scene).residual(p0, p0, p0, zero)
    far_log = Simulator(scene, barrier="log").residual(p0, p0, p0, zero)
    assert torch.count_nonzero(far_ipc) == 0
    assert far_log[0, 3] > 0 and far_log[0, 6] < 0  # bodies 1 and 2 are pushed apart
