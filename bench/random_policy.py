"""Sparsity calibration: how often a uniform random policy succeeds in a 60-step episode.

For each task, ``--episodes`` envs (one batch) take uniformly random discrete actions for one
horizon; an episode succeeds if the true reward fires at any step (it then terminates). The
implicit-HER reward is counted on the same rollouts for comparison. Also reported: env-step
throughput at this batch size, and whether any state was non-finite or overlapping.

Usage:
    python bench/random_policy.py [--episodes 1000] [--tasks gathering sorting artmanip] [--seed 0]

Writes bench/results/random_policy.json next to this file, replacing only the rows of the tasks run.
"""

from __future__ import annotations

import argparse
import math
import time

import torch

import rtg
from task_results import write_task_rows


def rollout(task: str, episodes: int, seed: int) -> dict:
    env = rtg.make_env(task, num_envs=episodes, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    td = env.reset()
    alive = torch.ones(episodes, dtype=torch.bool)
    success = torch.zeros(episodes, dtype=torch.bool)
    iher = torch.zeros(episodes, dtype=torch.bool)
    bad = 0
    t0 = time.perf_counter()
    for _ in range(env.horizon):
        td["action"] = torch.randint(env.num_actions, (episodes,), generator=gen)
        nxt = env.step(td)["next"]
        state = nxt["state"]
        bad += int((~torch.isfinite(state).all(-1).all(-1) | env.task.overlaps(state)).sum())
        success |= alive & nxt["terminated"][:, 0]
        iher |= alive & env.task.reward_iher(state)
        alive &= ~nxt["done"][:, 0]
        td = nxt
    wall = time.perf_counter() - t0
    rate = success.double().mean().item()
    # 95% upper bound on the success probability (Clopper-Pearson; with 0 successes, 1 - 0.05^(1/n))
    k = int(success.sum())
    upper = 1 - 0.05 ** (1 / episodes) if k == 0 else min(1.0, rate + 1.96 * math.sqrt(rate * (1 - rate) / episodes))
    return {"task": task, "episodes": episodes, "successes": k, "success_rate": rate, "success_rate_95_upper": upper,
            "iher_success_rate": iher.double().mean().item(), "bad_states": bad, "wall_s": wall,
            "ms_per_env_step": 1e3 * wall / (episodes * env.horizon)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--tasks", nargs="+", default=list(rtg.TASKS), choices=rtg.TASKS)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    rows = []
    print(f"{'task':>10} {'episodes':>8} {'success':>8} {'95% ub':>7} {'I-HER':>7} {'bad':>4} {'ms/step':>8}")
    for task in args.tasks:
        r = rollout(task, args.episodes, args.seed)
        rows.append(r)
        print(f"{task:>10} {r['episodes']:>8} {r['success_rate']:>8.2%} {r['success_rate_95_upper']:>7.2%} "
              f"{r['iher_success_rate']:>7.2%} {r['bad_states']:>4} {r['ms_per_env_step']:>8.2f}", flush=True)
    command = f"python bench/random_policy.py --episodes {args.episodes} --seed {args.seed} --tasks <task>"
    write_task_rows("random_policy", rows, command, torch_threads=torch.get_num_threads())


if __name__ == "__main__":
    main()
