"""The batched TorchRL env: specs, determinism, resets, rewards, errors, collectors."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import InitTracker, TransformedEnv
from torchrl.envs.utils import check_env_specs

import rtg
from rtg.envs import decode_discrete
from rtg.sim import pusher_start

f64 = torch.float64


@pytest.mark.parametrize("task", rtg.TASKS)
@pytest.mark.parametrize("mode", ["discrete", "continuous"])
def test_check_env_specs(task, mode):
    check_env_specs(rtg.make_env(task, num_envs=3, seed=0, action_mode=mode))


def test_public_surface():
    env = rtg.make_env("gathering", num_envs=2)
    assert rtg.TASKS == ("gathering", "sorting", "artmanip")
    assert env.num_actions == 48 and env.batch_size == torch.Size([2])
    td = env.reset()
    assert td["observation"].dtype == torch.float32 and td["observation"].shape == (2, 24)
    assert td["state"].dtype == f64 and td["state"].shape == (2, 7, 6)
    assert env.sim.world_vertices(td["state"]).shape == (2, 7, env.sim.scene.max_vertices, 2)
    assert env.sim.scene.vertex_mask.shape == (7, env.sim.scene.max_vertices)


def _rollout(env, actions, start):
    td = env.reset(TensorDict({"state": start}, env.batch_size), set_state=True)
    states = []
    for a in actions:
        td["action"] = a
        td = env.step(td)["next"]
        states.append(td["state"])
    return torch.stack(states)


def test_same_seed_same_rollout_and_batched_equals_one_by_one():
    gen = torch.Generator().manual_seed(0)
    actions = [torch.randint(48, (4,), generator=gen) for _ in range(5)]
    a, b = rtg.make_env("sorting", num_envs=4, seed=7), rtg.make_env("sorting", num_envs=4, seed=7)
    start, start_b = a.reset()["state"], b.reset()["state"]
    assert torch.equal(start, start_b)  # same seed: same initial states ...
    batched = _rollout(a, actions, start)
    assert torch.equal(batched, _rollout(b, actions, start_b))  # ... and the same transitions
    assert torch.equal(a.reset()["state"], b.reset()["state"])  # and the generators stay in step
    single = rtg.make_env("sorting", num_envs=1, seed=0)
    for k in range(4):
        one = _rollout(single, [x[k:k + 1] for x in actions], start[k:k + 1])
        assert torch.equal(one[:, 0], batched[:, k])


def test_reset_to_state_is_exact_and_partial_resets_touch_only_masked_rows():
    env = rtg.make_env("artmanip", num_envs=4, seed=1)
    target = env.task.sample_initial_states(4, torch.Generator().manual_seed(3))
    td = env.reset(TensorDict({"state": target}, [4]), set_state=True)
    assert torch.equal(td["state"], target) and (td["step_count"] == 0).all()
    td["action"] = torch.tensor([0, 9, 18, 27])
    td = env.step(td)["next"]
    td["_reset"] = torch.tensor([[True], [False], [False], [True]])
    before = td.clone()
    after = env.reset(td, set_state=False)  # (TorchRL updates the input td in place)
    assert torch.equal(after["state"][1:3], before["state"][1:3])
    assert not torch.equal(after["state"][0], before["state"][0])
    assert after["step_count"].flatten().tolist() == [0, 1, 1, 0]


def test_rewards_and_flags_follow_the_task():
    env = rtg.make_env("gathering", num_envs=8, seed=2)
    goal = env.task.sample_goal_states(8, torch.Generator().manual_seed(0))
    td = env.reset(TensorDict({"state": goal}, [8]), set_state=True)
    td["action"] = torch.randint(48, (8,), generator=torch.Generator().manual_seed(1))
    nxt = env.step(td)["next"]
    success = env.task.reward(nxt["state"])
    assert torch.equal(nxt["reward"][:, 0], success.float())
    assert torch.equal(nxt["terminated"][:, 0], success) and torch.equal(nxt["done"][:, 0], success)
    moved = (nxt["state"][:, 1:, :2] - goal[:, 1:, :2]).norm(dim=-1).float()
    assert torch.allclose(nxt["object_displacement"], moved)


def test_a_partial_step_pushes_only_its_rows_and_the_others_keep_their_state_and_flags():
    env = rtg.make_env("gathering", num_envs=8, seed=2)
    goal = env.task.sample_goal_states(8, torch.Generator().manual_seed(0))
    td = env.reset(TensorDict({"state": goal}, [8]), set_state=True)
    td["action"] = torch.randint(48, (8,), generator=torch.Generator().manual_seed(1))
    td["terminated"] = td["done"] = torch.tensor([[True], [False]]).repeat(4, 1)  # rows 0, 2, ... ended before
    rows = torch.tensor([False, True]).repeat(4)
    full = env.step(td.clone())["next"]
    part = env.step(td.clone().set("_step", rows))["next"]
    for key in ("state", "observation", "reward", "done", "terminated", "truncated", "step_count", "push_valid"):
        assert torch.equal(part[key][rows], full[key][rows]), key
    assert torch.equal(part["state"][~rows], goal[~rows]) and (part["step_count"][~rows] == 0).all()
    assert not part["reward"][~rows].any() and not part["object_displacement"][~rows].any()
    assert part["terminated"][~rows].all() and part["done"][~rows].all()  # their flags are the input's


def test_terminate_outside_ends_the_episode_without_reward_when_an_object_leaves_the_workspace():
    env = rtg.make_env("gathering", num_envs=8, seed=0, terminate_outside=True, workspace=4.0)
    start = env.task.sample_initial_states(8, torch.Generator().manual_seed(3))
    td = env.reset(TensorDict({"state": start}, [8]), set_state=True)
    # push object 1 along +x (direction 0): those starting within one stride of the edge leave it
    td["action"] = torch.zeros(8, dtype=torch.long)
    nxt = env.step(td)["next"]
    out = (nxt["state"][:, 1:, :2].abs() > 4.0).any(-1).any(-1)
    assert out.any() and (~out).any()
    assert torch.equal(env.outside(nxt["state"]), out)
    assert torch.equal(nxt["terminated"][:, 0], out) and torch.equal(nxt["done"][:, 0], out)
    assert not nxt["reward"].any() and not nxt["truncated"].any()


def test_truncation_at_the_horizon():
    env = rtg.make_env("gathering", num_envs=2, seed=0, horizon=3)
    ro = env.rollout(10, break_when_any_done=True)
    assert ro.shape[1] == 3 and ro["next", "truncated"][:, -1].all()


def test_continuous_action_reproduces_the_discrete_push():
    env = rtg.make_env("sorting", num_envs=3, seed=0)
    cont = rtg.make_env("sorting", num_envs=3, seed=0, action_mode="continuous")
    start = env.reset()["state"]
    action = torch.tensor([5, 12, 40])
    body, angle = decode_discrete(action, 6)
    d = torch.stack([torch.cos(angle), torch.sin(angle)], -1)
    p0 = pusher_start(env.sim, start, body, d)
    a = torch.cat([p0, 2.0 * d], -1).float()
    ref = _rollout(env, [action], start)[0]
    got = _rollout(cont, [a], start)[0]
    assert torch.allclose(got, ref, atol=1e-5)  # the float32 action rounds the start by ~1e-7


def test_reset_pool_fraction_holds_within_sampling_error():
    env = rtg.make_env("gathering", num_envs=200, seed=0)
    pool = env.task.sample_initial_states(3, torch.Generator().manual_seed(5))
    env.set_reset_pool(pool, fraction=0.3)
    hits = 0
    for _ in range(3):
        s = env.reset()["state"]
        hits += int((s[:, None] == pool[None]).flatten(2).all(-1).any(-1).sum())
    share = hits / 600
    assert abs(share - 0.3) < 4 * math.sqrt(0.3 * 0.7 / 600), share
    env.set_reset_pool(None)
    assert not (env.reset()["state"][:, None] == pool[None]).flatten(2).all(-1).any()


def test_collector_rollouts_have_no_nan_and_no_overlap():
    env = TransformedEnv(rtg.make_env("artmanip", num_envs=16, seed=3), InitTracker())
    collector = Collector(env, policy=None, frames_per_batch=16 * 8, total_frames=16 * 16)
    for batch in collector:
        state = batch["next", "state"].reshape(-1, 7, 6)
        assert torch.isfinite(state).all()
        assert not env.base_env.task.overlaps(state).any()
    collector.shutdown()


def test_domain_randomization_shifts_objects_within_the_bound():
    plain = rtg.make_env("sorting").task
    shaken = rtg.make_env("sorting", domain_randomization=1.0).task
    base = plain._sample_initial(16, torch.Generator().manual_seed(4))
    moved = shaken._initial_with_randomization(16, torch.Generator().manual_seed(4))
    shift = moved[:, 1:, :2] - base[:, 1:, :2]
    assert shift.abs().max() <= 1.0 and shift.abs().mean() > 0.2
    assert not shaken.overlaps(moved).any()


def test_bad_input_names_the_argument():
    with pytest.raises(ValueError, match="task must be one of"):
        rtg.make_env("stacking")
    with pytest.raises(ValueError, match="unknown override.*goal_radius"):
        rtg.make_env("gathering", goal_radious=2.0)
    with pytest.raises(ValueError, match="action_mode must be one of"):
        rtg.make_env("gathering", action_mode="hybrid")
    with pytest.raises(ValueError, match="goal_radius must be > 0"):
        rtg.make_env("gathering", goal_radius=-1.0)
    env = rtg.make_env("gathering", num_envs=2)
    td = env.reset()
    td["action"] = torch.tensor([0, 48])
    with pytest.raises(ValueError, match=r"discrete actions must be in 0\.\.47"):
        env.step(td)
    with pytest.raises(ValueError, match=r"state must have shape \(2, 7, 6\)"):
        env.reset(TensorDict({"state": torch.zeros(2, 6, 6, dtype=f64)}, [2]), set_state=True)
    overlapping = td["state"].clone()
    overlapping[:, 2, :2] = overlapping[:, 1, :2]
    with pytest.raises(ValueError, match="overlap"):
        env.reset(TensorDict({"state": overlapping}, [2]), set_state=True)
    cont = rtg.make_env("gathering", num_envs=2, action_mode="continuous")
    td = cont.reset()
    td["action"] = torch.tensor([[0.0, 0.0, 3.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="continuous actions"):
        cont.step(td)


@pytest.mark.parametrize("kwargs, name", [({"num_envs": 2.0}, "num_envs"), ({"push_stride": float("inf")}, "push_stride"),
                                          ({"workspace": float("nan")}, "workspace"), ({"seed": -1}, "seed"),
                                          ({"seed": 1.5}, "seed")])
def test_a_careless_env_argument_is_named(kwargs, name):
    with pytest.raises(ValueError, match=name):
        rtg.make_env("gathering", **kwargs)


def test_a_nan_state_is_refused_and_a_uint8_action_is_an_index_not_a_mask():
    env = rtg.make_env("gathering", num_envs=2, seed=0)
    td = env.reset()
    td["action"] = torch.tensor([9, 17])
    reference = env.step(td.clone())["next", "state"]
    td["action"] = torch.tensor([9, 17], dtype=torch.uint8)
    assert torch.equal(env.step(td.clone())["next", "state"], reference)
    td["state"][1, 3, 2] = float("nan")
    with pytest.raises(ValueError, match=r"'state' must be finite; NaN or inf in batch elements \[1\]"):
        env.step(td)
