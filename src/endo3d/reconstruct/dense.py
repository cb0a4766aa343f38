"""Dense depth from sparse stripe points, 3D points and meshes from depth maps, depth pictures.

The pattern's stripes run roughly along the image columns, so the measured points are dense along
each stripe and ~one stripe spacing apart across them. :func:`dense_depth` fills the map along the
image rows between neighbouring stripes, then closes short gaps along the columns (a dashed stripe's
gaps); both fills are linear in inverse depth (exact on planes for a pinhole camera) and never bridge
a gap that is too wide or a depth edge.

Conventions (``docs/conventions.md``): pixels (u, v) = (column, row); images (rows, cols); depth is
z in mm in the camera frame, NaN where unknown.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from endo3d.geometry.camera import Camera
from endo3d.io.atomic import atomic_file
from endo3d.io.images import as_rgb8
from endo3d.reconstruct import _kernels as _k

__all__ = ["DenseDepth", "DenseOptions", "Mesh", "dense_depth", "depth_figure", "depth_picture",
           "depth_picture_with_bar", "mesh_from_depth", "points_from_depth"]


@dataclass(frozen=True)
class DenseOptions:
    """Options of :func:`dense_depth`.

    Attributes
    ----------
    max_gap_px : float
        Largest distance (px) along a row between two measured points that is bridged. The default,
        120 px, is three times a typical 40 px stripe spacing: up to two missing stripes are
        bridged, a wider hole (an occlusion shadow, the edge of the lit area) is not.
    max_vertical_gap_px : float
        Largest distance (px) along a column between two known pixels that is bridged (the gaps of
        a dashed stripe, rows the detector dropped). The default, 40 px, is one stripe spacing, so
        the filled map is no coarser along the stripes than across them; below 2 the column pass
        is off.
    max_rel_jump : float
        Largest change of depth between the two bracketing samples, relative to the nearer one,
        per 100 px of distance between them (a gradient of ln z per 100 px). A surface tilted by
        theta from frontal has d(ln z)/du ~ tan(theta) / f near the image centre, so the default
        0.2 joins surfaces tilted up to ~65 deg on the HD device (f ~ 1100 px), while two stripes
        40 px apart whose depths differ by more than 8 % (2.4 mm at 30 mm, a polyp's rim or a
        fold) are a depth edge and stay apart.
    """

    max_gap_px: float = 120.0
    max_vertical_gap_px: float = 40.0
    max_rel_jump: float = 0.2

    def __post_init__(self) -> None:
        for name in ("max_gap_px", "max_vertical_gap_px", "max_rel_jump"):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not (math.isfinite(val) and val >= 0):
                raise ValueError(f"{name}: must be a finite number >= 0, got {val!r}")


@dataclass(frozen=True, eq=False)
class DenseDepth:
    """A dense depth map and where its values come from.

    Attributes
    ----------
    depth_mm : (H, W) float32, mm
        z in the camera frame; NaN where unknown.
    measured : (H, W) bool
        Pixels holding a measured stripe point (the point rounded to the nearest pixel).
    interpolated : (H, W) bool
        Pixels filled by interpolation. Disjoint from ``measured``; together they are exactly the
        finite pixels of ``depth_mm``.
    """

    depth_mm: np.ndarray
    measured: np.ndarray
    interpolated: np.ndarray

    @property
    def known(self) -> np.ndarray:
        """(H, W) bool: pixels with a depth (measured or interpolated)."""
        return self.measured | self.interpolated


def dense_depth(uv: np.ndarray, depth_mm: np.ndarray, image_shape: tuple[int, int],
                options: DenseOptions = DenseOptions(), stride_px: int = 1) -> DenseDepth:
    """Dense depth map from stripe points, interpolated along rows, then along columns.

    Parameters
    ----------
    uv : (N, 2) float, px
        Sub-pixel positions (u, v) of the measured stripe points. Rows with NaN, or outside the
        image, are ignored.
    depth_mm : (N,) float, mm
        z of each point; NaN or <= 0 marks a missing point.
    image_shape : (rows, cols)
        Shape of the map.
    options : DenseOptions
    stride_px : int
        Make the map of every ``stride_px``-th row and column only (from 0; shape
        ``ceil(rows / stride_px), ceil(cols / stride_px)``), from the points on those rows, with the
        gaps and the depth-jump criterion of ``options`` kept in image pixels: what a display at that
        scale needs (the live depth contours), at a ``stride_px**2`` smaller cost.

    Returns
    -------
    DenseDepth
        Each point is written to its nearest pixel (points sharing a pixel are averaged in inverse
        depth). Along each row, consecutive points (sorted by u) at most ``max_gap_px`` apart and
        without a depth jump (``max_rel_jump``) are joined linearly in inverse depth, using their
        sub-pixel u. Then, along each column, known pixels at most ``max_vertical_gap_px`` apart
        are joined the same way. Pixels outside the span of known samples stay NaN.

    Examples
    --------
    >>> uv = np.array([[1.0, 0.0], [5.0, 0.0], [9.0, 0.0]])
    >>> dd = dense_depth(uv, np.array([20.0, 20.0, 30.0]), (1, 11))
    >>> dd.depth_mm.round(2).tolist()
    [[nan, 20.0, 20.0, 20.0, 20.0, 20.0, nan, nan, nan, 30.0, nan]]
    >>> dd.measured.nonzero()[1].tolist(), dd.interpolated.nonzero()[1].tolist()
    ([1, 5, 9], [2, 3, 4])
    """
    if not isinstance(options, DenseOptions):
        raise TypeError(f"options: expected DenseOptions, got {type(options).__name__}")
    H, W = (int(s) for s in image_shape)
    if H <= 0 or W <= 0:
        raise ValueError(f"image_shape: must be (rows, cols) > 0, got {tuple(image_shape)!r}")
    uv = np.asarray(uv, dtype=np.float64)
    z = np.ascontiguousarray(np.asarray(depth_mm, dtype=np.float64).ravel())
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv: must be (N, 2) pixel positions, got shape {uv.shape}")
    if z.shape[0] != uv.shape[0]:
        raise ValueError(f"depth_mm: must hold one depth per point ({uv.shape[0]}), got {z.shape[0]}")
    s = int(stride_px) if not isinstance(stride_px, bool) else 0
    if s != stride_px or s < 1:
        raise ValueError(f"stride_px: must be an integer >= 1, got {stride_px!r}")
    max_gap, max_vgap, jump = options.max_gap_px, options.max_vertical_gap_px, options.max_rel_jump
    if s > 1:
        with np.errstate(invalid="ignore"):
            row = np.round(uv[:, 1])
            on = np.nonzero(np.mod(row, s) == 0)[0]
        uv = np.stack([uv[on, 0] / s, row[on] / s], axis=1)
        z = np.ascontiguousarray(z[on])
        # the same gaps in image pixels; the jump is per 100 px of span, and the spans are s times shorter
        H, W, max_gap, max_vgap, jump = -(-H // s), -(-W // s), max_gap / s, max_vgap / s, jump * s
    depth = np.empty((H, W), np.float32)
    measured = np.empty((H, W), np.bool_)
    interpolated = np.empty((H, W), np.bool_)
    # the column pass is on when max_vertical_gap_px >= 2 (in image pixels, whatever the stride)
    _k.fill_rows(np.ascontiguousarray(uv[:, 0]), np.ascontiguousarray(uv[:, 1]), z,
                 float(max_gap), float(jump), depth, measured, interpolated,
                 options.max_vertical_gap_px >= 2, float(max_vgap))
    return DenseDepth(depth, measured, interpolated)


# ---------------------------------------------------------------------- 3D from depth
def _check_depth(camera: Camera, depth_mm: np.ndarray) -> np.ndarray:
    depth = np.asarray(depth_mm)
    if depth.shape != camera.shape:
        raise ValueError(f"depth_mm: must have the camera's shape (rows, cols) {camera.shape}, got {depth.shape}")
    return depth


def _lift(rays: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Points (..., 3) on ``rays`` (..., 3) at z == ``depth``; NaN where the ray does not look forward."""
    rz = rays[..., 2]
    ahead = rz > 1e-12  # a fisheye ray at or beyond 90 degrees has no point at a positive z
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(ahead, depth.astype(np.float64) / np.where(ahead, rz, 1.0), np.nan)
    return rays * scale[..., None]


