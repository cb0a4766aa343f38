"""``endo3d bench 3d``: the 3D endoscope's targets, for both coded patterns, on the standard and adverse sets.

For each pattern (direct, De Bruijn) a capture set is simulated (cached in the work folder), the
device is calibrated from its own ``calib/`` images, and every scene's pattern frame is reconstructed.
Against the simulator's ground truth (``depth.npy``, read here only):

* well-positioned points (the seed's robustness measure): share of the 3D points within 0.5 mm of
  the true surface point on the same camera ray;
* depth RMS on the frontal wall at 30 mm;
* wrongly identified stripes: tracks whose decoded stripe is not the one the true surface point lies
  on (counted per point and per track);
* coverage: share of the detected stripe points that lie on a true stripe *within the calibrated
  depth range* and give a 3D point;
* on the adverse set: the share within 0.5 mm and the points more than 2 mm off with a confidence of
  0.9 or more;
* speed: pattern frame to point cloud, and with the dense depth map, on one core: the median of 21
  frames after 3 warm-up frames (3 after 1 with ``--quick``).

Pixels at a depth edge of the true depth map (over 0.5 mm across 3 x 3 pixels) are left out of the
comparison: the true point of such a pixel is ambiguous.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from endo3d.bench.sim import QUICK_ADVERSE, QUICK_STANDARD, BenchResult, bench_device, cores, size_label
from endo3d.geometry.error_model import depth_error_mm
from endo3d.io.images import read_image
from endo3d.io.outputs import claim_folder
from endo3d.patterns import builtin_pattern
from endo3d.sim.device import load_device

PATTERNS = ("direct", "debruijn")


def _ensure_set(work: Path, pattern: str, preset: str, quick: bool, log) -> Path:
    from endo3d.sim.dataset import SimulateOptions, simulate_set

    dev = bench_device(quick, 1280)
    out = work / f"{'quick_' if quick else ''}3d_{pattern}_{preset}"
    if (out / "set.json").exists():
        meta = json.loads((out / "set.json").read_text())
        if meta.get("preset") == preset and meta.get("image_size") == [dev.camera.width, dev.camera.height]:
            return out
    log(f"simulating the {pattern} {preset} set")
    scenes = (QUICK_STANDARD if preset == "standard" else QUICK_ADVERSE) if quick else ()
    # the adverse set is reconstructed with the standard set's calibration: it needs no views of its own
    views = (12, 16) if quick else (18, 20)
    if preset != "standard" and quick:
        views = (0, 0)
    opts = SimulateOptions(preset=preset, seed=0, n_camera_views=views[0], n_projector_views=views[1], scenes=scenes,
                           overwrite=True)
    return simulate_set(out, dev, builtin_pattern(pattern), opts)


def _ensure_system(work: Path, pattern: str, std: Path, quick: bool, log):
    from endo3d.calib.system import CalibrateOptions, calibrate_system
    from endo3d.io.system import load_system, save_system

    f = work / f"{'quick_' if quick else ''}3d_{pattern}_system.json"
    pat = builtin_pattern(pattern)
    if f.exists():
        try:
            return load_system(f, pat), None
        except Exception:  # noqa: BLE001 - stale or other version: recalibrate
            pass
    log(f"calibrating the {pattern} device")
    t = time.perf_counter()
    res = calibrate_system(std / "calib", pat, CalibrateOptions())
    save_system(res.system, f)
    return res.system, time.perf_counter() - t


def _edge_free(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    import cv2

    d = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    rng = cv2.dilate(d, k) - cv2.erode(d, k)
    H, W = depth.shape
    ui = np.clip(np.round(uv[:, 0]).astype(int), 0, W - 1)
    vi = np.clip(np.round(uv[:, 1]).astype(int), 0, H - 1)
    return (rng[vi, ui] <= 0.5) & np.isfinite(depth[vi, ui])


def _mirrored(rec, true_projector) -> bool:
    """True when the calibrated projector's x axis is opposite to the true one (its stripes named in
    mirror order: the same light, the other of a centrosymmetric pattern's two equal namings)."""
    if rec.system.projector is None:
        return False
    x_cal = rec.system.projector.to_projector().R_cam_from_proj[:, 0]
    return float(x_cal @ true_projector.R_cam_from_proj[:, 0]) < 0


