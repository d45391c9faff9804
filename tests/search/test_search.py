"""RTG beam search and its dataset: true transitions, monotone ranks, determinism, resumption."""

import json
import shutil

import pytest
import torch
from tensordict import TensorDict

import rtg
from rtg.search import (GAP_TOLERANCE, beam_search, branching, generate_dataset, load_dataset, pushes_to_goal, rank,
                        return_lower_bound, sample_pushes)

SMALL = dict(breadth=2, depth=2, require_converged=True)  # (certified nodes: the tests below tell them apart)


@pytest.fixture(scope="module")
def search():
    env = rtg.make_env("gathering", seed=0)
    g = torch.Generator().manual_seed(0)
    goals, targets = env.task.sample_goal_states(2, g), env.task.sample_initial_states(2, g)
    data, stats = beam_search(env, goals, targets, return_stats=True, **SMALL)
    return env, goals, targets, data, stats


def test_every_stored_transition_is_what_env_step_gives(search):
    env, *_, data, _ = search
    n = data.batch_size[0]
    assert n > 48
    stepper = rtg.make_env("gathering", num_envs=n, seed=0)
    td = stepper.reset(TensorDict({"state": data["state"]}, [n]), set_state=True)
    td["action"] = data["action"]
    nxt = stepper.step(td)["next"]
    assert torch.equal(nxt["state"], data["next", "state"])
    for key in ("observation", "reward", "terminated", "done", "truncated"):
        assert torch.equal(nxt[key], data["next", key]), key
    assert torch.equal(td["observation"], data["observation"])
    assert torch.equal(data["next", "reward"][:, 0].bool(), env.task.reward(data["next", "state"]))
    assert not env.task.overlaps(data["state"]).any() and torch.isfinite(data["state"]).all()
    assert data["next", "reward"].any()  # depth-1 candidates that replay into the goal


def test_a_continuous_search_stores_sampled_pushes_that_env_step_replays_exactly():
    env = rtg.make_env("gathering", seed=0, action_mode="continuous")
    g = torch.Generator().manual_seed(0)
    goals, targets = env.task.sample_goal_states(2, g), env.task.sample_initial_states(2, g)
    data, stats = beam_search(env, goals, targets, breadth=2, depth=2, candidates=24, return_stats=True,
                              generator=torch.Generator().manual_seed(1))
    n = data.batch_size[0]
    assert n > 24 and stats.candidates % 24 == 0 and data["action"].dtype == torch.float32
    box = env.action_spec_unbatched.space
    assert ((data["action"] >= box.low) & (data["action"] <= box.high)).all()
    stepper = rtg.make_env("gathering", num_envs=n, seed=0, action_mode="continuous")
    td = stepper.reset(TensorDict({"state": data["state"]}, [n]), set_state=True)
    td["action"] = data["action"]
    nxt = stepper.step(td)["next"]
    assert torch.equal(nxt["state"], data["next", "state"])
    assert torch.equal(nxt["reward"], data["next", "reward"]) and data["next", "reward"].any()
    good = (data["parent"] >= 0) & data["converged"] & (data["gap"] <= GAP_TOLERANCE)
    assert good.any()  # the chain holds below depth 1 too
    again = beam_search(env, goals, targets, breadth=2, depth=1, candidates=24,
                        generator=torch.Generator().manual_seed(1))
    assert (again == data[data["depth"] == 1]).all()  # seeded: the same candidates, the same transitions
    pushes = pushes_to_goal(env, data)  # the continuous pushes replayed along the chains
    assert torch.equal(pushes, _replayed_pushes(data, "continuous")) and (pushes > 1).any()


def test_sampled_pushes_follow_their_distribution_and_bad_travel_is_named():
    env = rtg.make_env("gathering", seed=0, action_mode="continuous")
    body, disp = sample_pushes(20_000, env, torch.Generator().manual_seed(0))
    counts = torch.bincount(body, minlength=7)[1:].double()
    assert counts.min() > 0.9 * 20_000 / 6 and body.min() >= 1  # uniform over the six objects
    length = disp.norm(dim=-1) / env.push_stride
    assert 0.5 <= float(length.min()) and float(length.max()) <= 1.0 and abs(float(length.mean()) - 0.75) < 0.01
    angle = torch.atan2(disp[:, 1], disp[:, 0])
    assert abs(float(torch.cos(angle).mean())) < 0.03 and abs(float(torch.sin(angle).mean())) < 0.03
    with pytest.raises(ValueError, match="travel"):
        sample_pushes(1, env, torch.Generator(), travel=(0.0, 1.0))


