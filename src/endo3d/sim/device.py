"""The virtual device: what ``device.json`` holds (true camera, projector, laser, optics, sensor).

The file is validated on load: every field has its allowed range, and an error names the field.
It is ground truth: the pipeline never reads it, only the simulator, the tests and the benches.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_serializer, model_validator

from endo3d.geometry.camera import N_DIST, Camera
from endo3d.io.errors import InputError, check_file_version, read_json_object, validate_file_model
from endo3d.geometry.projector import Projector, rotation_from_rotvec

DEVICE_FILE_VERSION = 1


class DeviceError(InputError):
    """An invalid device description; the message names the field and the allowed range."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CameraSpec(_Strict):
    """The camera's intrinsics (OpenCV conventions, pixels)."""

    model: Literal["radtan", "fisheye"] = "fisheye"
    width: int = Field(1920, gt=0, le=8192, description="image width, px")
    height: int = Field(1080, gt=0, le=8192, description="image height, px")
    fx: float = Field(1100.0, gt=0, description="focal length, px")
    fy: float = Field(1100.0, gt=0, description="focal length, px")
    cx: float = Field(961.3, description="principal point u, px")
    cy: float = Field(538.2, description="principal point v, px")
    dist: tuple[float, ...] = (-0.045, 0.012, -0.004, 0.0006)
    fov_deg: float | None = Field(None, gt=0.0, le=270.0,
                                  description="diagonal field of view (across the image circle, when there is one); "
                                              "when given, fx = fy are derived from it")
    image_circle_px: float | None = Field(None, gt=0.0, le=8192.0,
                                          description="radius of the image circle of a circular fisheye, px: nothing "
                                                      "is imaged outside it (None: the image fills the frame)")
    image_circle_centre_px: tuple[float, float] | None = Field(
        None, description="centre (u, v) of the image circle, px (None: the principal point)")

    @model_validator(mode="after")
    def _check(self) -> CameraSpec:
        if len(self.dist) != N_DIST[self.model]:
            raise ValueError(f"dist: the {self.model} model takes {N_DIST[self.model]} coefficients, got {len(self.dist)}")
        if self.image_circle_centre_px is not None and self.image_circle_px is None:
            raise ValueError("image_circle_centre_px: give image_circle_px (the radius) too")
        if self.image_circle_centre_px is not None and not all(math.isfinite(x) for x in self.image_circle_centre_px):
            raise ValueError(f"image_circle_centre_px: must be finite, got {list(self.image_circle_centre_px)}")
        if self.fov_deg is not None:
            # the fields are validated (types, ranges) by now: the focal length follows from them
            f = self._focal_from_fov()
            object.__setattr__(self, "fx", f)
            object.__setattr__(self, "fy", f)
        try:
            self.to_camera()  # raises ValueError naming the field
        except ValueError as err:  # the camera calls it circle; device.json, image_circle_px / _centre_px
            text = str(err)
            if text.startswith("circle:"):
                name = "image_circle_centre_px" if self.image_circle_centre_px is not None else "image_circle_px"
                raise ValueError(name + ":" + text[len("circle:"):]) from None
            raise
        return self

    def _focal_from_fov(self) -> float:
        """fx = fy that give the diagonal field of view ``fov_deg`` through the lens's distortion."""
        fov = self.fov_deg
        if self.model == "radtan" and fov >= 180.0:
            raise ValueError(f"fov_deg: a radial-tangential lens cannot see 180 degrees or more (allowed: below 180), "
                             f"got {fov:g}; use the fisheye model")
        half = np.radians(fov / 2)
        r_und = np.tan(half) if self.model == "radtan" else half
        r2 = r_und * r_und
        if self.model == "radtan":
            k1, k2, _, _, k3 = self.dist
            r_d = r_und * (1 + r2 * (k1 + r2 * (k2 + r2 * k3)))
        else:
            k1, k2, k3, k4 = self.dist
            r_d = r_und * (1 + r2 * (k1 + r2 * (k2 + r2 * (k3 + r2 * k4))))
        if not (math.isfinite(r_d) and r_d > 0):
            raise ValueError(f"fov_deg: the distortion folds over before {fov:g} degrees")
        # the image radius must grow with the field angle up to the edge: where it turns back, rays
        # of two angles meet one pixel, and the frame's corners see a narrower field than asked for
        th = np.linspace(0.0, half, 257)[1:]
        ru = np.tan(th) if self.model == "radtan" else th
        q = ru * ru
        if self.model == "radtan":
            rd = ru * (1 + q * (k1 + q * (k2 + q * k3)))
        else:
            rd = ru * (1 + q * (k1 + q * (k2 + q * (k3 + q * k4))))
        if np.any(np.diff(rd) <= 0):
            at = float(np.degrees(2 * th[int(np.argmax(np.diff(rd) <= 0))]))
            raise ValueError(f"fov_deg: the distortion folds over at {at:.0f} of the {fov:g} degrees asked for")
        reach = self.image_circle_px if self.image_circle_px is not None else np.hypot(self.width / 2, self.height / 2)
        f = float(reach / r_d)
        if not math.isfinite(f):
            raise ValueError(f"fov_deg: gives no finite focal length with this distortion, got {fov:g} degrees")
        return f

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        data = handler(self)
        for k in ("image_circle_px", "image_circle_centre_px"):  # devices without a circle: device.json as before
            if data.get(k) is None:
                data.pop(k, None)
        return data

    @property
    def image_circle(self) -> tuple[float, float, float] | None:
        """(u, v, radius) px of the image circle, or None when the image fills the frame."""
        if self.image_circle_px is None:
            return None
        u, v = self.image_circle_centre_px if self.image_circle_centre_px is not None else (self.cx, self.cy)
        return (float(u), float(v), float(self.image_circle_px))

    def to_camera(self) -> Camera:
        return Camera(self.model, self.width, self.height, self.fx, self.fy, self.cx, self.cy, tuple(self.dist),
                      self.image_circle)


