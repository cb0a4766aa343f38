"""``system.json``: a calibrated structured-light system (camera, laser, light surfaces, spline, quality).

Versioned and validated on load. A calibration file of another version, or made for another
pattern, is an error, never a guess.
"""

from __future__ import annotations

import hashlib
from datetime import datetime, timezone
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_serializer, model_validator

from endo3d import __version__
from endo3d.geometry.camera import Camera
from endo3d.geometry.projector import Projector, rotation_from_rotvec
from endo3d.geometry.rays import ConeSurface, PlaneSurface
from endo3d.io.atomic import write_text_atomic
from endo3d.io.errors import InputError, field_error, read_json_object, validate_file_model
from endo3d.patterns.pattern import Pattern

SYSTEM_FILE_VERSION = 1
SYSTEM_KIND = "endo3d-system"


class _M(BaseModel):
    model_config = ConfigDict(extra="forbid")


class CameraEntry(_M):
    """The calibrated camera. ``image_circle`` (optional, ``[u, v, radius]`` px): the part of the frame
    the lens images and its model holds over; absent for a lens whose image fills the frame."""

    model: Literal["radtan", "fisheye"]
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    dist: list[float]
    rms_px: float = Field(ge=0)
    heldout_rms_px: dict[str, float] = {}
    n_views: int = Field(ge=0)
    image_circle: tuple[float, float, float] | None = None

    @field_validator("image_circle")
    @classmethod
    def _circle(cls, v):
        if v is not None and not (np.all(np.isfinite(v)) and v[2] > 0):
            raise ValueError("must be [u, v, radius] px, finite, with a positive radius")
        return v

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        data = handler(self)
        if data.get("image_circle") is None:  # files of frame-filling lenses stay as they were
            data.pop("image_circle", None)
        return data

    def to_camera(self) -> Camera:
        try:
            return Camera(self.model, self.width, self.height, self.fx, self.fy, self.cx, self.cy, tuple(self.dist),
                          self.image_circle)
        except ValueError as err:  # the camera calls it circle; this file, image_circle
            text = str(err)
            raise ValueError("image_circle:" + text[len("circle:"):] if text.startswith("circle:") else text) from None

    @classmethod
    def from_camera(cls, cam: Camera, rms_px: float, heldout: dict[str, float], n_views: int) -> CameraEntry:
        return cls(model=cam.model, width=cam.width, height=cam.height, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy,
                   dist=list(cam.dist), rms_px=rms_px, heldout_rms_px=heldout, n_views=n_views,
                   image_circle=cam.circle)


class LaserEntry(_M):
    wavelength_nm: float = Field(ge=200, le=2000)
    channel_weights: tuple[float, float, float]
    line_axis: Literal["rows", "cols"] = "rows"
    line_sigma_px: float = Field(gt=0)


class SurfaceEntry(_M):
    """A stripe's model-based light surface: a plane (n . X = offset) or a cone."""

    model: Literal["plane", "cone"]
    normal: tuple[float, float, float] | None = None
    offset_mm: float | None = None
    apex_mm: tuple[float, float, float] | None = None
    axis: tuple[float, float, float] | None = None
    alpha: float | None = None
    rms_mm: float = Field(ge=0)

    def to_surface(self):
        if self.model == "plane":
            if self.normal is None or self.offset_mm is None:
                raise ValueError("a plane surface needs normal and offset_mm")
            return PlaneSurface(np.array(self.normal), float(self.offset_mm))
        if self.apex_mm is None or self.axis is None or self.alpha is None:
            raise ValueError("a cone surface needs apex_mm, axis and alpha")
        return ConeSurface(np.array(self.apex_mm), np.array(self.axis), float(self.alpha))


class SplineEntry(_M):
    """Model-free calibration: 1/z as a tensor-product B-spline of undistorted (x, y)."""

    tx: list[float]
    ty: list[float]
    coeffs: list[float]
    kx: int = Field(ge=1, le=5)
    ky: int = Field(ge=1, le=5)
    bbox: tuple[float, float, float, float]
    rms_mm: float = Field(ge=0)

    @field_validator("tx", "ty", "coeffs", "bbox")
    @classmethod
    def _finite(cls, v):
        if not np.all(np.isfinite(v)):
            raise ValueError("must be finite")
        return v

    @model_validator(mode="after")
    def _shape(self) -> SplineEntry:
        # what the reconstruction's B-spline needs: knots in order, enough of them, one coefficient
        # per pair of basis functions
        for name, t, k in (("tx", self.tx, self.kx), ("ty", self.ty, self.ky)):
            if len(t) < 2 * (k + 1):
                raise ValueError(f"{name}: a degree-{k} spline needs at least {2 * (k + 1)} knots, got {len(t)}")
            if np.any(np.diff(t) < 0):
                raise ValueError(f"{name}: the knots must not decrease")
        n = (len(self.tx) - self.kx - 1) * (len(self.ty) - self.ky - 1)
        if len(self.coeffs) != n:
            raise ValueError(f"coeffs: the knots and degrees give {n} coefficients, got {len(self.coeffs)}")
        x0, x1, y0, y1 = self.bbox
        if not (x0 <= x1 and y0 <= y1):
            raise ValueError(f"bbox: must be (x0, x1, y0, y1) with x0 <= x1 and y0 <= y1, got {list(self.bbox)}")
        return self


