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
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from endo3d.geometry.camera import Camera
from endo3d.geometry.projector import Projector
from endo3d.sim.device import DeviceSpec
from endo3d.sim import _kernels as _k
from endo3d.sim.scene import Hit, Scene, cast_rays

#: Reference geometry for the exposure constants: a frontal wall at 30 mm.
REF_DISTANCE_MM = 30.0
#: Tissue albedo in (R, G, B) under white light, before texture.
TISSUE_RGB = np.array([0.78, 0.42, 0.33])
METAL_RGB = np.array([0.55, 0.56, 0.58])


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
def _solid_noise(X: np.ndarray, seed: int, octaves: int = 5, base_mm: float = 4.0) -> np.ndarray:
    """Smooth pseudo-random solid texture in about [-1, 1] of 3D points (N, 3), fixed to the surface."""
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
    return _k.solid_noise(np.ascontiguousarray(X, dtype=np.float32), np.asarray(kdirs, np.float32),
                          np.asarray(phases, np.float32), amps.astype(np.float32))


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
        alb *= (1.0 - vessel[:, None] * np.array([0.15, 0.55, 0.5], np.float32))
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


def vignetting_map(camera: Camera, strength: float) -> np.ndarray:
    """(H, W) float32 relative illumination, 1 at the centre, ``1 - strength`` at the corners."""
    g = camera.pixel_grid()
    r2 = ((g[:, 0] - camera.cx) ** 2 + (g[:, 1] - camera.cy) ** 2)
    r2 /= r2.max()
    return (1.0 - strength * r2).reshape(camera.shape).astype(np.float32)


def defocus_sigma_px(device: DeviceSpec, depth_mm: np.ndarray) -> np.ndarray:
    """PSF sigma per pixel (px) from the in-focus blur and a thin-lens defocus term."""
    o = device.optics
    z = np.where(np.isfinite(depth_mm), depth_mm, o.focus_mm)
    defocus = o.defocus_px_mm * np.abs(1.0 / z - 1.0 / o.focus_mm)
    return np.sqrt(o.blur_sigma_px ** 2 + defocus ** 2).astype(np.float32)


def apply_blur(img: np.ndarray, sigma_map: np.ndarray) -> np.ndarray:
    """Spatially varying Gaussian blur: blend of a few blur levels by the per-pixel sigma (H, W)."""
    smin, smax = float(np.min(sigma_map)), float(np.max(sigma_map))
    if smax < 0.05:
        return img
    if smax - smin < 0.02:
        return cv2.GaussianBlur(img, (0, 0), sigmaX=smax, sigmaY=smax, borderType=cv2.BORDER_REFLECT)
    levels = np.geomspace(max(smin, 0.05), smax, 4)
    pos = np.interp(sigma_map, levels, np.arange(len(levels))).astype(np.float32)
    out = np.zeros_like(img)
    for k, s in enumerate(levels):
        w = np.clip(1.0 - np.abs(pos - k), 0.0, 1.0)  # hat weights sum to one
        if not np.any(w > 0):
            continue
        b = cv2.GaussianBlur(img, (0, 0), sigmaX=float(s), sigmaY=float(s), borderType=cv2.BORDER_REFLECT)
        out += b * (w[..., None] if img.ndim == 3 else w)
    return out


def motion_blur(img: np.ndarray, length_px: float, angle_deg: float) -> np.ndarray:
    """Linear motion blur of ``length_px`` along ``angle_deg`` (image axes, u right, v down)."""
    if length_px < 0.5:
        return img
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
    return cv2.filter2D(img, -1, k, borderType=cv2.BORDER_REFLECT)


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
    fy = np.fft.fftfreq(Hp)[:, None]
    fx = np.fft.fftfreq(Wp)[None, :]
    pupil = (fx ** 2 + fy ** 2) <= (1.0 / (2.0 * grain_px)) ** 2
    field = np.zeros((Hp, Wp), np.complex64)
    n = int(pupil.sum())
    field[pupil] = (rng.standard_normal(n) + 1j * rng.standard_normal(n)).astype(np.complex64)
    u = np.fft.ifft2(field)[:H, :W]
    S = (u.real ** 2 + u.imag ** 2).astype(np.float32)
    S /= S.mean()
    return (1.0 + contrast * (S - 1.0)).astype(np.float32)


