"""Physically based frames of the virtual endoscope.

Radiometry (linear, in units of the sensor's full well):

* pattern light on the surface: ``P * I(alpha, beta) * cos(incidence) / r_proj^2`` (a point source),
  Lambertian reflection with the tissue's albedo at the laser wavelength, zero where the projector's
  view of the point is blocked (projector shadows), plus a specular lobe on wet tissue;
* white light from the tip: ``W * albedo * cos(incidence) / r^2`` plus specular highlights;
* the camera sees radiance (no 1/r^2 on the way back), times vignetting;
* laser speckle (multiplicative, exponential statistics mixed to a settable contrast, grain set by
  the aperture), depth-dependent defocus, motion blur;
* sensor: photon shot noise, read noise, black level, 8-bit quantisation with saturation.

Colour: the three channels' spectral responses (smooth models of an RGB sensor's filters) weigh the
laser wavelength, so a red, green or near-infrared laser lands in the channels it would on a real sensor.

Implementation: the per-pixel work runs in numba kernels (``sim/_kernels/``), single-threaded, in
two fused passes over the pixels plus one compose-and-readout pass per frame. Ray parameters and hit
points are float64, radiometry float32. Blur and motion blur are linear, so the white light and the
laser (a crop around the lit pixels) are blurred apart and added when a frame is read out. The
random numbers (speckle phases, sensor noise) are standard normals of a counter-based generator
seeded from ``rng``: the same seed gives the same frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
import scipy.fft

from endo3d.geometry.camera import Camera
from endo3d.geometry.projector import Projector
from endo3d.sim.device import DeviceSpec
from endo3d.sim import _kernels as _k
from endo3d.sim.scene import Hit, Scene, cast_rays, cast_rays_into

#: Reference geometry for the exposure constants: a frontal wall at 30 mm.
REF_DISTANCE_MM = 30.0
#: Tissue albedo in (R, G, B) under white light, before texture.
TISSUE_RGB = np.array([0.78, 0.42, 0.33])
METAL_RGB = np.array([0.55, 0.56, 0.58])
#: What a vessel takes away from the albedo in (R, G, B) at its centre line.
VESSEL_RGB = np.array([0.15, 0.55, 0.5])


def channel_response(wavelength_nm: float) -> np.ndarray:
    """(3,) relative response of the R, G, B channels at a wavelength (smooth filter models).

    Examples
    --------
    >>> r = channel_response(650.0)
    >>> int(np.argmax(r)), bool(r[0] > 5 * r[1])
    (0, True)
    """
    lam = float(wavelength_nm)
    centres = np.array([605.0, 535.0, 460.0])
    widths = np.array([42.0, 38.0, 34.0])
    resp = np.exp(-0.5 * ((lam - centres) / widths) ** 2)
    # the red filter stays open into the near infrared; all three leak there (no IR-cut filter)
    if lam > 605.0:
        resp[0] = max(resp[0], np.exp(-0.5 * ((lam - 605.0) / 120.0) ** 2))
    if lam > 750.0:
        resp = np.maximum(resp, 0.25 * np.exp(-(lam - 750.0) / 250.0))
    return resp / resp.max()


def albedo_at(wavelength_nm: float, albedo_rgb: np.ndarray) -> np.ndarray:
    """(N,) albedo at a wavelength, interpolated from per-channel albedos (N, 3) by the filter weights."""
    w = channel_response(wavelength_nm)
    return albedo_rgb @ (w / w.sum())


@dataclass(frozen=True)
class RenderOptions:
    """What to simulate; switch effects off for ground-truth checks."""

    speckle: bool = True
    noise: bool = True
    quantize: bool = True
    blur: bool = True
    specular: bool = True
    vignetting: bool = True
    texture: bool = True
    ambient: bool = True
    speckle_contrast: float | None = None  # None: the device's
    specular_gain: float = 1.0
    liquid: float = 0.0  # adverse: share of the surface under saturated liquid blobs
    snr_scale: float = 1.0  # < 1: less light, same noise (low signal-to-noise)


# ---------------------------------------------------------------------- surface appearance
@lru_cache(maxsize=256)
def _noise_params(seed: int, octaves: int, base_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Wave vectors (K, 3), phases (K,) and amplitudes (K,), float32, of a solid noise field."""
    rng = np.random.default_rng(seed)
    kdirs, phases, amps = [], [], []
    for k in range(octaves):
        wl = base_mm / (1.7 ** k)
        for _ in range(2):
            kd = rng.normal(size=3)
            kdirs.append(kd / np.linalg.norm(kd) * 2 * np.pi / wl)
            phases.append(rng.uniform(0, 2 * np.pi))
            amps.append(0.6 ** k)
    amps = np.asarray(amps)
    amps = amps / amps.sum() * 1.6
    out = (np.asarray(kdirs, np.float32), np.asarray(phases, np.float32), amps.astype(np.float32))
    for a in out:
        a.setflags(write=False)
    return out


