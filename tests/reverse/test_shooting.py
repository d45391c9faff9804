"""Shooting in hinge coordinates (rtg.reverse.shooting) and the chain guess of the reverse simulator."""

import pytest
import torch

import rtg
from rtg.reverse import STATUS, ChainShot, ChainShotOptions, ReverseSimulator
from rtg.reverse.shooting import HingeCoordinates, shoot
from rtg.sim import drive_pusher, pusher_start
from rtg.sim.geometry import rectangle
from rtg.sim.scene import Hinge, Scene
from rtg.sim.catalog import hinged_chain, pusher_polygon
from rtg.sim.placement import hinge_separation
from tests.reverse.pushes import chain_pushes

f64 = torch.float64


def test_hinge_coordinates_close_every_hinge_and_round_trip():
    scene = hinged_chain(6)
    coords = HingeCoordinates(scene)
    assert coords.size == 3 + 5
    z = torch.randn(32, coords.size, generator=torch.Generator().manual_seed(0), dtype=f64) * 3
    p = coords.poses(z, torch.zeros(32, scene.num_bodies, 3, dtype=f64))
    assert hinge_separation(scene, p).abs().max() < 1e-12  # exact geometry: the anchors coincide
    assert torch.equal(coords.reduce(p), z)
    goal = rtg.make_env("artmanip", seed=0).task.sample_goal_states(4, torch.Generator().manual_seed(1))
    assert torch.allclose(coords.poses(coords.reduce(goal[..., :3]), goal[..., :3]), goal[..., :3], atol=1e-12)


def test_hinge_coordinates_need_hinges_ordered_from_the_root():
    bodies = [pusher_polygon()] + [rectangle(1.0, 0.4) for _ in range(3)]
    rest = torch.zeros(4, 3, dtype=f64)
    rest[1:, 0] = torch.tensor([0.0, 1.0, 2.0], dtype=f64)
    outward_in = Scene(bodies, [Hinge(2, 3, (1.5, 0.0)), Hinge(1, 2, (0.5, 0.0))], rest_poses=rest)
    with pytest.raises(ValueError, match="order the hinges"):
        HingeCoordinates(outward_in)


@pytest.mark.parametrize("exact", [False, True])
def test_shoot_solves_a_smooth_nonlinear_map_to_its_root(exact):
    # a made-up forward map with a known root: the end poses of coordinates A z + 0.3 sin(z)
    coords = HingeCoordinates(hinged_chain(3))
    gen = torch.Generator().manual_seed(0)
    A = torch.eye(coords.size, dtype=f64) + 0.2 * torch.randn(coords.size, coords.size, generator=gen, dtype=f64)
    template = torch.zeros(6, 4, 3, dtype=f64)

    def end_poses(z, rows):
        return coords.poses(z @ A.T + 0.3 * torch.sin(z), template[rows])

    def forward(z, rows):
        p = end_poses(z, rows)
        return p[:, None].expand(-1, 3, -1, -1), torch.zeros(len(rows), 2, dtype=f64), torch.ones(len(rows), dtype=torch.bool)

    def jacobian(z, traj, start, rows):  # (b, N-1, 3, m) by autograd, row by row
        return torch.stack([torch.autograd.functional.jacobian(lambda x: end_poses(x[None], r[None])[0, 1:], x)
                            for x, r in zip(z, rows)])

    root = torch.randn(6, coords.size, generator=gen, dtype=f64)
    end, _, _ = forward(root, torch.arange(6))
    shot = shoot(forward, root + 0.5 * torch.randn(root.shape, generator=gen, dtype=f64), end[:, -1], iterations=60,
                 jacobian=jacobian if exact else None)
    assert (shot.miss < 1e-8).all()
    assert (shot.z - root).abs().max() < 1e-6


@pytest.mark.parametrize("threshold", [1.0, torch.tensor([torch.inf, 1.0], dtype=f64)])
def test_shoot_gives_up_on_a_candidate_still_far_off_and_leaves_the_others_alone(threshold):
    # the end poses are the coordinates themselves, except candidate 1's root x, which stays at 2;
    # the threshold is one number for both, or one per candidate
    coords = HingeCoordinates(hinged_chain(2))
    template = torch.zeros(2, 3, 3, dtype=f64)

    def run(give_up):
        evaluated = torch.zeros(2, dtype=torch.long)

        def forward(z, rows):
            evaluated.index_add_(0, rows, torch.ones_like(rows))
            z = torch.where((rows == 1)[:, None] & (torch.arange(z.shape[1]) == 0), 2.0, z)
            p = coords.poses(z, template[rows])
            return p[:, None], torch.zeros(len(rows), 2, dtype=f64), torch.ones(len(rows), dtype=torch.bool)

        end = coords.poses(torch.zeros(2, coords.size, dtype=f64), template)
        history = []
        shot = shoot(forward, torch.full((2, coords.size), 0.3, dtype=f64), end, iterations=30, history=history,
                     give_up=give_up)
        return shot, evaluated, torch.stack(history)

    plain, plain_evaluations, _ = run(())
    shot, evaluations, history = run(((3, threshold),))
    assert shot.miss[0] < 1e-9 and torch.equal(shot.z[0], plain.z[0])  # the landing candidate is untouched
    assert (history[3:, 1] == history[2, 1]).all() and history[2, 1] > 1.0  # candidate 1 stopped after 3 iterations
    assert evaluations[1] < plain_evaluations[1]


