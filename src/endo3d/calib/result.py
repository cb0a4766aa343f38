"""What a calibration returns: one result type for the ruler's line and for a coded pattern.

:func:`endo3d.calib.system.calibrate_system` returns a :class:`CalibrationResult` whatever the
pattern: ``laser`` and ``sheets`` are set for the ruler's single line, ``stripes`` and ``poses``
for a coded pattern; ``pairs`` says what became of every board/pattern pair, by file name.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from endo3d.calib.camera import CameraCalibResult
from endo3d.calib.laser import LaserCalibResult, PoseSheet
from endo3d.calib.stripes import StripesCalibResult
from endo3d.io.system import CameraFile, SystemFile


@dataclass
class PairResult:
    """What became of one board/pattern pair: used (with its points and depth) or refused (why)."""

    name: str
    ok: bool
    reason: str | None
    n_points: int = 0
    depth_mm: float | None = None
    note: str = ""  # how the pair was taken (CalibPair.note)
    file: str = ""  # its pattern frame's file name
    n_stripes: int = 0  # a coded pattern's stripes identified on the board (0 for the ruler's line)


@dataclass
class CalibrationResult:
    """A calibrated system and how it was obtained.

    Attributes
    ----------
    system : SystemFile — what ``system.json`` holds
    camera : CameraCalibResult — the camera stage (views used and rejected, residuals)
    pairs : list of PairResult — every board/pattern pair, used or refused with its reason
    laser : LaserCalibResult or None — the ruler's light sheet (plane, cone, spline, held-out errors)
    sheets : list of PoseSheet — the ruler's line points on each used board
    stripes : StripesCalibResult or None — a coded pattern's projector and stripes
    poses : list of dict stripe id -> PoseSheet — a coded pattern's stripe points on each used board
    """

    system: SystemFile
    camera: CameraCalibResult
    pairs: list[PairResult]
    laser: LaserCalibResult | None = None
    sheets: list[PoseSheet] = field(default_factory=list)
    stripes: StripesCalibResult | None = None
    poses: list[dict[int, PoseSheet]] = field(default_factory=list)

    @property
    def coded(self) -> bool:
        """True for a coded pattern's calibration, False for the ruler's line."""
        return self.stripes is not None


@dataclass
class CameraOnlyResult:
    """``endo3d calibrate --camera-only``: the camera on its own (:class:`CameraFile`) and its calibration."""

    camera_file: CameraFile
    camera: CameraCalibResult
