"""Where the time of whole training runs went: the phase split that ``recipes/train.py`` logs, per finished run.

``bench/train_loop.py`` times the first few thousand interactions, where the policy is still random;
a trained policy pushes clustered objects, whose pushes take about twice the Newton iterations
(``bench/kernel_ab.py``: 100 against 53 per push on Gathering), so the simulation's share of a whole
run is larger than there. This reads the last evaluation row of every run in ``--runs`` that reached
its budget (``metrics.jsonl``: cumulative seconds per phase) and its machine (``run.json``), and
prints each phase's share and the cost per interaction and per gradient step. The runs' own logs
say whether they had the machine to themselves; most here shared it with another run.

Usage:
    python bench/run_split.py [--runs results/best]

Writes bench/results/run_split.json next to this file.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

PHASES = ("policy", "env", "extend", "sample", "grad", "priority", "eval", "checkpoint")  # recipes/train.py's


def split(folder: Path) -> dict | None:
    """The phase split of the run in ``folder``, or None unless it reached its budget."""
    lines = [line for line in (folder / "metrics.jsonl").read_text().splitlines() if line.strip()]
    info = json.loads((folder / "run.json").read_text())
    if not lines or json.loads(lines[-1])["budget"] < info["config"]["interactions"]:
        return None
    last = json.loads(lines[-1])
    seconds = {p: last.get(f"time_{p}_s", 0.0) for p in PHASES}
    total = sum(seconds.values())
    return {"run": str(folder), "interactions": last["interactions"], "grad_steps": last["grad_steps"],
            "total_min": total / 60, **{f"{p}_share": seconds[p] / total for p in PHASES},
            "env_ms_per_interaction": 1e3 * seconds["env"] / max(last["interactions"], 1),
            "grad_ms_per_step": 1e3 * seconds["grad"] / max(last["grad_steps"], 1),
            "sample_and_priority_ms_per_step": 1e3 * (seconds["sample"] + seconds["priority"]) / max(last["grad_steps"], 1),
            "machine": info.get("machine", {})}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=Path, default=Path("results/best"), help="a folder of <task>/<method>/seed<k>/ runs")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "run_split.json")
    args = parser.parse_args()
    if not args.runs.is_dir():
        parser.error(f"--runs must be a folder of runs, got {args.runs}")
    rows = [r for f in sorted(args.runs.glob("*/*/seed*")) if (f / "run.json").exists() and (r := split(f))]
    print(f"{'run':45s} {'min':>6s} {'env':>5s} {'grad':>5s} {'sample+prio':>11s} {'eval':>5s} "
          f"{'env ms/int':>10s} {'grad ms/step':>12s}")
    for r in rows:
        name = str(Path(r["run"]).relative_to(args.runs))
        print(f"{name:45s} {r['total_min']:6.0f} {r['env_share']:5.0%} {r['grad_share']:5.0%} "
              f"{r['sample_share'] + r['priority_share']:11.0%} {r['eval_share']:5.0%} "
              f"{r['env_ms_per_interaction']:10.2f} {r['grad_ms_per_step']:12.1f}")
    machines = [r.pop("machine") for r in rows]
    meta = {"command": f"python bench/run_split.py --runs {args.runs}",
            "machine": machines[0] if machines and all(m == machines[0] for m in machines) else "several (see run.json)",
            "note": "the runs' own timings: most shared the 2 cores with another run (one thread each)"}
    args.out.parent.mkdir(exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
