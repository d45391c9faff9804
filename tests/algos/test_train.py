"""DQN / DDQN / CQL / BC: the loss decreases on a fixed batch; the training recipe runs, logs, resumes."""

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

import rtg
from rtg.algos import RETURN_BOUND_KEY, evaluate, make_bc, make_cql, make_dqn

ROOT = Path(__file__).resolve().parents[2]


def _recipe(name: str = "train"):
    spec = importlib.util.spec_from_file_location(f"{name}_recipe", ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[f"{name}_recipe"] = module
    spec.loader.exec_module(module)
    return module


def _one_step_batch(n: int, action: torch.Tensor):
    """A Gathering env of ``n`` envs and the replay-layout batch of one push ``action`` from its reset."""
    env = rtg.make_env("gathering", num_envs=n, seed=0)
    td = env.reset()
    td["action"] = action
    return env, env.step(td).select("observation", "action", ("next", "observation"), ("next", "reward"),
                                    ("next", "done"), ("next", "terminated"))


def test_each_loss_decreases_on_a_fixed_batch():
    env, batch = _one_step_batch(64, torch.randint(48, (64,), generator=torch.Generator().manual_seed(0)))
    batch["next", "reward"][:8] = 1.0  # some signal to fit
    makers = {"dqn": lambda: make_dqn(env, 0.8, 1e-3, double=False, num_cells=(64,), target_update_interval=10_000),
              "ddqn": lambda: make_dqn(env, 0.8, 1e-3, double=True, num_cells=(64,), target_update_interval=10_000),
              "ddqn-huber-clipped": lambda: make_dqn(env, 0.8, 1e-3, num_cells=(64,), target_update_interval=10_000,
                                                     loss_function="smooth_l1", max_grad_norm=1.0),
              "ddqn-log-value": lambda: make_dqn(env, 0.8, 1e-3, num_cells=(64,), target_update_interval=10_000,
                                                 value_transform="log"),
              "ddqn-log-objects-bfloat16": lambda: make_dqn(env, 0.8, 1e-3, num_cells=(64,), value_transform="log",
                                                            target_update_interval=10_000, architecture="objects",
                                                            precision="bfloat16"),
              "cql": lambda: make_cql(env, 0.8, 1e-3, num_cells=(64,), target_update_interval=10_000),
              "bc": lambda: make_bc(env, 1e-3, num_cells=(64,))}
    for name, make in makers.items():
        torch.manual_seed(0)
        agent = make()
        first = last = agent.update(batch.clone())
        for _ in range(200):  # the loss halves within 200 updates
            last = agent.update(batch.clone())
            if last < 0.5 * first:
                break
        assert last < 0.5 * first, (name, first, last)


def test_gradient_clipping_bounds_the_norm_and_bad_options_are_named():
    env, batch = _one_step_batch(16, torch.zeros(16, dtype=torch.long))
    batch["next", "reward"][:] = 100.0  # a large TD error, so the raw gradient is far above the bound
    agent = make_dqn(env, 0.8, num_cells=(32,), max_grad_norm=0.5)
    agent.update(batch.clone())
    norm = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in agent.loss.parameters() if p.grad is not None]))
    assert norm <= 0.5 + 1e-5
    for bad in ({"loss_function": "l1"}, {"max_grad_norm": -1.0}, {"floor_pushes": -1}, {"floor_pushes": 20}):
        try:
            make_dqn(env, 0.8, num_cells=(8,), **bad)
        except ValueError as e:
            assert next(iter(bad)) in str(e)
        else:
            raise AssertionError(f"{bad} was accepted")


