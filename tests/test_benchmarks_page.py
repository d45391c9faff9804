"""BENCHMARKS.md is the page ``bench/summary.py`` makes from the benchmark JSONs on disk now."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_benchmarks_md_is_regenerated_from_the_current_json():
    spec = importlib.util.spec_from_file_location("bench_summary", ROOT / "bench" / "summary.py")
    summary = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(summary)
    page = summary.page()
    assert (ROOT / "BENCHMARKS.md").read_text() == page, "run: python bench/summary.py"
    for path in (ROOT / "bench" / "results").glob("*.json"):  # a row per benchmark
        assert f"| [{path.stem}](#" in page