def evaluate_frame(rec, dev, pattern, scene_dir: Path) -> dict:
    """Accuracy figures of one reconstructed scene against its ground truth."""
    from endo3d.detect.stripes import detect_stripes
    from endo3d.sim.truth import stripe_index_at_pixels

    img = read_image(scene_dir / "pattern.png")
    depth = np.load(scene_dir / "depth.npy")
    cam = dev.camera_model()
    proj = dev.projector_model(pattern)
    r = rec.reconstruct(img, str(scene_dir))
    out = {"scene": scene_dir.name, "refused": r.refused, "n_points": int(r.points.shape[0])}
    # the detected stripe points that a perfect decoder would turn into 3D points: on a true
    # stripe, within the calibrated depth range, away from depth edges
    det = detect_stripes(img, rec.weights, rec.options.detect)
    ti, TX = stripe_index_at_pixels(cam, proj, depth, det.uv)
    z0, z1 = rec.system.depth_range_mm
    lit = (ti >= 0) & _edge_free(depth, det.uv) & (TX[:, 2] >= z0) & (TX[:, 2] <= z1)
    out["n_lit"] = int(lit.sum())
    if r.refused or r.points.shape[0] == 0:
        out.update(within=np.nan, n_eval=0, wrong_points=0, wrong_tracks=0, coverage=0.0, high_conf_2mm=0,
                   off_2mm=0, rms_dz=np.nan, confidence=np.zeros(0), good=np.zeros(0, bool))
        return out
    ok = _edge_free(depth, r.uv)
    t_idx, X = stripe_index_at_pixels(cam, proj, depth, r.uv)
    err = np.linalg.norm(r.points - X, axis=1)
    ids = np.array([s.id for s in pattern.stripes])
    if _mirrored(rec, proj):
        # a centrosymmetric pattern looks the same turned by 180 degrees about the projector's axis:
        # the calibration names the stripes by convention from the camera toward the projector (see
        # calib.coded.bootstrap_projector), the mirror of the design's names for a projector at -x
        ids = ids[::-1]
    wrong = ok & (t_idx >= 0) & (ids[np.maximum(t_idx, 0)] != r.stripe_id)
    e = err[ok]
    dz = (r.points[:, 2] - X[:, 2])[ok]
    inr = ok & (X[:, 2] >= z0) & (X[:, 2] <= z1)
    out.update(
        within=float(np.mean(e < 0.5)) if e.size else np.nan, n_eval=int(ok.sum()),
        wrong_points=int(wrong.sum()),
        wrong_tracks=int(np.unique(np.c_[r.stripe_id[wrong], np.round(r.uv[wrong, 0] / 50)], axis=0).shape[0])
        if wrong.any() else 0,
        coverage=float(min(1.0, inr.sum() / max(lit.sum(), 1))),
        high_conf_2mm=int(((err > 2.0) & ok & (r.confidence >= 0.9)).sum()),
        off_2mm=int(((err > 2.0) & ok & (r.confidence > 0.5)).sum()),
        rms_dz=float(np.sqrt(np.mean(dz[np.abs(dz) < 0.5] ** 2))) if np.any(np.abs(dz) < 0.5) else np.nan,
        median_depth=float(np.median(X[ok, 2])) if ok.any() else np.nan,
        # per evaluated point, for the reliability of the confidence
        confidence=r.confidence[ok].astype(np.float64), good=e < 0.5,
    )
    return out


