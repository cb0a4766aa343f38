"""Reading and writing frames: PNG or JPEG, 8- or 16-bit, grey or colour; arrays are RGB (rows, cols, 3)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from endo3d.io.atomic import atomic_file
from endo3d.io.errors import InputError


def read_image(path: str | Path, expect_size: tuple[int, int] | None = None) -> np.ndarray:
    """Read a frame as an array: (H, W) for grey files, (H, W, 3) RGB for colour; uint8 or uint16.

    Parameters
    ----------
    path : path of a PNG or JPEG file
    expect_size : (width, height), optional
        When given, a frame of another size is an error (e.g. against a calibration).

    Raises
    ------
    InputError
        The file is missing, unreadable/corrupt, or of the wrong size; the message names it.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise InputError(f"{path}: not a readable image (corrupt or unsupported format)")
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = img[..., :3]
        img = np.ascontiguousarray(img[..., ::-1])  # BGR -> RGB
    if img.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{path}: unsupported pixel type {img.dtype} (8- or 16-bit images only)")
    if expect_size is not None and (img.shape[1], img.shape[0]) != tuple(expect_size):
        raise InputError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, expected {expect_size[0]}x{expect_size[1]}")
    return img


def to_gray_float(img: np.ndarray) -> np.ndarray:
    """(H, W) float32 in [0, 1] from a grey or RGB frame (8- or 16-bit)."""
    scale = 1.0 / (65535.0 if img.dtype == np.uint16 else 255.0)
    f = img.astype(np.float32) * np.float32(scale)
    if f.ndim == 3:
        f = f @ np.array([0.299, 0.587, 0.114], np.float32)
    return f


def write_png(path: str | Path, img: np.ndarray) -> None:
    """Write a grey (H, W) or RGB (H, W, 3) uint8/uint16 array as PNG (atomically: temp file, then rename)."""
    path = Path(path)
    arr = img[..., ::-1] if img.ndim == 3 else img
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(arr))
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    with atomic_file(path) as tmp:
        buf.tofile(str(tmp))


def as_rgb8(image: np.ndarray) -> np.ndarray:
    """A frame as (H, W, 3) uint8: grey is repeated, 16-bit is cut to its 8 high bits, alpha dropped."""
    img = np.asarray(image)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ValueError(f"image: 8- or 16-bit frames only, got {img.dtype}")
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image: expected (H, W) or (H, W, 3), got shape {img.shape}")
    return np.ascontiguousarray(img)
