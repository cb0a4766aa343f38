"""Laser line detector: accuracy, coverage, outliers, honesty of sigma_px and speed (HD, one core).

Run with the project's interpreter::

    .venv/bin/python benchmarks/bench_line.py [--seeds 2] [--runs 15] [--methods steger,cog] [--quick]

Scenes on the default HD device (``default_device()``, pattern ``line_pattern()``): frontal walls
at 20, 30 and 45 mm and a wall at 30 mm tilted 40 degrees along the line, each rendered under

* (a) ``RenderOptions(speckle=False)``: no speckle, sensor noise on;
* (b) ``RenderOptions(speckle_contrast=0.9)``: strong speckle;
* (c) ``RenderOptions(speckle_contrast=0.9, specular_gain=3.0, liquid=0.05, snr_scale=0.35)``: adverse.

Truth per row: ``stripe_u_on_plane`` (the column where the pixel ray meets the plane at the
stripe's alpha). Per method and condition (all scenes and seeds pooled):

* ``rms``: RMS error of the valid points (px), outliers included; ``rms<1``: without them;
* ``cover``: share of the rows that hold the line (finite truth, lit) with a valid point;
* ``>1px``: share of the valid points off by more than 1 px;
* ``z``: RMS of error / sigma_px (1 when sigma_px is honest);
* ``ms``: median time of ``detect_line`` per HD frame (single thread, after a warm-up), searching
  the whole frame, and for the default method also within the line's epipolar band for a
  15-100 mm working range (``search_range``, as a calibrated pipeline would pass it).

Targets (issue 3): rms <= 0.1 px without speckle, <= 0.25 px with strong speckle; the detector
within ~2 ms of the 3 ms "HD pattern frame to 3D profile" budget.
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

from endo3d.detect import METHODS, LineDetectOptions, detect_line, laser_weights_from_frames  # noqa: E402
from endo3d.patterns import line_pattern  # noqa: E402
from endo3d.sim.device import default_device  # noqa: E402
from endo3d.sim.presets import _tilted_normal  # noqa: E402
from endo3d.sim.render import RenderOptions, render_pair  # noqa: E402
from endo3d.sim.scene import Plane, Scene  # noqa: E402
from endo3d.sim.truth import stripe_u_on_plane  # noqa: E402

cv2.setNumThreads(1)

CONDITIONS = {
    "a no speckle": RenderOptions(speckle=False),
    "b speckle 0.9": RenderOptions(speckle_contrast=0.9),
    "c adverse": RenderOptions(speckle_contrast=0.9, specular_gain=3.0, liquid=0.05, snr_scale=0.35),
}


def scenes() -> list[Scene]:
    out = []
    for z in (20.0, 30.0, 45.0):
        out.append(Scene(name=f"plane_{z:.0f}mm", primitives=(Plane(point=(0.0, 0.0, z), normal=(0.0, 0.0, 1.0)),),
                         texture_seed=int(z)))
    n = _tilted_normal(40.0, 0.0)
    out.append(Scene(name="tilted_40deg", primitives=(Plane(point=(0.0, 0.0, 30.0), normal=tuple(n)),),
                     texture_seed=140))
    return out


def truth_rows(cam, projector, scene: Scene, alpha: float, dev) -> np.ndarray:
    """(H,) true u per row (NaN where the line is not in the row): a clean render gives the guess."""
    clean = render_pair(dev, projector, scene, np.random.default_rng(0),
                        RenderOptions(speckle=False, noise=False, quantize=False, specular=False), camera=cam)
    lit = clean.lit
    r = clean.pattern[..., 0] - clean.pattern[..., 1:].mean(axis=2)
    plane = scene.primitives[0]
    out = np.full(cam.height, np.nan)
    for v in range(cam.height):
        if not lit[v].any():
            continue
        g = float(np.argmax(r[v]))
        out[v] = stripe_u_on_plane(cam, projector, plane, alpha, float(v), g)
    return out


def evaluate(det, truth: np.ndarray) -> dict:
    has = np.isfinite(truth)
    ok = det.valid() & has
    err = det.uv[ok, 0] - truth[ok]
    z = err / det.sigma_px[ok]
    return {"err": err, "z": z, "n_truth": int(has.sum()), "n_ok": int(ok.sum())}


def summarise(items: list[dict]) -> dict:
    err = np.concatenate([d["err"] for d in items]) if items else np.zeros(0)
    z = np.concatenate([d["z"] for d in items]) if items else np.zeros(0)
    n_truth = sum(d["n_truth"] for d in items)
    n_ok = sum(d["n_ok"] for d in items)
    inl = np.abs(err) <= 1.0
    return {
        "rms": float(np.sqrt(np.mean(err ** 2))) if err.size else float("nan"),
        "rms_in": float(np.sqrt(np.mean(err[inl] ** 2))) if inl.any() else float("nan"),
        "cover": n_ok / max(n_truth, 1),
        "out": float(np.mean(~inl)) if err.size else float("nan"),
        "z": float(np.sqrt(np.mean(z ** 2))) if z.size else float("nan"),
        "z_in": float(np.sqrt(np.mean(z[inl] ** 2))) if inl.any() else float("nan"),
    }


def time_detect(img: np.ndarray, weights: np.ndarray, opt: LineDetectOptions, runs: int) -> float:
    detect_line(img, weights, opt)  # warm-up (numba cache load)
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        detect_line(img, weights, opt)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=2, help="renders per scene and condition")
    ap.add_argument("--runs", type=int, default=15, help="timed runs per frame")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--quick", action="store_true", help="one seed, 5 timed runs")
    ap.add_argument("--per-scene", action="store_true", help="also print the table per scene")
    args = ap.parse_args(argv)
    seeds = 1 if args.quick else args.seeds
    runs = 5 if args.quick else args.runs
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]

    dev = default_device()
    cam = dev.camera_model()
    pat = line_pattern()
    projector = dev.projector_model(pat)
    alpha = pat.stripes[0].alpha
    sc_list = scenes()
    print(f"device {dev.name} {cam.width}x{cam.height}, line pattern {pat.wavelength_nm:.0f} nm; "
          f"{len(sc_list)} scenes x {len(CONDITIONS)} conditions x {seeds} seeds", flush=True)
    t0 = time.perf_counter()
    truths = {s.name: truth_rows(cam, projector, s, alpha, dev) for s in sc_list}
    print(f"truth per row: {time.perf_counter() - t0:.1f} s", flush=True)

    # the laser colour as the calibration measures it: from a pattern frame and its white frame
    cal = render_pair(dev, projector, sc_list[1], np.random.default_rng(99), RenderOptions(), camera=cam)
    weights = laser_weights_from_frames(cal.pattern, cal.white)
    print(f"laser weights from frames: {np.round(weights, 4).tolist()}", flush=True)

    # the epipolar band of the line for a 15-100 mm working range: what a calibrated pipeline
    # passes as search_range (the coarse pass then scans that band only)
    band = []
    for z in (15.0, 100.0):
        plane = Plane(point=(0.0, 0.0, z), normal=(0.0, 0.0, 1.0))
        u_ref = truths[sc_list[1].name]
        for v in range(0, cam.height, 60):
            guess = float(np.interp(v, np.nonzero(np.isfinite(u_ref))[0], u_ref[np.isfinite(u_ref)]))
            for g in np.arange(guess - 600.0, guess + 600.0, 12.0):
                uu = stripe_u_on_plane(cam, projector, plane, alpha, float(v), float(g))
                if np.isfinite(uu):
                    band.append(uu)
                    break
    search = (min(band) - 12.0, max(band) + 12.0)
    print(f"epipolar band of the line for 15-100 mm: u in [{search[0]:.0f}, {search[1]:.0f}]", flush=True)

    results: dict[tuple[str, str], list[dict]] = {}
    per_scene: dict[tuple[str, str, str], list[dict]] = {}
    times: dict[str, list[float]] = {m: [] for m in methods}
    times_band: list[float] = []
    default = LineDetectOptions().method
    for cname, ropt in CONDITIONS.items():
        for sc in sc_list:
            for seed in range(seeds):
                fp = render_pair(dev, projector, sc, np.random.default_rng(1000 + seed), ropt, camera=cam)
                for m in methods:
                    opt = LineDetectOptions(method=m)
                    det = detect_line(fp.pattern, weights, opt)
                    ev = evaluate(det, truths[sc.name])
                    results.setdefault((m, cname), []).append(ev)
                    per_scene.setdefault((m, cname, sc.name), []).append(ev)
                    if seed == 0:
                        times[m].append(time_detect(fp.pattern, weights, opt, runs))
                if seed == 0:
                    times_band.append(time_detect(fp.pattern, weights, LineDetectOptions(search_range=search), runs))
        print(f"  rendered and detected: {cname}", flush=True)

    head = f"{'method':<10s} {'condition':<14s} {'rms px':>7s} {'rms<1':>7s} {'cover':>6s} {'>1px':>7s} " \
           f"{'z':>6s} {'z<1':>6s}"
    print()
    print(head)
    print("-" * len(head))
    for m in methods:
        for cname in CONDITIONS:
            s = summarise(results[(m, cname)])
            print(f"{m:<10s} {cname:<14s} {s['rms']:7.3f} {s['rms_in']:7.3f} {s['cover']:6.3f} {s['out']:7.2%} "
                  f"{s['z']:6.2f} {s['z_in']:6.2f}")
    print()
    print("median detect_line time per HD frame (single thread):")
    for m in methods:
        print(f"  {m:<10s} {1e3 * statistics.median(times[m]):6.2f} ms  (frames: "
              f"{1e3 * min(times[m]):.2f}-{1e3 * max(times[m]):.2f} ms)")
    print(f"  {default + ' + band':<10s} {1e3 * statistics.median(times_band):6.2f} ms  (default method, search_range = "
          f"the 15-100 mm epipolar band)")
    if args.per_scene:
        print()
        print(f"{'method':<10s} {'condition':<14s} {'scene':<14s} {'rms px':>7s} {'cover':>6s} {'>1px':>7s} {'z':>6s}")
        for m in methods:
            for cname in CONDITIONS:
                for sc in sc_list:
                    s = summarise(per_scene[(m, cname, sc.name)])
                    print(f"{m:<10s} {cname:<14s} {sc.name:<14s} {s['rms']:7.3f} {s['cover']:6.3f} {s['out']:7.2%} "
                          f"{s['z']:6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
