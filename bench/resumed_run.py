"""Late-training cost: where the time of a trained run's interactions goes, continued from its checkpoint.

``bench/train_loop.py`` times the first interactions of a run, from a random policy whose pushes
rarely touch much; a trained policy pushes through contact-rich scenes, and its replay holds the
whole run. Here a finished (or unfinished) run of ``recipes/train.py`` is copied, with its
checkpoint, to a scratch folder and trained ``--interactions`` further, and the time of each phase
of the loop (``recipes/train.py``'s ``PHASES``) over those interactions is read from its log,
per interaction and projected to a ``--budget`` run (the one evaluation and checkpoint at the end
counted once per ``eval_interval`` of the run). The threads are the process's (set
``OMP_NUM_THREADS`` and ``NUMBA_NUM_THREADS`` before starting it; both are recorded), so one
setting per call: compare settings in calls side by side on an otherwise idle machine.

Usage:
    OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 python bench/resumed_run.py results/best/sorting/rtg-ddqn/seed1
    python bench/resumed_run.py results/best/sorting/rtg-ddqn/seed1 --overlap

Writes bench/results/resumed_run.json next to this file (a row per run and thread setting).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numba
import torch

from rtg.machine import machine_info

import per_cpu  # bench/per_cpu.py, beside this file
from train_loop import recipe_module  # bench/train_loop.py, beside this file

ROOT = Path(__file__).resolve().parents[1]


def continue_run(run: Path, interactions: int, overlap: bool = False) -> dict:
    """Train a copy of ``run`` ``interactions`` beyond its checkpoint (``overlap``: with ``--overlap``); the
    seconds of each phase over them."""
    recipe = recipe_module()
    saved = json.loads((run / "run.json").read_text())
    ckpt = torch.load(run / "checkpoint.pt", mmap=True, weights_only=False)
    start = ckpt["budget"]
    scratch = Path(tempfile.mkdtemp(prefix="resumed_run_"))
    config = saved["config"] | {"out": str(scratch), "interactions": start + interactions, "wandb": False,
                                "stop_after": 0, "overlap": overlap}
    if config.get("dataset") and not Path(config["dataset"]).is_absolute():
        config["dataset"] = str(ROOT / config["dataset"])
    cfg = recipe.Config(**config)
    copy = scratch / cfg.task / run.parent.name / run.name
    copy.mkdir(parents=True)
    for name in ("checkpoint.pt", "metrics.jsonl", "metrics.csv"):
        shutil.copy2(run / name, copy / name)
    (copy / "run.json").write_text(json.dumps(saved | {"config": config}))
    t0 = time.perf_counter()
    recipe.train(cfg)
    wall = time.perf_counter() - t0
    last = json.loads((copy / "metrics.jsonl").read_text().splitlines()[-1])
    shutil.rmtree(scratch)
    seconds = {p: last[f"time_{p}_s"] - ckpt["timing"].get(p, 0.0) for p in recipe.PHASES}
    return {"run": str(run), "from_budget": start, "timed_interactions": last["budget"] - start,
            "grad_steps_timed": last["grad_steps"] - ckpt["grad_steps"], "wall_s": wall, "seconds": seconds,
            "eval_interval": cfg.eval_interval, "overlap": overlap}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="run folders holding run.json and checkpoint.pt")
    parser.add_argument("--interactions", type=int, default=10_000, help="interactions timed beyond each checkpoint")
    parser.add_argument("--budget", type=int, default=350_000, help="the run the costs are projected to")
    parser.add_argument("--overlap", action="store_true", help="continue with recipes/train.py --overlap")
    args = parser.parse_args()
    if args.interactions < 1 or args.budget < 1:
        parser.error("--interactions and --budget must be >= 1")
    missing = [str(r) for r in args.runs if not ((r / "run.json").exists() and (r / "checkpoint.pt").exists())]
    if missing:
        parser.error(f"no run.json and checkpoint.pt in {missing}")
    threads = {"torch_threads": torch.get_num_threads(), "numba_threads": numba.get_num_threads()}
    rows = [continue_run(run, args.interactions, args.overlap) | threads for run in args.runs]
    phases = list(rows[0]["seconds"])
    print(f"{'run':>44} {'thr':>3} {'overlap':>7} " + " ".join(f"{p:>8}" for p in phases)
          + f" {'ms/int':>7} {'min/run':>7}")
    once = ("eval", "checkpoint")  # (once per evaluation interval, not per interaction)
    for row in rows:
        per = {p: 1e3 * s / (row["eval_interval"] if p in once else row["timed_interactions"])
               for p, s in row["seconds"].items()}
        row["ms_per_interaction"] = per
        row["projected_min"] = sum(per.values()) * args.budget / 1e3 / 60
        print(f"{row['run'][-44:]:>44} {row['torch_threads']:>3} {str(row['overlap']):>7} "
              + " ".join(f"{per[p]:>8.3f}" for p in phases)
              + f" {sum(per.values()):>7.2f} {row['projected_min']:>7.1f}")
    print(f"(ms per interaction over {args.interactions:,} interactions beyond each checkpoint, evaluation and "
          f"checkpoint per interaction of their interval; minutes per {args.budget:,}-interaction run at that rate)")
    out = Path(__file__).parent / "results" / "resumed_run.json"
    machine = machine_info()
    saved = per_cpu.entries(out)
    this = [e for e in saved if per_cpu.same_cpu(e["machine"], machine)]
    others = [e for e in saved if not per_cpu.same_cpu(e["machine"], machine)]
    setting = lambda r: (r["run"], r["torch_threads"], r["numba_threads"], r.get("overlap", False))  # noqa: E731
    fresh = {setting(r) for r in rows}
    earlier = [r for e in this for r in e["rows"] if setting(r) not in fresh]  # (this CPU's other settings)
    per_cpu.save(out, {"command": "python bench/resumed_run.py " + " ".join(sys.argv[1:]), "machine": machine,
                       "budget": args.budget, "rows": earlier + rows}, others)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
