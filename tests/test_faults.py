"""Faults: the recipes killed (SIGKILL) at several moments resume to the uninterrupted result, and
damaged or foreign files are refused, naming the file, before anything is overwritten."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from rtg.files import exclusive_lock
from rtg.search import generate_dataset, load_dataset
from rtg.search.dataset import finished_shards
from tests.algos.test_train import _recipe

ROOT = Path(__file__).resolve().parents[1]
# one thread for torch and numba: a generation then searches in its own process, as its worker would
ONE_THREAD = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
GENERATION = dict(task="gathering", transitions=250, breadth=1, depth=2, pairs=1, seed=5)


def _command(script: str, **options) -> list[str]:
    args = [sys.executable, str(ROOT / "recipes" / script)]
    for key, value in options.items():
        args += [f"--{key.replace('_', '-')}"] + ([] if value is True else [str(value)])
    return args


def _kill_when(command: list[str], ready, timeout: float = 240.0, env: dict | None = None) -> bool:
    """Start ``command``, SIGKILL it as soon as ``ready()`` holds; True if it was killed, False if it ended first."""
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    start = time.monotonic()
    while process.poll() is None and time.monotonic() - start < timeout:
        if ready():
            process.send_signal(signal.SIGKILL)
            process.wait()
            return True
        time.sleep(0.002)
    if process.poll() is None:
        process.kill()
        pytest.fail(f"{command} neither ended nor reached its kill point in {timeout} s")
    assert process.returncode == 0, process.stderr.read().decode()
    return False


def _rows(run: Path) -> list[dict]:
    return [{k: v for k, v in json.loads(line).items() if not k.startswith("time_")}
            for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_generate_killed_mid_write_and_mid_round_resumes_to_the_uninterrupted_dataset(tmp_path):
    reference = generate_dataset(tmp_path / "reference", progress=False, **GENERATION)
    assert len(reference["rounds"]) >= 3
    out = tmp_path / "killed"
    command = _command("generate.py", out=out, **GENERATION)
    shards = out / "shards"
    writing = lambda: shards.is_dir() and any(p.name.endswith(".tmp") for p in shards.iterdir())  # noqa: E731
    killed = [_kill_when(command, writing, env=ONE_THREAD),  # a shard half written
              _kill_when(command, lambda: len(finished_shards(out)) >= 2, env=ONE_THREAD)]  # a round later
    assert killed[1]  # the second kill point always comes before the end
    if not json.loads((out / "metadata.json").read_text())["complete"]:
        with pytest.raises(ValueError, match="unfinished"):  # a partial dataset is never used unknowingly
            load_dataset(out)
    subprocess.run(command, cwd=ROOT, check=True, capture_output=True, env=ONE_THREAD)
    resumed = json.loads((out / "metadata.json").read_text())
    assert [r["round"] for r in resumed["rounds"]] == [r["round"] for r in reference["rounds"]]
    assert resumed["transitions"] == reference["transitions"] and resumed["complete"]
    assert (load_dataset(out) == load_dataset(tmp_path / "reference")).all()  # no row missing, none twice


def test_train_killed_mid_checkpoint_between_evaluations_and_after_an_evaluation_resumes_to_the_same_metrics(tmp_path):
    data = tmp_path / "data"
    generate_dataset(data, "gathering", transitions=50, breadth=1, depth=1, pairs=1, progress=False)
    options = dict(task="gathering", method="rtg", interactions=800, eval_interval=200, learning_starts=200,
                   num_envs=8, eval_episodes=8, hidden="32", batch_size=32, buffer_size=2000, dataset=data)
    recipe = _recipe()
    reference = recipe.train(recipe.Config(**{**options, "dataset": str(data)}, out=str(tmp_path / "reference")))
    run = tmp_path / "killed" / "gathering" / "rtg-ddqn" / "seed0"
    command = _command("train.py", out=tmp_path / "killed", **options)
    metrics = run / "metrics.jsonl"
    evaluations = lambda: len(metrics.read_text().splitlines()) if metrics.exists() else 0  # noqa: E731
    seen: list[float] = []

    def later_between_evaluations() -> bool:  # 0.3 s after the third evaluation: mid-training
        if evaluations() >= 3 and not seen:
            seen.append(time.monotonic())
        return bool(seen) and time.monotonic() - seen[0] > 0.3

    killed = [_kill_when(command, lambda: (run / "checkpoint.tmp").exists()),  # mid checkpoint write
              _kill_when(command, lambda: evaluations() >= 2),  # an evaluation written, its checkpoint not yet
              _kill_when(command, later_between_evaluations)]
    assert killed[1:] == [True, True]
    subprocess.run(command, cwd=ROOT, check=True, capture_output=True)
    assert _rows(run) == _rows(reference) and [r["budget"] for r in _rows(run)] == [200, 400, 600, 800]


def test_a_folder_of_another_run_is_refused_naming_the_option_and_nothing_in_it_changes(tmp_path):
    recipe = _recipe()
    cfg = recipe.Config(method="vanilla", interactions=400, eval_interval=400, learning_starts=200, eval_episodes=4,
                        hidden="16", batch_size=16, buffer_size=500, out=str(tmp_path))
    run = recipe.train(cfg)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name != ".lock"}
    with pytest.raises(SystemExit, match=r"--lr 5e-05 \(now 0.001\)"):
        recipe.train(recipe.Config(**{**vars(cfg), "lr": 1e-3}))
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name != ".lock"} == before


def test_train_finishes_a_dataset_whose_generation_was_interrupted(tmp_path):
    data = tmp_path / "data"
    options = dict(task="gathering", transitions=150, breadth=1, depth=1, pairs=1, seed=0)
    assert _kill_when(_command("generate.py", out=data, **options), lambda: len(finished_shards(data)) >= 1,
                      env=ONE_THREAD)
    with pytest.raises(ValueError, match="unfinished"):
        load_dataset(data)
    recipe = _recipe()
    recipe.train(recipe.Config(method="rtg", interactions=200, eval_interval=200, learning_starts=100, eval_episodes=4,
                               hidden="16", batch_size=16, buffer_size=500, dataset=str(data),
                               out=str(tmp_path / "runs")))
    meta = json.loads((data / "metadata.json").read_text())
    assert meta["complete"] and meta["transitions"] >= 150


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("dataset")
    generate_dataset(out, "gathering", transitions=60, breadth=1, depth=1, pairs=1, seed=1, progress=False)
    return out


def _copy(dataset: Path, tmp_path: Path) -> Path:
    import shutil

    return Path(shutil.copytree(dataset, tmp_path / "copy"))


def test_a_truncated_or_altered_shard_is_refused_naming_the_file_and_loading_writes_nothing(dataset, tmp_path):
    copy = _copy(dataset, tmp_path)
    state = copy / "shards" / "00000" / "state.memmap"
    full = state.read_bytes()
    state.write_bytes(full[: len(full) // 2])
    with pytest.raises(ValueError, match=r"00000/state.memmap is truncated"):
        load_dataset(copy)
    assert state.stat().st_size == len(full) // 2  # not re-extended by the attempt
    state.write_bytes(os.urandom(len(full)))
    with pytest.raises(ValueError, match=r"00000/state.memmap was altered"):
        load_dataset(copy)


def test_metadata_of_another_task_or_action_mode_and_a_foreign_writer_are_refused(dataset, tmp_path):
    foreign = r"metadata.json: the dataset was generated for task 'gathering', not 'sorting'"
    with pytest.raises(ValueError, match=foreign):
        load_dataset(dataset, task="sorting")
    with pytest.raises(ValueError, match="discrete actions, not continuous"):
        load_dataset(dataset, action_mode="continuous")
    copy = _copy(dataset, tmp_path)
    with exclusive_lock(copy, "another generation"):  # a second generate.py on the same folder
        with pytest.raises(RuntimeError, match="in use by a dataset generation"):
            generate_dataset(copy, "gathering", transitions=60, breadth=1, depth=1, pairs=1, seed=1, progress=False)
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    with pytest.raises(PermissionError, match="cannot write"):  # before any round is searched
        generate_dataset(blocked / "data", "gathering", transitions=60, progress=False)
    with pytest.raises(ValueError, match="seed must be an integer >= 0"):
        generate_dataset(copy, "gathering", seed=-1)


def test_bad_training_options_are_named_before_any_data_is_read(tmp_path):
    recipe = _recipe()
    for option, value, words in (("offline_fraction", 1.5, "--offline-fraction"), ("eval_episodes", 0, "--eval-episodes"),
                                 ("batch_size", 0, "--batch-size"), ("reset_fraction", -0.1, "--reset-fraction"),
                                 ("num_envs", 0, "--num-envs"), ("precision", "fp8", "--precision"),
                                 ("hidden", "512,,128", "--hidden")):
        cfg = recipe.Config(dataset=str(tmp_path / "missing"), out=str(tmp_path), **{option: value})
        with pytest.raises(ValueError, match=words):
            recipe.train(cfg)
    assert not (tmp_path / "missing").exists()
    torch.manual_seed(0)
