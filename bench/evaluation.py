"""Evaluation cost: pushing only the episodes still running against pushing every env to the horizon.

``rtg.algos.evaluate`` steps the finished episodes no more (TorchRL's partial step). With a policy
that mostly succeeds early, as a trained one does, most of an evaluation's pushes were spent on
episodes already over while the last one ran to the horizon. Here the scripted push-home policy
(:func:`rtg.algos.push_home`) plays that part on ``--episodes`` states from p(s0); both ways are
timed alternately, ``--repeats`` times, and must give the same scores.

Usage:
    python bench/evaluation.py [--episodes 100] [--repeats 2] [--tasks gathering sorting]

Writes bench/results/evaluation.json next to this file.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import rtg
from rtg.algos import evaluate, push_home

from task_results import write_task_rows  # bench/task_results.py, beside this file

TASKS = ("gathering", "sorting")  # push_home is a policy for the disc goals


def measure(task: str, episodes: int, repeats: int) -> dict:
    env = rtg.make_env(task, num_envs=episodes, seed=0)
    states = env.task.sample_initial_states(episodes, torch.Generator().manual_seed(0))
    pushes = []
    dynamics = env.dynamics.discrete
    env.dynamics.discrete = lambda state, *a: pushes.append(state.shape[0]) or dynamics(state, *a)  # count them
    policy = lambda td: td.set("action", push_home(env.task, td["state"]))  # noqa: E731
    times, scores, counted = {True: [], False: []}, {}, {}
    for _ in range(repeats):
        for skip in (True, False):
            pushes.clear()
            t0 = time.perf_counter()
            scores[skip] = evaluate(env, policy, states, skip_finished=skip)
            times[skip].append(time.perf_counter() - t0)
            counted[skip] = sum(pushes)
    if scores[True] != scores[False]:
        raise RuntimeError(f"{task}: the scores differ: {scores[True]} skipping finished episodes, {scores[False]} not")
    running, every = statistics.median(times[True]), statistics.median(times[False])
    return {"task": task, "episodes": episodes, **scores[True], "pushes_running_only": counted[True],
            "pushes_every_env": counted[False], "seconds_running_only": running, "seconds_every_env": every,
            "speedup": every / running}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    args = parser.parse_args()
    if args.episodes < 1 or args.repeats < 1:
        parser.error(f"--episodes and --repeats must be >= 1, got {args.episodes} and {args.repeats}")
    rows = []
    print(f"{'task':>10} {'success':>8} {'length':>7} {'pushes':>15} {'seconds':>13} {'speedup':>8}")
    for task in args.tasks:
        r = measure(task, args.episodes, args.repeats)
        rows.append(r)
        print(f"{task:>10} {r['success_rate']:>8.0%} {r['episode_length']:>7.1f} "
              f"{r['pushes_running_only']:>6} / {r['pushes_every_env']:>6} "
              f"{r['seconds_running_only']:>5.1f} / {r['seconds_every_env']:>5.1f} {r['speedup']:>7.2f}x", flush=True)
    command = f"python bench/evaluation.py --episodes {args.episodes} --repeats {args.repeats} --tasks <task>"
    write_task_rows("evaluation", rows, command)


if __name__ == "__main__":
    main()