def points_from_depth(camera: Camera, depth_mm: np.ndarray) -> np.ndarray:
    """3D point of every pixel of a depth map.

    Parameters
    ----------
    camera : Camera
        The camera the map was made for (its lens is undone through ``camera.pixel_rays``).
    depth_mm : (H, W) float, mm
        z per pixel, NaN where unknown; (H, W) == ``camera.shape``.

    Returns
    -------
    (H, W, 3) float64, mm
        Points in the camera frame with ``points[..., 2] == depth_mm``; NaN where the depth is
        unknown.

    Examples
    --------
    >>> cam = Camera("radtan", 4, 3, 100.0, 100.0, 1.5, 1.0)
    >>> pts = points_from_depth(cam, np.full((3, 4), 50.0))
    >>> pts.shape, pts[1, 0].round(3).tolist()
    ((3, 4, 3), [-0.75, 0.0, 50.0])
    """
    depth = _check_depth(camera, depth_mm)
    return _lift(camera.pixel_rays, depth)


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh in the camera frame.

    Attributes
    ----------
    vertices : (V, 3) float64, mm
    faces : (F, 3) int32
        Vertex indices of each triangle, wound so that the normal faces the camera.
    colors : (V, 3) uint8 or None
        RGB per vertex.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None


def _texture_rgb8(texture: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    tex = np.asarray(texture)
    if tex.shape[:2] != shape or tex.ndim not in (2, 3) or (tex.ndim == 3 and tex.shape[2] != 3):
        raise ValueError(f"texture_rgb: must be (H, W, 3) or (H, W) with (H, W) = {shape}, got {tex.shape}")
    if tex.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"texture_rgb: must be an 8- or 16-bit image, got {tex.dtype}")
    return as_rgb8(tex)


