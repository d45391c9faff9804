"""The push action: placement rule, tracking, and zero overlaps over many random pushes."""

import math

import pytest
import torch

import rtg
from rtg.sim import Scene, Simulator, drive_pusher, polygons_overlap, push, pusher_start, rectangle, regular_polygon

from rtg.sim.catalog import hinged_chain, mixed_scene
from rtg.sim.placement import hinge_separation, overlapping_pairs, random_placements
from rtg.sim.push import pusher_start_compiled

f64 = torch.float64


@pytest.mark.parametrize("shape, angle", [("box", 0.0), ("box", 1.5 * math.pi), ("disk", 0.25 * math.pi)])
def test_centred_push_moves_object_along_the_push_direction(shape, angle):
    """Through a face centre (box) or the centre of a 12-gon; a box pushed at a corner would turn."""
    obj = rectangle(1.0, 1.0) if shape == "box" else regular_polygon(12, 0.5, phase=math.pi / 12)
    sim = Simulator(Scene([regular_polygon(12, 0.25, density=50.0), obj]))
    s = torch.zeros(2, 6, dtype=f64)
    out = push(sim, s, torch.tensor(1), torch.tensor(angle), stride=2.0)
    d = torch.tensor([math.cos(angle), math.sin(angle)], dtype=f64)
    moved = out.state[1, :2]
    # the pusher starts d̂ behind the object and travels 2.0: the object moves 2.0 - d̂ - gap - lag
    along = float(moved @ d)
    assert 1.9 < along < 2.0, along
    assert abs(float(moved @ torch.tensor([-d[1], d[0]]))) < 1e-6
    assert abs(float(out.state[1, 2])) < 1e-4  # a centred push does not rotate the object
    assert out.converged and out.valid


@pytest.mark.parametrize("place", [pusher_start, pusher_start_compiled])
def test_placement_is_the_largest_negative_alpha_with_clearance(place):
    sim = Simulator(mixed_scene())
    gen = torch.Generator().manual_seed(0)
    s = random_placements(sim, 64, gen, half_width=2.4)  # crowded: other bodies often block the way
    body = torch.randint(1, 7, (64,), generator=gen)
    angle = torch.randint(0, 8, (64,), generator=gen).to(f64) * math.pi / 4
    d = torch.stack([torch.cos(angle), torch.sin(angle)], -1)
    start = place(sim, s, body, d)
    alpha = ((start - s[torch.arange(64), body, :2]) * d).sum(-1)
    assert (alpha < 0).all()
    clearance = sim.params.contact_distance

    def blocked(a):
        x = s.clone()
        x[:, 0, :2] = s[torch.arange(64), body, :2] + a[:, None] * d
        x[:, 0, 2] = 0
        w = sim.world_vertices(x)
        m = sim.scene.vertex_mask
        return polygons_overlap(w[:, :1].expand_as(w[:, 1:]), m[0], w[:, 1:], m[1:], tol=clearance * (1 - 1e-9)).any(-1)

    assert not blocked(alpha).any()  # clear at the chosen α
    assert blocked(alpha + 1e-6).all()  # and any larger α is not
    # somewhere in between the pusher would be clear again only if α were not the largest: sample
    for frac in torch.linspace(0.02, 0.98, 25, dtype=f64):
        a = alpha * frac
        assert blocked(a).all()


@pytest.mark.parametrize("scene", ["mixed", "chain"])
def test_the_compiled_alpha_rule_places_the_pusher_where_the_torch_one_does(scene):
    sim = rtg.make_env("artmanip").sim if scene == "chain" else Simulator(mixed_scene())
    gen = torch.Generator().manual_seed(2)
    s = random_placements(sim, 256, gen, half_width=2.4) if scene == "mixed" else \
        rtg.make_env("artmanip").task.sample_initial_states(256, gen)
    s[..., 2] += torch.rand(s.shape[:-1], generator=gen, dtype=f64) * (scene == "mixed")  # turned bodies
    body = torch.randint(1, sim.num_bodies, (4, 64), generator=gen)
    angle = torch.rand(4, 64, generator=gen, dtype=f64) * 2 * math.pi  # any direction, not only the 8
    d = torch.stack([torch.cos(angle), torch.sin(angle)], -1)
    s = s.view(4, 64, *s.shape[1:])
    torch.testing.assert_close(pusher_start_compiled(sim, s, body, d), pusher_start(sim, s, body, d),
                               atol=1e-12, rtol=0)
    assert pusher_start_compiled(sim, s.float(), body, d.float()).dtype == torch.float32


def test_start_jacobian_matches_central_differences_in_crowded_scenes():
    sim = Simulator(mixed_scene())
    gen = torch.Generator().manual_seed(1)
    s = random_placements(sim, 64, gen, half_width=2.4)
    s[..., 2] = torch.rand(s.shape[:-1], generator=gen, dtype=f64) * 2 * math.pi  # turned bodies: axes move too
    body = torch.randint(1, 7, (64,), generator=gen)
    angle = torch.randint(0, 8, (64,), generator=gen).to(f64) * math.pi / 4
    d = torch.stack([torch.cos(angle), torch.sin(angle)], -1)
    start, jac = pusher_start(sim, s, body, d, jacobian=True)
    assert torch.equal(start, pusher_start(sim, s, body, d))
    eps, fd = 1e-6, torch.zeros_like(jac)
    for i in range(3 * sim.num_bodies):
        step = torch.zeros(64, 3 * sim.num_bodies, dtype=f64)
        step[:, i] = eps
        shifted = [s.clone() for _ in range(2)]
        shifted[0][..., :3] += step.view(64, -1, 3)
        shifted[1][..., :3] -= step.view(64, -1, 3)
        fd[..., i] = (pusher_start(sim, shifted[0], body, d) - pusher_start(sim, shifted[1], body, d)) / (2 * eps)
    err = (jac - fd).abs().amax((-1, -2))
    # (a row whose binding vertex, axis or body switches within ±eps has a kink: allow one in 64)
    assert (err < 1e-6).sum() >= 63 and err.median() < 1e-8
    depends = (jac.view(64, 2, -1, 3) != 0).any(1)  # (row, body, x / y / θ)
    blocker = depends.any(-1) & (torch.arange(sim.num_bodies) != body[:, None])
    turning = depends[torch.arange(64), body, 2]
    assert blocker.any(-1).sum() >= 5 and turning.sum() >= 32  # (10 and 54 rows at this seed)


