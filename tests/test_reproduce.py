"""recipes/reproduce.py: runs what is missing, skips what is finished, reports conflicts and goes on."""

import csv
import json
import statistics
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
    # (BC and CQL train the paper's MLP under every preset: named by the learner they trained, not their folder)
    assert "| bc (paper) | " in summary and "| cql (paper) | " in summary and summary.count("% (1) |") == 2
    rows = list(csv.DictReader((tmp_path / "results" / "gathering" / "summary.csv").open()))
    assert sorted((r["learner"], r["method"], r["seed"]) for r in rows) == [("paper", "bc", "0"), ("paper", "cql", "0")]
    assert all((tmp_path / "results" / "figures" / f"{m}.png").exists()
               for m in ("success_rate", "episode_length", "return"))

    stamp = {name: (folder / "metrics.jsonl").stat().st_mtime_ns for name, folder in runs.items()}
    again = _reproduce(tmp_path, "--dry-run")
    assert again.stdout.count(": finished") == 2, again.stdout
    assert _reproduce(tmp_path, "--methods", "bc").returncode == 0
    assert stamp == {name: (folder / "metrics.jsonl").stat().st_mtime_ns for name, folder in runs.items()}
    assert "| cql (paper) | " in (tmp_path / "results" / "summary.md").read_text()  # all runs on disk, not the call's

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


def _reproduce_module():
    sys.path.insert(0, str(ROOT / "recipes"))
    import reproduce

    return reproduce


def test_the_studies_declare_their_simulator_dataset_and_folders():
    reproduce = _reproduce_module()
    box2d = reproduce.EXPERIMENTS["figure6"].runs(["artmanip"], [0])
    assert sorted(r.name for r in box2d) == ["rtg-ddqn", "rtg-ddqn-box2d", "vanilla-ddqn-box2d"]
    assert {r.config(Path("results")).simulator for r in box2d if r.name.endswith("box2d")} == {"box2d"}
    viscous = reproduce.EXPERIMENTS["figure6-viscous"].runs(["artmanip"], [0])
    assert sorted(r.name for r in viscous) == ["rtg-ddqn-box2d", "rtg-ddqn-box2d-viscous", "vanilla-ddqn-box2d",
                                               "vanilla-ddqn-box2d-viscous"]
    assert {r.dataset for r in viscous if r.method == "rtg"} == {"data/artmanip"}  # this simulator's RTG data
    td3 = reproduce.EXPERIMENTS["figure7"].runs(["artmanip"], [0])
    assert {r.dataset for r in td3} == {"data/artmanip-continuous"} and all(
        r.generation[-2:] == ["--action-mode", "continuous"] for r in td3)
    beams = {r.search: r for r in reproduce.EXPERIMENTS["figure9"].runs(["artmanip"], [0])}
    assert set(beams) == {(1, 16), (2, 16), (4, 16), (8, 4), (8, 8), None}  # None: the task's own, (8, 16)
    assert beams[None].dataset == "data/artmanip"
    run = beams[8, 4]
    assert (run.name, run.dataset, run.config(Path("results")).tag) == (
        "rtg-ddqn-b8-d4", "data/artmanip-b8-d4", "b8-d4")
    assert run.generation == reproduce.DATASETS["artmanip"] + ["--breadth", "8", "--depth", "4"]
    assert run.folder(Path("results")) == Path("results/best/artmanip/rtg-ddqn-b8-d4/seed0")
    assert reproduce.EXPERIMENTS["figure8"].tasks == ("artmanip",) and reproduce.EXPERIMENTS["main"].tasks == (
        "gathering", "sorting", "artmanip")
    ablation = {r.name: r for r in reproduce.EXPERIMENTS["offline-until"].runs(["sorting"], [1])}
    assert set(ablation) == {"rtg-ddqn-offline-until-100000", "rtg-ddqn", "rcg-ddqn"}  # beside the runs of main, baselines
    cut = ablation["rtg-ddqn-offline-until-100000"]
    assert (cut.dataset, cut.config(Path("results")).offline_until, ablation["rtg-ddqn"].config(Path("r")).offline_until) == (
        "data/sorting", 100_000, 0)
    assert cut.folder(Path("results")) == Path("results/best/sorting/rtg-ddqn-offline-until-100000/seed1")
    assert reproduce.EXPERIMENTS["offline-until"].study and not reproduce.EXPERIMENTS["baselines"].study


