"""QStep against its reference, the TorchRL loss it replaces: loss, TD errors and gradients agree."""

import copy

import pytest
import torch

import rtg
from rtg.algos import RETURN_BOUND_KEY, make_dqn
from rtg.algos.q_step import QStep

SETTINGS = {  # name: make_dqn options
    "dqn": {"double": False},
    "ddqn": {},
    "ddqn-huber": {"loss_function": "smooth_l1"},
    "ddqn-log": {"value_transform": "log"},
    "ddqn-log-objects": {"value_transform": "log", "architecture": "objects"},
    "ddqn-log-objects-bfloat16": {"value_transform": "log", "architecture": "objects", "precision": "bfloat16"},
}


def _batch(rows: int = 96, seed: int = 0):
    """A replay-layout batch of random pushes from random states, some rewarded, some terminated, weighted."""
    g = torch.Generator().manual_seed(seed)
    env = rtg.make_env("gathering", num_envs=rows, seed=seed)
    td = env.reset()
    td["action"] = torch.randint(env.num_actions, (rows,), generator=g)
    batch = env.step(td).select("observation", "action", ("next", "observation"), ("next", "reward"),
                                ("next", "terminated"))
    batch["next", "reward"][: rows // 8] = 1.0
    batch["next", "terminated"][: rows // 8] = True
    batch["priority_weight"] = torch.rand(rows, generator=g) + 0.5
    return env, batch


def _reference(agent, batch):
    """The TorchRL loss's value, its TD errors |δ| and the gradients of the online parameters."""
    agent.optimizer.zero_grad(set_to_none=True)
    td = batch.clone()
    loss = agent.loss(td)["loss"]
    loss.backward()
    return loss.detach(), td["td_error"].sqrt().reshape(-1), [p.grad.clone() for p in agent.loss.parameters()
                                                              if p.grad is not None]


def _q_step(agent, batch):
    agent.optimizer.zero_grad(set_to_none=True)
    loss, td_error = QStep(agent.loss)(batch.clone())
    loss.backward()
    return loss.detach(), td_error, [p.grad.clone() for p in agent.loss.parameters() if p.grad is not None]


def _assert_close(got, want):
    (loss, td, grads), (loss_ref, td_ref, grads_ref) = got, want
    torch.testing.assert_close(loss, loss_ref, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(td, td_ref, rtol=1e-5, atol=1e-6)
    assert len(grads) == len(grads_ref)
    for g, g_ref in zip(grads, grads_ref):
        torch.testing.assert_close(g, g_ref, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("name", list(SETTINGS))
def test_q_step_equals_the_torchrl_loss(name):
    env, batch = _batch()
    torch.manual_seed(0)
    agent = make_dqn(env, 0.8, 1e-3, num_cells=(32, 32), target_update_interval=3, **SETTINGS[name])
    with torch.no_grad():  # a target network unlike the online one, so a mix-up of the two shows
        for p in agent.loss.target_value_network_params.values(True, True):
            p.add_(0.05 * torch.randn_like(p))
    _assert_close(_q_step(agent, batch), _reference(agent, batch))
    no_weights = batch.exclude("priority_weight")
    _assert_close(_q_step(agent, no_weights), _reference(agent, no_weights))


def test_q_step_follows_target_updates_and_loaded_state():
    """The target copy is bound to the loss's target parameters: hard updates and load_state_dict reach it."""
    env, batch = _batch()
    torch.manual_seed(0)
    agent = make_dqn(env, 0.8, 1e-2, num_cells=(32,), value_transform="log", target_update_interval=2)
    saved = copy.deepcopy(agent.state_dict())
    for _ in range(5):  # Adam steps through the agent (QStep) and two hard target updates
        agent.update(batch.clone())
        _assert_close(_q_step(agent, batch), _reference(agent, batch))
    agent.load_state_dict(saved)
    _assert_close(_q_step(agent, batch), _reference(agent, batch))


def test_q_step_applies_the_return_bound():
    env, batch = _batch()
    agent = make_dqn(env, 0.8, num_cells=(16,), value_transform="log")
    batch[RETURN_BOUND_KEY] = torch.full((batch.shape[0],), 0.5)
    _assert_close(_q_step(agent, batch), _reference(agent, batch))
    _, td_bound = QStep(agent.loss)(batch)
    _, td_plain = QStep(agent.loss)(batch.exclude(RETURN_BOUND_KEY))
    assert not torch.equal(td_bound, td_plain)


def test_q_step_refuses_other_losses():
    with pytest.raises(TypeError, match="DQNLoss"):
        QStep(torch.nn.Linear(2, 2))
