"""rtg.machine: what a benchmark records of its machine, and which precision `auto` picks."""

import os
import subprocess
import warnings

import pytest
import torch

import rtg
from rtg import machine


def test_machine_info_names_the_cpu_its_flags_and_threads():
    info = machine.machine_info()
    assert info["cpu"] and isinstance(info["cpu_flags"], list) and info["torch_threads"] >= 1
    assert set(info["cpu_flags"]) <= machine.cpu_flags()
    assert info["native_bf16"] == bool(machine.cpu_flags() & set(machine.BF16_FLAGS)) or info["machine"] != "x86_64"


def test_the_cpu_id_tells_apart_generations_that_share_a_model_name(monkeypatch):
    monkeypatch.setattr(machine, "_cpuinfo", lambda: {"model name": "AMD EPYC", "cpu family": "25", "model": "1"})
    assert (machine.cpu_model(), machine.cpu_id()) == ("AMD EPYC", "family 25 model 1")
    monkeypatch.setattr(machine, "_cpuinfo", lambda: {"Features": "fp asimd"})  # (an Arm CPU: no family)
    assert machine.cpu_id() == ""


def test_code_version_is_the_checkout_commit_marked_dirty_by_tracked_changes_else_the_package_version(tmp_path):
    def git(*args):
        subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True,
                       env=os.environ | {"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
                                         "GIT_COMMITTER_EMAIL": "t@t", "HOME": str(tmp_path)})

    assert machine.code_version(tmp_path) == rtg.__version__  # not a checkout
    git("init", "-q")
    (tmp_path / "a.py").write_text("x = 1\n")
    git("add", "a.py")
    git("commit", "-qm", "a")
    head = subprocess.run(["git", "-C", str(tmp_path), "rev-parse", "HEAD"], capture_output=True, text=True).stdout
    assert machine.code_version(tmp_path) == head[:12]
    (tmp_path / "b.py").write_text("untracked\n")
    assert machine.code_version(tmp_path) == head[:12]  # (files git does not track are not the code that ran)
    (tmp_path / "a.py").write_text("x = 2\n")
    assert machine.code_version(tmp_path) == head[:12] + "-dirty"


@pytest.mark.parametrize("native, speedup, expected", [(False, 9.0, "float32"), (True, 1.4, "bfloat16"),
                                                       (True, 0.9, "float32")])
def test_auto_picks_bfloat16_only_with_native_units_that_a_probe_finds_faster(monkeypatch, native, speedup, expected):
    monkeypatch.setattr(machine, "native_bf16", lambda device="cpu": native)
    monkeypatch.setattr(machine, "_probe_speedup", lambda: speedup)
    precision, reason = machine.choose_precision("auto")
    assert precision == expected and reason.startswith("auto: ")
    assert ("no native bf16" in reason) == (not native)


def test_bfloat16_asked_for_without_native_units_is_kept_with_a_warning(monkeypatch):
    monkeypatch.setattr(machine, "native_bf16", lambda device="cpu": False)
    with pytest.warns(RuntimeWarning, match="no native bf16 units"):
        assert machine.choose_precision("bfloat16")[0] == "bfloat16"
    monkeypatch.setattr(machine, "native_bf16", lambda device="cpu": True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert machine.choose_precision("bfloat16") == ("bfloat16", "asked for")
    with pytest.raises(ValueError, match=r"precision must be one of \('auto', 'float32', 'bfloat16'\)"):
        machine.choose_precision("fp16")


def test_torch_threads_sets_and_restores_the_count_and_leaves_batched_lu_solves_working():
    threads = torch.get_num_threads()
    for count in (1, threads):
        with machine.torch_threads(count):
            assert torch.get_num_threads() == count
        assert torch.get_num_threads() == threads
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(3, 160, 160, generator=gen, dtype=torch.float64) + 160 * torch.eye(160, dtype=torch.float64)
    b = torch.randn(3, 160, generator=gen, dtype=torch.float64)  # (over 128 rows: MKL's threaded LU)
    x = torch.linalg.solve(a, b)
    assert torch.allclose(torch.einsum("bij,bj->bi", a, x), b, atol=1e-10)
    with pytest.raises(ValueError, match="count must be at least 1"):
        machine.torch_threads(0).__enter__()
