"""What machine a figure came from, and which precision is fast on it.

Benchmarks and result tables record :func:`machine_info` so that figures from different CPUs are
never compared as if from one: the same code runs bfloat16 matrix products 1.4× faster than
float32 on a CPU with AMX and 10–18× slower on one without native bf16 units (AVX2 only).
:func:`choose_precision` turns ``precision="auto"`` into the precision that is fast here.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import platform
import subprocess
import time
import warnings
from collections.abc import Iterator
from functools import cache
from pathlib import Path

import torch

__all__ = ["BF16_FLAGS", "PRECISION_CHOICES", "choose_precision", "code_version", "cpu_flags", "cpu_id", "cpu_model",
           "machine_info", "native_bf16", "torch_threads"]

BF16_FLAGS = ("amx_bf16", "avx512_bf16")  # x86 CPU flags of native bfloat16 matrix arithmetic
_REPORTED_FLAGS = ("avx", "avx2", "fma", "avx512f", "avx512_vnni", *BF16_FLAGS, "amx_tile", "amx_int8")
PRECISION_CHOICES = ("auto", "float32", "bfloat16")


@cache
def _cpuinfo() -> dict[str, str]:
    """The first processor's block of ``/proc/cpuinfo`` (empty where there is none)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    fields = {}
    for line in text.split("\n\n")[0].splitlines():
        key, _, value = line.partition(":")
        fields[key.strip()] = value.strip()
    return fields


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or the platform's processor string elsewhere."""
    info = _cpuinfo()
    return info.get("model name") or info.get("Model") or platform.processor() or platform.machine()


def cpu_flags() -> set[str]:
    """The CPU's feature flags (x86 ``flags``, Arm ``Features``); empty where unknown."""
    info = _cpuinfo()
    return set((info.get("flags") or info.get("Features") or "").split())


def cpu_id() -> str:
    """The CPU's x86 family and model numbers (``"family 25 model 1"``; empty where unknown): the model name of
    a virtual machine can be as vague as ``AMD EPYC`` for CPUs of different generations."""
    info = _cpuinfo()
    return f"family {info['cpu family']} model {info['model']}" if "cpu family" in info and "model" in info else ""


def machine_info() -> dict:
    """The facts a timing depends on: CPU model (and family), its SIMD and bf16 flags, cores, torch and threads.

    Example:
        >>> info = machine_info()
        >>> sorted(info)[:3]
        ['cpu', 'cpu_flags', 'cpu_id']
    """
    flags = cpu_flags()
    return {"cpu": cpu_model(), "cpu_id": cpu_id(), "cpu_flags": [f for f in _REPORTED_FLAGS if f in flags],
            "logical_cpus": os.cpu_count(), "native_bf16": native_bf16(), "machine": platform.machine(),
            "python": platform.python_version(), "torch": torch.__version__, "torch_threads": torch.get_num_threads()}


def code_version(root: str | Path | None = None) -> str:
    """The code a result came from: the git commit of the checkout at ``root`` (by default the one this package
    is imported from), ``-dirty`` where tracked files differ from it; the package's version outside a checkout.

    Example:
        >>> len(code_version()) > 0
        True
    """
    root = Path(root) if root is not None else Path(__file__).resolve().parents[1]

    def git(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10)

    try:
        head = git("rev-parse", "--short=12", "HEAD")
        if head.returncode == 0:
            return head.stdout.strip() + ("-dirty" if git("diff", "--quiet", "HEAD", "--").returncode == 1 else "")
    except (OSError, subprocess.TimeoutExpired):  # (no git here)
        pass
    from rtg import __version__

    return __version__


@cache
def _omp_set_num_threads():
    """``omp_set_num_threads`` of the OpenMP runtime torch is linked with, or None where there is none."""
    if not torch.backends.openmp.is_available():
        return None
    for library in sorted((Path(torch.__file__).parent / "lib").glob("libtorch_cpu.*")):
        try:
            setter = ctypes.CDLL(str(library)).omp_set_num_threads
        except (OSError, AttributeError):
            continue
        setter.argtypes, setter.restype = [ctypes.c_int], None
        return setter
    return None


