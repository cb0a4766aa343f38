"""Calibration views: a printed chessboard or ChArUco board seen by the camera, with or without the pattern.

The board is a textured plane. Its texture is sampled with a mip-map chosen from each pixel's
footprint on the board, so corners are rendered without aliasing (sub-pixel calibration needs it).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import cv2
import numpy as np

from endo3d.geometry.camera import Camera
from endo3d.geometry.projector import Projector, rotation_from_rotvec, rotvec_from_rotation
from endo3d.io.board import Board
from endo3d.sim import _kernels as _k
from endo3d.sim.device import DeviceSpec
from endo3d.sim.render import (REF_DISTANCE_MM, RenderOptions, _blank_outside, _blur_plan, _crop_box, _defocus_circle,
                               _defocus_sigma, _frame_readout, _optics, _optics_pad, _pattern_args, _speckled_crop,
                               channel_response, illumination_map, laser_gain)

PAPER_ALBEDO = 0.85
INK_ALBEDO = 0.05
BACKGROUND_ALBEDO = 0.18
#: Albedo of the room beyond the board's plane, seen by a wide lens in room light (walls).
ROOM_ALBEDO = 0.5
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


_PACKED: dict[int, tuple] = {}


def _packed_levels(tex: BoardTexture) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The texture's levels in one flat float32 array, with each level's offset, height and width
    (kept for as long as the texture lives)."""
    key = id(tex)
    hit = _PACKED.get(key)
    if hit is not None and hit[0]() is tex:
        return hit[1]
    levels = [np.ascontiguousarray(L, dtype=np.float32) for L in tex.levels]
    sizes = [L.size for L in levels]
    offs = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    packed = (np.concatenate([L.ravel() for L in levels]), offs, np.array([L.shape[0] for L in levels], np.int64),
              np.array([L.shape[1] for L in levels], np.int64))
    _PACKED[key] = (weakref.ref(tex, lambda _, k=key: _PACKED.pop(k, None)), packed)
    return packed


def sample_board(tex: BoardTexture, xb: np.ndarray, yb: np.ndarray, footprint_mm: np.ndarray) -> np.ndarray:
    """Albedo at board coordinates (H, W) mm, filtered to the pixel footprint (H, W) mm (trilinear mip-map).

    Bilinear within each level (texels outside the texture are the background albedo), linear
    between the two levels nearest to log2 of the footprint in texels.
    """
    xb = np.asarray(xb, dtype=np.float64)
    out = np.empty(xb.shape, np.float32)
    _k.sample_mip(*_packed_levels(tex), np.ascontiguousarray(xb).reshape(-1),
                  np.ascontiguousarray(yb, dtype=np.float64).reshape(-1),
                  np.ascontiguousarray(footprint_mm, dtype=np.float64).reshape(-1),
                  float(tex.margin_mm), float(tex.texels_per_mm), float(BACKGROUND_ALBEDO), out.reshape(-1))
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
                 options: RenderOptions = RenderOptions(), room_light: float = 0.0) -> BoardFrame:
    """One view of the board: white light of relative level ``white``, plus the pattern if ``projector`` is given.

    Pattern frames of a calibration pair use ``white = device.sensor.ambient_leak`` (white light off,
    leaking) or a small value (dimmed). ``room_light`` (share of the tip's light on a frontal board
    at 30 mm) lights the board uniformly and shows the room's walls (``ROOM_ALBEDO``) where the
    rays miss the board's plane (a wide lens sees the room around the board); 0 keeps the board
    alone in the dark, as for every view of a frame-filling lens.
    """
    H, W = camera.shape
    rays = np.ascontiguousarray(camera.pixel_rays, dtype=np.float64)
    R, t = pose.R, pose.t
    pat = projector.pattern if projector is not None else None
    pat_on = pat is not None
    pat_args = _pattern_args(projector)
    # one pass: board plane hit, board coordinates, depth, white-light factor and pattern irradiance
    xb = np.empty((H, W))
    yb = np.empty((H, W))
    depth = np.empty((H, W), np.float32)
    wl = np.empty((H, W), np.float32)
    E = np.empty((H, W) if pat_on else (1, 1), np.float32)
    _k.board_pass(rays, np.ascontiguousarray(R), np.ascontiguousarray(t), pat_on, *pat_args, REF_DISTANCE_MM,
                  xb, yb, depth, wl, E)
    if room_light > 0:
        on_plane = np.isfinite(xb)
        wl[on_plane] += np.float32(room_light)
    # footprint: board-coordinate change across one pixel
    foot = np.empty((H, W))
    fmax = _k.board_footprint(xb, yb, foot)
    # sample the texture only on the printed card (and a margin); the rest is the background
    bw, bh = board.size_mm
    lim = tex.margin_mm + 2 * max(float(fmax), 0.1)
    white_lin = np.empty((1, H, W), np.float32)
    laser = np.empty((H, W) if pat_on else (1, 1), np.float32)
    mask = np.empty((H, W), np.bool_)
    bbox = np.empty(4, np.int64)
    _k.board_shade(*_packed_levels(tex), xb, yb, foot, float(tex.margin_mm), float(tex.texels_per_mm), lim,
                   float(bw), float(bh), float(BACKGROUND_ALBEDO), wl, E, pat_on, np.float32(laser_gain(device)),
                   white_lin, laser, mask, bbox)
    if room_light > 0:  # the room beyond the board's plane
        white_lin[0][~on_plane & np.isfinite(rays[..., 2])] += np.float32(room_light * ROOM_ALBEDO)
    # paper is greyish-white under the tip's white light
    tint = np.array([1.0, 0.93, 0.86], np.float32)
    wcoef = tint * np.float32(white * device.sensor.white_level)
    plan = None
    if camera.circle is not None:
        _blank_outside(camera, white_lin, laser if pat_on else None)
    if options.blur:
        if camera.circle is None:
            sigma, smin, smax = _defocus_sigma(device, depth)
        else:  # the distance along each ray (z is 0 or negative at and beyond 90 degrees)
            dist = np.linalg.norm(np.stack([xb, yb, np.zeros_like(xb)], axis=-1) @ R.T + t, axis=-1)
            sigma, smin, smax = _defocus_circle(device, camera, dist)
        plan = _blur_plan(sigma, smin, smax)
    box = _crop_box(bbox, _optics_pad(plan, None), H, W) if pat_on else None
    laser_crop = _speckled_crop(laser, box, device, options, rng) if pat_on else None
    white_lin, laser_crop = _optics(white_lin, laser_crop, box, plan, None)
    vig = illumination_map(camera, device, options)
    lcoef = channel_response(device.laser.wavelength_nm).astype(np.float32) if pat_on else np.zeros(3, np.float32)
    frame = _frame_readout(white_lin, wcoef, laser_crop, box, lcoef, vig, device, rng, options.noise,
                           options.quantize)
    return BoardFrame(frame, mask)


