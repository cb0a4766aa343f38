"""The moving virtual endoscope: scenes seen from other tip poses, and the camera path."""

from __future__ import annotations

import numpy as np
import pytest

from endo3d.geometry.projector import rotation_from_rotvec
from endo3d.sim.motion import TipPose, scene_from_pose, tip_path
from endo3d.sim.presets import standard_scenes
from endo3d.sim.scene import Plane, Scene


def test_identity_pose_gives_the_scene_back(hd_device):
    from endo3d.patterns import line_pattern

    for sc in standard_scenes(hd_device.projector_model(line_pattern()))[:6]:
        moved = scene_from_pose(sc, TipPose(np.eye(3), np.zeros(3)))
        assert moved == sc


def test_advancing_the_tip_brings_the_wall_closer():
    sc = Scene(name="w", primitives=(Plane(point=(0.0, 0.0, 30.0), normal=(0.0, 0.0, 1.0)),))
    moved = scene_from_pose(sc, TipPose(np.eye(3), np.array([0.0, 0.0, 2.0])))
    p = moved.primitives[0]
    assert np.allclose(p.point, (0.0, 0.0, 28.0)) and np.allclose(p.normal, (0.0, 0.0, 1.0))
    # turning the tip turns the wall the other way in the camera frame
    R = rotation_from_rotvec(np.array([0.0, np.radians(10.0), 0.0]))
    turned = scene_from_pose(sc, TipPose(R, np.zeros(3))).primitives[0]
    assert np.allclose(turned.normal, R.T @ np.array([0.0, 0.0, 1.0]))


def test_the_path_is_a_closed_loop_starting_at_the_reference_pose():
    poses = tip_path(8, sweep_mm=2.0, advance_mm=1.0, turn_deg=1.5)
    assert len(poses) == 8
    assert np.allclose(poses[0].R_scene_from_cam, np.eye(3)) and np.allclose(poses[0].centre_mm, 0.0)
    c = np.array([p.centre_mm for p in poses])
    assert np.abs(c[:, 0]).max() == pytest.approx(2.0, abs=0.01) and c[:, 2].max() == pytest.approx(1.0)
    steps = np.linalg.norm(np.diff(np.r_[c, c[:1]], axis=0), axis=1)
    assert steps.max() < 2.0  # no jump, also from the last pose back to the first
    with pytest.raises(ValueError):
        tip_path(0)