def _solid_noise(X: np.ndarray, seed: int, octaves: int = 5, base_mm: float = 4.0) -> np.ndarray:
    """Smooth pseudo-random solid texture in about [-1, 1] of 3D points (N, 3), fixed to the surface."""
    kd, ph, am = _noise_params(int(seed), int(octaves), float(base_mm))
    return _k.solid_noise_fast(np.ascontiguousarray(X, dtype=np.float32), kd, ph, am)


def surface_albedo(scene: Scene, X: np.ndarray, prim: np.ndarray, texture: bool = True) -> np.ndarray:
    """(N, 3) albedo under white light: tissue colour, mucosal texture and vessels; metal for instruments."""
    n = X.shape[0]
    alb = np.tile(TISSUE_RGB.astype(np.float32), (n, 1))
    if texture and n:
        t = _solid_noise(X, scene.texture_seed)
        alb *= (1.0 + 0.10 * t)[:, None]
        # vessels: thin dark-red ridges of a warped noise field
        v = _solid_noise(X, scene.texture_seed + 1, octaves=2, base_mm=7.0)
        vessel = np.exp(-((v / 0.05) ** 2)).astype(np.float32)
        alb *= (1.0 - vessel[:, None] * VESSEL_RGB.astype(np.float32))
    for i, p in enumerate(scene.primitives):
        if p.material == "metal":
            alb[prim == i] = METAL_RGB
    return alb


def wet_mask(scene: Scene, X: np.ndarray, share: float) -> np.ndarray:
    """(N,) float32 in [0, 1]: liquid film covering about ``share`` of the surface, smooth-edged."""
    if share <= 0 or X.shape[0] == 0:
        return np.zeros(X.shape[0], np.float32)
    w = _solid_noise(X, scene.texture_seed + 7, octaves=2, base_mm=5.0)
    thr = np.quantile(w, 1.0 - share) if w.size > 10 else 0.5
    return np.clip((w - thr) / 0.08, 0.0, 1.0).astype(np.float32)


# ---------------------------------------------------------------------- geometry pass
@dataclass
class GeometryPass:
    """Everything about the scene as seen by one camera pixel grid (computed once, used by both frames)."""

    camera: Camera
    hit: Hit
    X: np.ndarray  # (N, 3) hit points, camera frame, NaN where nothing
    valid: np.ndarray  # (N,) bool

    @property
    def depth_mm(self) -> np.ndarray:
        """(H, W) float32 z in mm, NaN where nothing."""
        z = np.where(self.valid, self.X[:, 2], np.nan)
        return z.reshape(self.camera.shape).astype(np.float32)


def geometry_pass(camera: Camera, scene: Scene) -> GeometryPass:
    """Cast every pixel's ray into the scene."""
    rays = camera.pixel_rays.reshape(-1, 3)
    hit = cast_rays(scene, np.zeros(3), rays)
    valid = np.isfinite(hit.t)
    X = np.where(valid[:, None], rays * np.where(valid, hit.t, 0.0)[:, None], np.nan)
    return GeometryPass(camera, hit, X, valid)


def projector_light(geo: GeometryPass, projector: Projector, scene: Scene, shadows: bool = True):
    """Pattern irradiance at each visible point: I(alpha, beta) cos(inc) (30 mm / r)^2, in shadow 0.

    Returns
    -------
    E : (N,) float32
        Irradiance relative to a frontal wall at 30 mm lit with intensity 1.
    lit : (N,) bool
        The pattern is on at the point and the projector sees it (not in its shadow).
    ldir : (N, 3) float64
        Unit vector from each point to the projector.
    """
    N = geo.X.shape[0]
    E = np.zeros(N, np.float32)
    lit = np.zeros(N, bool)
    ldir = np.zeros((N, 3))
    idx = np.nonzero(geo.valid)[0]
    pat = projector.pattern
    if idx.size == 0 or pat is None:
        return E, lit, ldir
    X = np.ascontiguousarray(geo.X[idx])
    Ei, I, r, ld = _k.pattern_light(X, np.ascontiguousarray(geo.hit.normal[idx]), projector.R_cam_from_proj,
                                    projector.t_cam_from_proj, pat.image, pat.alpha_range[0], pat.dalpha,
                                    pat.beta_range[0], pat.dbeta, REF_DISTANCE_MM)
    on = I > 1e-6
    vis = on.copy()
    if shadows and np.any(on):
        sub = np.nonzero(on)[0]
        h = cast_rays(scene, projector.centre_cam, -ld[sub])
        vis[sub] = h.t >= r[sub] * (1 - 1e-7) - 1e-3
    E[idx] = np.where(vis, Ei, np.float32(0.0))
    lit[idx] = vis
    ldir[idx] = ld
    return E, lit, ldir


