"""The JSON file a per-task benchmark writes next to itself: re-running some tasks replaces only their rows."""

from __future__ import annotations

import json
from pathlib import Path

from rtg.machine import machine_info


def write_task_rows(name: str, rows: list[dict], command: str, **extra) -> Path:
    """Write ``bench/results/<name>.json`` with ``rows`` (one per task), keeping the rows of other tasks."""
    out = Path(__file__).parent / "results" / f"{name}.json"
    out.parent.mkdir(exist_ok=True)
    tasks = {r["task"] for r in rows}
    kept = json.loads(out.read_text())["results"] if out.exists() else []
    rows = [r for r in kept if r["task"] not in tasks] + rows
    out.write_text(json.dumps({"command": command, "machine": machine_info(), **extra,
                               "results": rows}, indent=2))
    print(f"wrote {out}")
    return out