def add_reliability(res: BenchResult, sec: str, label: str, frames: list[dict]) -> None:
    """The reliability of the points' confidence over ``frames`` (:func:`evaluate_frame`'s rows): the
    gap between confidence and the share within 0.5 mm, its rows and its series for the plot."""
    from endo3d.reconstruct.confidence import reliability

    c = np.concatenate([r["confidence"] for r in frames] or [np.zeros(0)])
    g = np.concatenate([r["good"] for r in frames] or [np.zeros(0, bool)])
    rel = reliability(c, g)
    res.add(sec, "confidence reliability: |confidence - share within 0.5 mm|, over the points "
                 f"({c.size} points, {label})", rel.ece, "", "<= 0.05", bool(rel.ece <= 0.05))
    res.add(sec, "  the same, averaged over the bins of >= 100 points", rel.mean_gap, "")
    res.series.setdefault("reliability", []).extend(
        {"set": f"{sec}: {label}", "lo": float(rel.edges[i]), "hi": float(rel.edges[i + 1]),
         "confidence": float(rel.mean_confidence[i]), "within": float(rel.frequency[i]), "count": int(rel.count[i])}
        for i in range(rel.count.size) if np.isfinite(rel.frequency[i]))


def run_3d_bench(work: Path, quick: bool = False, progress=None, patterns=None) -> BenchResult:
    """The 3D endoscope's bench table (see the module docstring); ``--quick``: the direct pattern only
    (the default), at 1280x720, on a few scenes."""
    from endo3d.reconstruct.pipeline import Reconstructor

    log = progress or (lambda s: None)
    work = claim_folder(work, "bench")
    res = BenchResult()
    for pname in patterns or (("direct",) if quick else PATTERNS):
        pat = builtin_pattern(pname)
        std = _ensure_set(work, pname, "standard", quick, log)
        adv = _ensure_set(work, pname, "adverse", quick, log)
        sysf, t_cal = _ensure_system(work, pname, std, quick, log)
        dev = load_device(std / "device.json")
        sec = f"3d {pname}"
        if sysf.projector is not None:
            P = sysf.projector.to_projector()
            Pt = dev.projector_model(pat)
            res.add(sec, "calibrated projector centre vs truth", float(np.linalg.norm(P.centre_cam - Pt.centre_cam)),
                    "mm")
        held = {k.replace("stripes_heldout_rms_mm_", ""): v for k, v in sysf.quality.items()
                if k.startswith("stripes_heldout_rms_mm_")}
        for k, v in held.items():
            res.add(sec, f"calibration: held-out triangulation RMS, {k} method"
                    + (" (default)" if k == sysf.quality.get("stripes_default_method") else ""), float(v), "mm")
        res.add(sec, "calibrated depth range", float(sysf.depth_range_mm[1] - sysf.depth_range_mm[0]), "mm",
                f"{sysf.depth_range_mm[0]:.1f}-{sysf.depth_range_mm[1]:.1f}")
        rec = Reconstructor(sysf, pat)
        rows = {}
        for label, folder in (("standard", std), ("adverse", adv)):
            log(f"{pname}: reconstructing the {label} set")
            rows[label] = [evaluate_frame(rec, dev, pat, d) for d in sorted((folder / "scenes").iterdir())]
        st = [r for r in rows["standard"] if not r["refused"]]
        n_eval = sum(r["n_eval"] for r in st)
        within = sum(r["within"] * r["n_eval"] for r in st if r["n_eval"]) / max(n_eval, 1)
        res.add(sec, f"clean scenes: well-positioned points (within 0.5 mm), {len(st)} scenes", 100 * within, "%",
                ">= 99", 100 * within >= 99)
        p30 = next((r for r in rows["standard"] if r["scene"] == "plane_30mm"), None)
        if p30 is not None:
            res.add(sec, "depth RMS on the wall at 30 mm", p30["rms_dz"], "mm", "<= 0.1",
                    bool(np.isfinite(p30["rms_dz"]) and p30["rms_dz"] <= 0.1))
        wp = sum(r["wrong_points"] for r in st)
        wt = sum(r["wrong_tracks"] for r in st)
        res.add(sec, f"clean scenes: wrongly identified stripe points ({wt} track pieces)", float(wp), "points", "0",
                wp == 0)
        n_lit = sum(r["n_lit"] for r in rows["standard"])
        cov = sum(r["coverage"] * r["n_lit"] for r in rows["standard"]) / max(n_lit, 1)
        res.add(sec, "clean scenes: coverage of the lit stripe points in range", 100 * cov, "%", ">= 90",
                100 * cov >= 90)
        refused = [r["scene"] for r in rows["standard"] if r["refused"]]
        res.add(sec, "clean scenes refused" + (f" ({', '.join(refused)})" if refused else ""), float(len(refused)),
                "scenes")
        # depth error per depth, next to the seed's eq. 2.12 for this device (as for the ruler)
        res.series.setdefault("3d_depth", []).extend(
            {"pattern": pname, "scene": r["scene"], "depth_mm": r["median_depth"], "rms_mm": r["rms_dz"]}
            for r in st if np.isfinite(r.get("median_depth", np.nan)) and np.isfinite(r["rms_dz"]))
        if "3d_theory" not in res.series:
            base = float(np.linalg.norm(dev.projector.t_mm))
            f_px = float(sysf.camera.fx)
            res.series["3d_theory"] = [{"depth_mm": float(z), "sigma_mm": float(depth_error_mm(z, base, f_px, 0.1))}
                                       for z in np.linspace(10.0, 60.0, 51)]
        res.series.setdefault("3d_scenes", []).extend(
            {"pattern": pname, "scene": r["scene"], "within": r["within"], "coverage": r["coverage"],
             "wrong_points": r["wrong_points"]} for r in rows["standard"] if not r["refused"])
        for r in rows["standard"]:
            if not r["refused"]:
                res.add(sec, f"  {r['scene']}: within 0.5 mm / coverage / wrong points", 100 * r["within"], "%",
                        f"{100 * r['coverage']:.0f} % / {r['wrong_points']}")
        ad = [r for r in rows["adverse"] if not r["refused"]]
        n_ad = sum(r["n_eval"] for r in ad)
        within_ad = sum(r["within"] * r["n_eval"] for r in ad if r["n_eval"]) / max(n_ad, 1)
        res.add(sec, f"adverse scenes: within 0.5 mm ({len(ad)} of {len(rows['adverse'])} reconstructed)",
                100 * within_ad, "%", ">= 97", 100 * within_ad >= 97)
        hc = sum(r["high_conf_2mm"] for r in ad)
        res.add(sec, "adverse scenes: points more than 2 mm off with confidence >= 0.9", float(hc), "points", "0",
                hc == 0)
        off = sum(r["off_2mm"] for r in st + ad)
        res.add(sec, "all scenes: points more than 2 mm off with confidence > 0.5", float(off), "points", "0", off == 0)
        add_reliability(res, sec, "clean and adverse scenes", st + ad)
        # speed, one core
        log(f"{pname}: speed")
        img = read_image(std / "scenes" / "polyp_cap_8mm" / "pattern.png")
        # steady state, as in a stream of frames: a few frames (with their dense maps) first, then
        # the median of many, which a shared machine's bursts of load do not move
        n, n_warm = (3, 1) if quick else (21, 3)
        ts, td = [], []
        with cores(1):
            for _ in range(n_warm):
                rec.dense(rec.reconstruct(img))
            for _ in range(n):
                t0 = time.perf_counter()
                r = rec.reconstruct(img)
                t1 = time.perf_counter()
                rec.dense(r)
                t2 = time.perf_counter()
                ts.append(t1 - t0)
                td.append(t2 - t0)
        hd = size_label(dev) == "HD"
        res.add(sec, f"{size_label(dev)} pattern frame to point cloud (median, one core)", 1e3 * float(np.median(ts)),
                "ms", "<= 10" if hd else "", (float(np.median(ts)) <= 0.010) if hd else None)
        res.add(sec, "with the dense depth map (median, one core)", 1e3 * float(np.median(td)), "ms",
                "<= 20" if hd else "", (float(np.median(td)) <= 0.020) if hd else None)
    return res