# ---------------------------------------------------------------------- optics and sensor
def laser_gain(device: DeviceSpec) -> float:
    """Scale of laser radiance: a frontal tissue wall at 30 mm under intensity 1 gives 0.66 of full scale."""
    return 0.66 / float(albedo_at(650.0, TISSUE_RGB[None, :])[0]) * device.laser.power


@lru_cache(maxsize=16)
def _vignetting_cached(camera: Camera, strength: float) -> np.ndarray:
    g = camera.pixel_grid()
    r2 = ((g[:, 0] - camera.cx) ** 2 + (g[:, 1] - camera.cy) ** 2)
    r2 /= r2.max()
    vig = (1.0 - strength * r2).reshape(camera.shape).astype(np.float32)
    vig.setflags(write=False)
    return vig


def vignetting_map(camera: Camera, strength: float) -> np.ndarray:
    """(H, W) float32 relative illumination, 1 at the centre, ``1 - strength`` at the corners.

    Computed once per camera and strength (the array is shared and read-only).
    """
    return _vignetting_cached(camera, float(strength))


@lru_cache(maxsize=16)
def _circle_cached(camera: Camera) -> np.ndarray:
    g = camera.pixel_grid()
    u0, v0, r = camera.circle
    d = np.hypot(g[:, 0] - u0, g[:, 1] - v0)
    mask = np.clip(r - d + 0.5, 0.0, 1.0).reshape(camera.shape).astype(np.float32)
    mask.setflags(write=False)
    return mask


def image_circle_map(camera: Camera) -> np.ndarray | None:
    """(H, W) float32 share of each pixel inside the camera's image circle (1 inside, 0 outside, a
    linear ramp over the pixel on the rim), or None when the image fills the frame. Cached, read-only."""
    return None if camera.circle is None else _circle_cached(camera)


def illumination_map(camera: Camera, device: DeviceSpec, options: RenderOptions) -> np.ndarray | None:
    """What multiplies a frame's light: vignetting (if ``options.vignetting``) times the image circle
    (always: outside it the lens images nothing, the sensor reads its black level and noise).
    None when neither applies."""
    vig = vignetting_map(camera, device.optics.vignetting) if options.vignetting else None
    circ = image_circle_map(camera)
    if circ is None:
        return vig
    return circ if vig is None else vig * circ


def _defocus_circle(device: DeviceSpec, camera: Camera, distance_mm: np.ndarray) -> tuple[np.ndarray, float, float]:
    """:func:`_defocus_sigma` of a lens with an image circle, (H, W): from the distance along each ray
    (a fisheye focuses on a shell around it, and sees points at and beyond 90 degrees, where z is 0 or
    negative); pixels outside the circle at the in-focus sigma (they hold no light to blur)."""
    sigma, _, _ = _defocus_sigma(device, np.ascontiguousarray(distance_mm, dtype=np.float32))
    sigma = sigma.reshape(camera.shape)
    sigma[image_circle_map(camera) <= 0] = np.float32(device.optics.blur_sigma_px)
    return sigma, float(sigma.min()), float(sigma.max())


def _blank_outside(camera: Camera, *planes: np.ndarray) -> None:
    """Multiply (in place) float32 planes (..., H, W) by the image circle: no light reaches the sensor
    outside it, so none is blurred into the rim."""
    circ = image_circle_map(camera)
    for a in planes:
        if a is not None:
            a *= circ


def defocus_sigma_px(device: DeviceSpec, depth_mm: np.ndarray) -> np.ndarray:
    """PSF sigma per pixel (px) from the in-focus blur and a thin-lens defocus term."""
    sigma, _, _ = _defocus_sigma(device, depth_mm)
    return sigma