def mesh_from_depth(camera: Camera, depth_mm: np.ndarray, texture_rgb: np.ndarray | None = None,
                    stride_px: int = 4, max_edge_rel: float = 0.05) -> Mesh:
    """Grid mesh of a depth map, cut at depth discontinuities.

    Parameters
    ----------
    camera : Camera
    depth_mm : (H, W) float, mm
        z per pixel, NaN where unknown; (H, W) == ``camera.shape``.
    texture_rgb : (H, W, 3) uint8, optional
        The white-light frame, to colour the vertices (grey (H, W) and 16-bit frames are accepted).
    stride_px : int
        Vertices are the pixels of every ``stride_px``-th row and column (from 0) with a depth.
    max_edge_rel : float
        A triangle whose longest 3D edge exceeds ``max_edge_rel`` times the depth of its nearest
        vertex spans a depth discontinuity and is dropped. A cell's diagonal is ~sqrt(2) stride / f
        times the depth over cos(tilt), so the default 0.05 with stride 4 keeps surfaces tilted up to
        ~84 deg on the HD device (f ~ 1100 px) and ~68 deg at f = 300 px, and cuts every step
        higher than 5 % of the depth (1.5 mm at 30 mm).

    Returns
    -------
    Mesh
        Two triangles per grid cell whose corners all have a depth; vertices no triangle uses are
        removed.

    Examples
    --------
    >>> cam = Camera("radtan", 9, 9, 300.0, 300.0, 4.0, 4.0)
    >>> m = mesh_from_depth(cam, np.full((9, 9), 30.0), stride_px=4)
    >>> m.vertices.shape, m.faces.shape, bool(np.allclose(m.vertices[:, 2], 30.0))
    ((9, 3), (8, 3), True)
    """
    depth = _check_depth(camera, depth_mm)
    s = int(stride_px)
    if s != stride_px or s < 1:
        raise ValueError(f"stride_px: must be an integer >= 1, got {stride_px!r}")
    if not (math.isfinite(max_edge_rel) and max_edge_rel > 0):
        raise ValueError(f"max_edge_rel: must be a positive number, got {max_edge_rel!r}")
    tex = _texture_rgb8(texture_rgb, camera.shape) if texture_rgb is not None else None
    pts = _lift(camera.pixel_rays[::s, ::s], depth[::s, ::s])
    h, w = pts.shape[:2]
    P = pts.reshape(-1, 3)
    ok = np.all(np.isfinite(P), axis=1) & (P[:, 2] > 0)
    idx = np.arange(h * w, dtype=np.int64).reshape(h, w)
    a, b = idx[:-1, :-1], idx[:-1, 1:]
    c, d = idx[1:, :-1], idx[1:, 1:]
    # x right, y down, z forward: (a, c, b) and (b, c, d) have normals towards the camera (-z)
    tri = np.stack([np.stack([a, c, b], axis=-1), np.stack([b, c, d], axis=-1)], axis=2).reshape(-1, 3)
    tri = tri[ok[tri].all(axis=1)]
    T = P[tri]  # (F, 3 corners, 3)
    edge = np.stack([np.linalg.norm(T[:, 1] - T[:, 0], axis=1), np.linalg.norm(T[:, 2] - T[:, 1], axis=1),
                     np.linalg.norm(T[:, 0] - T[:, 2], axis=1)], axis=1).max(axis=1)
    tri = tri[edge <= max_edge_rel * T[:, :, 2].min(axis=1)]
    used = np.zeros(h * w, bool)
    used[tri.ravel()] = True
    remap = np.cumsum(used) - 1
    colors = np.ascontiguousarray(tex[::s, ::s].reshape(-1, 3)[used]) if tex is not None else None
    return Mesh(vertices=P[used], faces=remap[tri].astype(np.int32), colors=colors)


