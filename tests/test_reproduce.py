"""recipes/reproduce.py: runs what is missing, skips what is finished, reports conflicts and goes on."""

import csv
import json
import subprocess
import sys
from pathlib import Path

from rtg.search import generate_dataset

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ["--experiment", "table1", "--tasks", "gathering", "--seeds", "0", "--interactions", "1200", "--jobs", "2"]


def _reproduce(cwd: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "recipes" / "reproduce.py"), *SMOKE, *extra], cwd=cwd,
                          capture_output=True, text=True, timeout=900)


def test_reproduce_runs_once_skips_finished_runs_and_reports_conflicts(tmp_path):
    generate_dataset(tmp_path / "data" / "gathering", "gathering", transitions=60, breadth=1, depth=1, pairs=1,
                     progress=False)
    first = _reproduce(tmp_path)
    assert first.returncode == 0, first.stdout + first.stderr
    runs = {name: tmp_path / "results" / "best" / "gathering" / name / "seed0" for name in ("bc", "cql")}
    for folder in runs.values():
        rows = (folder / "metrics.jsonl").read_text().splitlines()
        assert json.loads(rows[-1])["budget"] >= 1200  # (the budget advances by num_envs)
    summary = (tmp_path / "results" / "summary.md").read_text()
    assert "| bc (best) | " in summary and "| cql (best) | " in summary and summary.count("% (1) |") == 2
    rows = list(csv.DictReader((tmp_path / "results" / "gathering" / "summary.csv").open()))
    assert sorted((r["learner"], r["method"], r["seed"]) for r in rows) == [("best", "bc", "0"), ("best", "cql", "0")]
    assert all((tmp_path / "results" / "figures" / f"{m}.png").exists()
               for m in ("success_rate", "episode_length", "return"))

    stamp = {name: (folder / "metrics.jsonl").stat().st_mtime_ns for name, folder in runs.items()}
    again = _reproduce(tmp_path, "--dry-run")
    assert again.stdout.count(": finished") == 2, again.stdout
    assert _reproduce(tmp_path, "--methods", "bc").returncode == 0
    assert stamp == {name: (folder / "metrics.jsonl").stat().st_mtime_ns for name, folder in runs.items()}
    assert "| cql (best) | " in (tmp_path / "results" / "summary.md").read_text()  # all runs on disk, not the call's

    saved = json.loads((runs["bc"] / "run.json").read_text())
    saved["config"]["lr"] = 1e-3  # now the folder holds a run with other options
    (runs["bc"] / "run.json").write_text(json.dumps(saved))
    conflict = _reproduce(tmp_path)
    assert conflict.returncode == 1
    assert "--lr 0.001" in conflict.stdout and "1 run(s) failed" in conflict.stdout


def test_curves_average_the_seeds_that_reached_each_budget():
    sys.path.insert(0, str(ROOT / "recipes"))
    from plot import curve

    rows = lambda *values: [{"budget": 100 * (i + 1), "success_rate": v} for i, v in enumerate(values)]  # noqa: E731
    x, mean, std, counted = curve({0: rows(0.2, 0.4, 0.8), 1: rows(0.4, 0.6)}, "success_rate")
    assert x.tolist() == [100, 200, 300] and counted.tolist() == [2, 2, 1]
    assert mean.round(6).tolist() == [0.3, 0.5, 0.8] and std.round(6).tolist() == [0.1, 0.1, 0.0]