def sensor_readout(signal: np.ndarray, device: DeviceSpec, rng: np.random.Generator,
                   noise: bool = True, quantize: bool = True) -> np.ndarray:
    """Linear signal (share of full well, float32 (H, W, 3)) to an 8-bit frame (uint8), or float if not quantised."""
    s = device.sensor
    e = np.maximum(signal, 0.0) * np.float32(s.full_well_e)
    if noise:
        # shot noise (Gaussian approximation of Poisson, exact in mean and variance) plus read noise
        sd = np.sqrt(e + np.float32(s.read_noise_e ** 2))
        e = e + sd * rng.standard_normal(e.shape, dtype=np.float32)
    dn = s.black_level_dn + e / np.float32(s.full_well_e) * np.float32(255.0 - s.black_level_dn)
    if not quantize:
        return dn.astype(np.float32)
    return np.clip(np.rint(dn), 0, 255).astype(np.uint8)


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
    geo = geometry_pass(cam, scene)
    N = geo.X.shape[0]
    H, W = cam.shape
    idx = np.nonzero(geo.valid)[0]
    X = geo.X[idx]
    nrm = geo.hit.normal[idx]
    prim = geo.hit.prim[idx]
    alb = surface_albedo(scene, X, prim, options.texture)
    is_metal = np.isin(prim, [i for i, p in enumerate(scene.primitives) if p.material == "metal"])
    wet = wet_mask(scene, X, scene.wet)
    liquid = wet_mask(scene, X, options.liquid) if options.liquid > 0 else np.zeros(len(idx), np.float32)
    if options.specular:
        spec_w = (0.6 * wet + 0.35 * is_metal + 6.0 * liquid).astype(np.float32)
        spec_l = (2.5 * wet + 1.5 * is_metal + 25.0 * liquid).astype(np.float32)
    else:
        spec_w = spec_l = np.zeros(len(idx), np.float32)

    E, lit, ldir = projector_light(geo, projector, scene)
    lam = projector.pattern.wavelength_nm if projector.pattern is not None else device.laser.wavelength_nm
    resp = channel_response(lam).astype(np.float32)
    alb_l = albedo_at(lam, alb).astype(np.float32)
    white_s, laser_s = _k.shade(X, np.ascontiguousarray(nrm), np.ascontiguousarray(alb, dtype=np.float32), alb_l,
                                E[idx], np.ascontiguousarray(ldir[idx]), spec_w, spec_l, REF_DISTANCE_MM,
                                float(options.specular_gain))
    white_lin = np.zeros((N, 3), np.float32)
    white_lin[idx] = white_s
    white_img = white_lin.reshape(H, W, 3) * np.float32(device.sensor.white_level / TISSUE_RGB[0])
    laser = np.zeros(N, np.float32)
    laser[idx] = laser_s
    laser_img = laser.reshape(H, W) * np.float32(laser_gain(device))
    if options.speckle:
        contrast = device.laser.speckle_contrast if options.speckle_contrast is None else options.speckle_contrast
        laser_img = laser_img * speckle_field((H, W), device.laser.speckle_grain_px, contrast, rng)
    pattern_img = laser_img[..., None] * resp[None, None, :]
    if options.ambient:
        pattern_img = pattern_img + np.float32(device.sensor.ambient_leak) * white_img

    depth = geo.depth_mm
    frames = []
    for img in (pattern_img, white_img):
        img = img.astype(np.float32) * np.float32(options.snr_scale)
        if options.blur:
            img = apply_blur(img, defocus_sigma_px(device, depth))
            img = motion_blur(img, scene.motion_blur_px, scene.motion_angle_deg)
        if options.vignetting:
            img = img * vignetting_map(cam, device.optics.vignetting)[..., None]
        frames.append(sensor_readout(img, device, rng, options.noise, options.quantize))
    return FramePair(frames[0], frames[1], depth, lit.reshape(H, W))