def test_log_value_target_is_the_transformed_bellman_target():
    env, batch = _one_step_batch(32, torch.randint(48, (32,), generator=torch.Generator().manual_seed(2)))
    batch["next", "reward"][:4], batch["next", "terminated"][:4] = 1.0, True
    agent = make_dqn(env, 0.8, num_cells=(32,), value_transform="log")
    with torch.no_grad():  # make the target network differ from the online one, some values above the ceiling
        for p in agent.loss.target_value_network_params.values(True, True):
            p.add_(0.01 * torch.randn_like(p))
        list(agent.loss.target_value_network_params.values(True, True))[-1].add_(12.8)  # the output bias
    loss = agent.loss
    with torch.no_grad():
        u = agent.qnet(batch.select("observation").clone())["action_value"].gather(-1, batch["action"][:, None])[:, 0]
        greedy = agent.qnet(batch["next"].select("observation").clone())["action_value"].argmax(-1, keepdim=True)
        with loss.target_value_network_params.to_module(agent.qnet):
            u_next = agent.qnet(batch["next"].select("observation").clone())["action_value"].gather(-1, greedy)[:, 0]
    expected = torch.where(batch["next", "terminated"][:, 0], torch.zeros(32),
                           torch.log(torch.tensor(0.8)) + u_next)
    assert (expected > 0).any() and (expected < 0).any()  # some targets above the ceiling (Q = 1), some below
    expected = expected.clamp(env.horizon * math.log(0.8), 0.0)
    out = batch.clone()
    loss(out)
    assert torch.allclose(out["td_error"][:, 0], (u - expected).pow(2), rtol=1e-5, atol=1e-7)
    bound = torch.zeros(32)  # a known return lifts the target to its log, and only where it is higher
    bound[4:12] = 0.8 ** torch.arange(8.0)
    out = batch.clone().set(RETURN_BOUND_KEY, bound)
    loss(out)
    lifted = torch.maximum(expected, bound.clamp_min(math.exp(env.horizon * math.log(0.8))).log())
    assert (lifted > expected).any() and (lifted == expected).any()
    assert torch.allclose(out["td_error"][:, 0], (u - lifted).pow(2), rtol=1e-5, atol=1e-7)


def test_evaluate_counts_success_at_the_first_step():
    env = rtg.make_env("gathering", num_envs=4, seed=0)
    agent = make_dqn(env, gamma=0.8, num_cells=(16,))
    goals = env.task.sample_goal_states(4, torch.Generator().manual_seed(0))
    out = evaluate(env, agent.qnet, goals)  # any push from a goal state may leave the goal; lengths are counted
    assert 0.0 <= out["success_rate"] <= 1.0 and 1.0 <= out["episode_length"] <= env.horizon


def test_evaluate_pushes_only_the_running_episodes_and_scores_as_if_every_row_were_pushed():
    env = rtg.make_env("gathering", num_envs=8, seed=0, horizon=6)
    torch.manual_seed(0)
    agent = make_dqn(env, gamma=0.8, num_cells=(16,))
    goals = env.task.sample_goal_states(8, torch.Generator().manual_seed(0))
    pushed, discrete = [], env.dynamics.discrete
    env.dynamics.discrete = lambda state, *a: pushed.append(state.shape[0]) or discrete(state, *a)
    out = evaluate(env, agent.qnet, goals)
    env.dynamics.discrete = discrete
    # the reference pushes every row at every step and counts each episode up to its first done
    td = env.reset(TensorDict({"state": goals}, [8]), set_state=True)
    alive, length, ret = torch.ones(8, dtype=torch.bool), torch.zeros(8), torch.zeros(8)
    for _ in range(env.horizon):
        nxt = env.step(agent.qnet(td))["next"]
        length += alive
        ret += nxt["reward"][:, 0] * alive
        alive &= ~nxt["done"][:, 0]
        td = nxt
    assert 0 < out["success_rate"] < 1 and sum(pushed) == length.sum() < 8 * env.horizon
    assert out == {"success_rate": float((ret > 0).float().mean()), "episode_length": float(length.mean()),
                   "return": float(ret.mean())}


