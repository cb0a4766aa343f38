"""Figures of a camera calibration: per-view error, residual vectors, coverage of the image.

Drawn with matplotlib's Agg canvas directly (no pyplot, no display, no global backend switch).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from endo3d.calib.camera import CameraCalibResult, coverage_cells, imaged_cells
from endo3d.io.atomic import atomic_file

__all__ = ["camera_report_figures"]


def _figure(w_in: float, h_in: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w_in, h_in), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


def _image_axes(ax, image_size: tuple[int, int]) -> None:
    w, h = image_size
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)  # v grows downwards, as in the image
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")


def camera_report_figures(result: CameraCalibResult, image_size: tuple[int, int] | None,
                          out_dir: str | Path) -> list[Path]:
    """Write the figures of a camera calibration as PNG files.

    Parameters
    ----------
    result : CameraCalibResult
    image_size : (width, height), optional
        Defaults to ``result.image_size``.
    out_dir : path
        Created if needed.

    Returns
    -------
    list of Path
        ``camera_per_view_rms.png`` (bar chart of each view's reprojection RMS, rejected views
        listed), ``camera_residuals.png`` (residual vectors over the image, magnified) and
        ``camera_coverage.png`` (every detected corner over the image, with the coverage grid and
        the cells without corners shaded; with an image circle, the circle and only the cells inside it).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    size = tuple(image_size) if image_size is not None else tuple(result.image_size)
    w, h = int(size[0]), int(size[1])
    paths = []

    # 1. per-view RMS
    names = list(result.per_view_rms_px)
    vals = np.array([result.per_view_rms_px[n] for n in names])
    fig = _figure(max(6.0, 0.35 * len(names) + 2.0), 3.6)
    ax = fig.add_subplot()
    ax.bar(range(len(names)), vals, color="tab:blue")
    ax.axhline(result.rms_px, color="k", lw=0.8, ls="--", label=f"all views {result.rms_px:.3f} px")
    for m, v in result.heldout_rms_px.items():
        ax.axhline(v, lw=0.8, ls=":", color="tab:green" if m == result.model else "tab:red",
                   label=f"held-out {m} {v:.3f} px")
    ax.set_xticks(range(len(names)), names, rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("reprojection RMS (px)")
    ax.set_title(f"camera ({result.model}): reprojection error per view", fontsize=10)
    ax.legend(fontsize=7)
    if result.rejected:
        txt = "\n".join(f"{n}: {r}" for n, r in result.rejected[:8])
        if len(result.rejected) > 8:
            txt += f"\n... and {len(result.rejected) - 8} more"
        ax.text(0.01, 0.98, "rejected:\n" + txt, transform=ax.transAxes, va="top", fontsize=6,
                bbox=dict(facecolor="white", alpha=0.8, lw=0))
    paths.append(_save(fig, out / "camera_per_view_rms.png"))

    # 2. residual vectors
    fig = _figure(7.0, 7.0 * h / w + 0.8)
    ax = fig.add_subplot()
    uv = [result.image_points[n] for n in names]
    res = [result.residuals[n] for n in names]
    if uv:
        P = np.concatenate(uv)
        R = np.concatenate(res)
        mag = np.linalg.norm(R, axis=1)
        typical = float(np.percentile(mag, 90)) if mag.size else 1.0
        gain = 0.04 * w / max(typical, 1e-6)
        ax.quiver(P[:, 0], P[:, 1], R[:, 0] * gain, R[:, 1] * gain, mag, angles="xy", scale_units="xy", scale=1.0,
                  cmap="viridis", width=0.002)
        ax.set_title(f"residuals (observed - model), magnified {gain:.0f}x; 90% below {typical:.3f} px", fontsize=10)
    if result.image_circle is not None:
        _circles(ax, result)
    _image_axes(ax, (w, h))
    paths.append(_save(fig, out / "camera_residuals.png"))

    # 3. coverage
    fig = _figure(7.0, 7.0 * h / w + 0.8)
    ax = fig.add_subplot()
    g = result.options.coverage_grid
    counts = coverage_cells([result.image_points[n] for n in names], (w, h), g)
    circle = result.image_circle
    imaged = imaged_cells((w, h), g, circle, result.options.coverage_inside_share)
    for r in range(g):
        for c in range(g):
            if counts[r, c] == 0 and imaged[r, c]:
                ax.add_patch(_rect(c * w / g - 0.5, r * h / g - 0.5, w / g, h / g))
    if circle is not None:
        _circles(ax, result)
    for k in range(1, g):
        ax.axvline(k * w / g - 0.5, color="0.6", lw=0.6)
        ax.axhline(k * h / g - 0.5, color="0.6", lw=0.6)
    for n in names:
        p = result.image_points[n]
        ax.plot(p[:, 0], p[:, 1], ".", ms=2)
    for n, _ in result.rejected:
        det = result.detections.get(n)
        if det is not None and det.n_corners:
            ax.plot(det.image_points[:, 0], det.image_points[:, 1], "x", ms=3, color="0.5")
    title = f"coverage: corners of {len(names)} accepted views (shaded: no corner)"
    if circle is not None:
        title += f"\nimage circle: centre ({circle[0]:.1f}, {circle[1]:.1f}) px, radius {circle[2]:.1f} px"
    ax.set_title(title, fontsize=10)
    _image_axes(ax, (w, h))
    paths.append(_save(fig, out / "camera_coverage.png"))
    return paths


def _circles(ax, result: CameraCalibResult) -> None:
    """The image circle found in the views and, when smaller, the part the lens model holds over."""
    from matplotlib.patches import Circle

    u0, v0, r = result.image_circle
    ax.add_patch(Circle((u0, v0), r, fill=False, color="tab:orange", lw=1.0, label="image circle"))
    cam = result.camera.circle
    if cam is not None and cam[2] < r - 0.5:
        ax.add_patch(Circle(cam[:2], cam[2], fill=False, color="tab:orange", lw=0.8, ls="--",
                            label="lens model one-to-one"))
    ax.legend(fontsize=7, loc="lower right")


def _rect(x: float, y: float, w: float, h: float):
    from matplotlib.patches import Rectangle

    return Rectangle((x, y), w, h, facecolor="tab:red", alpha=0.15, edgecolor="none")