# ---------------------------------------------------------------------- pictures
def _depth_range(depth: np.ndarray, range_mm: tuple[float, float] | None) -> tuple[float, float]:
    if range_mm is not None:
        lo, hi = float(range_mm[0]), float(range_mm[1])
        if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
            raise ValueError(f"range_mm: must be (near, far) with far > near, got {range_mm!r}")
        return lo, hi
    finite = depth[np.isfinite(depth)]
    if finite.size == 0:
        return 0.0, 1.0
    lo, hi = (float(x) for x in np.percentile(finite, [1.0, 99.0]))  # a few outliers do not wash it out
    if not hi > lo:
        lo, hi = lo - 0.5, lo + 0.5
    return lo, hi


@functools.lru_cache(maxsize=8)
def _colour_table(cmap: str) -> np.ndarray:
    """(256, 3) uint8 RGB of a matplotlib colour map (looked up once per map)."""
    import matplotlib

    lut = np.round(matplotlib.colormaps[cmap](np.linspace(0.0, 1.0, 256))[:, :3] * 255.0).astype(np.uint8)
    lut.setflags(write=False)
    return lut


def depth_picture(depth_mm: np.ndarray, range_mm: tuple[float, float] | None = None,
                  measured: np.ndarray | None = None, cmap: str = "turbo") -> np.ndarray:
    """Colour picture of a depth map.

    Parameters
    ----------
    depth_mm : (H, W) float, mm
        NaN where unknown.
    range_mm : (near, far), optional
        Depths at the two ends of the colour map (clipped beyond); default: the 1st and 99th
        percentiles of the finite depths.
    measured : (H, W) bool, optional
        Pixels to mark (e.g. ``DenseDepth.measured``): drawn halfway to white.
    cmap : str
        A matplotlib colour map; near is its low end (blue for turbo), far its high end.

    Returns
    -------
    (H, W, 3) uint8
        RGB; black where the depth is unknown.

    Examples
    --------
    >>> pic = depth_picture(np.array([[10.0, np.nan, 20.0]]))
    >>> pic.shape, pic.dtype.name, pic[0, 1].tolist()
    ((1, 3, 3), 'uint8', [0, 0, 0])
    """
    depth = np.asarray(depth_mm, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth_mm: must be (H, W), got shape {depth.shape}")
    lo, hi = _depth_range(depth, range_mm)
    lut = _colour_table(cmap)
    finite = np.isfinite(depth)
    with np.errstate(invalid="ignore"):
        k = np.clip(np.round((depth - lo) * (255.0 / (hi - lo))), 0, 255)
    pic = lut[np.where(finite, k, 0).astype(np.intp)]
    pic[~finite] = 0
    if measured is not None:
        measured = np.asarray(measured, dtype=bool)
        if measured.shape != depth.shape:
            raise ValueError(f"measured: must have the shape of depth_mm {depth.shape}, got {measured.shape}")
        mark = measured & finite
        pic[mark] = ((pic[mark].astype(np.uint16) + 255) // 2).astype(np.uint8)
    return pic


def depth_bar_ticks(near_mm: float, far_mm: float, max_ticks: int = 6) -> np.ndarray:
    """Depths (mm) to label on a colour bar from ``near_mm`` to ``far_mm``: the multiples of the
    first step of 1, 2, 5, 10, 20, 50, ... mm that gives at most ``max_ticks`` of them.

    >>> depth_bar_ticks(15.0, 60.0).tolist()
    [20.0, 30.0, 40.0, 50.0, 60.0]
    >>> depth_bar_ticks(27.3, 29.9).tolist()
    [27.5, 28.0, 28.5, 29.0, 29.5]
    """
    span = far_mm - near_mm
    step = 1.0
    for k in range(-3, 6):
        for m in (1.0, 2.0, 5.0):
            step = m * 10.0 ** k
            if span / step <= max_ticks:
                return np.arange(math.ceil(near_mm / step - 1e-9), math.floor(far_mm / step + 1e-9) + 1) * step
    return np.array([near_mm, far_mm])


def depth_picture_with_bar(depth_mm: np.ndarray, range_mm: tuple[float, float] | None = None,
                           measured: np.ndarray | None = None, cmap: str = "turbo") -> np.ndarray:
    """:func:`depth_picture` with its colour bar in mm on the right: the picture as it is (one
    pixel per depth pixel), then a strip with the bar (near at the top, as on the live overlay)
    and its depths labelled (:func:`depth_bar_ticks`).

    Returns
    -------
    (H, W + strip, 3) uint8 RGB

    Examples
    --------
    >>> pic = depth_picture_with_bar(np.linspace(20.0, 40.0, 200 * 300).reshape(200, 300))
    >>> pic.shape[0], pic.shape[1] > 300, bool((pic[:, :300] == depth_picture(
    ...     np.linspace(20.0, 40.0, 200 * 300).reshape(200, 300))).all())
    (200, True, True)
    """
    import cv2

    depth = np.asarray(depth_mm, dtype=np.float64)
    pic = depth_picture(depth, range_mm, measured, cmap)
    lo, hi = _depth_range(depth, range_mm)
    H = depth.shape[0]
    sc = max(0.6, min(3.0, H / 540.0))
    pad = max(4, int(round(10 * sc)))
    bar_w = max(6, int(round(16 * sc)))
    fs, th = 0.4 * sc, max(1, int(round(sc)))
    labels = [(float(z), f"{z:g}") for z in depth_bar_ticks(lo, hi)]
    text_w = max(cv2.getTextSize(t + " mm", cv2.FONT_HERSHEY_SIMPLEX, fs, th)[0][0] for _, t in labels) if labels else 0
    strip = np.full((H, 2 * pad + bar_w + pad + text_w, 3), 32, np.uint8)
    top, bot = pad + int(round(8 * sc)), H - pad
    if bot - top >= 8:
        col = depth_picture(np.linspace(lo, hi, bot - top)[:, None].repeat(bar_w, axis=1), (lo, hi), cmap=cmap)
        strip[top:bot, pad:pad + bar_w] = col
        x = pad + bar_w + pad
        for k, (z, t) in enumerate(labels):
            y = int(round(top + (z - lo) / (hi - lo) * (bot - top - 1)))
            cv2.line(strip, (pad + bar_w, y), (pad + bar_w + pad // 2, y), (230, 230, 230), th)
            cv2.putText(strip, t + (" mm" if k == 0 else ""), (x, y + int(4 * sc)), cv2.FONT_HERSHEY_SIMPLEX, fs,
                        (230, 230, 230), th, cv2.LINE_AA)
    return np.concatenate([pic, strip], axis=1)


def depth_figure(path: str | Path, depth_mm: np.ndarray, range_mm: tuple[float, float] | None = None,
                 measured: np.ndarray | None = None, title: str | None = None, cmap: str = "turbo",
                 dpi: int = 110) -> Path:
    """Write a depth map as a PNG figure with pixel axes and a colour bar in mm (for reports).

    Parameters
    ----------
    path : path of the PNG
        Written atomically (temporary file, then rename); the folder is created if needed.
    depth_mm, range_mm, measured, cmap
        As for :func:`depth_picture`.
    title : str, optional
    dpi : int

    Returns
    -------
    Path
        ``path``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    depth = np.asarray(depth_mm, dtype=np.float64)
    pic = depth_picture(depth, range_mm, measured, cmap)
    lo, hi = _depth_range(depth, range_mm)
    H, W = depth.shape
    fig = Figure(figsize=(7.0, 7.0 * H / W * 0.85 + 0.6), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.imshow(pic, interpolation="nearest")  # pixel centres at integer (u, v), as in the conventions
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    if title:
        ax.set_title(title)
    bar = fig.colorbar(ScalarMappable(Normalize(lo, hi), cmap), ax=ax, shrink=0.9)
    bar.set_label("depth z (mm)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png")
    return path