def test_a_run_saved_when_minus_one_and_empty_meant_the_task_default_is_the_same_run():
    recipe = _recipe()
    cfg = recipe.Config()
    saved = {f.name: getattr(cfg, f.name) for f in recipe.dataclasses.fields(cfg)}
    saved |= {"gamma": -1.0, "domain_randomization": -1.0, "dataset": ""}
    assert recipe.differing_options(saved, cfg) == []
    assert recipe.differing_options(saved | {"gamma": 0.5}, cfg) == ["--gamma 0.5 (now None)"]


def test_run_folders_name_the_simulator_and_tag_and_bad_values_are_named():
    recipe = _recipe()
    assert recipe.run_name("rtg", "ddqn") == "rtg-ddqn" and recipe.run_name("bc", "ddqn") == "bc"
    assert recipe.run_name("vanilla", "ddqn", "box2d", "b2-d4") == "vanilla-ddqn-box2d-b2-d4"
    with pytest.raises(ValueError, match="--simulator must be one of"):
        recipe.validate(recipe.Config(simulator="mujoco"))
    with pytest.raises(ValueError, match="--tag may hold only"):
        recipe.validate(recipe.Config(tag="a/b"))
    cfg = recipe.Config()
    assert recipe.differing_options(recipe.dataclasses.asdict(cfg) | {"tag": "x"}, cfg) == []  # (it names the folder)
    assert recipe.differing_options(recipe.dataclasses.asdict(cfg) | {"simulator": "box2d"}, cfg) == [
        "--simulator 'box2d' (now 'native')"]


def test_presets_fill_the_learner_options_left_open_and_a_saved_run_is_compared_by_them():
    recipe = _recipe()
    learner = lambda cfg: (cfg.value_transform, cfg.network, cfg.hidden)  # noqa: E731
    assert learner(recipe.Config()) == ("log", "objects", "32")  # the default: the learner the results support
    assert learner(recipe.Config(algo="dqn")) == ("none", "objects", "32")  # (log Q needs Double DQN)
    assert learner(recipe.Config(preset="paper")) == ("none", "mlp", "512,512,128")  # Table 2
    assert learner(recipe.Config(hidden="64")) == ("log", "objects", "64")  # a flag overrides its preset
    assert learner(recipe.Config(method="cql")) == learner(recipe.Config(preset="paper", algo="td3")) == (
        "none", "mlp", "512,512,128")
    assert learner(recipe.Config(algo="td3")) == ("log", "objects", "64")  # log-Q critics, object actor and critic
    assert recipe.Config(algo="td3").lr == 3e-4 and recipe.Config().lr == recipe.Config(preset="paper", algo="td3").lr \
        == 5e-5 and recipe.Config(algo="td3", lr=1e-3).lr == 1e-3
    # chain targets and TD3+BC: the best TD3's on the RTG chains only; a flag turns them off
    on_chains = lambda cfg: (cfg.chain_targets, cfg.bc_weight)  # noqa: E731
    assert on_chains(recipe.Config(algo="td3")) == (True, 2.5)
    assert on_chains(recipe.Config(algo="td3", method="vanilla")) == on_chains(recipe.Config(algo="td3", method="random")) \
        == on_chains(recipe.Config(algo="td3", preset="paper")) == on_chains(recipe.Config()) == (False, 0.0)
    assert on_chains(recipe.parse(["--algo", "td3", "--no-chain-targets", "--bc-weight", "0"])) == (False, 0.0)
    with pytest.raises(ValueError, match="--preset must be one of"):
        recipe.Config(preset="fast")
    # the default dataset named or not is one dataset; a method that reads none is not told apart by it
    unnamed = recipe.dataclasses.asdict(recipe.Config(algo="td3"))
    assert recipe.differing_options(unnamed, recipe.Config(algo="td3", dataset="data/gathering-continuous")) == []
    assert recipe.differing_options(unnamed, recipe.Config(algo="td3", dataset="data/other")) == [
        "--dataset 'data/gathering-continuous' (now 'data/other')"]
    assert recipe.differing_options(recipe.dataclasses.asdict(recipe.Config(method="vanilla")),
                                    recipe.Config(method="vanilla", dataset="data/other")) == []
    # a run saved before presets existed (explicit learner options, no preset) is the same run as its preset's
    paper = recipe.Config(preset="paper")
    saved = {k: v for k, v in recipe.dataclasses.asdict(paper).items() if k != "preset"}
    assert recipe.differing_options(saved, paper) == []
    assert recipe.differing_options(saved, recipe.Config()) == [
        "--value-transform 'none' (now 'log')", "--hidden '512,512,128' (now '32')", "--network 'mlp' (now 'objects')"]


