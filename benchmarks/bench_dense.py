"""Dense depth map: time of ``dense_depth`` on an HD frame (one core).

Run with the project's interpreter::

    .venv/bin/python benchmarks/bench_dense.py [--runs 50]

Input: 30 near-vertical stripes 40 px apart (slanted 0.04 px per row) over 1000 rows of a
1920 x 1080 frame (~30 000 points), on a tilted plane (1/z affine in u, v), with 2 % of the points
dropped at random and one stripe dashed (10 of every 40 rows missing), so that the row and the
column fills both work. Prints the median, the fastest and the slowest of ``--runs`` calls after a
warm-up (numba cache load), and the share of the frame filled.

Target: <= 8 ms median.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

from endo3d.reconstruct import (  # single-threaded kernels: one core by construction
    DenseOptions,
    dense_depth,
)

H, W = 1080, 1920


def hd_points(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) uv and (N,) depth in mm of the synthetic HD frame, stripe by stripe (the decoder's order)."""
    rng = np.random.default_rng(seed)
    v = np.arange(40.0, 1040.0)
    uv, z = [], []
    for k in range(30):
        u = 360.0 + 40.0 * k + 0.04 * (v - 540.0) + rng.normal(0.0, 0.1, v.size)
        keep = rng.random(v.size) > 0.02
        if k == 7:
            keep &= (v % 40) >= 10
        inv = 1.0 / 30.0 + 1.2e-5 * (u - 960.0) + 0.6e-5 * (v - 540.0)
        uv.append(np.column_stack([u, v])[keep])
        z.append(1.0 / inv[keep])
    return np.concatenate(uv), np.concatenate(z)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=50)
    args = ap.parse_args(argv)
    uv, z = hd_points()
    opt = DenseOptions()
    dd = dense_depth(uv, z, (H, W), opt)  # warm-up: load (or compile) the kernels
    ts = []
    for _ in range(args.runs):
        t0 = time.perf_counter()
        dense_depth(uv, z, (H, W), opt)
        ts.append(time.perf_counter() - t0)
    print(f"dense_depth {W}x{H}, {uv.shape[0]} points, {opt}")
    print(f"  filled: {dd.measured.mean():.2%} measured, {dd.interpolated.mean():.2%} interpolated")
    print(f"  median {1e3 * statistics.median(ts):.2f} ms  (min {1e3 * min(ts):.2f}, max {1e3 * max(ts):.2f}, "
          f"{args.runs} runs, one core)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