def test_push_sensitivity_matches_finite_differences_of_the_push():
    env, s0, _, problem, v, converged = chain_pushes(count=3)
    assert converged.all()
    exact = problem.push_sensitivity(v, torch.arange(3))  # (3, 3N, 3(N-1))
    eps, columns = 1e-4, []
    for j in range(exact.shape[-1]):
        ends = []
        for sign in (1.0, -1.0):
            state = s0.clone()
            state[:, 1 + j // 3, j % 3] += sign * eps
            start = pusher_start(env.sim, state, problem.body, problem.direction)
            ends.append(drive_pusher(env.sim, state, start, problem.displacement, problem.h).trajectory[:, -1].flatten(1))
        columns.append((ends[0] - ends[1]) / (2 * eps))
    fd = torch.stack(columns, -1)
    assert exact.abs().max() > 0.5  # the push carries the chain: far from a zero map
    assert (fd - exact).abs().max() < 1e-3  # measured 6e-4 (the forward solves' own tolerance shows in the differences)


def test_chain_pushes_are_recovered_from_the_initial_guess():
    # before the chain shot, 0 of these 16 pushes converged from the straight slide-back guess (it lies
    # 1.6-2.2 from the true start); measured with it: 11 of 16 (6 without the back-push start),
    # replaying onto the given state within 1.2e-6
    env, s0, s1, problem, _, _ = chain_pushes()
    action = torch.randint(env.num_actions, (16,), generator=torch.Generator().manual_seed(4))
    out = ReverseSimulator(env).reverse(s1, action)
    converged = out["converged"]
    assert int(converged.sum()) >= 8
    assert (out["gap"][converged] < 1e-5).all()
    assert env.task.admissible(out["prev_state"][converged]).all()
    assert all(STATUS[i] in ("converged", "infeasible", "iteration_cap", "saddle", "shot_missed") for i in out["status"].tolist())


def test_priority_gives_the_full_shot_to_the_candidates_it_names_and_the_quick_rule_to_the_others():
    # A row's result depends, in the last bits, on the batch it is solved in (vectorised sin/cos,
    # BLAS kernels), and the shot amplifies that, so runs are compared bit for bit only where
    # every row shares the same batches in both.
    env, _, s1, _, _, _ = chain_pushes(count=6)
    action = torch.randint(env.num_actions, (6,), generator=torch.Generator().manual_seed(4))
    quick = ((1, 1e-9),)  # the quick rule stops every shot that has not landed after one iteration
    rs = ReverseSimulator(env, chain=ChainShotOptions(slides=(), quick_give_up=quick))  # one shot per candidate, as the search
    seen = []

    def chosen(start, rows):
        seen.append((start.shape, rows.clone()))
        return rows % 2 == 0

    mixed = rs.reverse(s1, action, priority=chosen)
    assert seen[0][0] == (6, env.sim.num_bodies, 6) and torch.equal(seen[0][1], torch.arange(6))
    full = rs.reverse(s1, action)  # no priority: every candidate gets the full shot
    everyone = rs.reverse(s1, action, priority=lambda start, rows: torch.ones(len(rows), dtype=torch.bool))
    assert torch.equal(everyone["prev_state"], full["prev_state"])
    nobody = rs.reverse(s1, action, priority=lambda start, rows: torch.zeros(len(rows), dtype=torch.bool))
    quick_only = ReverseSimulator(env, chain=ChainShotOptions(slides=(), give_up=quick)).reverse(s1, action)
    assert torch.equal(nobody["prev_state"], quick_only["prev_state"])
    assert not torch.equal(full["prev_state"], quick_only["prev_state"])  # the rules differ on these pushes
    # the quick rows of the mixed run stop after the first iteration, which all rows share in both runs
    missed = quick_only["status"] == STATUS.index("shot_missed")
    odd = missed & (torch.arange(6) % 2 == 1)
    assert odd.any() and torch.equal(mixed["prev_state"][odd], quick_only["prev_state"][odd])
    assert torch.equal(mixed["status"][odd], quick_only["status"][odd])
    rule = ChainShot._either_rule(torch.arange(6) % 2 == 0, ((5, 0.2), (10, 0.1)), quick)
    thresholds = {k: v.tolist() for k, v in rule}
    assert thresholds == {1: [torch.inf, 1e-9] * 3, 5: [0.2, torch.inf] * 3, 10: [0.1, torch.inf] * 3}


def test_the_coordinates_jacobian_matches_autograd():
    coords = HingeCoordinates(hinged_chain(4))
    z = torch.randn(3, coords.size, generator=torch.Generator().manual_seed(2), dtype=f64)
    template = torch.zeros(3, 5, 3, dtype=f64)
    exact = torch.stack([torch.autograd.functional.jacobian(lambda x: coords.poses(x[None], t[None])[0, 1:].flatten(), x)
                         for x, t in zip(z, template)])
    assert torch.allclose(coords.object_jacobian(z, template), exact, atol=1e-8)


@pytest.mark.parametrize("kwargs, name", [({"give_up": ((0, 1.0),)}, "give_up"),
                                          ({"give_up": (5,)}, "give_up"),
                                          ({"give_up": ((5, -1.0),)}, "give_up"),
                                          ({"quick_give_up": ((1, 0.0),)}, "quick_give_up"),
                                          ({"slides": (), "back_push": False}, "slides"),
                                          ({"slides": (1.5,)}, "slides"),
                                          ({"polish_miss": 0.0}, "polish_miss"),
                                          ({"iterations": -1}, "iterations")])
def test_the_chain_shot_options_name_a_bad_setting(kwargs, name):
    with pytest.raises(ValueError, match=name):
        ChainShotOptions(**kwargs)