def test_kept_ranks_never_get_worse_and_chains_hold(search):
    env, goals, targets, data, stats = search
    history = torch.tensor(stats.best_rank_by_depth)
    assert history[0].isfinite().all()  # Algorithm 1 starts from r_best = inf: depth 1 always keeps nodes
    assert (history[1:] <= history[:-1]).all()
    assert torch.allclose(torch.tensor(stats.best_rank), history[-1])
    assert torch.allclose(data["rank"], rank(data["state"], targets[data["pair"]]))
    linked = data["parent"] >= 0
    assert torch.equal(data["depth"][linked], data["depth"][data["parent"][linked]] + 1)
    for d in range(2, int(data["depth"].max()) + 1):  # the kept nodes of a pair are distinct states
        for p in data["pair"].unique():
            kept = data["parent"][(data["depth"] == d) & (data["pair"] == p)].unique()
            centres = data["state"][kept][:, 1:, :2]
            apart = (centres[:, None] - centres[None]).norm(dim=-1).mean(-1)
            assert (apart + torch.eye(len(kept)) > GAP_TOLERANCE).all()
    good = linked & data["converged"] & (data["gap"] <= GAP_TOLERANCE)
    successor = data["state"][data["parent"][good]]
    gap = (data["next", "state"][good][:, 1:, :2] - successor[:, 1:, :2]).norm(dim=-1).mean(-1)
    assert torch.allclose(gap, data["gap"][good].to(gap))


def _replayed_pushes(data, action_mode: str = "discrete") -> torch.Tensor:
    """Pushes to the goal of each row, by stepping its own push, then its ancestors', through ``env.step``."""
    n = data.batch_size[0]
    stepper = rtg.make_env("gathering", num_envs=n, seed=0, action_mode=action_mode)
    td = stepper.reset(TensorDict({"state": data["state"]}, [n]), set_state=True)
    row, expected = torch.arange(n), torch.full((n,), -1)
    for k in range(1, int(data["depth"].max()) + 2):
        going = (expected < 0) & (row >= 0)
        action = data["action"][row.clamp_min(0)]
        td["action"] = torch.where(going.view(-1, *[1] * (action.dim() - 1)), action, 0)
        nxt = stepper.step(td)["next"]
        expected[going & nxt["reward"][:, 0].bool()] = k
        row = torch.where(going, data["parent"][row.clamp_min(0)], -1)
        td = stepper.reset(TensorDict({"state": torch.where(going[:, None, None], nxt["state"], td["state"])}, [n]),
                           set_state=True)
    return expected


def test_pushes_to_goal_is_what_replaying_the_chain_through_env_step_gives(search):
    env, *_, data, _ = search
    pushes = pushes_to_goal(env, data, chunk=37)  # (a chunk that splits the rows unevenly)
    expected = _replayed_pushes(data)
    assert torch.equal(pushes, expected)
    some = torch.tensor([int(data.batch_size[0]) - 1, 0, 5])
    assert torch.equal(pushes_to_goal(env, data, rows=some), expected[some])  # only some rows' chains
    assert (pushes == 1).sum() == data["next", "reward"].sum() and (pushes > 1).any() and (pushes < 0).any()
    bound = return_lower_bound(pushes, 0.8)
    assert torch.allclose(bound, torch.where(pushes > 0, 0.8 ** (pushes - 1.0), 0.0))


def test_branching_counts_each_expanded_nodes_children_as_a_loop_over_nodes_does(search):
    *_, data, _ = search
    genuine = data["converged"] & (data["gap"] <= GAP_TOLERANCE)
    per_node = []
    for node in data["parent"][data["parent"] >= 0].unique().tolist():
        kids = data["parent"] == node
        better = genuine & kids & (data["rank"] < data["rank"][node])
        per_node.append((int(kids.sum()), int((genuine & kids).sum()), int(better.sum())))
    expected = torch.tensor(per_node, dtype=torch.float64)
    stats = branching(data)
    assert stats["nodes"] == len(per_node) > 0
    assert stats["stored"] == pytest.approx(float(expected[:, 0].mean()))
    assert stats["genuine"] == pytest.approx(float(expected[:, 1].mean()))
    assert stats["improving"] == pytest.approx(float(expected[:, 2].mean()))
    assert stats["without_improving"] == pytest.approx(float((expected[:, 2] == 0).double().mean()))


def test_without_require_converged_the_replay_alone_decides(search):
    env, goals, targets, data, _ = search
    first = data[data["depth"] == 1]
    assert torch.equal(first["genuine"], first["converged"] & (first["gap"] <= GAP_TOLERANCE))
    loose = beam_search(env, goals, targets, breadth=SMALL["breadth"], depth=1, require_converged=False)
    assert torch.equal(loose["state"], first["state"])  # the same candidates; only the rule differs
    assert torch.equal(loose["genuine"], loose["gap"] <= GAP_TOLERANCE)
    assert (loose["genuine"] & ~loose["converged"]).any()  # stalled solves whose replay lands anyway