def _random_rotation_toward(rng, max_tilt_rad: float, max_roll_rad: float) -> np.ndarray:
    """Rotation vector of a board facing the camera, tilted by up to ``max_tilt_rad``, rolled by up to ``max_roll_rad``."""
    tilt = rng.uniform(0.15, 1.0) * max_tilt_rad
    axis_angle = rng.uniform(0, 2 * np.pi)
    tilt_rv = tilt * np.array([np.cos(axis_angle), np.sin(axis_angle), 0.0])
    roll = rng.uniform(-max_roll_rad, max_roll_rad)
    R = rotation_from_rotvec(tilt_rv) @ rotation_from_rotvec(np.array([0.0, 0.0, roll]))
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


def _facing(ray: np.ndarray) -> np.ndarray:
    """Rotation that turns the camera's axis (0, 0, 1) onto the unit vector ``ray`` (the shortest way)."""
    axis = np.cross([0.0, 0.0, 1.0], ray)
    s = float(np.linalg.norm(axis))
    ang = math.atan2(s, float(ray[2]))
    return rotation_from_rotvec(axis / s * ang) if s > 1e-12 else np.eye(3)


def camera_views(camera: Camera, board: Board, n: int, rng: np.random.Generator,
                 depth_range_mm: tuple[float, float] = (12.0, 35.0), max_tilt_deg: float = 45.0) -> list[BoardPose]:
    """Board poses for camera calibration: spread over the image (corners included) and the depth range.

    With an image circle, the targets spread over the circle, each board lies at its distance along
    the target's ray and faces the camera from there (then tilts): a board of a wide lens's margin
    seen edge-on would never be found.
    """
    poses: list[BoardPose] = []
    bw, bh = board.size_mm
    centre_b = np.array([bw / 2, bh / 2, 0.0])
    if camera.circle is None:
        box = (0.0, 0.0, float(camera.width), float(camera.height))
    else:
        u0, v0, r = camera.circle
        box = (max(u0 - r, 0.0), max(v0 - r, 0.0), min(u0 + r, camera.width), min(v0 + r, camera.height))
    # targets on a jittered grid over the image (or the circle), so the views cover it
    k = 0
    tries = 0
    while len(poses) < n and tries < 200 * n:
        tries += 1
        gx, gy = (k % 4 + rng.uniform(0.1, 0.9)) / 4, ((k // 4) % 3 + rng.uniform(0.1, 0.9)) / 3
        uv = np.array([[box[0] + gx * (box[2] - box[0]), box[1] + gy * (box[3] - box[1])]])
        z = rng.uniform(*depth_range_mm)
        ray = camera.unproject(uv)[0]
        rv = _random_rotation_toward(rng, np.radians(max_tilt_deg), np.radians(15))
        if camera.circle is None:
            c = ray / ray[2] * z
            R = rotation_from_rotvec(rv)
        else:
            if not (camera.in_image(uv)[0] and np.all(np.isfinite(ray))):
                continue
            c = ray * z
            R = _facing(ray) @ rotation_from_rotvec(rv)
            rv = tuple(rotvec_from_rotation(R))
        t = c - R @ centre_b
        if _corners_inside(camera, board, R, t, 8.0):
            poses.append(BoardPose(tuple(rv), tuple(t)))
            k += 1
    if len(poses) < n:
        raise ValueError(f"could not place {n} board views in the image (board too large for this camera?)")
    return poses


#: Where the calibration line meets the board in :func:`projector_views`.
LINE_PLACEMENTS = ("centre", "anywhere")


def _line_along_edge(R: np.ndarray, sheet_normal: np.ndarray, along_x: bool, rng: np.random.Generator) -> np.ndarray:
    """``R`` rolled about the board's normal so that the light sheet meets the board along its x (or y) axis,
    within a degree: the line then runs along a row (column) of square edges."""
    nb = R[:, 2]
    d = np.cross(sheet_normal, nb)
    if np.linalg.norm(d) < 1e-9:
        return R
    d /= np.linalg.norm(d)
    d = rotation_from_rotvec(nb * np.radians(rng.uniform(-1.0, 1.0))) @ d
    x = d if along_x else np.cross(d, nb)  # y = z x x: for along y, x = d x z
    y = np.cross(nb, x)
    return np.stack([x, y, nb], axis=1)


def projector_views(camera: Camera, projector: Projector, board: Board, n: int, rng: np.random.Generator,
                    depth_range_mm: tuple[float, float] = (18.0, 52.0), max_tilt_deg: float = 35.0,
                    placement: str = "centre") -> list[BoardPose]:
    """Board poses for projector calibration: the pattern's central stripe crosses the board, depths spread evenly.

    ``placement``: ``"centre"``, the stripe crosses the board near its centre; ``"anywhere"``, as a
    hand-held board falls: the stripe meets the board anywhere on its squares or its paper margin
    (one square wide), and in a third of the views it runs along a row or column of square edges;
    for a pattern of several stripes, the board is held anywhere across the pattern (a stripe drawn
    at random takes the central one's part), so that every stripe is seen and the zero order is often
    off the board.
    """
    if projector.pattern is None or not projector.pattern.stripes:
        raise ValueError("projector_views: the projector needs a pattern with stripes")
    if placement not in LINE_PLACEMENTS:
        raise ValueError(f"placement: must be one of {', '.join(LINE_PLACEMENTS)}, got {placement!r}")
    stripes = projector.pattern.stripes
    mid = stripes[len(stripes) // 2]
    bw, bh = board.size_mm
    sq = board.square_mm
    centre_b = np.array([bw / 2, bh / 2, 0.0])
    # the central stripe's light sheet: it holds the projector's centre and its y and z axes
    sheet_normal = projector.R_cam_from_proj[:, 0]
    depths = np.linspace(*depth_range_mm, n)
    rng.shuffle(depths)
    poses: list[BoardPose] = []
    for z in depths:
        for _ in range(400):
            aim = mid
            if placement == "anywhere" and len(stripes) > 1:
                aim = stripes[int(rng.integers(len(stripes)))]
            beta = rng.uniform(0.4 * aim.beta_min, 0.4 * aim.beta_max)
            alpha = aim.alpha + rng.uniform(-0.03, 0.03)
            d = projector.rays_cam(np.array([alpha]), np.array([beta]))[0]
            c0 = projector.centre_cam
            s = (z - c0[2]) / d[2]
            c = c0 + s * d
            rv = _random_rotation_toward(rng, np.radians(max_tilt_deg), np.radians(20))
            R = rotation_from_rotvec(rv)
            at_b = centre_b
            if placement == "anywhere":
                kind = rng.integers(3)
                if kind == 0:  # along a row (x) or column (y) of square edges, or the squares' border
                    along_x = bool(rng.integers(2))
                    R = _line_along_edge(R, sheet_normal, along_x, rng)
                    rv = rotvec_from_rotation(R)
                    if along_x:
                        at_b = np.array([rng.uniform(0, bw), sq * rng.integers(0, board.squares[1] + 1), 0.0])
                    else:
                        at_b = np.array([sq * rng.integers(0, board.squares[0] + 1), rng.uniform(0, bh), 0.0])
                else:  # anywhere on the squares or on the paper margin around them
                    at_b = np.array([rng.uniform(-0.9 * sq, bw + 0.9 * sq), rng.uniform(-0.9 * sq, bh + 0.9 * sq), 0.0])
            t = c - R @ at_b
            if _corners_inside(camera, board, R, t, 8.0):
                poses.append(BoardPose(tuple(rv), tuple(t)))
                break
        else:
            raise ValueError(f"could not place a projector calibration view at {z:.1f} mm")
    return poses
