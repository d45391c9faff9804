"""TorchRL-layer overhead: ``env.step`` versus the bare push it wraps, on the same states and actions.

For each task, ``--envs`` scenes drawn from p(s0) and uniformly random discrete actions; "bare"
is :func:`rtg.sim.push` alone, "env" is ``PushEnv.step`` (TensorDict in and out, reward,
observation, flags). Both are timed alternately, ``--repeats`` times each, and the medians
compared as a ratio (target: env within 1.2× of bare).

Usage:
    python bench/env_step.py [--envs 8 32 64] [--repeats 15] [--tasks gathering sorting artmanip]

Writes bench/results/env_step.json next to this file.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

import rtg
from rtg.envs import decode_discrete
from rtg.machine import machine_info
from rtg.sim import push


def measure(task: str, envs: int, repeats: int) -> dict:
    env = rtg.make_env(task, num_envs=envs, seed=0)
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    actions = [torch.randint(env.num_actions, (envs,), generator=gen) for _ in range(repeats + 1)]

    def bare(a):
        return push(env.sim, td["state"], *decode_discrete(a, env.task.num_objects), stride=env.push_stride)

    def step(a):
        t = td.clone()
        t["action"] = a
        return env.step(t)

    bare(actions[0]), step(actions[0])  # warm-up (numba cache load)
    times = {"bare": [], "env": []}
    for a in actions[1:]:
        for name, fn in (("bare", bare), ("env", step)):
            t0 = time.perf_counter()
            fn(a)
            times[name].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    return {"task": task, "envs": envs, "bare_ms_per_env_step": 1e3 * med["bare"] / envs,
            "env_ms_per_env_step": 1e3 * med["env"] / envs, "ratio": med["env"] / med["bare"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", type=int, nargs="+", default=[64], help="batch sizes (one row each)")
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--tasks", nargs="+", default=list(rtg.TASKS), choices=rtg.TASKS)
    args = parser.parse_args()
    rows = []
    print(f"{'task':>10} {'envs':>5} {'bare ms':>8} {'env ms':>8} {'ratio':>6}")
    for task, envs in ((t, n) for t in args.tasks for n in args.envs):
        r = measure(task, envs, args.repeats)
        rows.append(r)
        print(f"{task:>10} {r['envs']:>5} {r['bare_ms_per_env_step']:>8.3f} {r['env_ms_per_env_step']:>8.3f} "
              f"{r['ratio']:>6.2f}", flush=True)
    out = Path(__file__).parent / "results" / "env_step.json"
    out.parent.mkdir(exist_ok=True)
    command = f"python bench/env_step.py --envs {' '.join(map(str, args.envs))} --repeats {args.repeats}"
    out.write_text(json.dumps({"command": command,
                               "machine": machine_info(), "results": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
