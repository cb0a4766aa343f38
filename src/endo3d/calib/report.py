"""The calibration report: an HTML page with PNG plots (matplotlib), written next to ``system.json``.

Per-view reprojection errors, residual vectors over the image, coverage of the image by the board
corners, the light-sheet residuals per pose, and the model-based and spline methods compared on the
held-out poses.
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from endo3d.io.outputs import OutputFolder, as_output_folder, staged_output


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _image_axes(ax, W: int, H: int, title: str) -> None:
    """Axes laid out like the image: u to the right, v down, pixel centres at integers."""
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_title(title)


def _view_residuals(cam_res):
    """[(name, uv (N,2), residual (N,2))] from the camera calibration result."""
    out = []
    pts = getattr(cam_res, "image_points", {}) or {}
    res = getattr(cam_res, "residuals", {}) or {}
    for name in cam_res.accepted:
        if name in pts and name in res:
            out.append((name, np.asarray(pts[name]).reshape(-1, 2), np.asarray(res[name]).reshape(-1, 2)))
    return out


def _keep(plt, fig, folder: Path, name: str, caption: str, figs: list[tuple[str, str]]) -> None:
    """Lay out ``fig``, save it as ``folder/name`` (PNG) and list it with its caption for the page."""
    fig.tight_layout()
    fig.savefig(folder / name, dpi=110)
    plt.close(fig)
    figs.append((name, caption))


def write_report(result, out_dir: str | Path | OutputFolder) -> Path:
    """Write ``index.html`` and its PNG figures into ``out_dir`` (all or nothing); returns the HTML path.

    ``out_dir`` is new, empty, or an earlier report (replaced); see
    :func:`endo3d.io.outputs.check_output_folder`.
    """
    plt = _plt()
    target = as_output_folder(out_dir, "calibrate", option="--report")
    out_dir = target.path
    with staged_output(target) as tmp:
        # a whole calibration's system.json, or a camera-only calibration's camera.json
        sysf = getattr(result, "system", None) or result.camera_file
        cam_res = result.camera
        circle = getattr(cam_res, "image_circle", None)
        las = getattr(result, "laser", None)
        W, H = sysf.image_size
        figs: list[tuple[str, str]] = []

        # 1. per-view reprojection RMS
        names = list(cam_res.per_view_rms_px.keys())
        vals = [cam_res.per_view_rms_px[n] for n in names]
        fig, ax = plt.subplots(figsize=(8, 3.2))
        ax.bar(range(len(vals)), vals, color="#4c72b0")
        ax.set_xticks(range(len(vals)), names, rotation=60, fontsize=7)
        ax.axhline(cam_res.rms_px, color="k", lw=0.8, ls="--", label=f"overall {cam_res.rms_px:.3f} px")
        ax.set_ylabel("reprojection RMS (px)")
        ax.set_title(f"camera: {cam_res.model} model, per-view reprojection error")
        ax.legend()
        _keep(plt, fig, tmp, "camera_per_view.png", "Per-view reprojection RMS", figs)

        # 2. residual vectors and 3. coverage
        vr = _view_residuals(cam_res)
        if vr:
            uv = np.concatenate([v[1] for v in vr])
            r = np.concatenate([v[2] for v in vr])
            fig, ax = plt.subplots(figsize=(8, 8 * H / W + 0.6))
            q = ax.quiver(uv[:, 0], uv[:, 1], r[:, 0], r[:, 1], np.linalg.norm(r, axis=1), angles="xy",
                          scale_units="xy", scale=1.0 / 200.0,
                          cmap="viridis", width=0.002)
            fig.colorbar(q, ax=ax, label="residual (px)")
            _image_axes(ax, W, H, "reprojection residuals over the image (arrows x200)")
            _keep(plt, fig, tmp, "camera_residuals.png", "Residual vectors over the image", figs)
            fig, ax = plt.subplots(figsize=(8, 8 * H / W + 0.6))
            for name, p, _ in vr:
                ax.plot(p[:, 0], p[:, 1], ".", ms=2, label=name)
            if circle is not None:
                ax.add_patch(plt.Circle(circle[:2], circle[2], fill=False, color="tab:orange", lw=1.0))
            _image_axes(ax, W, H, "coverage: board corners of the accepted views"
                        + (" (orange: the image circle)" if circle is not None else ""))
            _keep(plt, fig, tmp, "camera_coverage.png", "Coverage of the image", figs)

        cam_rows = [
            ("camera model", cam_res.model),
            ("reprojection RMS", f"{cam_res.rms_px:.4f} px"),
            ("held-out reprojection RMS", ", ".join(f"{k}: {v:.4f} px" for k, v in cam_res.heldout_rms_px.items())),
            ("views used / rejected", f"{len(cam_res.accepted)} / {len(cam_res.rejected)}"),
        ]
        if circle is not None:
            cam_rows.append(("image circle",
                             f"centre ({circle[0]:.1f}, {circle[1]:.1f}) px, radius {circle[2]:.1f} px"))
        if las is not None:
            rows = cam_rows + _laser_section(plt, result, tmp, figs)
        elif getattr(result, "stripes", None) is not None:
            rows = cam_rows + _coded_section(plt, result, tmp, figs)
        else:
            rows = cam_rows
        rej = "".join(f"<li>{html.escape(n)}: {html.escape(w)}</li>" for n, w in cam_res.rejected)
        pairs = getattr(result, "pairs", [])
        rej += "".join(f"<li>{html.escape(_pair_label(p))}: {html.escape(p.reason or '')}</li>" for p in pairs if not p.ok)
        warn = "".join(f"<li>{html.escape(w)}</li>" for w in sysf.warnings)
        what = f"pattern {sysf.pattern.name}" if hasattr(sysf, "pattern") else "camera only"
        page = ["<!doctype html><html><head><meta charset='utf-8'><title>endo3d calibration report</title>",
                "<style>body{font-family:sans-serif;max-width:980px;margin:2em auto}td{padding:2px 10px}"
                "img{max-width:100%}</style></head><body>",
                "<h1>endo3d calibration report</h1>",
                f"<p>{html.escape(sysf.generator)}, {html.escape(sysf.created)}, image {W}x{H}, "
                f"{html.escape(what)}</p><table>"]
        page += [f"<tr><td>{html.escape(k)}</td><td>{html.escape(str(v))}</td></tr>" for k, v in rows]
        page.append("</table>")
        if pairs:
            page.append("<h2>Board/pattern pairs</h2><table><tr><th>pair</th><th>taken</th><th>used</th>"
                        "<th>points</th><th>depth (mm)</th><th>why not</th></tr>")
            for p in pairs:
                depth = "" if p.depth_mm is None else f"{p.depth_mm:.1f}"
                page.append(f"<tr><td>{html.escape(_pair_label(p))}</td><td>{html.escape(getattr(p, 'note', ''))}"
                            f"</td><td>{'yes' if p.ok else 'no'}</td><td>{p.n_points}</td><td>{depth}</td>"
                            f"<td>{html.escape(p.reason or '')}</td></tr>")
            page.append("</table>")
        if rej:
            page.append(f"<h2>Rejected</h2><ul>{rej}</ul>")
        if warn:
            page.append(f"<h2>Warnings</h2><ul>{warn}</ul>")
        for f, title in figs:
            page.append(f"<h2>{html.escape(title)}</h2><img src='{f}' alt='{html.escape(title)}'>")
        page.append("</body></html>")
        (tmp / "index.html").write_text("\n".join(page))
    return out_dir / "index.html"


def _pair_label(p) -> str:
    """A pair as the user knows it: its pattern frame's file name (or its number)."""
    return getattr(p, "file", "") or f"pair {p.name}"


