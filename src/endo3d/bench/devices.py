"""``endo3d bench devices``: the 3D endoscope on devices drawn at random, each calibrated from its own images.

The other benches run the default device, which the code was developed on. Here devices are drawn
by :func:`endo3d.sim.device.random_device` (lens model and field of view, distortion, resolution,
baseline on either side, projector tilts and offsets, laser wavelength, speckle, blur, noise; seeds
1, 2, ...): for each, a capture set is simulated (cached in the work folder), the device is
calibrated from its ``calib/`` images alone with the direct pattern, and clean and adverse scenes
are reconstructed. The figures are those of ``endo3d bench 3d`` (:func:`endo3d.bench.threed.evaluate_frame`)
per device, and their spread over the devices: the worst device against the targets.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from endo3d.bench.sim import BenchResult
from endo3d.io.outputs import claim_folder
from endo3d.patterns import builtin_pattern
from endo3d.sim.device import load_device, random_device

#: Scenes of each device's set (full bench; ``--quick``: the first two of each).
DEVICE_STANDARD = ("plane_30mm", "tilted_30deg", "tilted_60deg", "lumen_along", "polyp_cap_8mm", "polyp_lumen_13mm")
DEVICE_ADVERSE = ("adverse_plane_30mm", "adverse_polyp_cap_8mm", "adverse_lumen_along")


def _ensure_device_set(work: Path, seed: int, preset: str, quick: bool, log) -> Path:
    from endo3d.sim.dataset import SimulateOptions, simulate_set

    out = work / f"{'quick_' if quick else ''}device_{seed}_{preset}"
    dev = random_device(np.random.default_rng(seed), (640, 360) if quick else None)
    if (out / "set.json").exists() and (out / "device.json").exists():
        meta = json.loads((out / "set.json").read_text())
        if meta.get("preset") == preset and load_device(out / "device.json") == dev:
            return out
    scenes = DEVICE_STANDARD if preset == "standard" else DEVICE_ADVERSE
    views = ((12, 16) if quick else (16, 20)) if preset == "standard" else (0, 0)
    log(f"device {seed} ({dev.name}): simulating the {preset} set")
    opts = SimulateOptions(preset=preset, seed=seed, n_camera_views=views[0], n_projector_views=views[1],
                           scenes=scenes[:2] if quick else scenes, overwrite=True)
    return simulate_set(out, dev, builtin_pattern("direct"), opts)


def run_devices_bench(work: Path, quick: bool = False, progress=None, n_devices: int | None = None) -> BenchResult:
    """The bench table of devices drawn at random (see the module docstring): 6 devices (2 at
    640x360 with ``--quick``)."""
    from endo3d.bench.threed import add_reliability, evaluate_frame
    from endo3d.calib.system import CalibrateOptions, calibrate_system
    from endo3d.io.errors import InputError
    from endo3d.io.system import load_system, save_system
    from endo3d.reconstruct.pipeline import Reconstructor

    log = progress or (lambda s: None)
    work = claim_folder(work, "bench")
    res = BenchResult()
    pat = builtin_pattern("direct")
    sec = "3d random devices"
    n = n_devices or (2 if quick else 6)
    per_device = []
    frames = []  # every reconstructed scene of every device, for the confidence's reliability
    for seed in range(1, n + 1):
        std = _ensure_device_set(work, seed, "standard", quick, log)
        adv = _ensure_device_set(work, seed, "adverse", quick, log)
        dev = load_device(std / "device.json")
        f = work / f"{'quick_' if quick else ''}device_{seed}_system.json"
        try:
            sysf = load_system(f, pat)
        except Exception:  # noqa: BLE001 - not there yet, stale or another version: calibrate
            log(f"device {seed}: calibrating")
            try:
                sysf = calibrate_system(std / "calib", pat, CalibrateOptions()).system
            except InputError as err:
                res.add(sec, f"device {seed} ({dev.name}): calibration refused: {err}", 0.0, "", "calibrated", False)
                per_device.append({"seed": seed, "name": dev.name, "calibrated": False})
                continue
            save_system(sysf, f)
        rec = Reconstructor(sysf, pat)
        log(f"device {seed}: reconstructing")
        rows = {label: [evaluate_frame(rec, dev, pat, d) for d in sorted((folder / "scenes").iterdir())]
                for label, folder in (("standard", std), ("adverse", adv))}
        fig = {"seed": seed, "name": dev.name, "calibrated": True,
               "depth_range_mm": list(sysf.depth_range_mm),
               "pairs_used": f"{sysf.quality.get('stripe_pairs_used')} of {sysf.quality.get('stripe_pairs')}"}
        for label, rs in rows.items():
            n_lit = sum(r["n_lit"] for r in rs)
            ok = [r for r in rs if not r["refused"]]
            n_eval = sum(r["n_eval"] for r in ok)
            fig[label] = {
                "coverage": sum(r["coverage"] * r["n_lit"] for r in rs) / max(n_lit, 1),
                "within": sum(r["within"] * r["n_eval"] for r in ok if r["n_eval"]) / max(n_eval, 1),
                "wrong_points": int(sum(r["wrong_points"] for r in ok)),
                "high_conf_2mm": int(sum(r["high_conf_2mm"] for r in ok)),
                "refused": [r["scene"] for r in rs if r["refused"]],
                "scenes": {r["scene"]: round(100 * r["coverage"], 1) for r in rs},
            }
        fig["off_2mm"] = int(sum(r["off_2mm"] for rs in rows.values() for r in rs if not r["refused"]))
        frames.extend(r for rs in rows.values() for r in rs if not r["refused"])
        per_device.append(fig)
        s, a = fig["standard"], fig["adverse"]
        z0, z1 = fig["depth_range_mm"]
        res.add(sec, f"device {seed} ({dev.name}, {z0:.0f}-{z1:.0f} mm, pairs {fig['pairs_used']}): clean coverage "
                     f"/ within 0.5 mm / wrong points", 100 * s["coverage"], "%",
                f"{100 * s['within']:.2f} % / {s['wrong_points']}")
        res.add(sec, f"device {seed}: adverse coverage / within 0.5 mm / confident points > 2 mm off",
                100 * a["coverage"], "%", f"{100 * a['within']:.2f} % / {a['high_conf_2mm']}")
    res.series["devices"] = per_device
    done = [d for d in per_device if d["calibrated"]]
    res.add(sec, "devices calibrated from their own images", float(len(done)), "devices", f"{n}", len(done) == n)
    if done:
        cov = np.array([d["standard"]["coverage"] for d in done])
        res.add(sec, "clean coverage over the devices: worst (median)", 100 * float(cov.min()), "%",
                f">= 85 (median {100 * float(np.median(cov)):.1f})", bool(cov.min() >= 0.85))
        cov_a = np.array([d["adverse"]["coverage"] for d in done])
        res.add(sec, "adverse coverage over the devices: worst (median)", 100 * float(cov_a.min()), "%",
                f">= 60 (median {100 * float(np.median(cov_a)):.1f})", bool(cov_a.min() >= 0.60))
        w = np.array([d["standard"]["within"] for d in done])
        res.add(sec, "clean points within 0.5 mm: worst device", 100 * float(w.min()), "%", ">= 99",
                bool(w.min() >= 0.99))
        wa = np.array([d["adverse"]["within"] for d in done])
        res.add(sec, "adverse points within 0.5 mm: worst device", 100 * float(wa.min()), "%", ">= 97",
                bool(wa.min() >= 0.97))
        wp = sum(d["standard"]["wrong_points"] for d in done)
        res.add(sec, "clean scenes: wrongly identified stripe points, all devices", float(wp), "points", "0", wp == 0)
        hc = sum(d["adverse"]["high_conf_2mm"] for d in done)
        res.add(sec, "adverse: points > 2 mm off with confidence >= 0.9, all devices", float(hc), "points", "0",
                hc == 0)
        off = sum(d["off_2mm"] for d in done)
        res.add(sec, "all scenes: points > 2 mm off with confidence > 0.5, all devices", float(off), "points", "0",
                off == 0)
        add_reliability(res, sec, "all devices, clean and adverse", frames)
    return res
