"""The scripted reference policy and the data ablations built on it."""

import math

import pytest
import torch
from tensordict import TensorDict

import rtg
from rtg.algos import evaluate, home_directions, push_home, scripted_transitions


def test_home_directions_are_exact_on_hand_placed_objects():
    task = rtg.make_env("gathering").task
    state = task.sample_goal_states(1, torch.Generator().manual_seed(0))
    placed = {0: (5.0, 0.0, 4), 1: (0.0, -4.0, 2), 2: (-3.0, -3.0, 1), 3: (2.0, 2.0, 5)}  # object: x, y, direction
    for obj, (x, y, _) in placed.items():
        state[0, obj + 1, :2] = torch.tensor([x, y], dtype=torch.float64)
    direction, outside = home_directions(task, state)
    for obj, (x, y, d) in placed.items():
        assert direction[0, obj] == d
        assert math.isclose(float(outside[0, obj]), math.hypot(x, y) - task.goal_radius, rel_tol=1e-12)
    assert push_home(task, state).tolist() == [0 * 8 + 4]  # object 0 is the farthest out


@pytest.mark.parametrize("task", ["gathering", "sorting"])
def test_push_home_solves_the_disc_tasks(task):
    env = rtg.make_env(task, num_envs=16, seed=3)
    policy = lambda td: td.set("action", push_home(env.task, td["state"]))  # noqa: E731
    scores = evaluate(env, policy, env.reset()["state"])  # (solved episodes are not pushed on)
    assert scores["success_rate"] >= 0.75  # (bench/scripted_policy.py measures the rate on 500 episodes)


def test_scripted_transitions_are_true_transitions_and_reach_the_goal():
    data = scripted_transitions("gathering", 2000, seed=1, num_envs=32, epsilon=0.3)
    assert data.batch_size == torch.Size([2000]) and data["next", "reward"].any()
    env = rtg.make_env("gathering", num_envs=64, seed=0)
    rows = data[:64]
    td = env.reset(TensorDict({"state": rows["state"]}, [64]), set_state=True)
    td["action"] = rows["action"]
    assert torch.equal(env.step(td)["next", "state"], rows["next", "state"])
    with pytest.raises(ValueError, match="epsilon"):
        scripted_transitions("gathering", 10, epsilon=1.5)