def _laser_section(plt, result, tmp: Path, figs: list) -> list[tuple[str, str]]:
    """The ruler's light sheet: residuals per pose and the methods on held-out poses; table rows."""
    las = result.laser
    # 4. light-sheet residuals per pose
    surf = las.surface
    fig, ax = plt.subplots(figsize=(8, 3.4))
    for s in result.sheets:
        ax.plot(s.points[:, 2], surf.residual(s.points) * 1e3, ".", ms=2, label=s.name)
    ax.set_xlabel("depth z (mm)")
    ax.set_ylabel("distance to the light surface (um)")
    ax.set_title(f"light-sheet points vs the fitted {las.surface_model} (RMS "
                 f"{(las.cone.rms_mm if las.surface_model == 'cone' and las.cone else las.plane.rms_mm) * 1e3:.1f} um)")
    _keep(plt, fig, tmp, "laser_residuals.png", "Light-surface residuals", figs)

    # 5. methods compared on the held-out poses
    held = [s for s in result.sheets if s.name in las.heldout_poses]
    if held:
        fig, ax = plt.subplots(figsize=(8, 3.4))
        z = np.concatenate([s.points[:, 2] for s in held])
        usable = method_usable(las.heldout_rms_mm)
        for k, e in las.heldout_errors_mm.items():
            if e.size == z.size and usable[k]:  # an unusable method would set the scale and hide the others
                ax.plot(z, e * 1e3, ".", ms=2, label=f"{k}: RMS {las.heldout_rms_mm[k] * 1e3:.1f} um")
        off = [k for k, ok in usable.items() if not ok]
        if off:
            ax.plot([], [], " ", label=f"not shown, unusable: {heldout_text({k: las.heldout_rms_mm[k] for k in off})}")
        ax.set_xlabel("depth z (mm)")
        ax.set_ylabel("triangulation error (um)")
        ax.set_title("held-out poses: model-based surfaces vs the cubic-spline calibration")
        ax.legend()
        _keep(plt, fig, tmp, "laser_methods.png", "The two calibration methods on held-out poses", figs)

    return [
        ("light surface", las.surface_model),
        ("laser held-out triangulation RMS", heldout_text(las.heldout_rms_mm)),
        ("default laser method", las.default_method),
        ("calibrated depth range", f"{las.depth_range_mm[0]:.1f} - {las.depth_range_mm[1]:.1f} mm"),
        ("laser pairs used", f"{len(result.sheets)} of {len(result.pairs)}"),
    ]

