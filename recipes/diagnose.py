"""What a trained Q network knows: where its greedy policy fails, whether its best push of each
object points home, and how well it satisfies the Bellman equation on the RTG dataset.

    python recipes/diagnose.py results/best/gathering/rtg-ddqn/seed0/checkpoint.pt

For a checkpoint of ``recipes/train.py`` (DQN / DDQN, a task with one goal disc per object label):

1. the greedy policy from the run's evaluation states: success rate, the value it predicts for the
   start states (max_a Q(s0, a)) against the discounted return it then realises (γ^(pushes − 1) on
   success, else 0: over- or under-estimation where the policy starts), and for the failures how
   many objects ended inside their disc and how far (summed over objects) they ended from it;
2. the direction probe: for every object outside its disc, whether the push direction with the
   highest Q points within 45° of the disc's centre (3 of the 8 directions do: chance is 37.5 %),
   on p(s0) states and on states of the RTG dataset;
3. the Bellman residual on the RTG dataset per reverse depth: mean Q(s, a) and the RMS of
   Q(s, a) − (r + γ (1 − terminated) Q_target(s', argmax_a' Q(s', a'))), absolute and relative.

For a TD3 checkpoint (continuous pushes) it asks where the actor fails instead: its greedy episodes
from the evaluation states (success, and how many of its pushes move an object at all), then from
RTG states a known number of pushes from the goal (``rtg.search.pushes_to_goal`` of genuine rows,
up to ``--probe-states`` per count), and what its first critic prefers there: ``Q(s, π(s))`` against ``Q(s, a_data)``,
the push that reaches the goal along the chain.

Prints the tables and writes ``diagnosis.json`` next to the checkpoint.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch
from tensordict import TensorDict

import rtg
from rtg.algos import TABLE2_GAMMA, LogValueDQNLoss, home_directions, make_dqn, make_td3
from rtg.search import load_dataset, pushes_to_goal
from rtg.sim.push import aimed_body, pusher_overlaps

PUSH_COUNTS = (1, 2, 4, 8, 16)  # TD3: the RTG states probed, by pushes to the goal along their chain


def q_values(agent, observation: torch.Tensor, target: bool = False) -> torch.Tensor:
    """``(B, actions)`` Q values of the online (or target) network (exp of the output of a log-value network)."""
    td = TensorDict({"observation": observation}, [observation.shape[0]])
    if target:
        with agent.loss.target_value_network_params.to_module(agent.qnet):
            values = agent.qnet(td)["action_value"]
    else:
        values = agent.qnet(td)["action_value"]
    return values.exp() if isinstance(agent.loss, LogValueDQNLoss) else values


def failures(env, agent, states: torch.Tensor, gamma: float) -> dict:
    """Greedy episodes from ``states``: success, predicted and realised start values, and where the
    failures left the objects."""
    td = env.reset(TensorDict({"state": states}, [env.num_envs]), set_state=True)
    final, alive = states.clone(), torch.ones(env.num_envs, dtype=torch.bool)
    realised = torch.zeros(env.num_envs)
    for k in range(env.horizon):
        values = q_values(agent, td["observation"])
        if k == 0:
            predicted = values.amax(-1)
        td["action"] = values.argmax(-1)
        nxt = env.step(td)["next"]
        final[alive] = nxt["state"][alive]
        realised += alive * nxt["reward"][:, 0] * gamma ** k
        alive &= ~nxt["done"][:, 0]
        td = nxt
        if not alive.any():
            break
    _, outside = home_directions(env.task, final)
    failed = ~env.task.reward(final)
    inside = (outside <= 0).sum(-1)[failed]
    return {"success_rate": float(1 - failed.double().mean()), "predicted_start_value": float(predicted.mean()),
            "realised_start_return": float(realised.mean()), "failures": int(failed.sum()),
            "objects_inside_at_failure": torch.bincount(inside, minlength=env.task.num_objects + 1).tolist(),
            "summed_distance_outside_at_failure": float(outside.clamp_min(0).sum(-1)[failed].mean()) if failed.any()
            else 0.0}


def direction_probe(task, agent, states: torch.Tensor) -> float:
    """Fraction of (state, object outside its disc) whose best-Q push points within 45° of home."""
    q = q_values(agent, task.observation(states)).view(states.shape[0], task.num_objects, -1)
    home, outside = home_directions(task, states)
    off = (q.argmax(-1) - home).remainder(q.shape[-1])
    near = (off <= 1) | (off >= q.shape[-1] - 1)
    return float(near[outside > 0].double().mean())


def bellman_residual(agent, data: TensorDict, gamma: float) -> list[dict]:
    """Per reverse depth of the RTG data: mean Q(s, a) and the RMS Bellman residual (double-DQN target)."""
    q = q_values(agent, data["observation"]).gather(-1, data["action"].view(-1, 1))[:, 0]
    greedy = q_values(agent, data["next", "observation"]).argmax(-1, keepdim=True)
    nxt = q_values(agent, data["next", "observation"], target=True).gather(-1, greedy)[:, 0]
    target = data["next", "reward"][:, 0] + gamma * (~data["next", "terminated"][:, 0]) * nxt
    residual = q - target
    rows = []
    for depth in data["depth"].unique().tolist():
        m = data["depth"] == depth
        rms = float(residual[m].pow(2).mean().sqrt())
        rows.append({"depth": depth, "transitions": int(m.sum()), "mean_q": float(q[m].mean()), "rms_residual": rms,
                     "relative_rms_residual": rms / max(float(q[m].abs().mean()), 1e-12)})
    return rows


def actor_episodes(env, agent, states: torch.Tensor) -> dict:
    """The TD3 actor's greedy episodes from ``states``: success, pushes taken, the share of them that
    moved an object (a push that touches nothing leaves the state as it was) and the share that started
    overlapping a body (a no-op: ``rtg.sim.push.drive_pusher`` simulates nothing)."""
    td = env.reset(TensorDict({"state": states}, [env.num_envs]), set_state=True)
    alive, success = torch.ones(env.num_envs, dtype=torch.bool), torch.zeros(env.num_envs, dtype=torch.bool)
    pushes = moved = overlapping = 0
    for _ in range(env.horizon):
        td = agent.greedy(td)
        placed = td["state"].clone()
        placed[:, 0, :2], placed[:, 0, 2:] = td["action"][:, :2].to(placed), 0.0
        overlapping += int((pusher_overlaps(env.sim, placed) & alive).sum())
        nxt = env.step(td)["next"]
        change = (nxt["state"][:, 1:] - td["state"][:, 1:]).abs().flatten(1).amax(-1) > 1e-9
        pushes, moved = pushes + int(alive.sum()), moved + int((change & alive).sum())
        success |= alive & (nxt["reward"][:, 0] > 0)
        alive &= ~nxt["done"][:, 0]
        td = nxt
        if not alive.any():
            break
    return {"episodes": env.num_envs, "success_rate": float(success.double().mean()), "pushes": pushes,
            "pushes_moving_an_object": moved / max(pushes, 1), "pushes_starting_in_a_body": overlapping / max(pushes, 1)}


def critic_preference(agent, sim, data: TensorDict) -> dict:
    """The first critic on ``data``'s rows: mean Q of the data's push and of the actor's, and how often
    it rates the actor's higher (Q is exp of the output for log-value critics)."""
    loss = agent.loss
    actor_action = agent.greedy(data.select("observation").clone())["action"]
    with loss.qvalue_network_params[0].to_module(loss.qvalue_network):
        value = {name: loss.qvalue_network(TensorDict({"observation": data["observation"], "action": a},
                                                      data.batch_size))["state_action_value"][:, 0]
                 for name, a in (("data", data["action"]), ("actor", actor_action))}
    if agent.log_values:
        value = {k: v.exp() for k, v in value.items()}
    same = aimed_body(sim, data["state"], actor_action) == aimed_body(sim, data["state"], data["action"])
    return {"q_data": float(value["data"].mean()), "q_actor": float(value["actor"].mean()),
            "actor_rated_higher": float((value["actor"] > value["data"]).double().mean()),
            "actor_pushes_the_datas_object": float(same.double().mean())}


