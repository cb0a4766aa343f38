"""``calib/board.json``: the calibration target (chessboard or ChArUco), validated on load."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from endo3d.io.errors import read_json_object, validate_file_model

#: ArUco dictionaries endo3d knows by name (OpenCV's predefined ones).
ARUCO_DICTIONARIES = ("DICT_4X4_50", "DICT_4X4_100", "DICT_5X5_50", "DICT_5X5_100", "DICT_6X6_50", "DICT_6X6_250")


class Board(BaseModel):
    """A planar calibration target.

    Board frame: origin at the top-left outer corner of the squares, x along the rows of squares
    (to the right in the board's own picture), y down, z into the board; millimetres.
    ``inner_corners = [cols, rows]`` counts the chessboard's inner corners (OpenCV's pattern size).
    For ChArUco boards the squares are ``inner_corners + 1``.

    Examples
    --------
    >>> b = Board(type="chessboard", inner_corners=(9, 6), square_mm=2.0)
    >>> b.corner_points_mm().shape, b.corner_points_mm()[0].tolist()
    ((54, 3), [2.0, 2.0, 0.0])
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    type: Literal["chessboard", "charuco"]
    inner_corners: tuple[int, int]
    square_mm: float = Field(gt=0.05, le=200.0)
    dictionary: str = "DICT_4X4_50"
    marker_mm: float | None = Field(None, gt=0.0)

    @model_validator(mode="after")
    def _check(self) -> Board:
        c, r = self.inner_corners
        if c < 2 or r < 2 or c > 60 or r > 60:
            raise ValueError(f"inner_corners: each count must be within 2-60, got {list(self.inner_corners)}")
        if self.type == "chessboard" and c == r:
            raise ValueError("inner_corners: a chessboard needs different counts (its orientation is ambiguous otherwise)")
        if self.type == "charuco":
            if self.dictionary not in ARUCO_DICTIONARIES:
                raise ValueError(f"dictionary: must be one of {', '.join(ARUCO_DICTIONARIES)}, got {self.dictionary!r}")
            m = self.marker_mm if self.marker_mm is not None else 0.7 * self.square_mm
            if not 0 < m < self.square_mm:
                raise ValueError(f"marker_mm: must be smaller than square_mm ({self.square_mm}), got {m}")
        return self

    @property
    def squares(self) -> tuple[int, int]:
        """(cols, rows) of squares."""
        return (self.inner_corners[0] + 1, self.inner_corners[1] + 1)

    @property
    def size_mm(self) -> tuple[float, float]:
        """(width, height) of the squares area, mm."""
        return (self.squares[0] * self.square_mm, self.squares[1] * self.square_mm)

    @property
    def marker_size_mm(self) -> float:
        return self.marker_mm if self.marker_mm is not None else 0.7 * self.square_mm

    def corner_points_mm(self) -> np.ndarray:
        """(N, 3) float64 inner corners in the board frame, OpenCV's order (row by row, x fastest)."""
        c, r = self.inner_corners
        j, i = np.mgrid[0:r, 0:c]
        pts = np.stack([(i.ravel() + 1) * self.square_mm, (j.ravel() + 1) * self.square_mm, np.zeros(c * r)], -1)
        return pts.astype(np.float64)

    def opencv_charuco(self):
        """The equivalent ``cv2.aruco.CharucoBoard`` (square and marker sizes in mm)."""
        import cv2

        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(self.squares, self.square_mm, self.marker_size_mm, d)


def load_board(path: str | Path) -> Board:
    """Read and validate ``board.json``; :class:`InputError` naming the file and field."""
    path = Path(path)
    data = read_json_object(path, missing_hint="the calibration folder must hold board.json")
    return validate_file_model(Board, data, str(path))


def board_to_json(board: Board) -> str:
    return board.model_dump_json(indent=2, exclude_none=True) + "\n"
