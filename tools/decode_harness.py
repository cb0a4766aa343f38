"""Equivalence and speed harness of the stripe decoder (developer tool, not part of the package).

The reference is the plain NumPy decoder kept in the package, :mod:`endo3d.decode.reference`
(the CI tests compare it with the kernels on a few small frames; this runs many larger ones).

``render OUT``: renders a varied set of pattern frames with the simulator (both coded patterns, the
standard and adverse scene presets, several devices), detects their stripes and saves, per frame,
the detection and the reference decoder's output to ``OUT/NNN_*.npz``.

``compare OUT``: decodes every saved detection with ``endo3d.decode`` and checks that labels and
reasons are identical and floats equal within 1e-9 relative to the saved reference output;
``--time`` also times the reference and the new decoder on each frame, side by side (median over
``--repeat`` runs of each).

Run with ``PYTHONPATH=src`` from the repository, e.g. ``NUMBA_NUM_THREADS=1 python
tools/decode_harness.py compare /tmp/decode_ref --time``.
"""

from __future__ import annotations

import argparse
import collections
import json
import time
from pathlib import Path

import numpy as np

DECODED_FIELDS = ("stripe", "stripe_id", "confidence", "reason", "track_label", "track_score",
                  "track_posterior", "track_reason", "track_best")
EXACT = ("stripe", "stripe_id", "reason", "track_label", "track_reason", "track_best")
DET_FIELDS = ("uv", "sigma_px", "amplitude", "width_px", "segment", "track", "scatter_px")


def reference_decoder():
    """The plain NumPy decoder, :mod:`endo3d.decode.reference`."""
    from endo3d.decode import reference

    return reference


def devices():
    from endo3d.sim.device import default_device, other_device

    hd = default_device()
    other = other_device()
    wide = hd.model_copy(update=dict(
        name="hd-blue-8mm",
        projector=hd.projector.model_copy(update=dict(t_mm=(8.0, -0.5, 0.3), rotvec_rad=(0.0, -0.25, 0.01))),
        laser=hd.laser.model_copy(update=dict(wavelength_nm=450.0))))
    return {"hd": hd, "other720": other, "hd_blue_8mm": wide, "half_hd": hd.scaled(960, 540)}


def render(out: Path, quick: bool) -> None:
    from endo3d.decode import CodedModel
    from endo3d.detect.line import laser_weights_from_wavelength
    from endo3d.detect.stripes import detect_stripes
    from endo3d.patterns import builtin_pattern
    from endo3d.sim.presets import preset_jobs
    from endo3d.sim.render import render_pair

    ref_decode = reference_decoder()

    out.mkdir(parents=True, exist_ok=True)
    plan = [("hd", "standard"), ("hd", "adverse"), ("other720", "standard"), ("other720", "adverse"),
            ("hd_blue_8mm", "adverse"), ("half_hd", "standard")]
    if quick:
        plan = plan[:2]
    n = 0
    for dev_name, preset in plan:
        dev = devices()[dev_name]
        cam = dev.camera_model()
        for pname in ("direct", "debruijn"):
            pat = builtin_pattern(pname)
            proj = dev.projector_model(pat)
            model = CodedModel(cam, proj, pat, 1.0, (15.0, 60.0))
            jobs = preset_jobs(preset, proj)
            if dev_name in ("hd_blue_8mm", "half_hd", "other720") and preset == "standard":
                jobs = jobs[::3]
            for j, job in enumerate(jobs):
                t0 = time.perf_counter()
                fr = render_pair(dev, proj, job.scene, np.random.default_rng(1000 + j), job.options)
                det = detect_stripes(fr.pattern, laser_weights_from_wavelength(dev.laser.wavelength_nm))
                dec = ref_decode.decode_stripes(det, model)
                name = f"{n:03d}_{dev_name}_{pname}_{job.scene.name}"
                np.savez_compressed(
                    out / f"{name}.npz",
                    meta=json.dumps({"device": dev_name, "pattern": pname, "preset": preset, "scene": job.scene.name,
                                     "depth_range_mm": [15.0, 60.0]}),
                    noise=det.noise, n_tracks=det.n_tracks,
                    **{f"det_{k}": getattr(det, k) for k in DET_FIELDS},
                    **{f"ref_{k}": getattr(dec, k) for k in DECODED_FIELDS})
                print(f"{name}: {det.uv.shape[0]} peaks, {det.n_tracks} tracks, {dec.n_identified_tracks} identified "
                      f"({time.perf_counter() - t0:.1f} s)", flush=True)
                n += 1


def load(out: Path):
    """(name, meta, detection, reference outputs) of every saved frame."""
    from endo3d.detect.stripes import StripeDetection

    for f in sorted(out.glob("*.npz")):
        z = np.load(f)
        det = StripeDetection(**{k: z[f"det_{k}"] for k in DET_FIELDS}, noise=float(z["noise"]),
                              n_tracks=int(z["n_tracks"]))
        yield f.stem, json.loads(str(z["meta"])), det, {k: z[f"ref_{k}"] for k in DECODED_FIELDS}