def diagnose_td3(args, ckpt: dict, gamma: float) -> dict:
    cfg, task = ckpt["config"], ckpt["config"]["task"]
    make = lambda n: rtg.make_env(task, num_envs=n, seed=cfg["eval_seed"], action_mode="continuous",  # noqa: E731
                                  terminate_outside=cfg.get("terminate_outside", False))
    env = make(cfg["eval_episodes"])
    agent = make_td3(env, gamma, cfg["lr"], num_cells=[int(h) for h in cfg["hidden"].split(",")],
                     bc_weight=cfg.get("bc_weight", 0.0), architecture=cfg.get("network", "mlp"),
                     value_transform=cfg.get("value_transform", "none"), floor_pushes=cfg.get("floor_pushes", 0))
    agent.load_state_dict(ckpt["agent"])
    gen = torch.Generator().manual_seed(cfg["eval_seed"])
    report = {"checkpoint": str(args.checkpoint), "budget": ckpt["budget"],
              "p(s0)": actor_episodes(env, agent, env.task.sample_initial_states(cfg["eval_episodes"], gen))}
    data = load_dataset(cfg["dataset"] or f"data/{task}-continuous", task, "continuous")
    gen = torch.Generator().manual_seed(args.seed)
    genuine = data["genuine"].nonzero().squeeze(-1)  # (a chain reaches the goal only through genuine links)
    sample = genuine[torch.randperm(len(genuine), generator=gen)[:20 * args.probe_states]]
    pushes = pushes_to_goal(env, data, rows=sample)
    print(f"{'start states':>24} {'n':>5} {'success':>8} {'pushes moving':>14} {'starting in':>12} {'Q data':>8} "
          f"{'Q actor':>8} {'actor rated higher':>19} {'same object':>12}")
    rows = [("p(s0)", report["p(s0)"], {})]
    for k in PUSH_COUNTS:
        picked = sample[pushes == k][:args.probe_states]
        if not len(picked):
            continue
        episodes = actor_episodes(make(len(picked)), agent, data["state"][picked])
        critic = critic_preference(agent, env.sim, data[picked])
        report[f"{k} pushes from the goal"] = episodes | critic
        rows.append((f"RTG, {k} pushes from goal", episodes, critic))
    for name, ep, critic in rows:
        print(f"{name:>24} {ep['episodes']:>5} {ep['success_rate']:>8.1%} {ep['pushes_moving_an_object']:>14.1%} "
              f"{ep['pushes_starting_in_a_body']:>12.1%} "
              + (f"{critic['q_data']:>8.4f} {critic['q_actor']:>8.4f} {critic['actor_rated_higher']:>19.1%} "
                 f"{critic['actor_pushes_the_datas_object']:>12.1%}"
                 if critic else ""))
    return report