class ProjectorSpec(_Strict):
    """The laser-DOE projector's pose in the camera frame."""

    rotvec_rad: tuple[float, float, float] = Field(
        (0.012, -0.1651, 0.02), description="rotation vector of R_cam_from_proj, radians")
    t_mm: tuple[float, float, float] = Field(
        (5.0, 0.25, 0.4), description="projector centre in the camera frame, mm")

    @field_validator("rotvec_rad")
    @classmethod
    def _rot(cls, v):
        if not math.sqrt(sum(x * x for x in v)) < math.pi / 2:
            raise ValueError("rotation angle must be below 90 degrees (the projector looks forward)")
        return v

    @field_validator("t_mm")
    @classmethod
    def _base(cls, v):
        b = math.sqrt(sum(x * x for x in v))
        if not 0.5 <= b <= 50.0:
            raise ValueError(f"baseline |t_mm| must be within 0.5-50 mm, got {b:.3g} mm")
        return v


class LaserSpec(_Strict):
    wavelength_nm: float = Field(650.0, ge=380.0, le=1100.0, description="laser wavelength, nm")
    power: float = Field(1.0, gt=0, le=100.0, description="relative power; 1 puts a frontal line at 30 mm near 2/3 of full scale")
    speckle_contrast: float = Field(0.25, ge=0.0, le=1.0, description="speckle contrast (std/mean), 1 = fully developed")
    speckle_grain_px: float = Field(1.6, ge=0.5, le=20.0, description="mean speckle grain size, px")


class OpticsSpec(_Strict):
    blur_sigma_px: float = Field(0.7, ge=0.0, le=10.0, description="in-focus PSF sigma, px")
    focus_mm: float = Field(30.0, gt=1.0, le=500.0, description="best-focus distance, mm")
    defocus_px_mm: float = Field(12.0, ge=0.0, le=1000.0, description="defocus sigma per 1/mm away from focus, px*mm")
    vignetting: float = Field(0.45, ge=0.0, lt=1.0, description="relative fall-off at the image corners")


class SensorSpec(_Strict):
    full_well_e: float = Field(9000.0, gt=10.0, description="electrons at the saturation level")
    read_noise_e: float = Field(4.0, ge=0.0, description="read noise, electrons rms")
    black_level_dn: float = Field(2.0, ge=0.0, lt=64.0, description="black level, 8-bit DN")
    ambient_leak: float = Field(0.06, ge=0.0, le=1.0, description="share of the white light present in pattern frames")
    white_level: float = Field(0.55, gt=0.0, le=4.0, description="white-light exposure of a frontal wall at 30 mm, share of full scale")