def test_patience_searches_on_past_stale_depths(search):
    env, goals, targets, data, stats = search
    patient, more = beam_search(env, goals, targets, patience=2, return_stats=True, **SMALL)
    assert len(more.best_rank_by_depth) == SMALL["depth"]  # no pair may stop before d_max
    assert (torch.tensor(more.best_rank) <= torch.tensor(stats.best_rank) + 1e-12).all()
    first = patient["depth"] == 1  # depth 1 does not depend on the stopping rule
    assert (patient[first] == data[data["depth"] == 1]).all()


def test_a_search_is_deterministic(search):
    env, goals, targets, data, _ = search
    again = beam_search(env, goals, targets, **SMALL | {"depth": 1})  # depth 1 only, to save time
    assert (again == data[data["depth"] == 1]).all()


def test_bad_arguments_are_named():
    env = rtg.make_env("gathering", seed=0)
    s = env.task.sample_goal_states(1)
    with pytest.raises(ValueError, match="breadth"):
        beam_search(env, s, s, breadth=0)
    with pytest.raises(ValueError, match="reward 1"):
        beam_search(env, env.task.sample_initial_states(1), s)


def test_resuming_gives_the_uninterrupted_dataset_and_wrong_task_is_refused(tmp_path):
    opts = dict(task="gathering", breadth=1, depth=1, pairs=1, seed=3, progress=False)
    whole = generate_dataset(tmp_path / "whole", transitions=100, **opts)
    assert len(whole["rounds"]) >= 2  # so that resuming after round 0 has rounds left to do
    generate_dataset(tmp_path / "part", transitions=1, **opts)  # stops after round 0
    (tmp_path / "part" / "shards" / ".00001.tmp").mkdir()  # an interrupted round 1
    resumed = generate_dataset(tmp_path / "part", transitions=100, **opts)
    a, b = load_dataset(tmp_path / "whole"), load_dataset(tmp_path / "part", task="gathering")
    assert (a == b).all() and resumed["transitions"] == whole["transitions"] == a.batch_size[0]
    assert whole["config"]["require_converged"] is False  # the default: the replay alone decides
    assert torch.equal(a["genuine"], a["gap"] <= GAP_TOLERANCE)
    with pytest.raises(ValueError, match="sorting"):
        load_dataset(tmp_path / "whole", task="sorting")
    with pytest.raises(ValueError, match="discrete actions, not continuous"):
        load_dataset(tmp_path / "whole", action_mode="continuous")
    meta = json.loads((tmp_path / "whole" / "metadata.json").read_text())
    meta["format_version"] = 0
    (tmp_path / "whole" / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="format version"):
        load_dataset(tmp_path / "whole")
    with pytest.raises(ValueError, match="other settings"):
        generate_dataset(tmp_path / "part", transitions=100, **{**opts, "breadth": 2})
    assert "focus_shots" not in whole["config"]  # it acts on the chain shot only: no hinges, no setting


def test_a_hinged_dataset_records_whether_its_shots_were_focused_and_refuses_the_other_setting(tmp_path):
    opts = dict(task="artmanip", transitions=1, breadth=1, depth=1, pairs=1, seed=3, progress=False)
    meta = generate_dataset(tmp_path / "chain", **opts)
    assert meta["config"]["focus_shots"] is True and meta["transitions"] > 0
    with pytest.raises(ValueError, match="other settings"):
        generate_dataset(tmp_path / "chain", **{**opts, "focus_shots": False})


def test_a_dataset_searched_by_two_workers_is_the_one_worker_dataset_bit_for_bit_and_gaps_are_filled(tmp_path):
    opts = dict(task="gathering", breadth=1, depth=1, pairs=1, seed=3, progress=False)
    one = generate_dataset(tmp_path / "one", transitions=100, **opts)
    two = generate_dataset(tmp_path / "two", transitions=100, workers=2, **opts)
    rounds = [entry["round"] for entry in one["rounds"]]
    assert [entry["round"] for entry in two["rounds"]] == rounds == list(range(len(rounds)))
    assert one["complete"] and two["complete"] and one["transitions"] == two["transitions"] >= 100
    before = load_dataset(tmp_path / "one")
    assert (before == load_dataset(tmp_path / "two")).all()  # same rounds, same rows, same bits
    assert two["elapsed_s"] > 0 and two["transitions_per_s"] == two["transitions"] / two["elapsed_s"]
    shutil.rmtree(tmp_path / "one" / "shards" / "00001")  # a round lost between others
    with pytest.raises(ValueError, match="00001 is recorded in metadata.json but missing"):
        load_dataset(tmp_path / "one")
    refilled = generate_dataset(tmp_path / "one", transitions=100, **opts)
    assert [r["round"] for r in refilled["rounds"]] == rounds
    assert (load_dataset(tmp_path / "one") == before).all()
