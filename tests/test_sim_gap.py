"""bench/sim_gap.py: an RTG dataset replays exactly in this simulator, and the Box2D twin lands elsewhere."""

import sys
from pathlib import Path

import torch

from rtg.search import generate_dataset

ROOT = Path(__file__).resolve().parents[1]


def test_dataset_rows_replay_exactly_here_and_with_a_gap_in_box2d(tmp_path):
    sys.path.insert(0, str(ROOT / "bench"))
    from sim_gap import measure

    generate_dataset(tmp_path / "data", "gathering", transitions=60, breadth=1, depth=2, pairs=1, progress=False)
    row, gaps = measure("gathering", tmp_path / "data", rows=40, batch=16, seed=0, viscous=True)
    assert row["random_native_rows"] == gaps["random rows", "native"].numel() == 40
    assert float(gaps["random rows", "native"].abs().max()) == 0.0  # the stored next states are this simulator's
    assert float(gaps["random rows", "box2d"].max()) > 0.0  # another simulator's pushes
    assert row["rewarded_native_still_succeed"] == 1.0 or row["rewarded_native_rows"] == 0
    assert float(gaps["random rows", "box2d-viscous"].max()) > 0.0  # (a third simulator: Box2D, viscous table)
    assert not torch.equal(gaps["random rows", "box2d-viscous"], gaps["random rows", "box2d"])