class StripeEntry(_M):
    id: int
    alpha: float
    surface: SurfaceEntry
    spline: SplineEntry | None = None
    default_method: Literal["surface", "spline"] = "surface"
    heldout_rms_mm: dict[str, float] = {}


class ProjectorEntry(_M):
    """The laser-DOE projector fitted jointly to all stripes (optional; multi-stripe calibrations).

    Pose in the camera frame (``X_cam = R(rotvec_rad) X_proj + t_mm``) and the common scale of the
    designed alphas. The roll about the projector x axis is not observable from stripes; it is a
    convention of the fit (see :mod:`endo3d.calib.stripes`).
    """

    rotvec_rad: tuple[float, float, float]
    t_mm: tuple[float, float, float]
    alpha_scale: float = Field(gt=0)
    rms_mm: float = Field(ge=0)
    heldout_rms_mm: float | None = Field(None, ge=0)
    n_points: int = Field(0, ge=0)
    n_stripes: int = Field(0, ge=0)

    @field_validator("rotvec_rad", "t_mm")
    @classmethod
    def _finite(cls, v):
        if not np.all(np.isfinite(v)):
            raise ValueError("must be finite")
        return v

    def to_projector(self) -> Projector:
        """The pose as a :class:`~endo3d.geometry.projector.Projector` (no pattern)."""
        return Projector(rotation_from_rotvec(np.array(self.rotvec_rad)), np.array(self.t_mm))


class PatternEntry(_M):
    name: str
    n_stripes: int = Field(ge=1)
    fingerprint: str = Field(min_length=8)


class _CalibrationFile(_M):
    """The head that ``system.json`` and ``camera.json`` share: which file it is (``kind``, set by
    each; the keys keep this order in the files), its version and writer, the image size and camera."""

    kind: str
    version: int
    generator: str = ""
    created: str = ""
    image_size: tuple[int, int]
    camera: CameraEntry


class SystemFile(_CalibrationFile):
    """``system.json``: a calibrated device (camera, laser, projector, stripes, depth range), versioned;
    see docs/formats.md. Read with :func:`load_system`, written with :func:`save_system`."""

    kind: Literal["endo3d-system"] = SYSTEM_KIND
    laser: LaserEntry
    pattern: PatternEntry
    stripes: list[StripeEntry] = Field(min_length=1)
    projector: ProjectorEntry | None = None
    depth_range_mm: tuple[float, float]
    quality: dict[str, float | int | str] = {}
    warnings: list[str] = []


def pattern_fingerprint(pattern: Pattern) -> str:
    """A short hash of a pattern's geometry (stripes, grid), to tell calibrations of other patterns apart."""
    h = hashlib.sha256()
    h.update(pattern.name.encode())
    h.update(np.round(np.array(pattern.alpha_range + pattern.beta_range), 9).tobytes())
    for s in pattern.stripes:
        h.update(np.round(np.array([s.id, s.alpha, s.beta_min, s.beta_max, s.sigma_alpha]), 9).tobytes())
        if s.dashed:  # continuous stripes hash as before, so existing calibrations stay valid
            h.update(np.round(np.array([s.period, s.duty, s.phase]), 9).tobytes())
        h.update(s.code.encode())
    return h.hexdigest()[:16]


def now_iso() -> str:
    return datetime.now(timezone.utc).replace(microsecond=0).isoformat()


def check_system_output(path: str | Path, inputs=(), option: str = "-o") -> Path:
    """Check where a calibration will be written: a new file, or a calibration endo3d wrote (replaced).

    Raises
    ------
    OutputError
        One line naming the path: a folder, a missing or read-only folder, a file of the user's,
        or an input.
    """
    from endo3d.io.outputs import check_output_file, json_kind_is

    return check_output_file(path, "an endo3d calibration", json_kind_is(SYSTEM_KIND), inputs=inputs, option=option)


def save_system(system: SystemFile, path: str | Path) -> Path:
    """Write ``system.json`` atomically (temp file, then rename), after :func:`check_system_output`."""
    return write_text_atomic(check_system_output(path), system.model_dump_json(indent=2) + "\n")


