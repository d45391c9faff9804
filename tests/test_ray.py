"""On Ray: generation makes the dataset local workers make (a killed worker costs only its round), and
TorchRL's RayCollector steps our env in remote workers."""

import functools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

ray = pytest.importorskip("ray", reason="Ray is not installed (the optional extra: pip install -e '.[ray]')")

import rtg  # noqa: E402
from rtg.distributed import connect  # noqa: E402
from rtg.search import generate_dataset, load_dataset  # noqa: E402

OPTS = dict(task="gathering", transitions=90, breadth=1, depth=1, pairs=1, seed=3, progress=False)


@pytest.fixture(scope="module")
def local_ray():
    assert connect(num_cpus=2) == 2
    yield
    ray.shutdown()


def _kill_first_round_task(killed: list[int]) -> None:
    """SIGKILL the first Ray worker seen running a round (its process title is ``ray::_round_task``)."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        for pid in filter(str.isdigit, os.listdir("/proc")):
            try:
                with open(f"/proc/{pid}/cmdline") as f:
                    running_a_round = f.read().startswith("ray::_round_task")
            except OSError:
                continue
            if running_a_round:
                os.kill(int(pid), signal.SIGKILL)
                killed.append(int(pid))
                return
        time.sleep(0.05)


def test_ray_makes_the_two_worker_dataset_bit_for_bit_even_when_a_worker_is_killed_mid_round(local_ray, tmp_path):
    reference = generate_dataset(tmp_path / "processes", workers=2, **OPTS)
    killed: list[int] = []
    killer = threading.Thread(target=_kill_first_round_task, args=(killed,), daemon=True)
    killer.start()
    on_ray = generate_dataset(tmp_path / "ray", workers=2, backend="ray", **OPTS)
    killer.join()
    assert killed, "no round was seen running, so none was killed"
    rounds = [entry["round"] for entry in reference["rounds"]]
    assert [entry["round"] for entry in on_ray["rounds"]] == rounds == list(range(len(rounds)))
    assert on_ray["complete"] and on_ray["transitions"] == reference["transitions"] >= 90
    assert (load_dataset(tmp_path / "ray") == load_dataset(tmp_path / "processes")).all()  # same rows, same bits


def test_a_bad_backend_is_named(tmp_path):
    with pytest.raises(ValueError, match="backend must be one of \\('processes', 'ray'\\)"):
        generate_dataset(tmp_path / "x", backend="dask", **OPTS)


def _env_starting_from(pool: torch.Tensor):
    env = rtg.make_env("gathering", num_envs=4, seed=0, horizon=5)
    env.set_reset_pool(pool, fraction=1.0)
    return env


@pytest.mark.filterwarnings("ignore:The policy is not an nn.Module", "ignore:RayCollector iteration started")
def test_two_remote_collectors_deliver_finite_transitions_that_start_from_the_reset_pool(local_ray):
    from torchrl.collectors.distributed import RayCollector

    pool = rtg.make_env("gathering").task.sample_initial_states(3, torch.Generator().manual_seed(1))
    collector = RayCollector([functools.partial(_env_starting_from, pool)] * 2, policy=None, frames_per_batch=40,
                             total_frames=160, remote_configs={"num_cpus": 1, "memory": 1024**3})
    try:
        assert len(collector.remote_collectors) == 2
        batches = [batch for batch in collector]  # (not list(): len(RayCollector) raises in TorchRL 0.14.1)
    finally:
        collector.shutdown()
    assert sum(b.numel() for b in batches) == 160
    data = torch.cat([b.reshape(-1) for b in batches])
    for key in ("state", "observation", ("next", "state"), ("next", "observation"), ("next", "reward")):
        assert torch.isfinite(data[key].float()).all(), key
    starts = data["state"][data["step_count"].squeeze(-1) == 0]  # the first state of every episode
    assert len(starts) >= 8  # (horizon 5 over 10 steps of 4 envs: each env reset at least twice)
    assert (starts[:, None] == pool[None]).flatten(2).all(-1).any(-1).all()  # each one a state of the pool


def test_reproduce_on_ray_trains_each_run_as_a_task_into_the_local_layout(tmp_path):
    root = Path(__file__).resolve().parents[1]
    generate_dataset(tmp_path / "data" / "gathering", "gathering", transitions=60, breadth=1, depth=1, pairs=1,
                     progress=False)
    done = subprocess.run([sys.executable, str(root / "recipes" / "reproduce.py"), "--experiment", "table1",
                           "--methods", "bc", "--tasks", "gathering", "--seeds", "0", "--interactions", "1200",
                           "--backend", "ray"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout + done.stderr
    rows = (tmp_path / "results" / "best" / "gathering" / "bc" / "seed0" / "metrics.jsonl").read_text()
    assert json.loads(rows.splitlines()[-1])["budget"] >= 1200
    assert "0 run(s) failed" in done.stdout