def compare_outputs(ref: dict, new) -> list[str]:
    """What differs between the reference outputs and a Decoded (empty if equivalent)."""
    bad = []
    for k in DECODED_FIELDS:
        a, b = ref[k], np.asarray(getattr(new, k))
        if a.shape != b.shape or a.dtype != b.dtype:
            bad.append(f"{k}: shape/dtype {a.shape} {a.dtype} vs {b.shape} {b.dtype}")
            continue
        if k in EXACT:
            d = np.nonzero(a != b)[0]
            if d.size:
                bad.append(f"{k}: {d.size} differ, first at {d[:5].tolist()}: "
                           f"{a[d[:5]].tolist()} vs {b[d[:5]].tolist()}")
        else:
            same_nan = np.isnan(a) == np.isnan(b)
            with np.errstate(invalid="ignore"):
                rel = np.abs(a - b) / np.maximum(np.abs(a), 1e-300)
            rel = np.where(np.isnan(a) & np.isnan(b), 0.0, np.where(a == b, 0.0, rel))
            if not same_nan.all() or rel.max(initial=0.0) > 1e-9:
                i = int(np.argmax(rel))
                bad.append(f"{k}: max rel {rel.max():.3g} at {i}: {a[i]!r} vs {b[i]!r}")
    return bad


def compare(out: Path, timing: bool, repeat: int) -> int:
    from endo3d.decode import CodedModel, DecodeOptions, decode_stripes
    from endo3d.patterns import builtin_pattern

    opts = DecodeOptions()

    ref_decode = reference_decoder() if timing else None
    devs = devices()
    cams = {}
    n_frames = n_bad = 0
    t_first = None
    rows = []
    max_rel = {k: 0.0 for k in DECODED_FIELDS if k not in EXACT}
    kinds = collections.defaultdict(lambda: [0, 0])
    for name, meta, det, ref in load(out):
        dev = devs[meta["device"]]
        cam = cams.setdefault(meta["device"], dev.camera_model())
        pat = builtin_pattern(meta["pattern"])
        model = CodedModel(cam, dev.projector_model(pat), pat, 1.0, tuple(meta["depth_range_mm"]))
        if t_first is None:
            t0 = time.perf_counter()
            decode_stripes(det, model, opts)
            t_first = time.perf_counter() - t0
        new = decode_stripes(det, model, opts)
        bad = compare_outputs(ref, new)
        if timing:  # the saved reference must still be what the reference code gives
            live = ref_decode.decode_stripes(det, model, opts)
            bad += [f"reference not reproduced: {x}" for x in compare_outputs(ref, live)]
        for k in max_rel:
            a, b = ref[k], getattr(new, k)
            with np.errstate(invalid="ignore"):
                r = np.where(a == b, 0.0, np.abs(a - b) / np.maximum(np.abs(a), 1e-300))
            max_rel[k] = max(max_rel[k], float(np.nanmax(r, initial=0.0)))
        n_frames += 1
        n_bad += bool(bad)
        status = "OK  " if not bad else "DIFF"
        line = f"{status} {name}"
        if timing:
            # each decoder `repeat` times in a row (warm, as in a stream of frames)
            tr, tn = [], []
            for _ in range(repeat):
                t0 = time.perf_counter()
                ref_decode.decode_stripes(det, model, opts)
                tr.append(time.perf_counter() - t0)
            for _ in range(repeat):
                t0 = time.perf_counter()
                decode_stripes(det, model, opts)
                tn.append(time.perf_counter() - t0)
            rows.append((meta, cam.width, cam.height, np.median(tr) * 1e3, np.median(tn) * 1e3))
            line += f"  ref {rows[-1][3]:7.2f} ms  new {rows[-1][4]:6.2f} ms"
        print(line, flush=True)
        for b in bad:
            print("     ", b)
        kinds[(meta["device"], meta["pattern"], meta["preset"])][bool(bad)] += 1
    for (dev_name, pattern, preset), (ok, bad) in sorted(kinds.items()):
        print(f"  {dev_name:12s} {pattern:9s} {preset:9s}: {ok} identical, {bad} differ")
    print(f"{n_frames - n_bad} of {n_frames} frames identical (labels, reasons exact; floats within 1e-9)")
    print("largest relative float difference:", {k: f"{v:.2g}" for k, v in max_rel.items()})
    print(f"first call of the new decoder (compile or cache load included): {t_first * 1e3:.0f} ms")
    if rows:
        for (w, h) in sorted({(r[1], r[2]) for r in rows}, reverse=True):
            for pattern in ("direct", "debruijn", None):
                sel = [r for r in rows if (r[1], r[2]) == (w, h) and pattern in (None, r[0]["pattern"])]
                if sel:
                    print(f"{w}x{h} {pattern or 'all':8s}: {len(sel):3d} frames, median ref "
                          f"{np.median([r[3] for r in sel]):7.2f} ms, new {np.median([r[4] for r in sel]):6.2f} ms")
    return 1 if n_bad else 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("command", choices=["render", "compare"])
    ap.add_argument("out", type=Path)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--time", action="store_true")
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    if a.command == "render":
        render(a.out, a.quick)
        return 0
    return compare(a.out, a.time, a.repeat)


if __name__ == "__main__":
    raise SystemExit(main())