def _run(recipe, out, method, interactions, dataset=None, stop_after=0, algo="ddqn", **options):
    cfg = recipe.Config(method=method, algo=algo, interactions=interactions, eval_interval=200, learning_starts=200,
                        num_envs=8, eval_episodes=8, hidden="32", batch_size=32, buffer_size=2000, out=str(out),
                        dataset_transitions=64, dataset=str(dataset) if dataset else None, stop_after=stop_after, **options)
    return recipe.train(cfg)


def test_tiny_runs_of_every_method_complete_and_a_resumed_run_continues_the_same_curve(tmp_path):
    recipe = _recipe()
    # a tiny RTG dataset for the rtg method
    from rtg.search import generate_dataset
    generate_dataset(tmp_path / "data", "gathering", transitions=50, breadth=1, depth=1, pairs=1, progress=False)
    generate_dataset(tmp_path / "data-continuous", "gathering", transitions=20, breadth=1, depth=1, pairs=1,
                     progress=False, action_mode="continuous", candidates=24)
    runs = [("ddqn", m) for m in rtg.algos.METHODS] + [("dqn", "vanilla")] + [("td3", m) for m, plan in recipe.METHOD.items() if plan.continuous]
    for algo, method in runs:
        data = tmp_path / ("data-continuous" if algo == "td3" else "data")
        run = _run(recipe, tmp_path / "full", method, 400, data, algo=algo)
        assert run.parent.name == (f"{method}-{algo}" if recipe.METHOD[method].interacts else method)
        rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
        assert [r["budget"] for r in rows] == [200, 400]
        assert [r["interactions"] for r in rows] == ([200, 400] if recipe.METHOD[method].interacts else [0, 0])
        assert rows[-1]["grad_steps"] == (400 - 200) // 4 + 2  # every 4 interactions after learning_starts
        assert all(0.0 <= r["success_rate"] <= 1.0 for r in rows)
        assert (run / "metrics.csv").read_text().count("\n") == 3
    chained = _run(recipe, tmp_path / "chained", "rtg", 400, tmp_path / "data-continuous", algo="td3", chain_targets=True)
    assert json.loads((chained / "run.json").read_text())["config"]["chain_targets"]
    with pytest.raises(ValueError, match="--chain-targets needs"):
        recipe.validate(recipe.Config(algo="td3", method="vanilla", chain_targets=True))
    # sim-to-sim: the same RTG data, the agent interacting with and evaluated in the Box2D twin
    twin = _run(recipe, tmp_path / "full", "rtg", 400, tmp_path / "data", simulator="box2d", tag="t1")
    assert twin.parent.name == "rtg-ddqn-box2d-t1"
    native = [json.loads(line) for line in (tmp_path / "full/gathering/rtg-ddqn/seed0/metrics.jsonl").read_text().splitlines()]
    in_twin = [json.loads(line) for line in (twin / "metrics.jsonl").read_text().splitlines()]
    assert [r["budget"] for r in in_twin] == [200, 400] and in_twin[-1]["loss"] != native[-1]["loss"]  # other pushes
    # log Q with the RTG chains' returns as lower bounds (replayed once, then cached beside the dataset)
    _run(recipe, tmp_path / "bound", "rtg", 400, tmp_path / "data", value_transform="log", return_bound=True)
    assert (tmp_path / "data" / "pushes_to_goal.pt").exists()
    full = [json.loads(line) for line in (tmp_path / "full/gathering/rtg-ddqn/seed0/metrics.jsonl").read_text().splitlines()]
    _run(recipe, tmp_path / "split", "rtg", 400, tmp_path / "data", stop_after=200)  # interrupted at 200
    run = _run(recipe, tmp_path / "split", "rtg", 400, tmp_path / "data")  # resumes from the checkpoint
    resumed = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    strip = lambda rows: [{k: v for k, v in r.items() if not k.startswith("time_")} for r in rows]
    assert strip(resumed) == strip(full)
    sessions = json.loads((run / "run.json").read_text())["sessions"]  # each start: where it trained, on what code
    assert [s["from_budget"] for s in sessions] == [0, 200] and all(s["code"] and s["machine"]["cpu"] for s in sessions)
    # the diagnosis reads the run's checkpoint and its dataset
    _recipe("diagnose").main([str(run / "checkpoint.pt"), "--probe-states", "32"])
    report = json.loads((run / "diagnosis.json").read_text())
    assert 0.0 <= report["greedy"]["success_rate"] <= 1.0 and report["greedy"]["predicted_start_value"] != 0
    assert sum(report["greedy"]["objects_inside_at_failure"]) == report["greedy"]["failures"]
    assert all(0.0 <= v <= 1.0 for v in report["direction_probe"].values())
    assert [r["depth"] for r in report["bellman"]] == [1]  # the tiny dataset is one reverse step deep
    # and a TD3 run's: the object actor's greedy episodes, none of whose pushes starts in a body (the α rule)
    _recipe("diagnose").main([str(chained / "checkpoint.pt"), "--probe-states", "8"])
    report = json.loads((chained / "diagnosis.json").read_text())
    episodes = report["p(s0)"]
    assert episodes["pushes"] > 0 and 0.0 <= episodes["success_rate"] <= 1.0
    assert episodes["pushes_starting_in_a_body"] == 0.0 and episodes["pushes_moving_an_object"] > 0
    assert all(0.0 <= row["q_data"] for key, row in report.items() if key.endswith("from the goal"))


