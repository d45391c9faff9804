"""A/B of two versions of the compiled push kernel (``rtg/sim/fast_push.py``) in one process.

Both files are loaded as separate modules and run on the same pushes, alternately, round by round,
so that load on the machine hits them alike; each push batch runs on one numba thread, timed in
its thread CPU time, and the minimum over rounds compared (the minimum is what load inflates least). Inputs: per task, 64 goal
states (clustered objects: the contact-rich pushes of a trained policy) and 64 states from p(s0),
random discrete actions. The outputs of the two versions are compared bit for bit, so a change
meant to be a pure speed-up shows as ``identical``.

Usage:
    python bench/kernel_ab.py                          # HEAD's kernel against the working tree's
    python bench/kernel_ab.py --base old.py --new rtg/sim/fast_push.py [--rounds 15]

Writes bench/results/kernel_ab.json next to this file.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numba
import numpy as np
import torch

import rtg
from rtg.envs import decode_discrete
from rtg.machine import machine_info
from rtg.sim.push import pusher_start

KERNEL = Path(__file__).resolve().parents[1] / "rtg" / "sim" / "fast_push.py"


def load_kernel(path: Path, name: str):
    """The kernel module at ``path``, compiled afresh (no numba cache: two versions share function names)."""
    source = path.read_text().replace("_JIT = dict(cache=True)", "_JIT = dict(cache=False)")
    source = source.replace("@nb.njit(parallel=True, cache=True)", "@nb.njit(parallel=True, cache=False)")
    copy = Path(tempfile.mkdtemp()) / f"{name}.py"
    copy.write_text(source)
    spec = importlib.util.spec_from_file_location(name, copy)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def push_inputs(env, kind: str, count: int, gen: torch.Generator) -> tuple:
    """``drive_pusher_compiled``'s arguments for ``count`` random pushes from goal or initial states."""
    sample = env.task.sample_goal_states if kind == "goal" else env.task.sample_initial_states
    states = sample(count, gen)
    body, angle = decode_discrete(torch.randint(env.num_actions, (count,), generator=gen), env.task.num_objects)
    direction = torch.stack([torch.cos(angle), torch.sin(angle)], -1)
    start = pusher_start(env.sim, states, body, direction)
    states[:, 0, :2], states[:, 0, 2:] = start, 0.0
    return states.numpy(), start.numpy(), (env.push_stride * direction).numpy(), 10


def measure(kernels: dict, sim, args: tuple, rounds: int) -> dict:
    outputs = {k: m.drive_pusher_compiled(sim, *args) for k, m in kernels.items()}  # (also the warm-up)
    identical = all(np.array_equal(a, b) for a, b in zip(*outputs.values()))
    times = {k: [] for k in kernels}
    for _ in range(rounds):
        for name, module in kernels.items():
            t0 = time.thread_time()
            module.drive_pusher_compiled(sim, *args)
            times[name].append(1e3 * (time.thread_time() - t0) / len(args[0]))
    best = {k: min(v) for k, v in times.items()}
    return {"base_ms_per_push": best["base"], "new_ms_per_push": best["new"],
            "base_median_ms": statistics.median(times["base"]), "new_median_ms": statistics.median(times["new"]),
            "new_over_base": best["new"] / best["base"], "identical": identical,
            "newton_iterations_per_push": float(outputs["base"][2].mean())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--base", type=Path, help="the kernel to compare against (default: HEAD's)")
    parser.add_argument("--new", type=Path, default=KERNEL, help="the kernel to measure (default: the working tree's)")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--pushes", type=int, default=64, help="pushes per batch")
    parser.add_argument("--tasks", nargs="+", default=list(rtg.TASKS), choices=rtg.TASKS)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "kernel_ab.json")
    args = parser.parse_args()
    if args.rounds < 1 or args.pushes < 1:
        parser.error(f"--rounds and --pushes must be >= 1, got {args.rounds} and {args.pushes}")
    base = args.base
    if base is None:
        base = Path(tempfile.mkdtemp()) / "head.py"
        base.write_text(subprocess.run(["git", "show", "HEAD:rtg/sim/fast_push.py"], capture_output=True, text=True,
                                       check=True, cwd=KERNEL.parent).stdout)
    numba.set_num_threads(1)  # (thread CPU time counts the calling thread only)
    kernels = {"base": load_kernel(base, "kernel_base"), "new": load_kernel(args.new, "kernel_new")}
    rows = []
    print(f"{'task':10s} {'states':6s} {'base ms':>8s} {'new ms':>8s} {'new/base':>9s} {'Newton its':>10s}  identical")
    for task in args.tasks:
        env = rtg.make_env(task, seed=0)
        gen = torch.Generator().manual_seed(0)
        for kind in ("goal", "initial"):
            row = {"task": task, "states": kind,
                   **measure(kernels, env.sim, push_inputs(env, kind, args.pushes, gen), args.rounds)}
            rows.append(row)
            print(f"{task:10s} {kind:6s} {row['base_ms_per_push']:8.3f} {row['new_ms_per_push']:8.3f} "
                  f"{row['new_over_base']:9.3f} {row['newton_iterations_per_push']:10.0f}  {row['identical']}")
    meta = {"command": "python bench/kernel_ab.py" + (f" --base {args.base}" if args.base else "")
            + f" --rounds {args.rounds} --pushes {args.pushes}", "base": str(args.base or "HEAD"),
            "new": str(args.new), "threads": {"torch": torch.get_num_threads()}, "machine": machine_info()}
    args.out.parent.mkdir(exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
