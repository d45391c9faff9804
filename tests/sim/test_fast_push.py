"""The compiled push reproduces the torch reference push."""

import math

import pytest
import torch

from rtg.sim import NewtonOptions, Simulator, push
from rtg.sim.catalog import hinged_chain, mixed_scene
from rtg.sim.placement import overlapping_pairs, random_placements

f64 = torch.float64


def _actions(n, gen, n_objects=6):
    body = torch.randint(1, n_objects + 1, (n,), generator=gen)
    angle = torch.randint(0, 8, (n,), generator=gen).to(f64) * math.pi / 4
    return body, angle


def test_compiled_matches_torch_on_mixed_scenes():
    sim = Simulator(mixed_scene())
    gen = torch.Generator().manual_seed(11)
    s = random_placements(sim, 24, gen, half_width=2.6)
    for _ in range(2):
        body, angle = _actions(24, gen)
        ref = push(sim, s, body, angle, backend="torch")
        fast = push(sim, s, body, angle, backend="compiled")
        assert (fast.state - ref.state).abs().max() < 1e-9
        assert (fast.newton_iterations == ref.newton_iterations).float().mean() >= 0.9
        assert torch.equal(fast.converged, ref.converged) and torch.equal(fast.valid, ref.valid)
        s = ref.state


def test_compiled_matches_torch_on_the_hinged_chain():
    """Chain pushes can sit near unstable equilibria (a straight chain pushed end-on buckles either
    way), where round-off picks the branch: elements must agree to round-off whenever both solvers
    took the same Newton path, and most must."""
    scene = hinged_chain(6)
    sim = Simulator(scene)
    gen = torch.Generator().manual_seed(12)
    s = torch.zeros(12, 7, 6, dtype=f64)
    s[:, :, :3] = scene.rest_poses
    body, angle = _actions(12, gen)
    ref = push(sim, s, body, angle, backend="torch")
    fast = push(sim, s, body, angle, backend="compiled")
    same_path = fast.newton_iterations == ref.newton_iterations
    gap = (fast.state - ref.state).abs().amax((1, 2))
    assert (gap[same_path] < 1e-9).all()
    assert same_path.float().mean() >= 0.6
    assert not overlapping_pairs(sim, fast.state).any()


def test_compiled_push_is_independent_of_batch_composition():
    sim = Simulator(mixed_scene())
    gen = torch.Generator().manual_seed(13)
    s = random_placements(sim, 5, gen)
    body, angle = _actions(5, gen)
    batched = push(sim, s, body, angle, backend="compiled").state
    alone = torch.stack([push(sim, s[k:k + 1], body[k:k + 1], angle[k:k + 1], backend="compiled").state[0]
                         for k in range(5)])
    assert torch.equal(batched, alone)


def test_backend_choice_is_validated():
    s = torch.zeros(2, 2, 6, dtype=f64)
    s[:, 0, 0] = -5.0
    dynamic = Simulator(hinged_chain(1), mode="dynamic")
    with pytest.raises(ValueError, match="backend 'compiled' needs"):
        push(dynamic, s, torch.tensor([1, 1]), torch.zeros(2), backend="compiled")
    with pytest.raises(ValueError, match="backend must be one of"):
        push(Simulator(hinged_chain(1)), s, torch.tensor([1, 1]), torch.zeros(2), backend="gpu")
    projected = Simulator(hinged_chain(1), newton=NewtonOptions(hessian="projected"))
    out = push(projected, s, torch.tensor([1, 1]), torch.zeros(2))  # auto falls back to torch
    assert out.converged.all()


def test_compiled_push_rejects_overlapping_input():
    sim = Simulator(mixed_scene())
    s = random_placements(sim, 2, torch.Generator().manual_seed(14))
    s[1, 2, :2] = s[1, 1, :2]  # two objects on top of each other
    with pytest.raises(ValueError, match=r"overlapping bodies in batch elements \[1\]"):
        push(sim, s, torch.tensor([1, 3]), torch.zeros(2), backend="compiled")