def test_td3_bc_pulls_the_actor_to_the_offline_actions_only():
    from rtg.algos import make_td3
    from rtg.data.mixed import OFFLINE, ONLINE

    env = rtg.make_env("gathering", num_envs=64, seed=0, action_mode="continuous")
    td = env.reset()
    g = torch.Generator().manual_seed(0)
    box = env.action_spec_unbatched.space
    td["action"] = box.low + (box.high - box.low) * torch.rand(64, 4, generator=g)
    batch = env.step(td).select("observation", "action", ("next", "observation"), ("next", "reward"),
                                ("next", "done"), ("next", "terminated"))
    batch["side"] = torch.tensor([OFFLINE, ONLINE]).repeat(32)
    offline = batch["side"] == OFFLINE

    def miss(agent, rows):  # mean squared distance of the actor's actions to the batch's, in half widths
        with torch.no_grad():
            action = agent.actor(batch.select("observation").clone())["action"]
        return float((((action - batch["action"]) / agent.action_scale) ** 2).sum(-1)[rows].mean())

    torch.manual_seed(0)
    agent = make_td3(env, 0.8, 1e-3, num_cells=(64,), bc_weight=0.05)  # cloning dominates
    before = miss(agent, offline)
    for _ in range(200):
        agent.update(batch.clone())
    assert miss(agent, offline) < 0.3 * before
    assert miss(agent, offline) < 0.5 * miss(agent, ~offline)  # the online rows' actions are not cloned


