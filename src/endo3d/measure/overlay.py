"""The 3D-aware virtual scale drawn on the white-light frame, and the flat scale it replaces.

Ticks are placed every millimetre of *true 3D distance along the surface* (labels every 5 mm), so
on a tilted or curved wall they bunch up where the wall recedes, unlike a flat virtual scale that
assumes the wall faces the camera at one depth.
"""

from __future__ import annotations

import cv2
import numpy as np

from endo3d.geometry.camera import Camera
from endo3d.measure.profile import LineProfile
from endo3d.measure.ruler import Measurement, PolypProposal

SCALE_RGB = (80, 255, 120)
MEASURE_RGB = (255, 230, 60)
POLYP_RGB = (90, 200, 255)


def _runs(valid: np.ndarray, uv: np.ndarray, max_gap_px: float) -> list[np.ndarray]:
    """Index runs of consecutive valid points without image gaps longer than ``max_gap_px``."""
    idx = np.nonzero(valid)[0]
    if idx.size == 0:
        return []
    gaps = np.linalg.norm(np.diff(uv[idx], axis=0), axis=1) > max_gap_px
    cuts = np.nonzero(gaps)[0] + 1
    return [r for r in np.split(idx, cuts) if r.size >= 2]


def tick_positions(profile: LineProfile, step_mm: float = 1.0, max_gap_px: float = 25.0,
                   origin_index: int | None = None) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """Where the scale's ticks go: (distance along the surface in mm, uv (2,), unit normal in the image (2,)).

    Distances are counted from ``origin_index`` (default: the first valid point of the longest run),
    positive one way and negative the other, along the 3D profile.
    """
    runs = _runs(profile.valid, profile.uv, max_gap_px)
    if not runs:
        return []
    run = max(runs, key=len) if origin_index is None else next((r for r in runs if origin_index in r), max(runs, key=len))
    P = profile.points[run]
    uv = profile.uv[run]
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))]
    if origin_index is not None and origin_index in run:
        s = s - s[int(np.nonzero(run == origin_index)[0][0])]
    ticks = []
    for k in np.arange(np.ceil(s[0] / step_mm), np.floor(s[-1] / step_mm) + 1):
        sk = k * step_mm
        j = int(np.clip(np.searchsorted(s, sk), 1, len(s) - 1))
        f = (sk - s[j - 1]) / max(s[j] - s[j - 1], 1e-12)
        p = uv[j - 1] + f * (uv[j] - uv[j - 1])
        t = uv[min(j + 2, len(uv) - 1)] - uv[max(j - 3, 0)]
        t = t / max(np.linalg.norm(t), 1e-9)
        ticks.append((float(sk), p, np.array([-t[1], t[0]])))
    return ticks


