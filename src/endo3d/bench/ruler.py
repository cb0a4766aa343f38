"""``endo3d bench ruler``: the endoscopic ruler against the simulator's ground truth.

Simulates the standard and adverse sets of the default HD device (cached in a work folder),
calibrates from the images alone, then measures: camera and laser calibration errors, line-centre
accuracy with and without speckle, distances of 2-25 mm on walls at 15-60 mm tilted up to 60 degrees
(with the seed's theoretical error next to the measured one per depth), polyp size classes, the
adverse set's honesty (errors against stated uncertainties, refusals), the flat virtual scale for
comparison, and the speed of a pattern frame to its 3D profile.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from endo3d.bench.sim import QUICK_ADVERSE, QUICK_STANDARD, BenchResult, bench_device, cores, size_label
from endo3d.geometry.error_model import depth_error_mm
from endo3d.io.images import read_image
from endo3d.io.outputs import claim_folder
from endo3d.patterns import line_pattern
from endo3d.sim.device import DeviceSpec, load_device
from endo3d.sim.scene import load_scene
from endo3d.sim.truth import stripe_point_on_row


@dataclass
class PairSample:
    scene: str
    depth_mm: float
    true_mm: float
    measured_mm: float | None
    sigma_mm: float | None
    refused: str | None
    flat_mm: float | None = None


@dataclass
class RulerBenchData:
    samples: list[PairSample] = field(default_factory=list)


def _ensure_set(work: Path, name: str, preset: str, seed: int, device: DeviceSpec, quick: bool, log) -> Path:
    from endo3d.sim.dataset import SimulateOptions, simulate_set

    out = work / (f"quick_{name}" if quick else name)
    scenes = (QUICK_STANDARD if preset == "standard" else QUICK_ADVERSE) if quick else ()
    marker = out / "set.json"
    if marker.exists():
        meta = json.loads(marker.read_text())
        if meta.get("preset") == preset and meta.get("seed") == seed and meta.get("image_size") == [
                device.camera.width, device.camera.height] and _scenes_current(out, preset, device, scenes):
            return out
    log(f"simulating the {preset} set")
    # the adverse set is measured with the standard set's calibration: it needs no views of its own
    views = (12, 9) if quick else (18, 14)
    if preset != "standard":
        views = (0, 0) if quick else views
    opts = SimulateOptions(preset=preset, seed=seed, n_camera_views=views[0], n_projector_views=views[1],
                           scenes=scenes, overwrite=True)
    return simulate_set(out, device, line_pattern(), opts)


def _scenes_current(out: Path, preset: str, device: DeviceSpec, names: tuple[str, ...] = ()) -> bool:
    """True when the cached set's scene files are the preset's scenes (``names`` of them, or all) as this
    version defines them (a changed preset must not be benchmarked on stale frames)."""
    from endo3d.sim.presets import preset_jobs

    for job in preset_jobs(preset, device.projector_model(line_pattern())):
        if names and job.scene.name not in names:
            continue
        f = out / "scenes" / job.scene.name / "scene.json"
        if not f.exists() or json.loads(f.read_text()) != json.loads(job.scene.model_dump_json()):
            return False
    return True


def _truth_points(dev: DeviceSpec, scene_dir: Path, uv: np.ndarray) -> np.ndarray:
    """True 3D line points (N, 3) at the rows of detected points uv (N, 2); NaN where none."""
    scene = load_scene(scene_dir / "scene.json")
    cam = dev.camera_model()
    proj = dev.projector_model(line_pattern())
    alpha = proj.pattern.stripes[0].alpha
    out = np.full((uv.shape[0], 3), np.nan)
    for i, (u, v) in enumerate(uv):
        _, X = stripe_point_on_row(cam, proj, scene, alpha, float(v), float(u))
        out[i] = X
    return out


def _pairs_for(profile, truth: np.ndarray, rng, n: int, lo_mm: float = 2.0, hi_mm: float = 25.0):
    idx = np.nonzero(profile.valid & np.isfinite(truth).all(axis=1))[0]
    if idx.size < 10:
        return []
    out = []
    for _ in range(40 * n):
        if len(out) >= n:
            break
        i, j = rng.choice(idx, 2, replace=False)
        d = float(np.linalg.norm(truth[j] - truth[i]))
        if lo_mm <= d <= hi_mm:
            out.append((int(i), int(j), d))
    return out


def run_ruler_bench(work: Path, quick: bool = False, progress=None) -> BenchResult:
    from endo3d.calib.system import calibrate_system
    from endo3d.io.system import save_system
    from endo3d.measure.overlay import flat_scale_distance_mm
    from endo3d.measure.pipeline import Ruler
    from endo3d.sim.render import RenderOptions, render_pair
    from endo3d.sim.scene import Plane, Scene

    log = progress or (lambda s: None)
    res = BenchResult()
    work = claim_folder(work, "bench")
    dev = bench_device(quick, 960)
    std = _ensure_set(work, "standard", "standard", 0, dev, quick, log)
    adv = _ensure_set(work, "adverse", "adverse", 0, dev, quick, log)
    dev_true = load_device(std / "device.json")  # ground truth: read by the bench only

    log("calibrating from the images")
    t0 = time.perf_counter()
    cal = calibrate_system(std / "calib", line_pattern())
    t_cal = time.perf_counter() - t0
    save_system(cal.system, work / ("quick_system.json" if quick else "system.json"))
    res.add("calibration", f"camera reprojection RMS ({cal.camera.model}, {len(cal.camera.accepted)} views)",
            cal.camera.rms_px, "px", "<= 0.1", cal.camera.rms_px <= 0.1)
    cam_true = dev_true.camera_model()
    g = cam_true.pixel_grid()[:: 97]
    rays = cam_true.unproject(g)
    uv_cal, _ = cal.camera.camera.project(rays)
    diff = np.linalg.norm(uv_cal - g, axis=1)
    res.add("calibration", "calibrated vs true camera, reprojection difference over the image (max)",
            float(np.nanmax(diff)), "px")
    for k, v in cal.laser.heldout_rms_mm.items():
        z = [s.points[:, 2] for s in cal.sheets if s.name in cal.laser.heldout_poses]
        zr = f"{min(map(np.min, z)):.0f}-{max(map(np.max, z)):.0f} mm" if z else ""
        tag = " (default)" if (k == "spline") == (cal.laser.default_method == "spline") and \
            (k == "spline" or k == cal.laser.surface_model) else ""
        res.add("calibration", f"laser held-out RMS vs the board-lifted points (board pose error included), "
                f"{k}{tag}, poses at {zr}", v, "mm")
    # the same held-out pixels against the simulator's truth (true camera ray on the true board plane)
    from endo3d.calib.laser import triangulate_spline, triangulate_surface
    from endo3d.geometry.projector import rotation_from_rotvec

    truth_poses = json.loads((std / "truth_calib.json").read_text())["projector_views"]
    cam_cal = cal.camera.camera
    errs_true: dict[str, list] = {"surface": [], "spline": []}
    for sh in cal.sheets:
        if sh.name not in cal.laser.heldout_poses:
            continue
        tp = truth_poses[int(sh.name)]
        R = rotation_from_rotvec(np.array(tp["rotvec_rad"]))
        tt = np.array(tp["t_mm"])
        ray = cam_true.unproject(sh.uv)
        n = R[:, 2]
        X_true = ray * ((n @ tt) / (ray @ n))[:, None]
        errs_true["surface"].append(np.linalg.norm(triangulate_surface(cam_cal, sh.uv, cal.laser.surface) - X_true, axis=1))
        if cal.laser.spline is not None:
            errs_true["spline"].append(np.linalg.norm(triangulate_spline(cam_cal, sh.uv, cal.laser.spline) - X_true,
                                                      axis=1))
    for k, v in errs_true.items():
        if v:
            e = np.concatenate(v)
            e = e[np.isfinite(e)]
            rms = float(np.sqrt(np.mean(e ** 2)))
            res.add("calibration", f"laser held-out triangulation RMS vs ground truth, {k} "
                    f"({'plane' if k == 'surface' else 'spline'} model)", rms, "mm", "<= 0.03", rms <= 0.03)
    res.add("calibration", "calibration time (camera + laser)", t_cal, "s")

    ruler = Ruler(cal.system)
    rng = np.random.default_rng(0)
    cam = cal.camera.camera
    f_px = float(cal.camera.camera.fx)
    baseline = float(np.linalg.norm(dev_true.projector.t_mm))

    # ---- line centre vs ground truth, without and with strong speckle (fresh renders of walls)
    log("line centre accuracy")
    proj_true = dev_true.projector_model(line_pattern())
    for label, opts in (("no speckle", RenderOptions(speckle=False)),
                        ("strong speckle (contrast 0.9)", RenderOptions(speckle_contrast=0.9))):
        errs = []
        for z, tilt in ((20.0, 0.0), (30.0, 0.0), (45.0, 0.0), (30.0, 40.0)):
            t = np.radians(tilt)
            plane = Plane(point=(0.0, 0.0, z), normal=(0.0, np.sin(t), np.cos(t)))
            sc = Scene(name="w", primitives=(plane,))
            fr = render_pair(dev_true, proj_true, sc, rng, opts, camera=cam_true)
            from endo3d.detect.line import detect_line
            det = detect_line(fr.pattern, ruler.weights, ruler.options.detect)
            v = np.nonzero(det.valid())[0][:: 3 if quick else 1]
            for i in v[::4]:
                u0, v0 = det.uv[i]
                ut, _ = stripe_point_on_row(cam_true, proj_true, sc, 0.0, float(v0), float(u0))
                if np.isfinite(ut):
                    errs.append(u0 - ut)
        e = np.array(errs)
        tgt = 0.1 if label == "no speckle" else 0.25
        rms = float(np.sqrt(np.mean(e ** 2))) if e.size else float("nan")
        res.add("detection", f"line centre vs truth, {label}, walls 20-45 mm ({e.size} points)", rms, "px",
                f"<= {tgt}", rms <= tgt)

    # ---- distances and depth on the standard set
    log("distances on the standard set")
    per_depth: dict[str, list] = {}
    samples: list[PairSample] = []
    along_z: list[float] = []  # along-surface error / stated sigma, on the flat walls (truth: the chord)
    along_refused = 0
    scene_dirs = sorted((std / "scenes").iterdir())
    n_pairs = 15 if quick else 40
    for d in scene_dirs:
        img = read_image(d / "pattern.png")
        prof = ruler.profile(img, str(d))
        truth = _truth_points(dev_true, d, prof.uv)
        ok = prof.valid & np.isfinite(truth).all(axis=1)
        if ok.sum() < 10:
            continue
        dz = prof.points[ok, 2] - truth[ok, 2]
        zmed = float(np.median(truth[ok, 2]))
        per_depth.setdefault(d.name, []).append((zmed, float(np.sqrt(np.mean(dz ** 2)))))
        for i, j, dist in _pairs_for(prof, truth, rng, n_pairs):
            m = ruler.measure(prof, prof.uv[i], prof.uv[j])
            flat = flat_scale_distance_mm(cam, prof.uv[i], prof.uv[j], float(prof.points[(i + j) // 2, 2])
                                          if np.isfinite(prof.points[(i + j) // 2, 2]) else zmed)
            samples.append(PairSample(d.name, zmed, dist, m.distance_mm, m.uncertainty_mm, m.refused, flat))
            if m.refused is None and (d.name.startswith("plane") or d.name.startswith("tilted")):
                if m.along_surface_mm is None:
                    along_refused += 1
                else:
                    along_z.append((m.along_surface_mm - dist) / m.along_uncertainty_mm)
    meas = [s for s in samples if s.measured_mm is not None]
    e = np.array([s.measured_mm - s.true_mm for s in meas])
    rel = np.array([1 - abs(s.measured_mm - s.true_mm) / s.true_mm for s in meas])
    res.add("distances", f"2-25 mm distances, standard set, {len(meas)} pairs on {len(per_depth)} scenes: RMS error",
            float(np.sqrt(np.mean(e ** 2))), "mm", "<= 0.1", float(np.sqrt(np.mean(e ** 2))) <= 0.1)
    res.add("distances", "relative accuracy (mean of 1 - |error| / distance)", float(100 * np.mean(rel)), "%",
            ">= 98", float(100 * np.mean(rel)) >= 98)
    res.add("distances", "refused on the standard set", float(len(samples) - len(meas)), "pairs")
    # the simulator's light sheet is an exact plane: wherever a refusal names the depth range alone,
    # the model held and the refusal was the calibration's boards', not the model's limit
    n_range = sum(1 for s in samples if s.refused and "depth range" in s.refused)
    res.add("distances", "refused for the depth range alone (the plane holds at every depth)", float(n_range),
            "pairs", "0", n_range == 0)
    if along_z:
        share = 100 * float(np.mean(np.abs(along_z) <= 2.0))
        res.add("distances", f"along the surface on the flat walls ({len(along_z)} pairs, {along_refused} refused): "
                "within 2 stated sigmas", share, "%", ">= 95", share >= 95)
    depth_series = res.series.setdefault("ruler_depth", [])
    for name, vals in sorted(per_depth.items(), key=lambda kv: kv[1][0][0]):
        z, rms = vals[0]
        theory = float(depth_error_mm(z, baseline, f_px, 0.1))
        res.add("depth", f"{name}: depth RMS at {z:.0f} mm (seed eq. 2.12 with 0.1 px: {theory:.3f} mm)", rms, "mm")
        depth_series.append({"scene": name, "depth_mm": z, "rms_mm": rms})
    zz = np.linspace(10.0, 60.0, 51)
    res.series["ruler_theory"] = [{"depth_mm": float(z), "sigma_mm": float(depth_error_mm(z, baseline, f_px, 0.1))}
                                  for z in zz]
    res.series["ruler_pairs"] = [{"scene": q.scene, "depth_mm": q.depth_mm, "true_mm": q.true_mm,
                                  "measured_mm": q.measured_mm, "sigma_mm": q.sigma_mm} for q in meas]
    tilt = [s for s in meas if "tilted" in s.scene or "lumen" in s.scene]
    if tilt:
        e3 = np.array([abs(s.measured_mm - s.true_mm) / s.true_mm for s in tilt])
        ef = np.array([abs(s.flat_mm - s.true_mm) / s.true_mm for s in tilt if s.flat_mm is not None])
        res.add("virtual scale", f"tilted and curved walls ({len(tilt)} pairs): 3D-aware scale mean error",
                float(100 * np.mean(e3)), "%")
        res.add("virtual scale", "same pairs: flat virtual scale (wall assumed facing the camera) mean error",
                float(100 * np.mean(ef)), "%")

    # ---- polyps
    log("polyp sizing")
    wrong = 0
    n_polyps = 0
    n_free = 0
    false_props: list[str] = []
    for d in scene_dirs:
        sc = json.loads((d / "scene.json").read_text())
        if not sc.get("polyps"):
            n_free += 1
            p = ruler.polyp(ruler.profile(read_image(d / "pattern.png"), str(d)))
            if p.found:
                false_props.append(f"{d.name} ({p.size_mm:.1f} mm)")
            continue
        true = sc["polyps"][0]["diameter_mm"]
        prof = ruler.profile(read_image(d / "pattern.png"), str(d))
        p = ruler.polyp(prof)
        n_polyps += 1
        size = p.size_mm if p.found else float("nan")
        cls = lambda x: int(np.searchsorted([5.0, 10.0, 20.0], x, side="right"))  # noqa: E731
        bad = (not p.found) or cls(size) != cls(true)
        wrong += int(bad)
        res.add("polyps", f"{d.name}: proposed size (true {true:g} mm)" + ("" if p.found else f" [{p.reason}]"),
                size, "mm", "same class", not bad)
        res.series.setdefault("polyps", []).append({"scene": d.name, "true_mm": true, "measured_mm": p.size_mm if p.found
                                                    else None, "sigma_mm": p.uncertainty_mm if p.found else None})
    res.add("polyps", f"misclassified at 5/10/20 mm, clean set ({n_polyps} polyps)", float(wrong), "polyps", "0",
            wrong == 0)
    sized = [q for q in res.series.get("polyps", []) if q["measured_mm"] is not None]
    if sized:
        # the clinical figures of polyp-sizing studies: relative accuracy and the share misclassified
        ra = 100 * float(np.mean([1 - abs(q["measured_mm"] - q["true_mm"]) / q["true_mm"] for q in sized]))
        res.add("clinical", f"polyp size relative accuracy (mean of 1 - |error| / size, {len(sized)} sized)", ra, "%")
    if n_polyps:
        res.add("clinical", "polyps misclassified at 5 / 10 / 20 mm (not sized counts as misclassified)",
                100 * wrong / n_polyps, "%", "0", wrong == 0)
    res.add("polyps", f"polyps proposed on the {n_free} polyp-free scenes"
            + (f" [{', '.join(false_props)}]" if false_props else ""), float(len(false_props)), "scenes")

    # ---- adverse set: honesty of the stated uncertainty
    log("adverse set")
    adv_samples: list[PairSample] = []
    for d in sorted((adv / "scenes").iterdir()):
        prof = ruler.profile(read_image(d / "pattern.png"), str(d))
        truth = _truth_points(dev_true, d, prof.uv)
        for i, j, dist in _pairs_for(prof, truth, rng, n_pairs):
            m = ruler.measure(prof, prof.uv[i], prof.uv[j])
            adv_samples.append(PairSample(d.name, 0.0, dist, m.distance_mm, m.uncertainty_mm, m.refused))
    ma = [s for s in adv_samples if s.measured_mm is not None]
    viol = [s for s in ma if abs(s.measured_mm - s.true_mm) > 3 * s.sigma_mm]
    res.add("adverse", f"distances reported ({len(ma)} of {len(adv_samples)} pairs; refused {len(adv_samples) - len(ma)})",
            float(len(ma)), "pairs")
    res.add("adverse", "reported distances off by more than 3 stated sigmas", float(len(viol)), "pairs", "0",
            len(viol) == 0)
    if ma:
        ea = np.array([s.measured_mm - s.true_mm for s in ma])
        res.add("adverse", "RMS error of the reported distances", float(np.sqrt(np.mean(ea ** 2))), "mm")

    # ---- speed: HD pattern frame to 3D profile, one core
    log("speed")
    img = read_image(std / "scenes" / "polyp_cap_8mm" / "pattern.png")
    times = []
    with cores(1):
        ruler.profile(img)
        for _ in range(10 if quick else 30):
            t0 = time.perf_counter()
            ruler.profile(img)
            times.append(time.perf_counter() - t0)
    t_ms = 1e3 * float(np.median(times))
    hd = size_label(dev) == "HD"
    res.add("speed", f"{size_label(dev)} pattern frame to 3D profile (median, one core)", t_ms, "ms",
            "<= 3" if hd else "", (t_ms <= 3.0) if hd else None)
    return res
