"""The object-centric Q network: action layout, weight sharing across objects, and its options."""

import math

import pytest
import torch

import rtg
from rtg.algos import ObjectQNetwork, make_dqn


def test_blocks_follow_the_action_layout_and_swap_with_their_objects():
    torch.manual_seed(0)
    net = ObjectQNetwork(num_objects=6, width=16)
    with torch.no_grad():  # without the slot one-hots the network is exactly permutation-equivariant
        net.encoder[0].weight[:, 4:] = 0.0
    obs = torch.randn(3, 24)
    perm = torch.tensor([2, 0, 1, 5, 3, 4])
    swapped = obs.view(3, 6, 4)[:, perm].reshape(3, 24)
    q, q_swapped = net(obs).view(3, 6, 8), net(swapped).view(3, 6, 8)
    assert torch.allclose(q_swapped, q[:, perm], atol=1e-6)  # object perm[k]'s 8 pushes moved to block k
    assert not torch.allclose(q_swapped, q, atol=1e-3)


def test_slots_tell_objects_apart_and_bad_options_are_named():
    torch.manual_seed(0)
    net = ObjectQNetwork(num_objects=2, width=8)
    same = torch.ones(1, 8)  # two identical objects: only their slots differ
    q = net(same).view(2, 8)
    assert not torch.allclose(q[0], q[1])
    with pytest.raises(ValueError, match="num_objects"):
        ObjectQNetwork(num_objects=0)
    env = rtg.make_env("gathering", num_envs=2, seed=0)
    with pytest.raises(ValueError, match="architecture"):
        make_dqn(env, 0.8, architecture="transformer")
    with pytest.raises(ValueError, match="layer_norm"):
        make_dqn(env, 0.8, architecture="objects", layer_norm=True)


def test_a_log_value_agent_on_objects_starts_at_the_floor():
    env = rtg.make_env("gathering", num_envs=4, seed=0)
    agent = make_dqn(env, 0.8, num_cells=(16,), value_transform="log", architecture="objects")
    values = agent.qnet(env.reset())["action_value"]
    assert values.shape == (4, 48)
    floor = env.horizon * torch.log(torch.tensor(0.8))
    assert torch.allclose(agent.qnet.module[0].module.head[-1].bias, floor.expand(8))  # the output layer


def test_the_factored_forward_equals_the_head_on_concatenated_features():
    torch.manual_seed(0)
    net = ObjectQNetwork(num_objects=5, width=32).double()
    obs = torch.randn(7, 20, dtype=torch.float64)
    objects = obs.view(7, 5, 4)  # the definition, written out: encoder on [object, slot], head on [h_i, mean, max]
    h = net.encoder(torch.cat([objects, torch.eye(5, dtype=torch.float64).expand(7, 5, 5)], -1))
    context = torch.cat([h.mean(-2), h.amax(-2)], -1).unsqueeze(-2).expand(7, 5, 64)
    expected = net.head(torch.cat([h, context], -1)).flatten(-2)
    assert torch.allclose(net(obs), expected, atol=1e-12)


@pytest.mark.parametrize("architecture", ["mlp", "objects"])
def test_bfloat16_hidden_layers_track_float32_and_keep_float32_values(architecture):
    env = rtg.make_env("gathering", num_envs=64, seed=0)
    torch.manual_seed(0)
    full = make_dqn(env, 0.8, num_cells=(64, 64), value_transform="log", architecture=architecture)
    mixed = make_dqn(env, 0.8, num_cells=(64, 64), value_transform="log", architecture=architecture,
                     precision="bfloat16")
    mixed.qnet.module[0].module.net.load_state_dict(full.qnet.module[0].module.state_dict())  # the same weights
    obs = env.reset()["observation"]
    u, u_mixed = (a.qnet.module[0].module(obs) for a in (full, mixed))
    assert u_mixed.dtype == torch.float32
    assert (u_mixed - u).abs().max() < 0.05  # bfloat16 activations: ~3 significant digits in the hidden layers
    assert (u_mixed - u).abs().max() > 0  # ... which did run in bfloat16
    output = [m for m in mixed.qnet.modules() if isinstance(m, torch.nn.Linear)][-1]
    assert output.bias.dtype == torch.float32 and torch.allclose(output.bias, torch.tensor(60 * math.log(0.8)))
    (u_mixed ** 2).mean().backward()
    assert all(p.grad is not None and p.grad.dtype == torch.float32 for p in mixed.qnet.parameters())
    with pytest.raises(ValueError, match="precision"):
        make_dqn(env, 0.8, precision="float16")


