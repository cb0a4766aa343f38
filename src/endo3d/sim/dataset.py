"""Write a capture set in the layout of SPEC.md, with the simulator's ground truth beside it.

Everything is written into a hidden temporary folder next to the target and moved into place only
when complete, so a failure never leaves a half-written set.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from endo3d import __version__
from endo3d.io.board import Board, board_to_json
from endo3d.io.errors import InputError
from endo3d.io.images import write_png
from endo3d.io.outputs import OutputFolder, as_output_folder, staged_output
from endo3d.patterns.pattern import Pattern
from endo3d.sim.boards import (LINE_PLACEMENTS, BoardPose, board_texture, camera_views, projector_views,
                               render_board)
from endo3d.sim.device import DeviceSpec, device_to_json
from endo3d.sim.presets import SceneJob, preset_jobs
from endo3d.sim.render import render_pair

SET_FILE_VERSION = 1
DEFAULT_BOARD = Board(type="chessboard", inner_corners=(9, 6), square_mm=2.0)
#: Room light of the camera views of a lens with an image circle (see SimulateOptions.room_light).
ROOM_LIGHT = 0.6


@dataclass(frozen=True)
class SimulateOptions:
    """Options of ``endo3d simulate`` (shared by the API and the command line)."""

    preset: str = "standard"
    seed: int = 0
    n_camera_views: int = 16
    n_projector_views: int = 12
    board: Board = DEFAULT_BOARD
    charuco_views: int = 0  # additional ChArUco views in calib/camera_charuco/ (written when > 0)
    scenes: tuple[str, ...] = ()  # restrict to these scene names (empty: all of the preset)
    extra_scenes: tuple[SceneJob, ...] = field(default=())  # custom scenes (e.g. from --scene)
    overwrite: bool = False
    # where the line meets the calibration boards: "centre" or "anywhere" (margin, square edges),
    # see endo3d.sim.boards.projector_views
    line_placement: str = "centre"
    # a rig without a laser-off frame: calib/projector/ holds NN_pattern only, taken in room light
    laser_on_only: bool = False
    # uniform room light (share of the tip's light on a frontal board at 30 mm) in the camera views
    # and, with laser_on_only, in the pattern frames; None: ROOM_LIGHT for a lens with an image circle
    # (it sees the room around the board up to its rim) and for laser-on-only photos, 0 otherwise
    # (the board alone, as always)
    room_light: float | None = None

    def __post_init__(self) -> None:
        if self.line_placement not in LINE_PLACEMENTS:
            raise ValueError(f"line_placement: must be one of {', '.join(LINE_PLACEMENTS)}, got {self.line_placement!r}")
        if self.room_light is not None and not 0.0 <= self.room_light <= 10.0:
            raise ValueError(f"room_light: must lie within 0-10, got {self.room_light}")


def _pose_json(poses: list[BoardPose]) -> list[dict]:
    return [{"rotvec_rad": list(p.rotvec_rad), "t_mm": list(p.t_mm)} for p in poses]


def is_capture_set(path: Path) -> bool:
    """True when ``path`` already holds a capture set (its ``calib/`` or ``scenes/`` or ``set.json``)."""
    return path.is_dir() and any((path / n).exists() for n in ("set.json", "calib", "scenes", "device.json"))


def simulate_set(out: str | Path | OutputFolder, device: DeviceSpec, pattern: Pattern, options: SimulateOptions = SimulateOptions(),
                 progress: Callable[[str, int], None] | None = None) -> Path:
    """Render a whole capture set: calibration views, pattern pairs and scenes, with ground truth.

    Parameters
    ----------
    out : path or OutputFolder
        The set's folder: new, empty, or an earlier set (replaced only with ``options.overwrite``);
        see :func:`endo3d.io.outputs.check_output_folder`.
    device : DeviceSpec
        The true device (written to ``device.json``).
    pattern : Pattern
        What the projector projects.
    options : SimulateOptions
    progress : callable(label, total) -> None, optional
        Called once with the number of frames to render, then with ``(label, 0)`` after each one.

    Returns
    -------
    Path of the written set.
    """
    target = as_output_folder(out, "simulate", overwrite=options.overwrite, needs_overwrite=True)
    cam = device.camera_model()
    projector = device.projector_model(pattern)
    rng = np.random.default_rng(options.seed)
    jobs = preset_jobs(options.preset, projector) + list(options.extra_scenes)
    if options.scenes:
        known = {j.scene.name for j in jobs}
        unknown = [s for s in options.scenes if s not in known]
        if unknown:
            raise InputError(f"scenes: unknown scene(s) {', '.join(unknown)}; this preset has {', '.join(sorted(known))}")
        jobs = [j for j in jobs if j.scene.name in options.scenes]
    board = options.board
    cam_poses = camera_views(cam, board, options.n_camera_views, rng)
    proj_poses = projector_views(cam, projector, board, options.n_projector_views, rng,
                                 placement=options.line_placement)
    charuco = Board(type="charuco", inner_corners=(8, 5), square_mm=2.4, dictionary="DICT_4X4_50", marker_mm=1.8)
    ch_poses = camera_views(cam, charuco, options.charuco_views, rng) if options.charuco_views else []
    total = len(cam_poses) + (1 if options.laser_on_only else 2) * len(proj_poses) + len(ch_poses) + len(jobs)
    if progress:
        progress("start", total)

    with staged_output(target) as tmp:
        (tmp / "calib" / "camera").mkdir(parents=True)
        (tmp / "calib" / "projector").mkdir(parents=True)
        (tmp / "scenes").mkdir()
        (tmp / "device.json").write_text(device_to_json(device))
        (tmp / "calib" / "board.json").write_text(board_to_json(board))
        tex = board_texture(board)
        room = options.room_light if options.room_light is not None else (ROOM_LIGHT if cam.circle else 0.0)
        for i, pose in enumerate(cam_poses):
            f = render_board(device, cam, board, tex, pose, rng, room_light=room)
            write_png(tmp / "calib" / "camera" / f"{i:02d}.png", f.image)
            if progress:
                progress(f"camera view {i:02d}", 0)
        if ch_poses:
            d = tmp / "calib" / "camera_charuco"
            d.mkdir()
            (d / "board.json").write_text(board_to_json(charuco))
            ctex = board_texture(charuco)
            for i, pose in enumerate(ch_poses):
                f = render_board(device, cam, charuco, ctex, pose, rng, room_light=room)
                write_png(d / f"{i:02d}.png", f.image)
                if progress:
                    progress(f"charuco view {i:02d}", 0)
        for i, pose in enumerate(proj_poses):
            if options.laser_on_only:
                lit = options.room_light if options.room_light is not None else ROOM_LIGHT
                fp = render_board(device, cam, board, tex, pose, rng, projector=projector,
                                  white=device.sensor.ambient_leak, room_light=lit)
                write_png(tmp / "calib" / "projector" / f"{i:02d}_pattern.png", fp.image)
            else:
                fw = render_board(device, cam, board, tex, pose, rng)
                fp = render_board(device, cam, board, tex, pose, rng, projector=projector,
                                  white=device.sensor.ambient_leak)
                write_png(tmp / "calib" / "projector" / f"{i:02d}_white.png", fw.image)
                write_png(tmp / "calib" / "projector" / f"{i:02d}_pattern.png", fp.image)
            if progress:
                for _ in range(1 if options.laser_on_only else 2):
                    progress(f"projector view {i:02d}", 0)
        for job in jobs:
            d = tmp / "scenes" / job.scene.name
            d.mkdir()
            fr = render_pair(device, projector, job.scene, rng, job.options, camera=cam)
            write_png(d / "pattern.png", fr.pattern)
            write_png(d / "white.png", fr.white)
            np.save(d / "depth.npy", fr.depth_mm.astype(np.float32))
            (d / "scene.json").write_text(job.scene.model_dump_json(indent=2) + "\n")
            if progress:
                progress(f"scene {job.scene.name}", 0)
        truth = {
            "version": SET_FILE_VERSION,
            "camera_views": _pose_json(cam_poses),
            "projector_views": _pose_json(proj_poses),
            "charuco_views": _pose_json(ch_poses),
            "note": "ground truth of the simulator: board poses (X_cam = R X_board + t); never read by the pipeline",
        }
        (tmp / "truth_calib.json").write_text(json.dumps(truth, indent=2) + "\n")
        manifest = {
            "version": SET_FILE_VERSION,
            "generator": f"endo3d {__version__} simulate",
            "preset": options.preset,
            "seed": options.seed,
            "pattern": pattern.name,
            "wavelength_nm": pattern.wavelength_nm,
            "image_size": [cam.width, cam.height],
            "scenes": [j.scene.name for j in jobs],
            "line_placement": options.line_placement,
            "laser_on_only": options.laser_on_only,
        }
        (tmp / "set.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return target.path