def _defocus_sigma(device: DeviceSpec, depth_mm: np.ndarray) -> tuple[np.ndarray, float, float]:
    """:func:`defocus_sigma_px` and its minimum and maximum."""
    o = device.optics
    depth = np.asarray(depth_mm)
    out = np.empty(depth.shape, np.float32)
    if depth.size == 0:
        return out, 0.0, 0.0
    lo, hi = _k.defocus_sigma(np.ascontiguousarray(depth), float(o.blur_sigma_px), float(o.defocus_px_mm),
                              float(o.focus_mm), out)
    return out, float(lo), float(hi)


@dataclass(frozen=True)
class _BlurPlan:
    """How :func:`apply_blur` blurs for a sigma map: not at all, one Gaussian, or a blend of levels."""

    kind: str  # "none", "single", "levels"
    sigma: float = 0.0
    levels: tuple[float, ...] = ()
    boxes: np.ndarray | None = None  # (4, 4) per level: rows and columns (inclusive) of the pixels it weighs
    pos: np.ndarray | None = None  # (H, W) float32 position of each pixel's sigma among the levels

    @property
    def radius_px(self) -> int:
        """Half-width of the widest kernel that the blur uses (cv2's float kernel: 4 sigma)."""
        if self.kind == "none":
            return 0
        return _kernel_radius(self.sigma if self.kind == "single" else max(self.levels))


def _kernel_radius(sigma: float) -> int:
    """At least the half-width of cv2's Gaussian kernel for float images (ksize = round(8 sigma + 1) | 1)."""
    return int(np.ceil(4.0 * sigma)) + 2


def _blur_plan(sigma_map: np.ndarray, smin: float | None = None, smax: float | None = None) -> _BlurPlan:
    if smin is None or smax is None:
        smin, smax = float(np.min(sigma_map)), float(np.max(sigma_map))
    if smax < 0.05:
        return _BlurPlan("none")
    if smax - smin < 0.02:
        return _BlurPlan("single", sigma=smax)
    levels = np.geomspace(max(smin, 0.05), smax, 4)
    sig = np.ascontiguousarray(sigma_map, dtype=np.float32)
    if sig.ndim != 2:
        sig = sig.reshape(sig.shape[0], -1)
    pos = np.empty(sig.shape, np.float32)
    boxes = np.empty((4, 4), np.int64)
    _k.blur_positions(sig, levels, pos, boxes)
    return _BlurPlan("levels", levels=tuple(float(x) for x in levels), boxes=boxes, pos=pos.reshape(sigma_map.shape))


def _gauss(img: np.ndarray, s: float) -> np.ndarray:
    return cv2.GaussianBlur(img, (0, 0), sigmaX=float(s), sigmaY=float(s), borderType=cv2.BORDER_REFLECT)


def _blur_plane(img: np.ndarray, plan: _BlurPlan, origin: tuple[int, int] = (0, 0),
                out: np.ndarray | None = None) -> np.ndarray:
    """Blur one float32 plane (H, W) by a plan, into ``out`` if given. ``origin``: where the plane's
    top-left pixel lies in the frame of the plan (the plane may be a crop of it).

    Levels are blurred only over the box of the pixels that weigh them, grown by the kernel's
    half-width (clamped at the plane's border, where the reflection is the same): the crop's blur
    equals the whole plane's blur inside the box.
    """
    if plan.kind == "none":
        if out is None:
            return img
        out[...] = img
        return out
    if plan.kind == "single":
        if out is None:
            return _gauss(img, plan.sigma)
        cv2.GaussianBlur(img, (0, 0), sigmaX=plan.sigma, sigmaY=plan.sigma, dst=out, borderType=cv2.BORDER_REFLECT)
        return out
    h, w = img.shape
    oy, ox = origin
    if out is None:
        out = np.zeros((h, w), np.float32)
    else:
        out[...] = 0.0
    for k, s in enumerate(plan.levels):
        r0, r1, c0, c1 = (int(x) for x in plan.boxes[k])
        # the level's box in plane coordinates, half-open
        r0, r1, c0, c1 = max(r0 - oy, 0), min(r1 + 1 - oy, h), max(c0 - ox, 0), min(c1 + 1 - ox, w)
        if r1 <= r0 or c1 <= c0:
            continue
        pad = _kernel_radius(s)
        pr0, pr1, pc0, pc1 = max(r0 - pad, 0), min(r1 + pad, h), max(c0 - pad, 0), min(c1 + pad, w)
        b = _gauss(np.ascontiguousarray(img[pr0:pr1, pc0:pc1]), s)
        _k.add_level(out[r0:r1, c0:c1], b[r0 - pr0:r1 - pr0, c0 - pc0:c1 - pc0],
                     plan.pos[oy + r0:oy + r1, ox + c0:ox + c1], k, False)
    return out


