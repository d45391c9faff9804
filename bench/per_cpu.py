"""Benchmark JSONs that keep one entry per CPU, ``{"per_cpu": [{"command", "machine", "rows", ...}, ...]}``.

A benchmark rerun on another machine adds its entry instead of overwriting figures measured on a
different CPU (``bench/summary.py`` shows each entry).
"""

from __future__ import annotations

import json
from pathlib import Path


def same_cpu(a: dict, b: dict) -> bool:
    """Whether two ``machine_info()`` records name one CPU: its model name and, where recorded, its family and
    model numbers (a record without them is another CPU than one with them)."""
    return a.get("cpu") == b.get("cpu") and a.get("cpu_id", "") == b.get("cpu_id", "")


def entries(out: Path) -> list[dict]:
    """The entries of ``out``: its ``per_cpu`` list, or the whole file where it holds one run (written before)."""
    if not out.exists():
        return []
    data = json.loads(out.read_text())
    return data["per_cpu"] if "per_cpu" in data else [data]


def save(out: Path, entry: dict, kept: list[dict]) -> None:
    """Write ``kept`` (the other CPUs' entries) and ``entry`` (this CPU's) to ``out``."""
    out.write_text(json.dumps({"per_cpu": kept + [entry]}, indent=1) + "\n")
