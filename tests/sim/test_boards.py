"""Calibration views of the virtual endoscope: board poses and renders, with and without an image circle."""

from __future__ import annotations

import numpy as np

from endo3d.io.board import Board
from endo3d.sim.boards import board_texture, camera_views, render_board
from endo3d.sim.device import circular_fisheye_device, default_device

BOARD = Board(type="chessboard", inner_corners=(9, 6), square_mm=2.0)


def test_board_views_of_a_circular_fisheye_stay_inside_the_circle():
    dev = circular_fisheye_device().scaled(516, 389)
    cam = dev.camera_model()
    poses = camera_views(cam, BOARD, 12, np.random.default_rng(1))
    obj = BOARD.corner_points_mm()
    u0, v0, r = cam.circle
    centres = []
    for pose in poses:
        uv, ok = cam.project(obj @ pose.R.T + pose.t)
        assert ok.all() and cam.in_image(uv, 4.0).all()
        centres.append(uv.mean(axis=0))
        # the board faces the camera along its ray (then tilts by at most 45 degrees)
        c = pose.R @ np.r_[np.array(BOARD.size_mm) / 2, 0.0] + pose.t
        cos = abs(pose.R[:, 2] @ c) / np.linalg.norm(c)
        assert cos > np.cos(np.radians(46.0))
    # spread over the circle, out toward its rim (not only its centre)
    d = np.hypot(*(np.array(centres) - [u0, v0]).T)
    assert d.max() > 0.6 * r


def test_circular_fisheye_board_view_is_black_outside_the_circle():
    dev = circular_fisheye_device().scaled(516, 389)
    cam = dev.camera_model()
    tex = board_texture(BOARD)
    pose = camera_views(cam, BOARD, 1, np.random.default_rng(2))[0]
    v, u = np.mgrid[0:cam.height, 0:cam.width]
    d = np.hypot(u - cam.circle[0], v - cam.circle[1])
    dark = render_board(dev, cam, BOARD, tex, pose, np.random.default_rng(0)).image
    lit = render_board(dev, cam, BOARD, tex, pose, np.random.default_rng(0), room_light=0.6).image
    for img in (dark, lit):
        out = img[d > cam.circle[2] + 1].astype(np.float64)
        assert abs(out.mean() - dev.sensor.black_level_dn) < 0.05
    # room light shows the room up to the rim (so the circle can be found), board or not
    rim = (d > cam.circle[2] - 6) & (d < cam.circle[2] - 2)
    assert lit[rim].mean() > dark[rim].mean() + 10
    assert lit[rim].min() > dev.sensor.black_level_dn + 5


def test_room_light_off_keeps_frame_filling_renders():
    """A lens without a circle renders as it always did (no room light, no circle)."""
    dev = default_device().scaled(240, 135)
    cam = dev.camera_model()
    tex = board_texture(BOARD)
    pose = camera_views(cam, BOARD, 1, np.random.default_rng(4))[0]
    a = render_board(dev, cam, BOARD, tex, pose, np.random.default_rng(0)).image
    b = render_board(dev, cam, BOARD, tex, pose, np.random.default_rng(0), room_light=0.0).image
    assert np.array_equal(a, b)