def apply_blur(img: np.ndarray, sigma_map: np.ndarray) -> np.ndarray:
    """Spatially varying Gaussian blur: blend of a few blur levels by the per-pixel sigma (H, W)."""
    plan = _blur_plan(sigma_map)
    if plan.kind == "none":
        return img
    if img.dtype != np.float32:
        if plan.kind == "single":
            return _gauss(img, plan.sigma)
        out = np.zeros_like(img)
        for k, s in enumerate(plan.levels):
            w = np.clip(1.0 - np.abs(plan.pos - k), 0.0, 1.0)
            if plan.boxes[k, 1] >= plan.boxes[k, 0]:
                out += _gauss(img, s) * (w[..., None] if img.ndim == 3 else w)
        return out
    if img.ndim == 2:
        return _blur_plane(np.ascontiguousarray(img), plan)
    # cv2 blurs single planes much faster than interleaved channels
    planes = [_blur_plane(np.ascontiguousarray(img[..., c]), plan) for c in range(img.shape[2])]
    return np.stack(planes, axis=-1)


def _motion_kernel(length_px: float, angle_deg: float) -> np.ndarray | None:
    if length_px < 0.5:
        return None
    n = int(np.ceil(length_px)) | 1
    k = np.zeros((n, n), np.float32)
    c = n // 2
    a = np.radians(angle_deg)
    for s in np.linspace(-length_px / 2, length_px / 2, 4 * n):
        x, y = c + s * np.cos(a), c + s * np.sin(a)
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        fx, fy = x - x0, y - y0
        for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
            if 0 <= x0 + dx < n and 0 <= y0 + dy < n:
                k[y0 + dy, x0 + dx] += w
    k /= k.sum()
    return k


def motion_blur(img: np.ndarray, length_px: float, angle_deg: float) -> np.ndarray:
    """Linear motion blur of ``length_px`` along ``angle_deg`` (image axes, u right, v down)."""
    k = _motion_kernel(length_px, angle_deg)
    if k is None:
        return img
    return cv2.filter2D(img, -1, k, borderType=cv2.BORDER_REFLECT)


@lru_cache(maxsize=32)
def _pupil_count(Hp: int, Wp: int, lim: float) -> int:
    # the FFT's frequencies (numpy's order) inside the aperture; _k.fill_pupil fills them in this order
    fy = np.fft.fftfreq(Hp)[:, None]
    fx = np.fft.fftfreq(Wp)[None, :]
    return int(np.count_nonzero(fx ** 2 + fy ** 2 <= lim))


def speckle_field(shape: tuple[int, int], grain_px: float, contrast: float, rng: np.random.Generator) -> np.ndarray:
    """(H, W) float32 multiplicative speckle of mean 1 and standard deviation ``contrast``.

    Fully developed speckle is the squared modulus of a circular complex Gaussian field: a random
    phase screen low-passed by the imaging aperture. The aperture's radius in the frequency domain
    sets the grain (~ the PSF of the aperture). Mixing ``1 + contrast * (S - 1)`` keeps the mean at 1.
    """
    if contrast <= 0:
        return np.ones(shape, np.float32)
    H, W = shape
    Hp, Wp = cv2.getOptimalDFTSize(H), cv2.getOptimalDFTSize(W)
    lim = (1.0 / (2.0 * grain_px)) ** 2
    n = _pupil_count(Hp, Wp, lim)
    z = np.empty(2 * n, np.float32)  # real and imaginary parts, standard normal
    _k.gauss_fill(_seed(rng), z)
    field = np.empty((Hp, Wp), np.complex64)
    _k.fill_pupil(field, lim, z)
    u = scipy.fft.ifft2(field, workers=1, overwrite_x=True)
    out = np.empty((H, W), np.float32)
    _k.speckle_from_field(u, H, W, float(contrast), out)
    return out


