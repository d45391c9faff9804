"""The α rule (where a push starts) in torch and in numba, at the batch sizes the TD3 object actor needs.

The object actor places a push of every object of every state it sees: ``B · N`` starts per call
(512 · 6 for a gradient step on ArtManip). Both implementations run on the same random states and
directions, interleaved round by round on one thread; the table gives the median time per call and
the largest difference between their starts.

Usage:
    OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 python bench/pusher_start.py [--rounds 9] [--tasks artmanip gathering]

Writes bench/results/pusher_start.json next to this file.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

import rtg
from rtg.machine import machine_info
from rtg.sim import pusher_start
from rtg.sim.push import pusher_start_compiled


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=9)
    parser.add_argument("--tasks", nargs="+", default=["artmanip", "gathering"], choices=rtg.TASKS)
    parser.add_argument("--rows", nargs="+", type=int, default=[48, 512, 3072])
    args = parser.parse_args()
    rows_out = []
    print(f"{'task':>10} {'starts':>7} {'torch ms':>9} {'numba ms':>9} {'speed-up':>9} {'max |Δ|':>9}")
    for task in args.tasks:
        env = rtg.make_env(task)
        gen = torch.Generator().manual_seed(0)
        for rows in args.rows:
            state = env.task.sample_initial_states(rows, gen)
            body = torch.randint(1, env.sim.num_bodies, (rows,), generator=gen)
            angle = torch.rand(rows, generator=gen, dtype=torch.float64) * 2 * torch.pi
            direction = torch.stack([angle.cos(), angle.sin()], -1)
            pusher_start_compiled(env.sim, state, body, direction)  # (compiles once)
            times = {"torch": [], "numba": []}
            for _ in range(args.rounds):
                for name, place in (("torch", pusher_start), ("numba", pusher_start_compiled)):
                    tic = time.perf_counter()
                    place(env.sim, state, body, direction)
                    times[name].append(time.perf_counter() - tic)
            gap = float((pusher_start(env.sim, state, body, direction)
                         - pusher_start_compiled(env.sim, state, body, direction)).abs().max())
            med = {k: 1000 * statistics.median(v) for k, v in times.items()}
            rows_out.append({"task": task, "starts": rows, "torch_ms": med["torch"], "numba_ms": med["numba"],
                             "max_abs_difference": gap})
            print(f"{task:>10} {rows:>7} {med['torch']:>9.2f} {med['numba']:>9.2f} "
                  f"{med['torch'] / med['numba']:>8.1f}x {gap:>9.1e}")
    out = Path(__file__).parent / "results" / "pusher_start.json"
    out.write_text(json.dumps({"machine": machine_info(), "threads": torch.get_num_threads(), "rounds": args.rounds,
                               "rows": rows_out}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