def _coded_section(plt, result, tmp: Path, figs: list) -> list[tuple[str, str]]:
    """Every stripe of a coded pattern: held-out RMS per stripe and method, the projector fit; table rows."""
    res = result.stripes
    ids = sorted(res.stripes)
    fig, ax = plt.subplots(figsize=(9, 3.4))
    usable = method_usable(res.heldout_rms_mm)
    for m, mk in (("projector", "o"), ("surface", "s"), ("spline", "^")):
        if not usable.get(m, True):
            continue  # kept off the scale: named in the table
        y = [res.stripes[i].heldout_rms_mm.get(m, np.nan) * 1e3 for i in ids]
        ax.plot(ids, y, mk, ms=4, label=f"{m}: {res.heldout_rms_mm.get(m, np.nan) * 1e3:.1f} um overall")
    ax.set_xlabel("stripe id")
    ax.set_ylabel("held-out triangulation RMS (um)")
    ax.set_title(f"every stripe on held-out poses (default: {res.default_method})")
    ax.legend()
    _keep(plt, fig, tmp, "stripes_heldout.png", "The calibration methods per stripe, on held-out poses", figs)
    p = res.projector
    rows = [("stripes calibrated", f"{len(ids)} of the pattern's"),
            ("held-out triangulation RMS", heldout_text(res.heldout_rms_mm)),
            ("default method", str(res.default_method)),
            ("calibrated depth range", f"{res.depth_range_mm[0]:.1f} - {res.depth_range_mm[1]:.1f} mm"),
            ("board/pattern pairs used", f"{len(result.poses)} of {len(result.pairs)}")]
    if p is not None and p.ok:
        rows.append(("projector (joint DOE fit)", f"centre {np.round(p.projector.centre_cam, 3).tolist()} mm, "
                     f"alpha scale {p.alpha_scale:.5f}, RMS {p.rms_mm * 1e3:.1f} um"))
    return rows


def method_usable(rms_mm: dict[str, float]) -> dict[str, bool]:
    """Which calibration methods' held-out errors are worth their name.

    A method is unusable when its held-out RMS is not finite, above 5 mm, or above 20 times the
    best method's (a spline extrapolating wildly between too few poses, say): it is not offered, it
    is printed as unusable and kept off the plots' scale.

    Examples
    --------
    >>> method_usable({"plane": 0.02, "cone": 0.021, "spline": 242.8})
    {'plane': True, 'cone': True, 'spline': False}
    """
    finite = [v for v in rms_mm.values() if np.isfinite(v)]
    best = min(finite) if finite else float("inf")
    return {k: bool(np.isfinite(v) and v <= 5.0 and v <= 20.0 * best) for k, v in rms_mm.items()}


def _mm(x: float) -> str:
    """A length for people: um below a millimetre, mm above, m above a metre."""
    if not np.isfinite(x):
        return "n/a"
    if x < 1.0:
        return f"{x * 1e3:.0f} um" if x >= 0.01 else f"{x * 1e3:.1f} um"
    return f"{x:.2f} mm" if x < 1000 else f"{x / 1e3:.1f} m"