def scale_primitives(shape: tuple[int, int], profile: LineProfile, measurement: Measurement | None = None,
                     polyp: PolypProposal | None = None, step_mm: float = 1.0,
                     label_every: int = 5) -> list[tuple]:
    """What :func:`draw_scale` draws on a frame of ``shape`` (rows, cols): the 3D-aware scale, the
    measurement and the proposed polyp base, as OpenCV drawing calls (:func:`draw_primitives`).

    The geometry (runs, ticks, texts) is computed here once; the live overlay draws the same
    primitives on two canvases (:func:`endo3d.video.overlay.ruler_overlay`).
    """
    scale = max(1.0, shape[1] / 960.0)
    th = max(1, int(round(scale)))
    aa = cv2.LINE_AA
    font = cv2.FONT_HERSHEY_SIMPLEX
    ops: list[tuple] = []
    for run in _runs(profile.valid, profile.uv, 25.0):
        pts = np.round(profile.uv[run] * 16).astype(np.int32).reshape(-1, 1, 2)
        ops.append((cv2.polylines, ([pts], False, SCALE_RGB, th, aa), {"shift": 4}))
    origin = None
    if measurement is not None and measurement.from_px is not None:
        d = np.linalg.norm(profile.uv - np.array(measurement.from_px), axis=1)
        origin = int(np.nanargmin(np.where(profile.valid, d, np.inf)))
    for s_mm, p, n in tick_positions(profile, step_mm, origin_index=origin):
        k = int(round(s_mm / step_mm))
        major = k % label_every == 0
        L = (9 if major else 5) * scale
        a = p - n * L
        b = p + n * L
        ops.append((cv2.line, (tuple(np.round(a * 16).astype(int)), tuple(np.round(b * 16).astype(int)), SCALE_RGB,
                               th, aa), {"shift": 4}))
        if major and k != 0:
            q = p + n * (L + 4 * scale)
            ops.append((cv2.putText, (f"{abs(s_mm):g}", (int(q[0]), int(q[1] + 4 * scale)), font, 0.4 * scale,
                                      SCALE_RGB, th, aa), {}))
    if measurement is not None and measurement.from_px is not None and measurement.to_px is not None:
        a, b = np.array(measurement.from_px), np.array(measurement.to_px)
        for q in (a, b):
            ops.append((cv2.circle, ((int(round(q[0])), int(round(q[1]))), int(5 * scale), MEASURE_RGB, th, aa), {}))
        if measurement.refused is None:
            txt = f"{measurement.distance_mm:.1f} +/- {measurement.uncertainty_mm:.1f} mm"
            if measurement.along_surface_mm is not None:
                txt += f" (surface {measurement.along_surface_mm:.1f})"
        else:
            txt = f"refused: {measurement.refused}"[:70]
        m = (a + b) / 2
        ops.append((cv2.putText, (txt, (int(m[0] + 12 * scale), int(m[1])), font, 0.5 * scale, MEASURE_RGB, th, aa),
                    {}))
    if polyp is not None and polyp.found:
        for q in (polyp.base_from_px, polyp.base_to_px):
            c = (int(round(q[0])), int(round(q[1])))
            ops.append((cv2.drawMarker, (c, POLYP_RGB, cv2.MARKER_TILTED_CROSS, int(12 * scale), th, aa), {}))
        q = np.array(polyp.apex_px)
        ops.append((cv2.putText, (f"polyp {polyp.size_mm:.1f} +/- {polyp.uncertainty_mm:.1f} mm",
                                  (int(q[0] + 14 * scale), int(q[1] + 22 * scale)), font, 0.5 * scale, POLYP_RGB, th,
                                  aa), {}))
    return ops


def draw_primitives(img: np.ndarray, ops: list[tuple]) -> np.ndarray:
    """Draw :func:`scale_primitives` on ``img`` (a C-contiguous (H, W, 3) uint8 array), in place;
    returns it."""
    for fn, args, kw in ops:
        fn(img, *args, **kw)
    return img


def draw_scale(white_rgb: np.ndarray, profile: LineProfile, measurement: Measurement | None = None,
               polyp: PolypProposal | None = None, step_mm: float = 1.0, label_every: int = 5) -> np.ndarray:
    """The white-light frame with the 3D-aware scale, the measurement and the proposed polyp base.

    Returns a new (H, W, 3) uint8 RGB image and leaves the input as it is (the live overlay draws
    :func:`scale_primitives` on its own canvases).
    """
    img = np.ascontiguousarray(white_rgb.copy())
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.dtype != np.uint8:
        img = (img >> 8).astype(np.uint8)
    return draw_primitives(img, scale_primitives(img.shape[:2], profile, measurement, polyp, step_mm, label_every))


def flat_scale_distance_mm(camera: Camera, a_uv, b_uv, reference_depth_mm: float) -> float:
    """The flat virtual scale's distance: both points taken on a wall facing the camera at one depth.

    This is what a laser virtual-scale endoscope shows (the scale is sized by the depth of a
    reference spot); on tilted or curved walls it is wrong, which the bench quantifies.
    """
    xy = camera.undistort_points(np.array([a_uv, b_uv], dtype=np.float64))
    return float(reference_depth_mm * np.linalg.norm(xy[1] - xy[0]))