def test_a_study_gets_its_figure_and_summary_once_a_run_of_its_own_is_on_disk(tmp_path, monkeypatch):
    reproduce = _reproduce_module()
    out = tmp_path / "results"

    def fake_run(name: str, seed: int, success: list[float]) -> None:
        folder = out / "best" / "artmanip" / name / f"seed{seed}"
        folder.mkdir(parents=True)
        rows = [{"budget": 200_000 * (k + 1), "interactions": 200_000 * (k + 1), "grad_steps": 50_000 * (k + 1),
                 "success_rate": v, "episode_length": 20.0, "return": v} for k, v in enumerate(success)]
        (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))

    fake_run("rtg-ddqn", 0, [0.5, 0.9])
    reproduce.write_results(out, None)
    assert "figure6" not in (out / "summary.md").read_text()  # only the run it shares with main
    fake_run("rtg-ddqn-box2d", 0, [0.3, 0.6])
    fake_run("rtg-ddqn-box2d", 1, [0.2, 0.8])
    reproduce.write_results(out, None)
    summary = (out / "summary.md").read_text()
    assert "| rtg-ddqn-box2d (best) | 70.0 ± 10.0 % (2) |" in summary and "figures/figure6.png" in summary
    assert "figure7" not in summary and (out / "figures" / "figure6.png").exists()
    assert "figure6-viscous" not in summary  # its Coulomb-twin runs are Figure 6's
    fake_run("rtg-ddqn-box2d-viscous", 0, [0.4, 0.7])
    reproduce.write_results(out, None)
    assert "| rtg-ddqn-box2d-viscous (best) | 70.0 ± 0.0 % (1) |" in (out / "summary.md").read_text()
    drawn = {}
    monkeypatch.setattr(reproduce, "draw", lambda panels, metric, path: drawn.setdefault(path.name, panels))
    reproduce.write_results(out, None)
    assert set(drawn["success_rate.png"]["artmanip"]) == {"rtg-ddqn (best)"}  # the study's runs: in its own
    assert set(drawn["figure6.png"]["artmanip"]) == {"rtg-ddqn (best)", "rtg-ddqn-box2d (best)"}
    rows = list(csv.DictReader((out / "artmanip" / "figure6.csv").open()))
    assert sorted((r["method"], r["seed"]) for r in rows) == [("rtg-ddqn", "0"), ("rtg-ddqn-box2d", "0"),
                                                              ("rtg-ddqn-box2d", "1")]

    monkeypatch.chdir(tmp_path)  # the beam ablation's table reads each dataset's metadata
    generate_dataset(Path("data/gathering-b1-d1"), "gathering", transitions=30, breadth=1, depth=1, pairs=1,
                     progress=False)
    table = reproduce.dataset_costs([reproduce.Run("best", "gathering", "ddqn", "rtg", 0, search=(1, 1)),
                                     reproduce.Run("best", "gathering", "ddqn", "rtg", 0, search=(2, 4))])
    assert "| data/gathering-b1-d1 | 1 | 1 | 48 |" in table and "| data/gathering-b2-d4 | | | not generated |" in table
    assert " min | 1 | 48 | " in table  # one node expanded, its 48 pushes reversed



