"""Block-tridiagonal solve benchmark: rtg.linalg (Thomas, cyclic reduction) vs dense and banded peers.

Random SPD block-tridiagonal systems, batch 48, block size 20, horizon h = 8 ... 256, float64.
Peers: dense ``torch.linalg.solve`` on the assembled (h·b)² matrix (skipped above h = 128, where
it needs gigabytes), and ``scipy.linalg.solve_banded`` (LAPACK gbsv, one system at a time).

Usage:
    python bench/linalg.py [--horizons 8 16 32 64 128 256] [--batch 48] [--block 20] [--repeats 5]

Writes bench/results/linalg.json next to this file.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import scipy.linalg
import torch

from rtg.linalg import block_tridiag_matmul, block_tridiag_solve
from rtg.machine import machine_info


def system(batch: int, n: int, b: int, gen: torch.Generator):
    lower = torch.randn(batch, n - 1, b, b, generator=gen, dtype=torch.float64)
    m = torch.randn(batch, n, b, b, generator=gen, dtype=torch.float64)
    diag = m @ m.transpose(-1, -2) + 4 * b * torch.eye(b, dtype=torch.float64)
    rhs = torch.randn(batch, n, b, generator=gen, dtype=torch.float64)
    return diag, lower, rhs


def dense(diag, lower):
    batch, n, b, _ = diag.shape
    a = torch.zeros(batch, n * b, n * b, dtype=diag.dtype)
    for k in range(n):
        a[:, k * b:(k + 1) * b, k * b:(k + 1) * b] = diag[:, k]
        if k + 1 < n:
            a[:, (k + 1) * b:(k + 2) * b, k * b:(k + 1) * b] = lower[:, k]
            a[:, k * b:(k + 1) * b, (k + 1) * b:(k + 2) * b] = lower[:, k].transpose(-1, -2)
    return a


def banded(a: np.ndarray, width: int) -> np.ndarray:
    """LAPACK band storage of a square matrix with ``width`` sub- and super-diagonals."""
    n = a.shape[0]
    ab = np.zeros((2 * width + 1, n))
    for d in range(-width, width + 1):
        diag = np.diagonal(a, offset=d)
        if d >= 0:
            ab[width - d, d:] = diag
        else:
            ab[width - d, :n + d] = diag
    return ab


def median_time(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--horizons", type=int, nargs="+", default=[8, 16, 32, 64, 128, 256])
    parser.add_argument("--batch", type=int, default=48)
    parser.add_argument("--block", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "linalg.json")
    args = parser.parse_args()
    gen = torch.Generator().manual_seed(0)
    b = args.block
    rows = []
    print(f"{'h':>5} {'thomas ms':>10} {'cyclic ms':>10} {'dense ms':>10} {'banded ms':>10} "
          f"{'dense/thomas':>13} {'banded/thomas':>14} {'residual':>9}")
    for n in args.horizons:
        diag, lower, rhs = system(args.batch, n, b, gen)
        row = {"h": n, "batch": args.batch, "block": b}
        for method in ("thomas", "cyclic"):
            row[f"{method}_ms"] = 1e3 * median_time(lambda: block_tridiag_solve(diag, lower, rhs, method=method), args.repeats)
            x = block_tridiag_solve(diag, lower, rhs, method=method)
            row[f"{method}_residual"] = float((block_tridiag_matmul(diag, lower, x) - rhs).norm() / rhs.norm())
        if n <= 128:
            a = dense(diag, lower)
            flat = rhs.reshape(args.batch, n * b)
            row["dense_ms"] = 1e3 * median_time(lambda: torch.linalg.solve(a, flat), max(1, args.repeats // 2))
            del a
        else:
            row["dense_ms"] = None
        a0 = dense(diag[:1], lower[:1])[0].numpy()
        ab = banded(a0, 2 * b - 1)
        r0 = rhs[0].reshape(-1).numpy()
        one = median_time(lambda: scipy.linalg.solve_banded((2 * b - 1, 2 * b - 1), ab, r0), args.repeats)
        row["banded_ms"] = 1e3 * one * args.batch  # the peer solves one system at a time
        row["dense_over_thomas"] = row["dense_ms"] / row["thomas_ms"] if row["dense_ms"] else None
        row["banded_over_thomas"] = row["banded_ms"] / row["thomas_ms"]
        rows.append(row)
        dense_ms = f"{row['dense_ms']:10.1f}" if row["dense_ms"] else f"{'-':>10}"
        ratio = f"{row['dense_over_thomas']:13.1f}" if row["dense_ms"] else f"{'-':>13}"
        print(f"{n:>5} {row['thomas_ms']:10.2f} {row['cyclic_ms']:10.2f} {dense_ms} {row['banded_ms']:10.1f} "
              f"{ratio} {row['banded_over_thomas']:14.1f} {max(row['thomas_residual'], row['cyclic_residual']):9.1e}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"command": f"python bench/linalg.py --horizons {' '.join(map(str, args.horizons))} --batch {args.batch} "
                       f"--block {args.block} --repeats {args.repeats}",
            "machine": machine_info(), "dtype": "float64"}
    args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