def test_overlap_lags_the_replay_one_env_step_and_its_runs_repeat_and_resume_exactly(tmp_path, monkeypatch):
    from rtg.data.mixed import MixedReplayBuffer
    from rtg.search import generate_dataset

    recipe = _recipe()
    generate_dataset(tmp_path / "data", "gathering", transitions=50, breadth=1, depth=1, pairs=1, progress=False)
    seen = []  # the online rows each gradient step's batch was drawn from
    sample = MixedReplayBuffer.sample
    monkeypatch.setattr(MixedReplayBuffer, "sample", lambda rb, *a: seen.append(len(rb.online)) or sample(rb, *a))
    curve = lambda run: [{k: v for k, v in json.loads(line).items() if not k.startswith("time_")}  # noqa: E731
                         for line in (run / "metrics.jsonl").read_text().splitlines()]
    threads = torch.get_num_threads()
    sequential = curve(_run(recipe, tmp_path / "sequential", "rtg", 400, tmp_path / "data"))
    assert seen[:4] == [200, 200, 208, 208]  # (8 envs, a gradient step per 4 interactions from 200 on)
    seen.clear()
    overlapped = curve(_run(recipe, tmp_path / "overlap", "rtg", 400, tmp_path / "data", overlap=True))
    assert seen[:4] == [192, 192, 200, 200]  # the env step in flight joins the replay after its gradient steps
    assert torch.get_num_threads() == threads
    assert [r["grad_steps"] for r in overlapped] == [r["grad_steps"] for r in sequential]
    assert curve(_run(recipe, tmp_path / "again", "rtg", 400, tmp_path / "data", overlap=True)) == overlapped
    _run(recipe, tmp_path / "split", "rtg", 400, tmp_path / "data", stop_after=200, overlap=True)
    assert curve(_run(recipe, tmp_path / "split", "rtg", 400, tmp_path / "data", overlap=True)) == overlapped
    with pytest.raises(ValueError, match="--overlap steps the envs"):
        recipe.validate(recipe.Config(method="bc", overlap=True))


def test_offline_until_ends_the_offline_share_and_the_reset_pool_there_and_on_resuming(tmp_path, monkeypatch):
    from rtg.data.mixed import OFFLINE, MixedReplayBuffer
    from rtg.envs.push_env import PushEnv
    from rtg.search import generate_dataset

    recipe = _recipe()
    generate_dataset(tmp_path / "data", "gathering", transitions=50, breadth=1, depth=1, pairs=1, progress=False)
    offline_rows, pools = [], []  # per gradient step: offline rows of its batch; every reset pool the env is given
    sample = MixedReplayBuffer.sample
    monkeypatch.setattr(MixedReplayBuffer, "sample",
                        lambda rb, *a: (batch := sample(rb, *a), offline_rows.append(int((batch["side"] == OFFLINE).sum())))[0])
    set_pool = PushEnv.set_reset_pool
    monkeypatch.setattr(PushEnv, "set_reset_pool", lambda env, states, *a: pools.append(states) or set_pool(env, states, *a))
    run = _run(recipe, tmp_path / "cut", "rtg", 400, tmp_path / "data", offline_until=200)
    # 2 gradient steps per env step of 8 from budget 200 on: only the first env step's have offline rows
    assert offline_rows[:2] == [16, 16] and offline_rows[2:] == [0] * (len(offline_rows) - 2) and len(offline_rows) > 2
    assert len(pools) == 2 and pools[0].shape[0] > 0 and pools[1] is None  # the RTG states, then none
    _run(recipe, tmp_path / "split", "rtg", 400, tmp_path / "data", offline_until=200, stop_after=200)
    offline_rows.clear()
    resumed = _run(recipe, tmp_path / "split", "rtg", 400, tmp_path / "data", offline_until=200)  # past the cut
    assert offline_rows and not any(offline_rows)
    curve = lambda run: [{k: v for k, v in json.loads(line).items() if not k.startswith("time_")}  # noqa: E731
                         for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert curve(resumed) == curve(run)
    with pytest.raises(ValueError, match="--offline-until ends the offline data"):
        recipe.validate(recipe.Config(method="vanilla", offline_until=1000))