class DeviceSpec(_Strict):
    """Everything the simulator needs to know about a device; the content of ``device.json``."""

    version: int = DEVICE_FILE_VERSION
    name: str = "endo3d-virtual-hd"
    camera: CameraSpec = CameraSpec()
    projector: ProjectorSpec = ProjectorSpec()
    laser: LaserSpec = LaserSpec()
    optics: OpticsSpec = OpticsSpec()
    sensor: SensorSpec = SensorSpec()

    @field_validator("version")
    @classmethod
    def _version(cls, v):
        return check_file_version(v, DEVICE_FILE_VERSION, "device")

    def camera_model(self) -> Camera:
        return self.camera.to_camera()

    def projector_model(self, pattern=None) -> Projector:
        return Projector(rotation_from_rotvec(np.array(self.projector.rotvec_rad)), np.array(self.projector.t_mm), pattern)

    def scaled(self, width: int, height: int) -> DeviceSpec:
        """The same device with the sensor resampled to ``width`` x ``height`` (for fast tests)."""
        cam = self.camera_model().with_size(width, height)
        s = width / self.camera.width
        circle = {}
        if cam.circle is not None:
            circle = dict(image_circle_px=cam.circle[2],
                          image_circle_centre_px=None if self.camera.image_circle_centre_px is None else cam.circle[:2])
        cs = self.camera.model_copy(update=dict(width=cam.width, height=cam.height, fx=cam.fx, fy=cam.fy,
                                                 cx=cam.cx, cy=cam.cy, **circle))
        lz = self.laser.model_copy(update=dict(speckle_grain_px=max(0.5, self.laser.speckle_grain_px * s)))
        op = self.optics.model_copy(update=dict(blur_sigma_px=self.optics.blur_sigma_px * s,
                                                defocus_px_mm=self.optics.defocus_px_mm * s))
        return self.model_copy(update=dict(camera=cs, laser=lz, optics=op, name=f"{self.name}-{width}x{height}"))


def device_from_dict(data: dict, source: str = "device") -> DeviceSpec:
    """Validate a device description; :class:`DeviceError` naming the field on failure."""
    return validate_file_model(DeviceSpec, data, source, DeviceError)


def load_device(path: str | Path) -> DeviceSpec:
    """Read and validate ``device.json``.

    Raises
    ------
    DeviceError
        When the file is missing, not JSON, or a field is out of range (the message names it).
    """
    path = Path(path)
    data = read_json_object(path, DeviceError)
    return device_from_dict(data, str(path))


def device_to_json(device: DeviceSpec) -> str:
    """The device as pretty JSON text (what ``device.json`` holds)."""
    return device.model_dump_json(indent=2) + "\n"


def circular_fisheye_device() -> DeviceSpec:
    """A circular fisheye: 1032x778, a 190-degree lens whose image circle (radius 370 px) lies inside
    the frame, black outside it. The rest (projector, laser, optics, sensor) is the default device's.

    Examples
    --------
    >>> cam = circular_fisheye_device().camera_model()
    >>> cam.circle, round(float(np.degrees(cam.diagonal_fov_rad())))
    ((515.8, 389.1, 370.0), 190)
    """
    return DeviceSpec(name="endo3d-virtual-circular-fisheye", camera=CameraSpec(
        model="fisheye", width=1032, height=778, cx=515.8, cy=389.1, dist=(0.012, -0.003, 0.0004, 0.0),
        fov_deg=190.0, image_circle_px=370.0))


def default_device() -> DeviceSpec:
    """The default virtual endoscope: 1920x1080 fisheye, ~120 degrees diagonal, 5 mm baseline, 650 nm.

    Examples
    --------
    >>> dev = default_device()
    >>> cam = dev.camera_model()
    >>> bool(115 < np.degrees(cam.diagonal_fov_rad()) < 125), round(dev.projector_model().baseline_mm, 2)
    (True, 5.02)
    """
    return DeviceSpec()


def other_device() -> DeviceSpec:
    """A device unlike the default, for tests and benches that must not be tuned to one device:
    1280x720 radial-tangential lens (strong barrel), 520 nm green laser, the projector 3.2 mm on
    the camera's -x side (the default's is on +x), turned by a few degrees.

    Examples
    --------
    >>> dev = other_device()
    >>> dev.camera.model, dev.camera.width, dev.laser.wavelength_nm, round(dev.projector_model().baseline_mm, 2)
    ('radtan', 1280, 520.0, 3.23)
    """
    return device_from_dict({
        "name": "other-radtan-green",
        "camera": {"model": "radtan", "width": 1280, "height": 720, "fx": 700.0, "fy": 702.0, "cx": 641.0,
                   "cy": 358.5, "dist": [-0.28, 0.09, 0.0008, -0.0005, -0.012]},
        "projector": {"rotvec_rad": [-0.02, 0.11, -0.03], "t_mm": [-3.2, 0.4, 0.2]},
        "laser": {"wavelength_nm": 520.0},
    })


