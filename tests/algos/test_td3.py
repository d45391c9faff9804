"""TD3 with log-value critics: the target against one computed by hand from the twin target critics."""

import math

import pytest
import torch

import rtg
from tensordict import TensorDict

from rtg.algos import CHAIN_ACTION_KEY, chain_actions, make_td3

KEYS = ("observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
        ("next", "terminated"))


def _batch(env, agent, rows: int = 64):
    with torch.no_grad():
        td = agent.policy(env.reset())
    batch = env.step(td).select(*KEYS)
    batch["next", "reward"][: rows // 4] = 1.0  # some rows rewarded, a few of those terminal
    batch["next", "terminated"][: rows // 8] = True
    return batch


@torch.no_grad()
def _target_values(loss, batch, action=None) -> torch.Tensor:
    """The smaller target critic's value at the next states, of ``action`` (default: the target actor's)."""
    nxt = batch["next"].select("observation").clone()
    if action is None:
        with loss.target_actor_network_params.to_module(loss.actor_network):
            action = loss.actor_network(nxt.clone())["action"]
    twins = []
    for params in loss.target_qvalue_network_params.unbind(0):
        with params.to_module(loss.qvalue_network):
            twins.append(loss.qvalue_network(nxt.clone().set("action", action))["state_action_value"])
    return torch.minimum(*twins).reshape(-1)


@pytest.mark.parametrize("architecture", ["objects", "mlp"])
def test_log_critics_learn_toward_the_log_of_the_twin_minimum_target(architecture):
    env = rtg.make_env("gathering", num_envs=64, seed=0, action_mode="continuous")
    torch.manual_seed(0)
    gamma = 0.8
    agent = make_td3(env, gamma, 1e-3, num_cells=(16,), architecture=architecture, value_transform="log",
                     policy_noise=0.0)  # (no target smoothing noise: the reference below is deterministic)
    batch = _batch(env, agent)
    for _ in range(5):  # move the online networks away from their targets
        agent.update(batch.clone())
    loss = agent.loss
    _, meta = loss.value_loss(batch.clone())

    u_next = _target_values(loss, batch)
    floor = env.horizon * math.log(gamma)
    alive = ~batch["next", "terminated"].reshape(-1)
    q = batch["next", "reward"].reshape(-1) + gamma * alive * u_next.exp()
    expected = q.clamp_min(math.exp(floor)).log().clamp_max(0.0)
    torch.testing.assert_close(meta["target_value"].reshape(-1), expected, rtol=1e-5, atol=1e-5)
    assert (expected <= 0).all() and (expected >= floor - 1e-6).all()
    assert torch.allclose(expected[: 64 // 8], torch.zeros(64 // 8))  # a terminal success is worth exactly 1


def test_log_critics_start_at_the_floor_and_fit_a_terminal_success():
    env = rtg.make_env("gathering", num_envs=64, seed=0, action_mode="continuous")
    torch.manual_seed(0)
    agent = make_td3(env, 0.8, 1e-2, num_cells=(16,), architecture="objects", value_transform="log")
    batch = _batch(env, agent)
    batch["next", "reward"][:] = 1.0
    batch["next", "terminated"][:] = True
    loss = agent.loss
    with loss.qvalue_network_params[0].to_module(loss.qvalue_network):
        start = loss.qvalue_network(batch.select("observation", "action").clone())["state_action_value"]
    floor = env.horizon * math.log(0.8)
    assert float(start.mean()) == pytest.approx(floor, abs=1.0)  # pessimistic, as Q = 0 is
    for _ in range(100):
        agent.update(batch.clone())
    with loss.qvalue_network_params[0].to_module(loss.qvalue_network):
        fitted = loss.qvalue_network(batch.select("observation", "action").clone())["state_action_value"]
    assert float(fitted.mean()) == pytest.approx(0.0, abs=0.25)  # log 1, from the floor at -13.4


def test_make_td3_names_a_bad_value_transform_or_floor():
    env = rtg.make_env("gathering", num_envs=2, seed=0, action_mode="continuous")
    with pytest.raises(ValueError, match="value_transform must be one of"):
        make_td3(env, 0.8, value_transform="sqrt")
    with pytest.raises(ValueError, match="floor_pushes"):
        make_td3(env, 0.8, floor_pushes=5)


def test_chain_targets_back_up_from_the_better_of_the_chain_push_and_the_actors():
    env = rtg.make_env("gathering", num_envs=64, seed=0, action_mode="continuous")
    torch.manual_seed(0)
    gamma = 0.8
    agent = make_td3(env, gamma, 1e-3, num_cells=(16,), architecture="objects", value_transform="log",
                     policy_noise=0.0, chain_targets=True)
    batch = _batch(env, agent)
    for _ in range(5):
        agent.update(batch.clone())
    chain = torch.rand(64, 4) * 4 - 2
    chain[::3] = float("nan")  # rows without a chain push: the actor's alone
    batch[CHAIN_ACTION_KEY] = chain
    work = batch.clone()  # (what update does before the critic step)
    work.set(("next", "chain_value"), agent._chain_values(work))
    _, meta = agent.loss.value_loss(work)
    actor, pushed = _target_values(agent.loss, batch), _target_values(agent.loss, batch, chain.nan_to_num())
    best = torch.where(chain.isnan().any(-1), actor, torch.maximum(actor, pushed))
    alive = ~batch["next", "terminated"].reshape(-1)
    q = batch["next", "reward"].reshape(-1) + gamma * alive * best.exp()
    expected = q.clamp_min(math.exp(env.horizon * math.log(gamma))).log().clamp_max(0.0)
    torch.testing.assert_close(meta["target_value"].reshape(-1), expected, rtol=1e-5, atol=1e-5)
    assert (pushed > actor)[~chain.isnan().any(-1)].any()  # the chain push did win somewhere
    agent.update(batch.clone())  # and an update runs with the key
    with pytest.raises(ValueError, match="chain_targets"):
        make_td3(env, gamma, chain_targets=True)


def test_chain_actions_are_each_rows_parent_push():
    data = TensorDict({"action": torch.arange(12.0).view(3, 4), "parent": torch.tensor([-1, 0, 1])}, [3])
    out = chain_actions(data)
    assert out[0].isnan().all() and torch.equal(out[1:], data["action"][:2])


def test_the_object_actors_exploration_and_target_smoothing_perturb_the_push_not_its_start():
    env = rtg.make_env("artmanip", num_envs=64, seed=0, action_mode="continuous")
    agent = make_td3(env, gamma=0.95, num_cells=(16,), architecture="objects", value_transform="log")
    td = env.reset()
    with torch.no_grad():
        greedy, noisy = agent.actor(td.clone())["action"], agent.policy(td.clone())["action"]
    assert torch.equal(noisy[:, :2], greedy[:, :2])  # the α rule's starts, clear of every body
    assert (noisy[:, 2:] - greedy[:, 2:]).abs().min() > 0
    torch.testing.assert_close(agent.loss.policy_noise, torch.tensor([0.0, 0.0, 0.2, 0.2]))
    plain = make_td3(env, gamma=0.95, num_cells=(16,))  # the paper's MLP TD3: noise on every coordinate
    with torch.no_grad():
        moved = plain.policy(td.clone())["action"] - plain.actor(td.clone())["action"]
    assert moved[:, :2].abs().min() > 0 and plain.loss.policy_noise == 0.2


def test_the_object_actors_step_raises_the_critics_value_of_every_proposal_and_fits_the_scores_to_it():
    torch.manual_seed(0)
    env = rtg.make_env("artmanip", num_envs=60, seed=0, action_mode="continuous")
    agent = make_td3(env, gamma=0.95, lr=1e-2, num_cells=(32,), architecture="objects", value_transform="log")
    batch = TensorDict({"observation": env.reset()["observation"]}, [60])
    observation = batch["observation"][:10]  # the step's B / N states

    def measure():
        with torch.no_grad():
            proposals, scores = agent.proposer.propose(observation)
            qnet = agent.loss.qvalue_network
            with agent.loss.qvalue_network_params.unbind(0)[0].to_module(qnet):
                value = qnet.module(observation.unsqueeze(-2).expand(-1, 6, -1), proposals).squeeze(-1)
        return float(value.mean()), float((scores - value).pow(2).mean())

    critic = agent.loss.qvalue_network_params.clone()
    (value0, error0) = measure()
    for _ in range(60):
        agent.actor_optimizer.zero_grad()
        agent._proposals_loss(batch).backward()
        agent.actor_optimizer.step()
    (value1, error1) = measure()
    assert value1 > value0 and error1 < 0.1 * error0, (value0, value1, error0, error1)
    assert (agent.loss.qvalue_network_params == critic).all()  # the critics are not the actor step's to change


def test_td3_bc_pulls_the_proposal_of_the_object_the_datas_push_aims_at_toward_that_push():
    from rtg.data.mixed import OFFLINE, ONLINE
    from rtg.search import sample_pushes
    from rtg.sim import pusher_start

    torch.manual_seed(0)
    env = rtg.make_env("artmanip", num_envs=64, seed=0, action_mode="continuous")
    td = env.reset()
    body, displacement = sample_pushes(64, env, torch.Generator().manual_seed(0))  # pushes as the RTG data's
    start = pusher_start(env.sim, td["state"], body, displacement / displacement.norm(dim=-1, keepdim=True))
    batch = TensorDict({"observation": td["observation"], "action": torch.cat([start, displacement], -1).float(),
                        "side": torch.tensor([OFFLINE, ONLINE]).repeat(32)}, [64])
    offline = batch["side"] == OFFLINE
    agent = make_td3(env, 0.95, 1e-3, num_cells=(32,), bc_weight=0.05, architecture="objects", value_transform="log")
    assert torch.equal(agent.proposer.aimed_object(batch["observation"], batch["action"]), body - 1)

    def miss(rows):  # the aimed object's proposal against the data's push, in half widths of the action box
        with torch.no_grad():
            proposal = agent.proposer.propose(batch["observation"])[0][torch.arange(64), body - 1]
        return float((((proposal - batch["action"]) / agent.action_scale) ** 2).sum(-1)[rows].mean())

    before = miss(offline), miss(~offline)
    for _ in range(150):
        agent.actor_optimizer.zero_grad()
        agent._with_behaviour_cloning(batch, agent._proposals_loss(batch), offline).backward()
        agent.actor_optimizer.step()
    assert miss(offline) < 0.3 * before[0] and miss(offline) < miss(~offline)
