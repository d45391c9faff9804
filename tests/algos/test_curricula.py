"""Start-state curricula (RCG, Backplay) and the BC demonstrations."""

import pytest
import torch
from tensordict import TensorDict

import rtg
from rtg.algos import StartCurriculum, backplay_stages, demonstrations, rcg_stages
from rtg.search import rank


def test_rcg_stages_hold_brownian_starts_within_each_epsilon():
    env = rtg.make_env("gathering", num_envs=8, seed=0)
    epsilons = (2.0, 4.0, 6.0)
    stages = rcg_stages(env, epsilons, walks=16, walk_length=6, seed=0)
    assert [s.shape[0] for s in stages] == sorted(s.shape[0] for s in stages)  # nested, growing pools
    for pool in stages:
        assert not env.task.reward(pool).any() and not env.task.overlaps(pool).any()
    # r is measured to the goal each walk began at: rebuild those goals and check the bound exactly
    goals = env.task.sample_goal_states(16, torch.Generator().manual_seed(0))
    nearest = torch.stack([rank(s.expand_as(goals), goals).min() for s in stages[0]])
    assert (nearest < epsilons[0]).all()
    with pytest.raises(ValueError, match="increasing"):
        rcg_stages(env, (4.0, 2.0))


def test_the_curriculum_advances_on_success_and_ends_at_p_s0():
    env = rtg.make_env("gathering", num_envs=4, seed=0)
    pools = [env.task.sample_initial_states(2, torch.Generator().manual_seed(k)) for k in range(2)]
    cur = StartCurriculum(env, pools, threshold=0.75, window=4)
    start = env.reset()["state"]
    assert all((start[i] == pools[0]).all((-1, -2)).any() for i in range(4))  # every reset from stage 0
    done, fail = torch.tensor([True, True, False, False]), torch.zeros(4, dtype=torch.bool)
    assert not cur.record(done, ~fail) and not cur.record(done, fail)  # 2 of 4 < 0.75
    saved = cur.state_dict()
    assert cur.record(done, ~fail) is False and cur.record(done, ~fail) is True  # 4 of the last 4
    assert cur.stage == 1
    again = StartCurriculum(env, pools, threshold=0.75, window=4)
    again.load_state_dict(saved)
    assert again.stage == 0 and again.state_dict() == saved
    for _ in range(2):
        cur.record(done, ~fail)
    assert cur.finished and env._pool is None  # after the last stage: p(s0)


def test_backplay_moves_its_window_back_along_the_demonstration():
    demo = torch.arange(6.0)[:, None, None].expand(6, 3, 6)
    stages = backplay_stages(demo, width=3)
    assert [s[:, 0, 0].tolist() for s in stages] == [[2, 3, 4], [1, 2, 3], [0, 1, 2], [0, 1], [0]]
    with pytest.raises(ValueError, match="width"):
        backplay_stages(demo, width=0)


def test_demonstrations_are_the_rows_on_chains_into_the_goal():
    data = TensorDict({"converged": torch.tensor([True, True, False]), "gap": torch.tensor([0.0, 0.5, 0.0]),
                       "x": torch.arange(3)}, [3])
    assert demonstrations(data)["x"].tolist() == [0]
    with pytest.raises(ValueError, match="no genuine predecessor"):
        demonstrations(data[1:])