@contextlib.contextmanager
def torch_threads(count: int) -> Iterator[None]:
    """Torch's intra-op threads on the calling thread set to ``count`` inside the block, restored after.

    Where torch runs on OpenMP this sets OpenMP's thread count and leaves MKL's thread settings alone:
    ``torch.set_num_threads(n)`` with n > 1 (even the count it has) also calls MKL's thread functions,
    after which torch 2.14's batched LU solves of matrices over 128 rows fail for the rest of the process
    ("Pivots given to lu_solve must all be greater or equal to 1"; ``tests/test_machine.py``).

    Args:
        count: threads inside the block, at least 1.

    Raises:
        ValueError: if ``count`` is below 1.

    Example:
        >>> with torch_threads(1):
        ...     torch.get_num_threads()
        1
    """
    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    before, setter = torch.get_num_threads(), _omp_set_num_threads() or torch.set_num_threads
    setter(count)
    try:
        yield
    finally:
        setter(before)


def native_bf16(device: str | torch.device = "cpu") -> bool:
    """Whether ``device`` has native bfloat16 matrix units (x86: AMX or AVX512-BF16; Arm: BF16; CUDA: Ampere+)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    flags = cpu_flags()
    return bool(flags & set(BF16_FLAGS)) or (platform.machine() in ("aarch64", "arm64") and "bf16" in flags)


def _probe_speedup(width: int = 512, batch: int = 512, repeats: int = 5) -> float:
    """float32 time / bfloat16 time of a ``batch × width × width`` autocast matrix product (median)."""
    x, w = torch.randn(batch, width), torch.randn(width, width)

    def seconds(dtype) -> float:
        times = []
        for _ in range(repeats + 1):
            t0 = time.perf_counter()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype is torch.bfloat16):
                (x @ w).sum().item()
            times.append(time.perf_counter() - t0)
        return sorted(times[1:])[repeats // 2]

    return seconds(torch.float32) / seconds(torch.bfloat16)


def choose_precision(requested: str = "auto", device: str | torch.device = "cpu") -> tuple[str, str]:
    """The precision to train in, and why: ``(precision, reason)``.

    ``"auto"`` picks bfloat16 only where the device has native bf16 units and a short probe
    (a 512 × 512 matrix product, a few ms) measures it faster than float32; float32 otherwise.
    An explicit ``"bfloat16"`` is kept, with a warning where the device has no native bf16 units.

    Args:
        requested: one of :data:`PRECISION_CHOICES`.
        device: where the network runs.

    Raises:
        ValueError: if ``requested`` is not one of :data:`PRECISION_CHOICES`.

    Example:
        >>> choose_precision("float32")
        ('float32', 'asked for')
    """
    if requested not in PRECISION_CHOICES:
        raise ValueError(f"precision must be one of {PRECISION_CHOICES}, got {requested!r}")
    if requested == "float32":
        return "float32", "asked for"
    native = native_bf16(device)
    where = cpu_model() if torch.device(device).type == "cpu" else str(device)
    if requested == "bfloat16":
        if not native:
            warnings.warn(f"precision='bfloat16' on {where}, which has no native bf16 units "
                          f"({' / '.join(BF16_FLAGS)}): bfloat16 matrix products are emulated there and run ~10x "
                          "slower than float32; use 'auto' or 'float32'", RuntimeWarning, stacklevel=2)
        return "bfloat16", "asked for" + ("" if native else " (no native bf16 units: slow here)")
    if not native:
        return "float32", f"auto: {where} has no native bf16 units"
    if torch.device(device).type != "cpu":
        return "bfloat16", f"auto: {where} has native bf16 units"
    speedup = _probe_speedup()
    if speedup > 1.1:
        return "bfloat16", f"auto: native bf16 units, bf16 matmul {speedup:.2f}x float32's speed in a probe"
    return "float32", f"auto: native bf16 units, but bf16 matmul only {speedup:.2f}x float32's speed in a probe"
