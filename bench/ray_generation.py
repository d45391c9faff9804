"""Ray's overhead on dataset generation: rounds per minute with ``--workers N`` against a local Ray of N CPUs.

Both backends search the same rounds (the datasets are equal, which this script checks), each
into a fresh folder, alternately, ``--repeats`` times; on Ray a round's cost includes shipping its
shard back to the driver. The local process pool is started by every generation; the local Ray
instance once, before the timed runs (its start-up is reported apart), and its worker processes
start in the first timed Ray run and are reused after it.

Usage:
    python bench/ray_generation.py [--workers 2] [--transitions 200] [--repeats 2] [--task gathering]

Writes bench/results/ray_generation.json next to this file.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import ray

import rtg
from rtg.distributed import connect
from rtg.machine import machine_info
from rtg.search import generate_dataset, load_dataset

SEARCH = dict(breadth=2, depth=2, pairs=1, seed=0, progress=False)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--transitions", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--task", choices=rtg.TASKS, default="gathering")
    args = parser.parse_args()
    t0 = time.perf_counter()
    connect(num_cpus=args.workers)
    startup = time.perf_counter() - t0
    seconds: dict[str, list[float]] = {"processes": [], "ray": []}
    rounds = 0
    with tempfile.TemporaryDirectory() as tmp:
        for repeat in range(args.repeats):
            order = ("processes", "ray") if repeat % 2 == 0 else ("ray", "processes")
            for backend in order:
                t0 = time.perf_counter()
                meta = generate_dataset(Path(tmp) / f"{backend}{repeat}", args.task, args.transitions,
                                        workers=args.workers, backend=backend, **SEARCH)
                seconds[backend].append(time.perf_counter() - t0)
                rounds = len(meta["rounds"])
            same = (load_dataset(Path(tmp) / f"processes{repeat}") == load_dataset(Path(tmp) / f"ray{repeat}")).all()
            if not same:
                raise SystemExit("the two backends generated different datasets")
    ray.shutdown()
    rows = [{"backend": b, "median_s": statistics.median(s), "seconds": s,
             "rounds_per_min": 60 * rounds / statistics.median(s)} for b, s in seconds.items()]
    ratio = rows[1]["median_s"] / rows[0]["median_s"]
    print(f"{args.task}: {rounds} rounds of {SEARCH['pairs']} pair(s), {args.workers} at once; Ray start-up {startup:.1f} s")
    print(f"{'backend':>10} {'median s':>9} {'rounds/min':>11}")
    for r in rows:
        print(f"{r['backend']:>10} {r['median_s']:>9.1f} {r['rounds_per_min']:>11.1f}")
    print(f"ray / processes wall time: {ratio:.2f}")
    out = Path(__file__).parent / "results" / "ray_generation.json"
    command = (f"python bench/ray_generation.py --workers {args.workers} --transitions {args.transitions} "
               f"--repeats {args.repeats} --task {args.task}")
    out.write_text(json.dumps({"command": command, "machine": machine_info(), "search": SEARCH, "rounds": rounds,
                               "ray_startup_s": startup, "ray_over_processes": ratio, "results": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