def test_invalid_start_leaves_state_unchanged():
    sim = Simulator(Scene(mixed_scene().bodies[:2]))
    s = torch.zeros(2, 2, 6, dtype=f64)
    s[:, 0, 0] = -5.0
    starts = torch.tensor([[0.1, 0.0], [-2.0, 0.0]], dtype=f64)  # inside the box, clear of it
    out = drive_pusher(sim, s, starts, torch.tensor([[1.0, 0.0], [1.0, 0.0]], dtype=f64))
    assert out.valid.tolist() == [False, True] and out.converged.tolist() == [False, True]
    assert torch.equal(out.state[0], s[0]) and out.state[1, 0, 0] > -1.5
    with pytest.raises(ValueError, match="overlapping bodies"):
        sim.step(torch.zeros(2, 6, dtype=f64), torch.zeros(3, dtype=f64))
    with pytest.raises(ValueError, match="body must be in 1..1"):
        push(sim, s, torch.tensor(0), torch.tensor(0.0))
    with pytest.raises(ValueError, match="substeps"):
        drive_pusher(sim, s, torch.zeros(2, dtype=f64), torch.ones(2, dtype=f64), substeps=0)


@pytest.mark.parametrize("backend, scenes, rounds", [("compiled", 512, 4), ("torch", 128, 2)])
def test_no_overlap_and_no_nan_over_many_random_pushes_in_mixed_scenes(backend, scenes, rounds):
    """2048 pushes on the compiled backend, 256 on the torch reference (which is 30× slower)."""
    sim = Simulator(mixed_scene())
    gen = torch.Generator().manual_seed(1)
    s = random_placements(sim, scenes, gen, half_width=2.6)
    for _ in range(rounds):  # consecutive random pushes of every scene
        body = torch.randint(1, 7, (scenes,), generator=gen)
        angle = torch.randint(0, 8, (scenes,), generator=gen).to(f64) * math.pi / 4
        out = push(sim, s, body, angle, backend=backend)
        assert torch.isfinite(out.state).all()
        assert not overlapping_pairs(sim, out.state).any()
        assert out.converged.float().mean() > 0.99
        s = out.state


def test_hinged_chain_stays_intact_and_free_of_overlaps():
    scene = hinged_chain(6)
    sim = Simulator(scene)
    gen = torch.Generator().manual_seed(2)
    s = torch.zeros(64, 7, 6, dtype=f64)
    s[:, :, :3] = scene.rest_poses
    worst = 0.0
    for _ in range(6):
        body = torch.randint(1, 7, (64,), generator=gen)
        angle = torch.randint(0, 8, (64,), generator=gen).to(f64) * math.pi / 4
        out = push(sim, s, body, angle)  # compiled backend (the torch one is matched in test_fast_push)
        s = out.state
        assert torch.isfinite(s).all() and not overlapping_pairs(sim, s).any(-1).any()
        worst = max(worst, float(hinge_separation(scene, s).max()))
    print(f"worst hinge residual after pushes: {worst:.2e}")
    assert worst < 1e-3
    assert (s[:, 1:, :2] - scene.rest_poses[1:, :2]).norm(dim=-1).max() > 0.5  # the chain did move


# An ArtManip state (pusher, then the six links) and a push whose 7th sub-step jams the chain: Newton
# needs a few hundred iterations there; stopped at 100 it left a hinge open by 5.5e-3 (5× the tolerance).
_JAM_POSES = [-1.7062927781346426, -0.3874062785387594, -0.044665878282399825, -2.0376008127811365, 0.368395221523585,
              0.6430048261826318, -1.2632744219027126, 0.4623029749348138, -0.4016279571276964, -1.2894270061534598,
              0.19367498811555878, -2.9340728740940367, -1.300369442702999, -0.03362422172857424, -0.30372972116866537,
              -0.46685684016427037, -0.36618898301510433, -0.4555441158434186, 0.35361698176514894,
              -0.39345924948167216, 0.38909418899770315]
_JAM_START, _JAM_DISPLACEMENT = [-0.5275461178863132, 0.36839522152358484], [-2.0, 0.0]


@pytest.mark.parametrize("backend", ["compiled", "torch"])
def test_a_push_that_jams_the_chain_converges_and_keeps_its_hinges_closed(backend):
    env = rtg.make_env("artmanip")
    task, sim = env.task, env.sim
    state = torch.zeros(1, 7, 6, dtype=f64)
    state[0, :, :3] = torch.tensor(_JAM_POSES, dtype=f64).reshape(7, 3)
    start, disp = torch.tensor([_JAM_START], dtype=f64), torch.tensor([_JAM_DISPLACEMENT], dtype=f64)
    out = drive_pusher(sim, state, start, disp, substeps=10, backend=backend)
    assert out.converged.item()
    assert hinge_separation(task.scene, out.state).max() < 1e-3
    assert task.admissible(out.state).item()
