"""A moving virtual endoscope: scenes seen from other tip poses, and a short camera path through them.

The renderer always looks from the origin of the camera frame, so a moving endoscope is simulated by
moving the scene the other way: every primitive is expressed in the camera frame of each pose.
The mucosal texture is a solid noise evaluated in the camera frame (:mod:`endo3d.sim.render`), so it
does not travel with the tissue; the geometry, the polyp and the projected pattern do.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endo3d.geometry.projector import rotation_from_rotvec, rotvec_from_rotation
from endo3d.sim.scene import Scene


@dataclass(frozen=True)
class TipPose:
    """Pose of the endoscope tip in the frame the scene is described in.

    ``X_scene = R_scene_from_cam @ X_cam + centre_mm``: ``centre_mm`` (3,) is the tip's optical centre.
    """

    R_scene_from_cam: np.ndarray
    centre_mm: np.ndarray


def _point(R: np.ndarray, t: np.ndarray, p) -> tuple[float, float, float]:
    return tuple(float(x) for x in R @ np.asarray(p, dtype=np.float64) + t)


def _direction(R: np.ndarray, d) -> tuple[float, float, float]:
    return tuple(float(x) for x in R @ np.asarray(d, dtype=np.float64))


_POINTS = ("point", "centre", "axis_point", "p0", "p1")
_DIRECTIONS = ("normal", "axis_dir", "step_dir")


def _move_primitive(prim: dict, R: np.ndarray, t: np.ndarray) -> dict:
    """A primitive's JSON description under ``X' = R X + t`` (points move, directions turn)."""
    out = dict(prim)
    for k in _POINTS:
        if k in out:
            out[k] = _point(R, t, out[k])
    for k in _DIRECTIONS:
        if k in out:
            out[k] = _direction(R, out[k])
    if "rotvec_rad" in out:  # an ellipsoid's axes turn with the scene
        out["rotvec_rad"] = tuple(float(x) for x in rotvec_from_rotation(R @ rotation_from_rotvec(out["rotvec_rad"])))
    if "host" in out:
        out["host"] = _move_primitive(out["host"], R, t)
    if "bumps" in out:
        out["bumps"] = [{**b, "centre": _point(R, t, b["centre"])} for b in out["bumps"]]
    return out


def scene_from_pose(scene: Scene, pose: TipPose, name: str | None = None) -> Scene:
    """The scene in the camera frame of a tip pose (what the endoscope sees from there).

    Parameters
    ----------
    scene : Scene
        Described in the frame of the reference pose (the identity pose gives it back unchanged).
    pose : TipPose
    name : str, optional
        Name of the moved scene (default: the scene's).

    Raises
    ------
    SceneError
        When the tip lies inside the tissue at that pose.
    """
    from endo3d.sim.scene import scene_from_dict

    R = np.asarray(pose.R_scene_from_cam, dtype=np.float64).T  # cam_from_scene
    t = -R @ np.asarray(pose.centre_mm, dtype=np.float64)
    data = scene.model_dump(mode="json")
    data["primitives"] = [_move_primitive(p, R, t) for p in data["primitives"]]
    data["polyps"] = [{**p, "base_centre": _point(R, t, p["base_centre"])} for p in data["polyps"]]
    if name is not None:
        data["name"] = name
    return scene_from_dict(data, f"scene {data['name']}")


def tip_path(n_poses: int, sweep_mm: float = 2.0, advance_mm: float = 1.0, turn_deg: float = 1.5) -> list[TipPose]:
    """A closed loop of tip poses around the reference pose: a slow sideways sweep while advancing
    toward the wall and back, with a small wobble of the viewing direction.

    Pose ``k`` of ``n_poses`` sits at phase ``phi = 2 pi k / n_poses``: centre
    ``(sweep sin phi, 0.4 sweep sin 2 phi, advance (1 - cos phi) / 2)`` mm, viewing direction turned
    by ``turn_deg * (sin phi, sin(2 phi) / 2)`` about the x and y axes. Pose 0 is the reference pose;
    the loop closes, so playing the poses in turn shows no jump.
    """
    if n_poses < 1:
        raise ValueError(f"n_poses: must be at least 1, got {n_poses}")
    poses = []
    for k in range(n_poses):
        phi = 2.0 * np.pi * k / n_poses
        c = np.array([sweep_mm * np.sin(phi), 0.4 * sweep_mm * np.sin(2 * phi), advance_mm * (1 - np.cos(phi)) / 2])
        turn = np.radians(turn_deg) * np.array([np.sin(phi), 0.5 * np.sin(2 * phi), 0.0])
        poses.append(TipPose(rotation_from_rotvec(turn), c))
    return poses
