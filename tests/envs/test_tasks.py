"""Tasks: goal samplers, rewards and the implicit-HER rewards on hand-built cases."""

import math

import pytest
import torch

import rtg
from rtg.sim.geometry import rotation, transform_points

f64 = torch.float64


@pytest.mark.parametrize("task", rtg.TASKS)
def test_goal_and_initial_samplers(task):
    t = rtg.make_env(task).task
    gen = torch.Generator().manual_seed(0)
    goal, start = t.sample_goal_states(16, gen), t.sample_initial_states(16, gen)
    assert t.reward(goal).all() and not t.overlaps(goal).any()
    assert not t.reward(start).any() and not t.overlaps(start).any()
    assert (goal[..., 3:] == 0).all() and (start[..., 3:] == 0).all()  # at rest


def test_artmanip_states_satisfy_the_hinges_exactly():
    t = rtg.make_env("artmanip").task
    gen = torch.Generator().manual_seed(1)
    for s in (t.sample_goal_states(8, gen), t.sample_initial_states(8, gen)):
        for (a, b), anchors in zip(t.scene.joint_bodies.tolist(), t.scene.joint_anchors):
            pa = transform_points(anchors[0][None], s[:, a, :3])
            pb = transform_points(anchors[1][None], s[:, b, :3])
            assert (pa - pb).abs().max() < 1e-12


def test_gathering_iher_off_centre():
    t = rtg.make_env("gathering").task
    s = t.sample_goal_states(1, torch.Generator().manual_seed(2))
    s[:, 1:, :2] += torch.tensor([5.0, 5.0], dtype=f64)  # gathered, but around (5, 5)
    assert not t.reward(s) and t.reward_iher(s)
    s[:, 1, :2] = torch.tensor([12.0, 0.0], dtype=f64)  # one object far away: no circle holds them
    assert not t.reward_iher(s)


def test_sorting_iher_needs_two_separated_circles():
    t = rtg.make_env("sorting").task
    s = t.sample_goal_states(1, torch.Generator().manual_seed(3))
    shifted = s.clone()
    shifted[:, 1:, :2] += torch.tensor([0.0, 4.0], dtype=f64)  # both groups moved together
    assert not t.reward(shifted) and t.reward_iher(shifted)
    merged = s.clone()
    labels = torch.tensor(t.labels)
    merged[:, 1:, 0] -= 2.5 * (2 * labels - 1).to(f64)  # both groups around the origin: too close
    assert not t.reward_iher(merged)


def test_artmanip_iher_is_the_pose_up_to_a_rigid_motion():
    t = rtg.make_env("artmanip").task
    s = t.sample_goal_states(1, torch.Generator().manual_seed(4))
    moved = s.clone()
    rot = rotation(torch.tensor(1.0, dtype=f64))
    moved[:, 1:, :2] = s[:, 1:, :2] @ rot.T + torch.tensor([2.0, -1.0], dtype=f64)
    moved[:, 1:, 2] += 1.0
    assert not t.reward(moved) and t.reward_iher(moved)
    mirrored = s.clone()
    mirrored[:, 1:, 1] *= -1  # the S mirrored is a Z: no rotation maps one onto the other
    mirrored[:, 1:, 2] *= -1
    assert not t.reward_iher(mirrored)
    straight = t.sample_initial_states(1, torch.Generator().manual_seed(0))
    assert not t.reward(straight)


def test_artmanip_target_is_an_s():
    t = rtg.make_env("artmanip").task
    turns = torch.diff(t.target[:, 2])
    assert turns[0] > 0 and turns[-1] < 0 and math.isclose(float(turns.sum()), 0.0, abs_tol=1e-12)