#: The ranges :func:`random_device` draws from: devices that fit the conventions (the camera-projector
#: baseline across the stripes, the projector looking forward beside the lens) and the built-in
#: coded patterns' design (a baseline of at most 6 mm over 15-60 mm: ``patterns.coded.direct_pattern``).
RANDOM_DEVICE_RANGES = {
    "size_px": ((1920, 1080), (1600, 900), (1280, 720), (1280, 800), (1024, 768), (960, 540)),
    "fisheye_share": 0.6,
    "fov_deg": {"fisheye": (110.0, 160.0), "radtan": (95.0, 125.0)},  # (narrower: the bench board does not fit)
    "baseline_mm": (2.5, 6.0),
    "toe_in_rad": (0.0, 0.2),  # the projector turned toward the camera's axis
    "tilt_rad": 0.04,  # +- about the other two axes
    "offset_mm": (0.6, 0.8),  # +- across (y) and along (z) the baseline
    "wavelength_nm": (450.0, 680.0),
    "power": (0.6, 1.6),
    "speckle_contrast": (0.1, 0.35),
    "blur_sigma_px_hd": (0.5, 1.0),
    "focus_mm": (20.0, 40.0),
    "read_noise_e": (2.0, 8.0),
    "white_level": (0.4, 0.7),
}


def random_device(rng: np.random.Generator, size_px: tuple[int, int] | None = None) -> DeviceSpec:
    """A device drawn at random within :data:`RANDOM_DEVICE_RANGES`: lens model and field of view,
    distortion, principal point, resolution, baseline on either side, projector tilts and offsets,
    laser wavelength and power, speckle, blur, focus and noise. For tests and benches that must hold
    for any device, not for the one the code was tuned on.

    Parameters
    ----------
    rng : numpy Generator (the device is a function of its state)
    size_px : (width, height), optional — else drawn from the ranges

    Examples
    --------
    >>> a, b = random_device(np.random.default_rng(1)), random_device(np.random.default_rng(1))
    >>> a == b, 2.5 <= a.projector_model().baseline_mm <= 6.1
    (True, True)
    """
    R = RANDOM_DEVICE_RANGES
    if size_px is None:
        size_px = R["size_px"][int(rng.integers(len(R["size_px"])))]
    W, H = int(size_px[0]), int(size_px[1])
    s = W / 1920.0  # pixel sizes scale with the resolution
    model = "fisheye" if rng.random() < R["fisheye_share"] else "radtan"
    for _ in range(100):  # a draw whose distortion folds over within the field of view is drawn again
        if model == "fisheye":
            dist = (rng.uniform(-0.06, 0.03), rng.uniform(-0.01, 0.02), rng.uniform(-0.005, 0.005),
                    rng.uniform(-0.001, 0.001))
        else:
            dist = (rng.uniform(-0.32, -0.05), rng.uniform(0.0, 0.1), rng.uniform(-1e-3, 1e-3),
                    rng.uniform(-1e-3, 1e-3), rng.uniform(-0.015, 0.0))
        try:
            cam = CameraSpec(model=model, width=W, height=H, cx=W / 2 + rng.uniform(-0.01, 0.01) * W,
                             cy=H / 2 + rng.uniform(-0.01, 0.01) * H, dist=dist,
                             fov_deg=float(rng.uniform(*R["fov_deg"][model])))
            break
        except ValueError:
            continue
    else:  # pragma: no cover - the ranges are drawn from for valid lenses
        raise RuntimeError("random_device: no valid lens in 100 draws")
    side = 1.0 if rng.random() < 0.5 else -1.0
    b = float(rng.uniform(*R["baseline_mm"]))
    oy, oz = R["offset_mm"]
    t = (side * b, float(rng.uniform(-oy, oy)), float(rng.uniform(-oz, oz)))
    tilt = R["tilt_rad"]
    rot = (float(rng.uniform(-tilt, tilt)), -side * float(rng.uniform(*R["toe_in_rad"])), float(rng.uniform(-tilt, tilt)))
    wl = float(rng.uniform(*R["wavelength_nm"]))
    return DeviceSpec(
        name=f"random-{model}-{W}x{H}-{'+' if side > 0 else '-'}{b:.1f}mm-{wl:.0f}nm",
        camera=cam,
        projector=ProjectorSpec(rotvec_rad=rot, t_mm=t),
        laser=LaserSpec(wavelength_nm=wl, power=float(rng.uniform(*R["power"])),
                        speckle_contrast=float(rng.uniform(*R["speckle_contrast"])),
                        speckle_grain_px=max(0.5, 1.6 * s * float(rng.uniform(0.8, 1.3)))),
        optics=OpticsSpec(blur_sigma_px=float(rng.uniform(*R["blur_sigma_px_hd"])) * s,
                          focus_mm=float(rng.uniform(*R["focus_mm"])), defocus_px_mm=12.0 * s * float(rng.uniform(0.6, 1.4)),
                          vignetting=float(rng.uniform(0.3, 0.6))),
        sensor=SensorSpec(read_noise_e=float(rng.uniform(*R["read_noise_e"])),
                          white_level=float(rng.uniform(*R["white_level"])),
                          ambient_leak=float(rng.uniform(0.02, 0.1))),
    )