@torch.no_grad()
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--probe-states", type=int, default=1000, help="(default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="(default: %(default)s)")
    args = parser.parse_args(argv)
    ckpt = torch.load(args.checkpoint, weights_only=False)
    cfg = ckpt["config"]
    task = cfg["task"]
    gamma = cfg["gamma"] if cfg["gamma"] not in (None, -1.0) else TABLE2_GAMMA[task]  # (-1.0: an older run's)
    out = args.checkpoint.parent / "diagnosis.json"
    if cfg["algo"] == "td3":
        out.write_text(json.dumps(diagnose_td3(args, ckpt, gamma), indent=2))
        print(f"wrote {out}")
        return
    extra = {"terminate_outside": cfg.get("terminate_outside", False)}
    env = rtg.make_env(task, num_envs=cfg["eval_episodes"], seed=cfg["eval_seed"], **extra)
    agent = make_dqn(env, gamma, num_cells=[int(h) for h in cfg["hidden"].split(",")],
                     value_transform=cfg.get("value_transform", "none"), layer_norm=cfg.get("layer_norm", False),
                     architecture=cfg.get("network", "mlp"),
                     precision=ckpt.get("precision", cfg.get("precision", "float32")))
    agent.load_state_dict(ckpt["agent"])
    gen = torch.Generator().manual_seed(cfg["eval_seed"])
    report = {"checkpoint": str(args.checkpoint), "budget": ckpt.get("budget", ckpt["interactions"]),
              "greedy": failures(env, agent, env.task.sample_initial_states(cfg["eval_episodes"], gen), gamma)}
    greedy = report["greedy"]
    print(f"greedy policy from {cfg['eval_episodes']} evaluation states: success {greedy['success_rate']:.0%}, "
          f"start value predicted {greedy['predicted_start_value']:.4f} / "
          f"realised {greedy['realised_start_return']:.4f}; "
          f"objects inside at failure (0..{env.task.num_objects}): {greedy['objects_inside_at_failure']}; "
          f"summed distance outside at failure {greedy['summed_distance_outside_at_failure']:.1f}")
    gen = torch.Generator().manual_seed(args.seed)
    probe = {"p(s0)": direction_probe(env.task, agent, env.task.sample_initial_states(args.probe_states, gen))}
    data = load_dataset(cfg["dataset"] or f"data/{task}", task)  # (None, or "" in an older run)
    rows = data[torch.randperm(data.batch_size[0], generator=gen)[:args.probe_states]]
    probe["rtg dataset"] = direction_probe(env.task, agent, rows["state"])
    report["direction_probe"] = probe
    print("best-Q push within 45 deg of home (chance 37.5 %): "
          + ", ".join(f"{k} {v:.1%}" for k, v in probe.items()))
    report["bellman"] = bellman_residual(agent, data, gamma)
    print(f"{'depth':>5} {'rows':>6} {'mean Q':>8} {'rms residual':>13} {'relative':>9}")
    for r in report["bellman"]:
        print(f"{r['depth']:>5} {r['transitions']:>6} {r['mean_q']:>8.4f} {r['rms_residual']:>13.4f} "
              f"{r['relative_rms_residual']:>9.1%}")
    out.write_text(json.dumps(report, indent=2))
    print(f"wrote {out}")
    if math.isnan(probe["p(s0)"]):
        raise SystemExit("no object outside its goal disc in the probe states")


if __name__ == "__main__":
    main()