def load_system(path: str | Path, pattern: Pattern | None = None) -> SystemFile:
    """Read and validate ``system.json``; with ``pattern``, check that the calibration was made for it.

    Raises
    ------
    InputError
        Missing or unreadable file, another kind or version, a field out of range, or a calibration of
        another pattern; the message names the file and the field.
    """
    path = Path(path)
    data = read_json_object(path, missing_hint="make one with endo3d calibrate")
    if data.get("kind") != SYSTEM_KIND:
        raise InputError(field_error(str(path), "kind", "not an endo3d calibration file"))
    if data.get("version") != SYSTEM_FILE_VERSION:
        raise InputError(field_error(str(path), "version", f"calibration file version {_short(data.get('version'))} "
                                     f"is not supported (this endo3d {__version__} reads version "
                                     f"{SYSTEM_FILE_VERSION}); recalibrate"))
    sf = validate_file_model(SystemFile, data, str(path))
    checks = [("camera", sf.camera.to_camera)]
    checks += [(f"stripes[{i}].surface", s.surface.to_surface) for i, s in enumerate(sf.stripes)]
    if sf.projector is not None:
        checks.append(("projector", sf.projector.to_projector))
    for where, check in checks:
        try:
            check()
        except ValueError as err:  # the geometry's own checks name the field of the part they build
            raise InputError(field_error(str(path), where, str(err))) from None
    if pattern is not None and (sf.pattern.fingerprint != pattern_fingerprint(pattern)):
        raise InputError(field_error(str(path), "pattern", f"this calibration was made for pattern {sf.pattern.name!r} "
                                     f"({sf.pattern.fingerprint}), not for {pattern.name!r} "
                                     f"({pattern_fingerprint(pattern)})"))
    return sf


def _short(value, limit: int = 40) -> str:
    """``repr(value)``, cut to ``limit`` characters (a corrupt file may hold anything there)."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def check_frame_size(image: np.ndarray, system: SystemFile, source: str = "system.json", name: str = "frame") -> None:
    """InputError naming the frame when its size differs from the calibration's (``image``: (H, W[, C]))."""
    h, w = image.shape[:2]
    W, H = system.image_size
    if (w, h) != (W, H):
        raise InputError(f"{name}: image is {w}x{h}, the calibration ({source}) is for {W}x{H}")


# ------------------------------------------------------------------------ camera.json
CAMERA_KIND = "endo3d-camera"
CAMERA_FILE_VERSION = 1


class CameraFile(_CalibrationFile):
    """``camera.json`` (``endo3d calibrate --camera-only``): a calibrated camera on its own, to be
    reused by a later laser or stripe calibration (``--camera camera.json``)."""

    kind: Literal["endo3d-camera"] = CAMERA_KIND
    quality: dict[str, float | int | str] = {}
    warnings: list[str] = []


def check_camera_output(path: str | Path, inputs=(), option: str = "-o") -> Path:
    """Check where a camera calibration will be written: new, or a ``camera.json`` endo3d wrote."""
    from endo3d.io.outputs import check_output_file, json_kind_is

    return check_output_file(path, "an endo3d camera calibration", json_kind_is(CAMERA_KIND), inputs=inputs,
                             option=option)


def save_camera(camera: CameraFile, path: str | Path) -> Path:
    """Write ``camera.json`` atomically, after :func:`check_camera_output`."""
    return write_text_atomic(check_camera_output(path), camera.model_dump_json(indent=2) + "\n")


def load_camera(path: str | Path) -> CameraFile:
    """Read and validate ``camera.json`` (or take the camera of a ``system.json``).

    Raises
    ------
    InputError
        Missing or unreadable, another kind or version, a field out of range; naming the file and field.
    """
    path = Path(path)
    data = read_json_object(path, missing_hint="make one with endo3d calibrate --camera-only")
    if data.get("kind") == SYSTEM_KIND:  # a full calibration holds a camera too
        sf = load_system(path)
        return CameraFile(version=CAMERA_FILE_VERSION, generator=sf.generator, created=sf.created,
                          image_size=sf.image_size, camera=sf.camera, quality={}, warnings=[])
    if data.get("kind") != CAMERA_KIND:
        raise InputError(field_error(str(path), "kind", "not an endo3d camera calibration (camera.json) nor a "
                                     "system.json"))
    if data.get("version") != CAMERA_FILE_VERSION:
        raise InputError(field_error(str(path), "version", f"camera file version {_short(data.get('version'))} is "
                                     f"not supported (this endo3d {__version__} reads version "
                                     f"{CAMERA_FILE_VERSION})"))
    cf = validate_file_model(CameraFile, data, str(path))
    try:
        cf.camera.to_camera()
    except ValueError as err:
        raise InputError(field_error(str(path), "camera", str(err))) from None
    if tuple(cf.image_size) != (cf.camera.width, cf.camera.height):
        raise InputError(field_error(str(path), "image_size", f"{list(cf.image_size)} is not the camera's "
                                     f"{cf.camera.width}x{cf.camera.height}"))
    return cf
