"""Calibration views: a printed chessboard or ChArUco board seen by the camera, with or without the pattern.

The board is a textured plane. Its texture is sampled with a mip-map chosen from each pixel's
footprint on the board, so corners are rendered without aliasing (sub-pixel calibration needs it).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from endo3d.geometry.camera import Camera
from endo3d.geometry.projector import Projector, rotation_from_rotvec
from endo3d.io.board import Board
from endo3d.sim import _kernels as _k
from endo3d.sim.device import DeviceSpec
from endo3d.sim.render import (REF_DISTANCE_MM, RenderOptions, albedo_at, apply_blur, channel_response,
                               defocus_sigma_px, laser_gain, sensor_readout, speckle_field, vignetting_map)

PAPER_ALBEDO = 0.85
INK_ALBEDO = 0.05
BACKGROUND_ALBEDO = 0.18
TEXELS_PER_MM = 64.0


@dataclass(frozen=True)
class BoardTexture:
    """Mip-mapped albedo of a board: level 0 has ``TEXELS_PER_MM``; a one-square paper margin around it."""

    levels: tuple[np.ndarray, ...]
    margin_mm: float
    texels_per_mm: float


def board_texture(board: Board, texels_per_mm: float = TEXELS_PER_MM) -> BoardTexture:
    """Albedo texture of the printed board (ink 0.05, paper 0.85), with a paper margin of one square."""
    s = board.square_mm
    w_mm, h_mm = board.size_mm
    tw, th = int(round(w_mm * texels_per_mm)), int(round(h_mm * texels_per_mm))
    if board.type == "chessboard":
        y, x = np.mgrid[0:th, 0:tw]
        sq = ((x + 0.5) / texels_per_mm // s + (y + 0.5) / texels_per_mm // s).astype(np.int64) % 2
        ink = sq == 0  # top-left square is black, as OpenCV's samples
        core = np.where(ink, INK_ALBEDO, PAPER_ALBEDO).astype(np.float32)
    else:
        img = board.opencv_charuco().generateImage((tw, th), marginSize=0, borderBits=1)
        core = (INK_ALBEDO + (PAPER_ALBEDO - INK_ALBEDO) * (img.astype(np.float32) / 255.0)).astype(np.float32)
    m = int(round(s * texels_per_mm))
    tex = cv2.copyMakeBorder(core, m, m, m, m, cv2.BORDER_CONSTANT, value=PAPER_ALBEDO)
    levels = [tex]
    while min(levels[-1].shape) > 16 and len(levels) < 10:
        levels.append(cv2.pyrDown(levels[-1]))
    return BoardTexture(tuple(levels), float(s), float(texels_per_mm))


def sample_board(tex: BoardTexture, xb: np.ndarray, yb: np.ndarray, footprint_mm: np.ndarray) -> np.ndarray:
    """Albedo at board coordinates (H, W) mm, filtered to the pixel footprint (H, W) mm (trilinear mip-map)."""
    lvl = np.log2(np.maximum(footprint_mm * tex.texels_per_mm, 1e-6))
    lvl = np.clip(lvl, 0.0, len(tex.levels) - 1.0).astype(np.float32)
    out = np.zeros(xb.shape, np.float32)
    for k, L in enumerate(tex.levels):
        w = np.clip(1.0 - np.abs(lvl - k), 0.0, 1.0)
        if not np.any(w > 0):
            continue
        # level-0 texel j is centred at j + 0.5 texels from the corner; pyrDown puts level-k texel i
        # at level-0 position 2^k i + 0.5
        mu = (((xb + tex.margin_mm) * tex.texels_per_mm - 0.5) / 2 ** k).astype(np.float32)
        mv = (((yb + tex.margin_mm) * tex.texels_per_mm - 0.5) / 2 ** k).astype(np.float32)
        s = cv2.remap(L, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=BACKGROUND_ALBEDO)
        out += w * s
    return out


@dataclass(frozen=True)
class BoardPose:
    """Pose of the board in the camera frame: ``X_cam = R_cam_from_board @ X_board + t_cam_from_board``."""

    rotvec_rad: tuple[float, float, float]
    t_mm: tuple[float, float, float]

    @property
    def R(self) -> np.ndarray:
        return rotation_from_rotvec(np.asarray(self.rotvec_rad))

    @property
    def t(self) -> np.ndarray:
        return np.asarray(self.t_mm, dtype=np.float64)


@dataclass
class BoardFrame:
    image: np.ndarray  # (H, W, 3) uint8 RGB
    board_mask: np.ndarray  # (H, W) bool, pixels on the squares area


def render_board(device: DeviceSpec, camera: Camera, board: Board, tex: BoardTexture, pose: BoardPose,
                 rng: np.random.Generator, projector: Projector | None = None, white: float = 1.0,
                 options: RenderOptions = RenderOptions()) -> BoardFrame:
    """One view of the board: white light of relative level ``white``, plus the pattern if ``projector`` is given.

    Pattern frames of a calibration pair use ``white = device.sensor.ambient_leak`` (white light off,
    leaking) or a small value (dimmed).
    """
    H, W = camera.shape
    rays = camera.pixel_rays.reshape(-1, 3)
    R, t = pose.R, pose.t
    n = R[:, 2]
    nd = rays @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        tt = (t @ n) / nd
    valid = (nd > 1e-9) & (tt > 0)
    tt = np.where(valid, tt, np.nan)
    X = rays * tt[:, None]
    Xb = (X - t) @ R
    xb = Xb[:, 0].reshape(H, W)
    yb = Xb[:, 1].reshape(H, W)
    # footprint: board-coordinate change across one pixel
    gx = np.hypot(*np.gradient(xb, axis=(0, 1)))
    gy = np.hypot(*np.gradient(yb, axis=(0, 1)))
    foot = np.nan_to_num(np.maximum(gx, gy), nan=1.0)
    # sample the texture only in the image box of the printed card; the rest is the background
    bw, bh = board.size_mm
    m = tex.margin_mm + 2 * float(np.max(foot[np.isfinite(xb)], initial=0.1))
    on_card = (xb > -m) & (xb < bw + m) & (yb > -m) & (yb < bh + m)
    alb = np.full((H, W), BACKGROUND_ALBEDO, np.float32)
    rows, cols = np.nonzero(on_card)
    if rows.size:
        r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
        alb[r0:r1, c0:c1] = sample_board(tex, np.nan_to_num(xb[r0:r1, c0:c1], nan=-1e4),
                                         np.nan_to_num(yb[r0:r1, c0:c1], nan=-1e4), foot[r0:r1, c0:c1])
    alb = np.where(valid.reshape(H, W), alb, np.float32(0.0))
    r = np.linalg.norm(X, axis=-1)
    cos_w = np.clip(nd, 0.0, 1.0)
    white_lin = (cos_w * (REF_DISTANCE_MM / r) ** 2).reshape(H, W).astype(np.float32)
    white_lin = np.nan_to_num(white_lin) * alb
    # paper is greyish-white under the tip's white light
    tint = np.array([1.0, 0.93, 0.86], np.float32)
    img = white_lin[..., None] * tint * np.float32(white * device.sensor.white_level)
    if projector is not None and projector.pattern is not None:
        Xv = np.nan_to_num(X)
        normals = np.broadcast_to(-n, Xv.shape).copy()
        E, I, _, _ = _k.pattern_light(Xv, normals, projector.R_cam_from_proj, projector.t_cam_from_proj,
                                      projector.pattern.image, projector.pattern.alpha_range[0],
                                      projector.pattern.dalpha, projector.pattern.beta_range[0],
                                      projector.pattern.dbeta, REF_DISTANCE_MM)
        E = np.where(valid, E, 0.0).reshape(H, W).astype(np.float32)
        lam = projector.pattern.wavelength_nm
        laser = E * alb * np.float32(laser_gain(device))
        if options.speckle:
            c = device.laser.speckle_contrast if options.speckle_contrast is None else options.speckle_contrast
            laser = laser * speckle_field((H, W), device.laser.speckle_grain_px, c, rng)
        img = img + laser[..., None] * channel_response(lam).astype(np.float32)
    depth = np.where(valid, X[:, 2], np.nan).reshape(H, W)
    if options.blur:
        img = apply_blur(img, defocus_sigma_px(device, depth))
    if options.vignetting:
        img = img * vignetting_map(camera, device.optics.vignetting)[..., None]
    frame = sensor_readout(img, device, rng, options.noise, options.quantize)
    mask = (xb >= 0) & (xb <= bw) & (yb >= 0) & (yb <= bh)
    return BoardFrame(frame, mask)


def _random_rotation_toward(rng, max_tilt_rad: float, max_roll_rad: float) -> np.ndarray:
    """Rotation vector of a board facing the camera, tilted by up to ``max_tilt_rad``, rolled by up to ``max_roll_rad``."""
    tilt = rng.uniform(0.15, 1.0) * max_tilt_rad
    axis_angle = rng.uniform(0, 2 * np.pi)
    tilt_rv = tilt * np.array([np.cos(axis_angle), np.sin(axis_angle), 0.0])
    roll = rng.uniform(-max_roll_rad, max_roll_rad)
    R = rotation_from_rotvec(tilt_rv) @ rotation_from_rotvec(np.array([0.0, 0.0, roll]))
    from endo3d.geometry.projector import rotvec_from_rotation
    return rotvec_from_rotation(R)


def _corners_inside(camera: Camera, board: Board, R: np.ndarray, t: np.ndarray, margin_px: float) -> bool:
    bw, bh = board.size_mm
    s = board.square_mm
    pts = np.array([[-s * 0.3, -s * 0.3, 0], [bw + s * 0.3, -s * 0.3, 0], [-s * 0.3, bh + s * 0.3, 0],
                    [bw + s * 0.3, bh + s * 0.3, 0], [bw / 2, -s * 0.3, 0], [bw / 2, bh + s * 0.3, 0],
                    [-s * 0.3, bh / 2, 0], [bw + s * 0.3, bh / 2, 0]])
    X = pts @ R.T + t
    uv, ok = camera.project(X)
    return bool(np.all(ok) and np.all(camera.in_image(uv, margin_px)))


def camera_views(camera: Camera, board: Board, n: int, rng: np.random.Generator,
                 depth_range_mm: tuple[float, float] = (12.0, 35.0), max_tilt_deg: float = 45.0) -> list[BoardPose]:
    """Board poses for camera calibration: spread over the image (corners included) and the depth range."""
    poses: list[BoardPose] = []
    bw, bh = board.size_mm
    centre_b = np.array([bw / 2, bh / 2, 0.0])
    # targets on a jittered grid over the image, so the views cover it
    k = 0
    tries = 0
    while len(poses) < n and tries < 200 * n:
        tries += 1
        gx, gy = (k % 4 + rng.uniform(0.1, 0.9)) / 4, ((k // 4) % 3 + rng.uniform(0.1, 0.9)) / 3
        uv = np.array([[gx * camera.width, gy * camera.height]])
        z = rng.uniform(*depth_range_mm)
        ray = camera.unproject(uv)[0]
        c = ray / ray[2] * z
        rv = _random_rotation_toward(rng, np.radians(max_tilt_deg), np.radians(15))
        R = rotation_from_rotvec(rv)
        t = c - R @ centre_b
        if _corners_inside(camera, board, R, t, 8.0):
            poses.append(BoardPose(tuple(rv), tuple(t)))
            k += 1
    if len(poses) < n:
        raise ValueError(f"could not place {n} board views in the image (board too large for this camera?)")
    return poses


def projector_views(camera: Camera, projector: Projector, board: Board, n: int, rng: np.random.Generator,
                    depth_range_mm: tuple[float, float] = (18.0, 52.0), max_tilt_deg: float = 35.0) -> list[BoardPose]:
    """Board poses for projector calibration: the pattern's central stripe crosses the board, depths spread evenly."""
    if projector.pattern is None or not projector.pattern.stripes:
        raise ValueError("projector_views: the projector needs a pattern with stripes")
    stripes = projector.pattern.stripes
    mid = stripes[len(stripes) // 2]
    bw, bh = board.size_mm
    centre_b = np.array([bw / 2, bh / 2, 0.0])
    depths = np.linspace(*depth_range_mm, n)
    rng.shuffle(depths)
    poses: list[BoardPose] = []
    for z in depths:
        for _ in range(400):
            beta = rng.uniform(0.4 * mid.beta_min, 0.4 * mid.beta_max)
            alpha = mid.alpha + rng.uniform(-0.03, 0.03)
            d = projector.rays_cam(np.array([alpha]), np.array([beta]))[0]
            c0 = projector.centre_cam
            s = (z - c0[2]) / d[2]
            c = c0 + s * d
            rv = _random_rotation_toward(rng, np.radians(max_tilt_deg), np.radians(20))
            R = rotation_from_rotvec(rv)
            t = c - R @ centre_b
            if _corners_inside(camera, board, R, t, 8.0):
                poses.append(BoardPose(tuple(rv), tuple(t)))
                break
        else:
            raise ValueError(f"could not place a projector calibration view at {z:.1f} mm")
    return poses