def heldout_text(rms_mm: dict[str, float]) -> str:
    """``plane 18 um, cone 19 um, spline unusable (243 m)``."""
    ok = method_usable(rms_mm)
    return ", ".join(f"{k} {_mm(v)}" if ok[k] else f"{k} unusable ({_mm(v)})" for k, v in rms_mm.items())


def _main_reasons(pairs, n: int = 2) -> str:
    from collections import Counter

    why = Counter((p.reason or "").split(": ", 1)[-1] for p in pairs if not p.ok)
    return "; ".join(f"{r} ({c})" for r, c in why.most_common(n))


def summary_lines(result) -> list[str]:
    """What a calibration did, for people: the camera, the pairs and stripes used and how, the
    held-out errors (unusable methods said so), then its warnings; one line each.

    ``result``: :class:`~endo3d.calib.result.CalibrationResult` or
    :class:`~endo3d.calib.result.CameraOnlyResult`.
    """
    c = result.camera
    lines = []
    reused = next((w for w in c.warnings if w.startswith("camera reused from")), None)
    if reused:
        lines.append(f"camera: {reused.removeprefix('camera ').split(' (')[0]}, {c.model}, reprojection RMS "
                     f"{c.rms_px:.3f} px")
    else:
        lines.append(f"camera: {c.model}, reprojection RMS {c.rms_px:.3f} px over {len(c.accepted)} views"
                     + (f" ({len(c.rejected)} rejected)" if c.rejected else ""))
        circle = getattr(c, "image_circle", None)
        if circle is not None:
            lines.append(f"  image circle: centre ({circle[0]:.1f}, {circle[1]:.1f}) px, radius {circle[2]:.1f} px")
        lines += [f"  rejected view {name}: {why}" for name, why in c.rejected]
    pairs = getattr(result, "pairs", [])
    if pairs:
        used = [p for p in pairs if p.ok]
        alone = sum(1 for p in used if getattr(p, "note", "").startswith("laser-on only"))
        how = f" ({alone} laser-on only, {len(used) - alone} with a laser-off frame)" if alone else ""
        if getattr(result, "laser", None) is not None:
            las = result.laser
            lines.append(f"laser: {len(used)} of {len(pairs)} pairs used{how}, {las.n_points} points; held-out "
                         f"triangulation RMS: {heldout_text(las.heldout_rms_mm)}; default {las.default_method} "
                         f"({las.surface_model} surface); depth range {las.depth_range_mm[0]:.1f}-"
                         f"{las.depth_range_mm[1]:.1f} mm")
        else:
            st = result.stripes
            n_pat = result.system.pattern.n_stripes
            own = sum(1 for s in st.stripes.values() if s.plane is not None)
            seen_few = sum(1 for s in st.stripes.values() if s.plane is None and s.n_poses > 0)
            unseen = sum(1 for s in st.stripes.values() if s.n_poses == 0)
            parts = [f"{own} with fits of their own", f"{seen_few} by the projector model only (seen in too few "
                     "poses)" if seen_few else "", f"{unseen} by the projector model, not validated (never seen)"
                     if unseen else "", f"{len(st.left_out)} left out" if st.left_out else ""]
            ident = {"code": ", stripes identified by the pattern's dashes (no zero order on 2 boards)",
                     "zero order": ", stripes counted from the zero order"}.get(
                result.system.quality.get("stripe_identity"), "")
            lines.append(f"stripes: {len(st.stripes)} of {n_pat} calibrated ({', '.join(p for p in parts if p)}) from "
                         f"{len(used)} of {len(pairs)} pairs{how}{ident}; held-out triangulation RMS: "
                         f"{heldout_text(st.heldout_rms_mm)}; default {st.default_method}; depth range "
                         f"{st.depth_range_mm[0]:.1f}-{st.depth_range_mm[1]:.1f} mm")
        if len(used) < 0.5 * len(pairs):
            lines.append(f"warning: only {len(used)} of {len(pairs)} board/pattern pairs were used; main reasons: "
                         f"{_main_reasons(pairs)}")
    sysf = getattr(result, "system", None) or result.camera_file
    lines += [f"warning: {w}" for w in sysf.warnings if not w.startswith("camera reused from")]
    return lines