def test_the_beam_ablation_is_drawn_at_the_budget_per_breadth_and_depth(tmp_path, monkeypatch):
    reproduce = _reproduce_module()
    monkeypatch.chdir(tmp_path)  # (its datasets, none generated here, are read relative to the checkout)
    out = tmp_path / "results"
    for name, seed, final in (("rtg-ddqn", 0, 0.9), ("rtg-ddqn", 1, 0.7), ("rtg-ddqn-b1-d16", 0, 0.4),
                              ("rtg-ddqn-b8-d4", 0, 0.6)):
        folder = out / "best" / "artmanip" / name / f"seed{seed}"
        folder.mkdir(parents=True)
        rows = [{"budget": b, "interactions": b, "grad_steps": b // 4, "success_rate": v, "episode_length": 20.0,
                 "return": v} for b, v in ((200_000, 0.1), (400_000, final))]
        (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    short = out / "best" / "artmanip" / "rtg-ddqn-b2-d16" / "seed0"  # (short of the budget: not a point yet)
    short.mkdir(parents=True)
    (short / "metrics.jsonl").write_text(json.dumps({"budget": 200_000, "interactions": 200_000, "grad_steps": 1,
                                                     "success_rate": 1.0, "episode_length": 9.0, "return": 1.0}) + "\n")
    runs = reproduce.EXPERIMENTS["figure9"].runs(["artmanip"], [0, 1])
    points = reproduce.beam_points(out, runs, {"artmanip": 400_000})["artmanip"]
    assert reproduce.TASK_BEAM == (8, 16) and set(points) == set(reproduce.BEAMS)
    assert points[8, 16]["success"] == [0.9, 0.7] and points[1, 16]["success"] == [0.4]
    assert points[2, 16]["success"] == [] and points[8, 4]["minutes"] is None  # not generated here
    reproduce.write_results(out, None)
    summary = (out / "summary.md").read_text()
    assert "figures/figure9-budget.png" in summary and (out / "figures" / "figure9-budget.png").stat().st_size > 0
    assert "| data/artmanip-b1-d16 | | | not generated |" in summary



def test_a_run_resumed_on_another_cpu_names_both_in_its_summary_row(tmp_path):
    _reproduce_module()
    import plot

    def cpu(family: int) -> dict:
        return {"cpu": "AMD EPYC", "cpu_id": f"family {family} model 1", "cpu_flags": ["avx2"]}

    sessions = [{"from_budget": 0, "machine": cpu(23)}, {"from_budget": 100_000, "machine": cpu(23)},
                {"from_budget": 250_016, "machine": cpu(25)}]
    (tmp_path / "run.json").write_text(json.dumps({"machine": cpu(23), "precision": "float32", "sessions": sessions}))
    assert plot.machine(tmp_path) == ("AMD EPYC family 23 model 1 (no avx512 / amx) then "
                                      "AMD EPYC family 25 model 1 (no avx512 / amx) from 250016", "float32")
    (tmp_path / "run.json").write_text(json.dumps({"machine": cpu(23), "precision": "float32"}))  # (before sessions)
    assert plot.machine(tmp_path)[0] == "AMD EPYC family 23 model 1 (no avx512 / amx)"
    (tmp_path / "run.json").write_text(json.dumps({"machine": cpu(23), "precision": "float32",
                                                   "sessions": sessions[2:]}))  # (begun before, resumed since)
    assert plot.machine(tmp_path)[0].endswith("then AMD EPYC family 25 model 1 (no avx512 / amx) from 250016")


def test_an_unfinished_run_resumes_from_its_checkpoint_and_starts_again_without_one(tmp_path):
    reproduce = _reproduce_module()
    run = reproduce.Run("best", "sorting", "ddqn", "vanilla", 0)
    folder = run.folder(tmp_path)
    folder.mkdir(parents=True)
    (folder / "run.json").write_text(json.dumps({"config": reproduce.dataclasses.asdict(run.config(tmp_path))}))
    (folder / "metrics.jsonl").write_text(json.dumps({"budget": 75_008, "interactions": 75_008}) + "\n")
    assert reproduce.status(run, tmp_path) == ("todo", 0)  # a fresh clone: the logs without their checkpoint
    (folder / "checkpoint.pt").write_bytes(b"")
    assert reproduce.status(run, tmp_path) == ("unfinished", 75_008)


def test_a_run_without_runs_of_its_own_is_costed_from_the_nearest_kind_on_disk(tmp_path):
    reproduce = _reproduce_module()

    def fake_run(name: str, seconds_per_interaction: float, task: str = "artmanip") -> None:
        folder = tmp_path / "best" / task / name / "seed0"
        folder.mkdir(parents=True)
        row = {"budget": 1000, "interactions": 1000, "time_env_s": 1000 * seconds_per_interaction}
        (folder / "metrics.jsonl").write_text(json.dumps(row) + "\n")

    fake_run("rtg-ddqn", 0.010)
    fake_run("rtg-ddqn-box2d", 0.005)
    fake_run("vanilla-ddqn-box2d", 0.004)
    fake_run("rtg-td3", 0.018)
    cost = lambda method, algo, simulator="native": reproduce.seconds_per_interaction(  # noqa: E731
        reproduce.Run("best", "artmanip", algo, method, 0, simulator=simulator), tmp_path)
    assert cost("rtg", "ddqn", "box2d") == 0.005  # its own folder
    assert cost("rtg", "ddqn", "box2d-viscous") == 0.005  # the longest shared prefix: rtg-ddqn-box2d*
    assert cost("vanilla", "ddqn") == 0.004  # its method and algorithm in another simulator
    assert cost("vanilla", "td3") == 0.018  # its algorithm
    assert cost("bc", "ddqn") == statistics.median([0.010, 0.004, 0.005, 0.018])  # the task
    assert reproduce.seconds_per_interaction(reproduce.Run("best", "sorting", "dqn", "rtg", 0),
                                             tmp_path) == statistics.median([0.010, 0.004, 0.005, 0.018])
