"""Task calibration from above: a scripted "push it home" policy, against the random policy's floor.

For the tasks whose goal is one disc per object label (Gathering, Sorting), the scripted policy
pushes the object farthest outside its goal disc along the discrete direction nearest to the
disc's centre. ``--episodes`` envs (one batch) start from p(s0) and run one horizon; reported are
the success rate, the episode length of the successes (median, mean, q90) and γ^length, the
discounted return a greedy Q-learner has to resolve at the start states (γ of the paper's Table 2).
ArtManip (a hinged chain into an S pose) has no such policy and is skipped.

Usage:
    python bench/scripted_policy.py [--episodes 1000] [--tasks gathering sorting] [--seed 0]

Writes bench/results/scripted_policy.json next to this file, replacing only the rows of the tasks run.
"""

from __future__ import annotations

import argparse
import math
import time

import torch

import rtg
from rtg.algos import TABLE2_GAMMA, push_home
from task_results import write_task_rows

TASKS = ("gathering", "sorting")


def rollout(task: str, episodes: int, seed: int) -> dict:
    env = rtg.make_env(task, num_envs=episodes, seed=seed)
    td = env.reset()
    alive = torch.ones(episodes, dtype=torch.bool)
    success = torch.zeros(episodes, dtype=torch.bool)
    length = torch.zeros(episodes)
    t0 = time.perf_counter()
    for _ in range(env.horizon):
        td["action"] = push_home(env.task, td["state"])
        nxt = env.step(td)["next"]
        length += alive
        success |= alive & nxt["terminated"][:, 0]
        alive &= ~nxt["done"][:, 0]
        td = nxt
        if not alive.any():
            break
    wall = time.perf_counter() - t0
    done = length[success]
    q = done.quantile(torch.tensor([0.5, 0.9])).tolist() if done.numel() else [math.nan, math.nan]
    gamma = TABLE2_GAMMA[task]
    return {"task": task, "episodes": episodes, "success_rate": success.double().mean().item(),
            "length_median": q[0], "length_mean": done.mean().item(), "length_q90": q[1], "gamma": gamma,
            "discounted_return_at_median_length": gamma ** q[0], "wall_s": wall}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    rows = []
    print(f"{'task':>10} {'episodes':>8} {'success':>8} {'median len':>10} {'mean len':>9} {'q90 len':>8} "
          f"{'γ^median':>9}")
    for task in args.tasks:
        r = rollout(task, args.episodes, args.seed)
        rows.append(r)
        print(f"{task:>10} {r['episodes']:>8} {r['success_rate']:>8.1%} {r['length_median']:>10.0f} "
              f"{r['length_mean']:>9.1f} {r['length_q90']:>8.0f} {r['discounted_return_at_median_length']:>9.3f}",
              flush=True)
    command = f"python bench/scripted_policy.py --episodes {args.episodes} --seed {args.seed} --tasks <task>"
    write_task_rows("scripted_policy", rows, command)


if __name__ == "__main__":
    main()