_COLMASKS: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _pattern_args(projector: Projector | None):
    """The kernels' view of a projector's pattern: R, t, image, its non-zero columns, alpha0, dalpha,
    beta0, dbeta (a dark dummy when there is no pattern)."""
    pat = projector.pattern if projector is not None else None
    if pat is None:
        return (np.eye(3), np.zeros(3), np.zeros((2, 2), np.float32), np.zeros(2, np.bool_), 0.0, 1.0, 0.0, 1.0)
    img = pat.image
    hit = _COLMASKS.get(id(img))
    if hit is None or hit[0] is not img:
        if len(_COLMASKS) > 8:
            _COLMASKS.clear()
        hit = (img, np.ascontiguousarray(np.any(img != 0, axis=0)))
        _COLMASKS[id(img)] = hit
    return (np.ascontiguousarray(projector.R_cam_from_proj, dtype=np.float64),
            np.ascontiguousarray(projector.t_cam_from_proj, dtype=np.float64), img, hit[1],
            float(pat.alpha_range[0]), float(pat.dalpha), float(pat.beta_range[0]), float(pat.dbeta))


def _seed(rng: np.random.Generator) -> np.uint64:
    """A 64-bit seed drawn from the generator, for the kernels' counter-based normals."""
    return np.uint64(rng.integers(0, 2 ** 64, dtype=np.uint64))


def _readout_constants(device: DeviceSpec):
    s = device.sensor
    return (np.float32(s.full_well_e), np.float32(s.read_noise_e ** 2), np.float32(s.black_level_dn),
            np.float32(255.0 - s.black_level_dn))


def sensor_readout(signal: np.ndarray, device: DeviceSpec, rng: np.random.Generator,
                   noise: bool = True, quantize: bool = True) -> np.ndarray:
    """Linear signal (share of full well, float32 (H, W, 3)) to an 8-bit frame (uint8), or float if not quantised.

    Shot noise (Gaussian approximation of Poisson, exact in mean and variance) plus read noise; the
    normals come from a counter-based generator seeded by one draw from ``rng``.
    """
    sig = np.ascontiguousarray(signal, dtype=np.float32)
    fw, rn2, black, gain = _readout_constants(device)
    seed = _seed(rng) if noise else np.uint64(0)
    out_u8 = np.empty(sig.shape, np.uint8) if quantize else np.empty(1, np.uint8)
    out_f = np.empty(1, np.float32) if quantize else np.empty(sig.shape, np.float32)
    _k.readout_flat(sig.reshape(-1), seed, bool(noise), fw, rn2, black, gain, bool(quantize),
                    out_u8.reshape(-1), out_f.reshape(-1))
    return out_u8 if quantize else out_f


def _crop_box(bbox: np.ndarray, pad: int, H: int, W: int) -> tuple[int, int, int, int] | None:
    """(r0, r1, c0, c1) half-open box of a kernel's inclusive bbox grown by ``pad``; None if empty."""
    r0, r1, c0, c1 = (int(x) for x in bbox)
    if r1 < r0 or c1 < c0:
        return None
    return max(r0 - pad, 0), min(r1 + 1 + pad, H), max(c0 - pad, 0), min(c1 + 1 + pad, W)


def _frame_readout(white: np.ndarray, wcoef, laser: np.ndarray | None, box, lcoef, vig: np.ndarray | None,
                   device: DeviceSpec, rng: np.random.Generator, noise: bool, quantize: bool) -> np.ndarray:
    """Compose wcoef * white (P, H, W) + lcoef * laser (crop at box) times vignetting, and read it out."""
    _, H, W = white.shape
    fw, rn2, black, gain = _readout_constants(device)
    seed = _seed(rng) if noise else np.uint64(0)
    has_laser = laser is not None
    lz = laser if has_laser else np.zeros((1, 1), np.float32)
    r0, c0 = (box[0], box[2]) if has_laser else (0, 0)
    out_u8 = np.empty((H, W, 3), np.uint8) if quantize else np.empty((1, 1, 3), np.uint8)
    out_f = np.empty((1, 1, 3), np.float32) if quantize else np.empty((H, W, 3), np.float32)
    _k.compose_readout(white, np.asarray(wcoef, np.float32), lz, r0, c0, np.asarray(lcoef, np.float32), has_laser,
                       vig if vig is not None else np.ones((1, 1), np.float32), vig is not None, seed, bool(noise),
                       fw, rn2, black, gain, bool(quantize), out_u8, out_f)
    return out_u8 if quantize else out_f


