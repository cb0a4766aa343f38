"""Render speed and noise-free line accuracy of the virtual endoscope (HD, one core).

Run with the project's interpreter::

    .venv/bin/python benchmarks/bench_render.py [--runs 5] [--no-accuracy] [--no-timing]

(a) times ``render_pair`` on the default device with the line pattern for three standard scenes,
and ``render_board`` for a camera-calibration view (white light) and a projector-calibration view
(pattern on the board): median of ``--runs`` runs after one warm-up (numba compiles, per-camera
caches fill);

(b) checks the line centre on a noise-free frontal plane: the intensity-weighted centroid per image
row of the red channel (within +-6 px of the row's peak) against the geometric line position (the u
along the row where the pixel's ray meets the plane at the stripe's alpha), RMS and max in px.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from scipy.optimize import brentq  # noqa: E402

from endo3d.io.board import Board  # noqa: E402
from endo3d.patterns import line_pattern  # noqa: E402
from endo3d.sim.boards import board_texture, camera_views, projector_views, render_board  # noqa: E402
from endo3d.sim.device import default_device  # noqa: E402
from endo3d.sim.presets import standard_scenes  # noqa: E402
from endo3d.sim.render import RenderOptions, render_pair  # noqa: E402

cv2.setNumThreads(1)

SCENES = ("plane_30mm", "polyp_cap_8mm", "lumen_along")


def _median_time(fn, runs: int) -> float:
    fn()  # warm-up: numba compile / cache load, per-camera caches
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def timing(runs: int) -> list[tuple[str, float]]:
    dev = default_device()
    cam = dev.camera_model()
    t0 = time.perf_counter()
    _ = cam.pixel_rays
    print(f"camera.pixel_rays (one-off per camera): {time.perf_counter() - t0:.2f} s", flush=True)
    projector = dev.projector_model(line_pattern())
    scenes = {s.name: s for s in standard_scenes(projector)}
    rows = []
    for name in SCENES:
        sc = scenes[name]
        t = _median_time(lambda: render_pair(dev, projector, sc, np.random.default_rng(1), camera=cam), runs)
        rows.append((f"render_pair {name}", t))
        print(f"  {rows[-1][0]:<34s} {t:7.3f} s", flush=True)
    board = Board(type="chessboard", inner_corners=(9, 6), square_mm=2.0)
    tex = board_texture(board)
    pose = camera_views(cam, board, 1, np.random.default_rng(3))[0]
    t = _median_time(lambda: render_board(dev, cam, board, tex, pose, np.random.default_rng(2)), runs)
    rows.append(("render_board (camera view, white)", t))
    print(f"  {rows[-1][0]:<34s} {t:7.3f} s", flush=True)
    ppose = projector_views(cam, projector, board, 1, np.random.default_rng(4))[0]
    t = _median_time(lambda: render_board(dev, cam, board, tex, ppose, np.random.default_rng(2), projector=projector,
                                          white=dev.sensor.ambient_leak), runs)
    rows.append(("render_board (projector view)", t))
    print(f"  {rows[-1][0]:<34s} {t:7.3f} s", flush=True)
    return rows


def line_centre_accuracy(half_window: int = 6) -> dict:
    """Noise-free line centroid per row versus the geometric line on plane_30mm (px)."""
    dev = default_device()
    cam = dev.camera_model()
    projector = dev.projector_model(line_pattern())
    scene = {s.name: s for s in standard_scenes(projector)}["plane_30mm"]
    plane = scene.primitives[0]
    alpha0 = projector.pattern.stripes[0].alpha
    opts = RenderOptions(speckle=False, noise=False, quantize=False, blur=False, vignetting=False, texture=False,
                         specular=False, ambient=False)
    pair = render_pair(dev, projector, scene, np.random.default_rng(0), opts, camera=cam)
    red = np.asarray(pair.pattern[..., 0], np.float64)
    H, W = red.shape
    peak_val = red.max(axis=1)
    good_rows = np.nonzero(peak_val > 0.5 * peak_val.max())[0]

    o = np.zeros(3)

    def alpha_at(u: float, v: float) -> float:
        d = cam.unproject(np.array([[u, v]]))
        t, _ = plane.entry(o, d)
        X = d * t[:, None]
        return float(projector.dircos_from_cam(X)[0, 0]) - alpha0

    diffs = []
    for v in good_rows:
        row = red[v]
        p = int(np.argmax(row))
        lo, hi = max(p - half_window, 0), min(p + half_window + 1, W)
        w = row[lo:hi]
        uc = float((w * np.arange(lo, hi)).sum() / w.sum())
        a, b = p - 10.0, p + 10.0
        fa, fb = alpha_at(a, v), alpha_at(b, v)
        if not (np.isfinite(fa) and np.isfinite(fb)) or fa * fb > 0:
            continue
        ug = brentq(alpha_at, a, b, args=(float(v),), xtol=1e-7)
        diffs.append(uc - ug)
    diffs = np.asarray(diffs)
    return dict(rows=int(diffs.size), rms=float(np.sqrt(np.mean(diffs ** 2))), max=float(np.max(np.abs(diffs))),
                mean=float(np.mean(diffs)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--no-accuracy", action="store_true")
    ap.add_argument("--no-timing", action="store_true")
    args = ap.parse_args(argv)
    if not args.no_timing:
        print(f"timing: median of {args.runs} runs after one warm-up, 1920x1080")
        rows = timing(args.runs)
        print()
        print(f"| {'case':<34s} | {'median s':>8s} |")
        print(f"|{'-' * 36}|{'-' * 10}|")
        for name, t in rows:
            print(f"| {name:<34s} | {t:8.3f} |")
        print()
    if not args.no_accuracy:
        acc = line_centre_accuracy()
        print(f"line centre, noise-free plane_30mm, {acc['rows']} rows: RMS {acc['rms']:.4f} px, "
              f"max {acc['max']:.4f} px, mean {acc['mean']:+.4f} px")
    return 0


if __name__ == "__main__":
    sys.exit(main())
