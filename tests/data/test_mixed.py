"""The mixed replay buffer: exact split, priorities routed to the sampled side, keys reconciled."""

import pytest
import torch
from tensordict import TensorDict

from rtg.data import OFFLINE, ONLINE, MixedReplayBuffer, prioritized_buffer


def _side(n, value, extra=None):
    data = {"obs": torch.full((n, 3), float(value)), "shared": torch.arange(n).float(), "next": {"r": torch.zeros(n, 1)}}
    data.update(extra or {})
    return TensorDict(data, [n])


def _total(rb):
    return float(rb._sampler._sum_tree.query(0, len(rb)))


def test_every_batch_is_exactly_the_split_and_keys_are_reconciled():
    online = prioritized_buffer(1000, data=_side(300, 0, {"action_value": torch.zeros(300, 4)}))
    offline = prioritized_buffer(1000, data=_side(200, 1, {"depth": torch.ones(200)}))
    for fraction, size in ((0.5, 512), (0.25, 100), (0.5, 7)):
        rb = MixedReplayBuffer(online, offline, offline_fraction=fraction)
        n_on, n_off = rb.split(size)
        assert n_off == round(fraction * size)
        for _ in range(20):
            b = rb.sample(size)
            assert int((b["side"] == OFFLINE).sum()) == n_off and int((b["side"] == ONLINE).sum()) == n_on
            assert torch.equal(b["obs"][:, 0], b["side"].float())  # each row really came from its side
            keys = set(b.keys(True, True))
            assert {"obs", "shared", ("next", "r"), "index", "priority_weight"} <= keys
            assert "action_value" not in keys and "depth" not in keys


def test_priorities_change_only_on_the_side_that_was_sampled():
    online, offline = prioritized_buffer(100, data=_side(50, 0)), prioritized_buffer(100, data=_side(50, 1))
    rb = MixedReplayBuffer(online, offline, offline_fraction=1.0)
    before_on, before_off = _total(online), _total(offline)
    b = rb.sample(32)
    b["td_error"] = torch.full((32,), 1e-3)
    rb.update_tensordict_priority(b)
    assert _total(online) == before_on and _total(offline) < before_off
    rb = MixedReplayBuffer(online, offline, offline_fraction=0.0)
    b = rb.sample(16)
    b["td_error"] = torch.full((16,), 1e-3)
    mid_off = _total(offline)
    rb.update_tensordict_priority(b)
    assert _total(offline) == mid_off and _total(online) < before_on


def test_missing_priority_key_and_bad_arguments_raise():
    rb = MixedReplayBuffer(prioritized_buffer(10, data=_side(5, 0)), prioritized_buffer(10, data=_side(5, 1)))
    with pytest.raises(KeyError, match="td_error"):
        rb.update_tensordict_priority(rb.sample(4))
    with pytest.raises(ValueError, match="offline_fraction"):
        MixedReplayBuffer(rb.online, rb.offline, offline_fraction=1.5)
    with pytest.raises(ValueError, match="batch_size"):
        rb.sample()
    with pytest.raises(RuntimeError, match="offline buffer is empty"):
        MixedReplayBuffer(rb.online, prioritized_buffer(10)).sample(4)


def test_direct_gather_draws_what_torchrl_sampling_draws_and_updates_the_same_priorities():
    from rtg.data.mixed import _gathers_directly

    def mixed():  # two seeded sides, one of them written past its capacity (the storage wraps)
        online = prioritized_buffer(64, data=_side(50, 0), seed=3)
        online.extend(_side(40, 2))
        return MixedReplayBuffer(online, prioritized_buffer(100, data=_side(80, 1), seed=4), batch_size=48)

    direct, reference = mixed(), mixed()
    assert _gathers_directly(direct.online) and _gathers_directly(direct.offline)
    reference.online._transform.append(lambda td: td)  # (a transform: the buffer takes TorchRL's own path)
    assert not _gathers_directly(reference.online)
    for round_ in range(5):
        a, b = direct.sample(), reference.sample()
        assert set(a.keys(True, True)) == set(b.keys(True, True))
        for key in a.keys(True, True):
            assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), (round_, key)
        a["td_error"] = b["td_error"] = torch.rand(48, generator=torch.Generator().manual_seed(round_))
        direct.update_tensordict_priority(a)
        reference.update_tensordict_priority(b)
        assert _total(direct.online) == _total(reference.online)
        assert _total(direct.offline) == _total(reference.offline)