def test_object_actor_pushes_its_top_scoring_object_from_where_the_alpha_rule_starts_clear_of_every_body():
    from rtg.algos.networks import ObjectActor
    from rtg.sim import pusher_start
    from rtg.sim.push import pusher_overlaps

    torch.manual_seed(0)
    env = rtg.make_env("artmanip", seed=0, action_mode="continuous")
    actor = ObjectActor(6, env.sim, env.workspace, env.push_stride, width=16)
    state = env.task.sample_initial_states(128, torch.Generator().manual_seed(0))  # links side by side
    obs = env.task.observation(state)
    action = actor(obs)
    start, push = action[:, :2].detach().double(), action[:, 2:].detach().double()
    length = push.norm(dim=-1)
    assert length.max() <= env.push_stride + 1e-6 and length.min() >= 0.5 * env.push_stride - 1e-6  # travel (0.5, 1)
    proposals, scores = actor.propose(obs)
    best = scores.argmax(-1)
    assert torch.equal(action, proposals[torch.arange(128), best])  # the top-scoring object's proposal
    other = (best + 1 + torch.arange(128) % 5) % 6  # (every other object, by row)
    assert torch.equal(actor.push_of(obs, other), proposals[torch.arange(128), other])  # any object's, alone
    assert torch.equal(actor.aimed_object(obs.repeat_interleave(6, 0), proposals.flatten(0, 1)).view(128, 6), torch.arange(6).expand(128, 6))
    centre = state[torch.arange(128), best + 1, :2]
    toward = push / length[:, None]
    offset = start - centre
    assert (offset * toward).sum(-1).max() < 0  # behind the chosen object's centre ...
    torch.testing.assert_close(offset[:, 0] * toward[:, 1] - offset[:, 1] * toward[:, 0],
                               torch.zeros(128, dtype=torch.float64), atol=1e-5, rtol=0)  # ... on its line

    def overlaps(at: torch.Tensor) -> torch.Tensor:  # the exact polygon test, the pusher placed at ``at``
        placed = state.clone()
        placed[:, 0, :2], placed[:, 0, 2:] = at, 0.0
        return pusher_overlaps(env.sim, placed)

    inside = (start.abs() < env.workspace).all(-1)  # (a start clamped into the box is not the α rule's)
    assert inside.float().mean() > 0.9 and not overlaps(start)[inside].any()
    rule = pusher_start(env.sim, state, best + 1, toward)  # (tested against the exact geometry in tests/sim)
    torch.testing.assert_close(start[inside], rule[inside], atol=1e-5, rtol=0)
    (proposals.sum() + scores.sum()).backward()
    head = actor.scene.head[-1].weight.grad  # rows 0, 1, 2 of the last layer: the angles, lengths, scores
    assert all(head[row].abs().sum() > 0 for row in range(3))
    with pytest.raises(ValueError, match="num_objects"):
        ObjectActor(5, env.sim, env.workspace, env.push_stride)
    with pytest.raises(ValueError, match="travel"):
        ObjectActor(6, env.sim, env.workspace, env.push_stride, travel=(0.0, 1.0))


def test_object_td3_updates_its_actor_and_critic_and_fits_a_batch():
    from rtg.algos import make_td3

    env = rtg.make_env("gathering", num_envs=64, seed=0, action_mode="continuous")
    torch.manual_seed(0)
    agent = make_td3(env, 0.8, 1e-3, num_cells=(32,), architecture="objects")
    with torch.no_grad():
        td = agent.policy(env.reset())
    batch = env.step(td).select("observation", "action", ("next", "observation"), ("next", "reward"),
                                ("next", "done"), ("next", "terminated"))
    before = {k: v.clone() for k, v in agent.loss.state_dict().items()}
    losses = [agent.update(batch.clone()) for _ in range(50)]
    after = agent.loss.state_dict()
    changed = {k.split(".")[0] for k in before if not torch.equal(before[k], after[k])}
    assert {"actor_network_params", "qvalue_network_params"} <= changed
    assert losses[-1] < losses[0]
    with pytest.raises(ValueError, match="architecture"):
        make_td3(env, 0.8, architecture="transformer")