def _speckled_crop(laser: np.ndarray, box, device: DeviceSpec, options: RenderOptions,
                   rng: np.random.Generator) -> np.ndarray | None:
    """The laser image (H, W) float32 cropped to ``box`` (rows r0:r1, columns c0:c1; None: no
    light, no crop) and multiplied by the speckle pattern. The speckle field is drawn from ``rng``
    whenever ``options.speckle`` is on, box or not, so that the frame's later noise is the same."""
    S, contrast = None, 0.0
    if options.speckle:
        contrast = device.laser.speckle_contrast if options.speckle_contrast is None else options.speckle_contrast
        S = speckle_field(laser.shape[:2], device.laser.speckle_grain_px, contrast, rng)
    if box is None:
        return None
    crop = np.ascontiguousarray(laser[box[0]:box[1], box[2]:box[3]])
    if S is not None and contrast > 0:
        _k.multiply_speckle(crop, S, box[0], box[2])
    return crop


def _optics(planes: np.ndarray, laser: np.ndarray | None, box, plan: _BlurPlan | None,
            motion: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """Defocus blur and motion blur of white-light planes (P, H, W) and of a laser crop (at box).

    Both are linear, so blurring the white light and the laser apart and adding them after is the
    blur of their sum; the laser crop has a margin of zeros wider than the kernels.
    """
    if plan is not None and plan.kind != "none":
        out = np.empty_like(planes)
        for c in range(planes.shape[0]):
            _blur_plane(planes[c], plan, out=out[c])
        planes = out
        if laser is not None:
            laser = _blur_plane(laser, plan, (box[0], box[2]))
    if motion is not None:
        out = np.empty_like(planes)
        for c in range(planes.shape[0]):
            cv2.filter2D(planes[c], -1, motion, dst=out[c], borderType=cv2.BORDER_REFLECT)
        planes = out
        if laser is not None:
            laser = cv2.filter2D(laser, -1, motion, borderType=cv2.BORDER_REFLECT)
    return planes, laser


def _optics_pad(plan: _BlurPlan | None, motion: np.ndarray | None) -> int:
    pad = plan.radius_px if plan is not None else 0
    if motion is not None:
        pad += motion.shape[0] // 2 + 1
    return pad


# ---------------------------------------------------------------------- frames
@dataclass
class FramePair:
    """A pattern frame and the white-light frame next to it, with ground truth."""

    pattern: np.ndarray  # (H, W, 3) uint8 (float32 if not quantised), RGB
    white: np.ndarray  # (H, W, 3) uint8, RGB
    depth_mm: np.ndarray  # (H, W) float32, NaN where nothing
    lit: np.ndarray  # (H, W) bool: the point sees the projector (not in its shadow) and the pattern is on


def render_pair(device: DeviceSpec, projector: Projector, scene: Scene, rng: np.random.Generator,
                options: RenderOptions = RenderOptions(), camera: Camera | None = None) -> FramePair:
    """Render the pattern frame and the white-light frame of a scene.

    Parameters
    ----------
    device : DeviceSpec
        Optics, sensor and laser settings (and the camera, unless ``camera`` is given).
    projector : Projector
        Pose and pattern (the pattern may differ from the device's default).
    scene : Scene
    rng : numpy Generator
        The only source of randomness (speckle, noise): same seed, same frames.
    options : RenderOptions
    """
    cam = camera or device.camera_model()
    H, W = cam.shape
    N = H * W
    rays3 = np.ascontiguousarray(cam.pixel_rays, dtype=np.float64)
    rays = rays3.reshape(N, 3)
    # geometry: first hit of every pixel's ray (float64 distances; float32 normals are enough to shade)
    t = np.empty(N)
    nrm = np.empty((N, 3), np.float32)
    prim = np.empty(N, np.int32)
    cast_rays_into(scene, np.zeros(3), rays, t, nrm, prim)

    # first pass: depth, liquid-film noise, pattern light before shadows
    pat = projector.pattern
    need_w = scene.wet > 0 or options.liquid > 0
    kd_w, ph_w, am_w = _noise_params(scene.texture_seed + 7, 2, 5.0)
    E = np.empty(N, np.float32)
    on_idx = np.empty(N, np.int64)
    w_film = np.empty(N if need_w else 1, np.float32)
    depth = np.empty(N, np.float32)
    o = device.optics
    sigma = np.empty((H, W) if options.blur else (1, 1), np.float32)
    srange = np.zeros(2, np.float32)
    n_on, n_valid = _k.render_prepass(rays3, t, nrm, need_w, kd_w, ph_w, am_w, pat is not None,
                                      *_pattern_args(projector), REF_DISTANCE_MM, E, on_idx, w_film, depth,
                                      bool(options.blur), float(o.blur_sigma_px), float(o.defocus_px_mm),
                                      float(o.focus_mm), sigma.reshape(-1), srange)
    # projector shadows: the pattern reaches a point only if nothing lies between it and the projector
    lit = np.zeros(N, np.bool_)
    if n_on:
        sub = on_idx[:n_on]
        dirs = np.empty((n_on, 3))
        r = np.empty(n_on)
        tp = np.ascontiguousarray(projector.t_cam_from_proj, dtype=np.float64)
        _k.shadow_rays(rays3, t, sub, tp, dirs, r)
        ts = np.empty(n_on)
        cast_rays_into(scene, projector.centre_cam, dirs, ts, np.empty((n_on, 3), np.float32),
                       np.empty(n_on, np.int32))
        _k.apply_shadows(sub, ts, r, E, lit)

    # liquid film (scene.wet) and liquid blobs (options.liquid): thresholds of the same noise field
    def film_threshold(share: float) -> float:
        if share <= 0 or n_valid == 0:
            return 0.0
        return float(_k.quantile_valid(w_film, t, 1.0 - share)) if n_valid > 10 else 0.5

    wet_on = scene.wet > 0 and n_valid > 0
    liq_on = options.liquid > 0 and n_valid > 0
    thr_wet = film_threshold(scene.wet)
    thr_liq = film_threshold(options.liquid)

    # second pass: albedo and shading
    lam = device.laser.wavelength_nm  # the light the laser emits (the pattern only says what it was designed for)
    resp = channel_response(lam)
    metal = np.array([p.material == "metal" for p in scene.primitives], np.bool_)
    kd1, ph1, am1 = _noise_params(scene.texture_seed, 5, 4.0)
    kd2, ph2, am2 = _noise_params(scene.texture_seed + 1, 2, 7.0)
    white = np.empty((3, H, W), np.float32)
    laser = np.empty((H, W), np.float32)
    bbox = np.empty(4, np.int64)
    _k.render_shade(
        _k.ShadeHits(rays3, t, nrm, prim, metal, E, np.ascontiguousarray(projector.t_cam_from_proj, dtype=np.float64)),
        _k.ShadeFilms(w_film, np.float32(thr_wet), wet_on, w_film, np.float32(thr_liq), liq_on),
        _k.ShadeTexture(bool(options.texture), kd1, ph1, am1, kd2, ph2, am2),
        _k.ShadeColours(resp / resp.sum(), TISSUE_RGB.astype(np.float32), METAL_RGB.astype(np.float32),
                        VESSEL_RGB.astype(np.float32)),
        _k.ShadeScales(bool(options.specular), float(options.specular_gain), REF_DISTANCE_MM,
                       np.float32(device.sensor.white_level / TISSUE_RGB[0]), np.float32(options.snr_scale),
                       np.float32(laser_gain(device))),
        white, laser, bbox)
    depth = depth.reshape(H, W)

    if cam.circle is not None:
        _blank_outside(cam, white, laser)
        if options.blur:
            sigma, srange[0], srange[1] = _defocus_circle(device, cam, t.reshape(H, W))

    # optics: defocus and motion blur (linear: the white light and the laser crop are blurred apart)
    plan = motion = None
    if options.blur:
        plan = _blur_plan(sigma, float(srange[0]), float(srange[1]))
        motion = _motion_kernel(scene.motion_blur_px, scene.motion_angle_deg)
    box = _crop_box(bbox, _optics_pad(plan, motion), H, W)
    laser_crop = _speckled_crop(laser, box, device, options, rng)
    white, laser_crop = _optics(white, laser_crop, box, plan, motion)

    vig = illumination_map(cam, device, options)
    amb = np.float32(device.sensor.ambient_leak) if options.ambient else np.float32(0.0)
    pattern_frame = _frame_readout(white, (amb, amb, amb), laser_crop, box, resp.astype(np.float32), vig, device, rng,
                                   options.noise, options.quantize)
    white_frame = _frame_readout(white, (1.0, 1.0, 1.0), None, None, (0.0, 0.0, 0.0), vig, device, rng,
                                 options.noise, options.quantize)
    return FramePair(pattern_frame, white_frame, depth, lit.reshape(H, W))
