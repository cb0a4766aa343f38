"""Reading and writing frames: PNG or JPEG, 8- or 16-bit, grey or colour; arrays are RGB (rows, cols, 3).

A file is checked before it is decoded: a PNG's chunks (lengths, CRCs, order), a JPEG's marker
segments up to and through its scans. Damage is then reported as one line naming the file
("truncated PNG (ends inside chunk IDAT)") instead of a decoder's message on the terminal, and no
header can make the decoder allocate an image far larger than the file could fill.
"""

from __future__ import annotations

import os
import re
import sys
import threading
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np

from endo3d.io.atomic import atomic_file
from endo3d.io.errors import InputError

#: The most pixels :func:`read_image` decodes: a damaged header may state any size (twice the
#: largest sensor a device file allows, 8192 x 8192).
MAX_IMAGE_PIXELS = 2 * 8192 * 8192

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_DEPTHS = {0: (1, 2, 4, 8, 16), 2: (8, 16), 3: (1, 2, 4, 8), 4: (8, 16), 6: (8, 16)}  # colour type -> bit depths
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # frame headers (C4 DHT, C8 reserved, CC DAC)
_JPEG_HIERARCHICAL = frozenset({0xC5, 0xC6, 0xC7, 0xCD, 0xCE, 0xCF})
_JPEG_NAMES = {0xC4: "DHT", 0xCC: "DAC", 0xDA: "SOS", 0xDB: "DQT", 0xDC: "DNL", 0xDD: "DRI", 0xFE: "COM"}

#: Lines libpng, libjpeg and OpenCV's log write to stderr about a file they decode (they have no
#: switch but OpenCV's log level): dropped from what the decode printed.
_DECODER_LINE = re.compile(
    rb"^(libpng (error|warning)|Corrupt JPEG data|Premature end of JPEG file|Invalid JPEG file structure"
    rb"|Not a JPEG file|Unsupported (JPEG|marker|color)|Bogus |Huffman table|Quantization table"
    rb"|Warning: (unknown JFIF|thumbnail image)|Invalid (SOS|component|crop|color)|Inconsistent progression"
    rb"|Maximum supported image dimension|Empty JPEG image|Sampling factors too large"
    rb"|Improper call to JPEG library|JPEG datastream contains no image|Didn't expect more than one scan"
    rb"|Wrong JPEG library version|Unknown APP|\[ ?(WARN|ERROR|INFO|DEBUG|FATAL|VERBOSE)\s*:)")
_decode_lock = threading.Lock()  # the decode's stderr and OpenCV's log level are the process's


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
        The file is missing, unreadable, truncated or corrupt, of another format, too large, or of
        the wrong size; one line naming it and what is wrong.
    """
    path = Path(path)
    try:
        is_file = path.is_file()
        data = path.read_bytes() if is_file else b""
    except (OSError, ValueError) as err:  # unreadable, or a path the system refuses (too long, NUL)
        raise InputError(f"{path}: cannot read the file ({getattr(err, 'strerror', None) or err})") from None
    if not is_file:
        raise InputError(f"{path}: no such file")
    problem = image_problem(data)
    if problem is not None:
        raise InputError(f"{path}: not a readable image: {problem}")
    with _decoder_messages_dropped():
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        kind = "PNG" if data.startswith(_PNG_SIGNATURE) else "JPEG"
        raise InputError(f"{path}: not a readable image: corrupt {kind} (its image data does not decode)")
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = img[..., :3]
        elif img.shape[2] != 3:
            raise InputError(f"{path}: unsupported image with {img.shape[2]} channels (grey or colour only)")
        img = np.ascontiguousarray(img[..., ::-1])  # BGR -> RGB
    if img.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{path}: unsupported pixel type {img.dtype} (8- or 16-bit images only)")
    if expect_size is not None and (img.shape[1], img.shape[0]) != tuple(expect_size):
        raise InputError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, expected {expect_size[0]}x{expect_size[1]}")
    return img


def image_problem(data: bytes) -> str | None:
    """What keeps ``data`` from being a sound PNG or JPEG file, in a few words; None when nothing does.

    Examples
    --------
    >>> image_problem(b"\\x89PNG\\r\\n")
    'truncated PNG (ends inside the signature)'
    >>> image_problem(b"GIF89a")
    'neither a PNG nor a JPEG file'
    """
    if data.startswith(_PNG_SIGNATURE):
        return _png_problem(data)
    if data.startswith(b"\xff\xd8"):
        return _jpeg_problem(data)
    if not data:
        return "the file is empty"
    if data.startswith(b"\x89PNG"):
        if _PNG_SIGNATURE.startswith(data):
            return "truncated PNG (ends inside the signature)"
        return "corrupt PNG (damaged signature, as by a transfer in text mode)"
    if data == b"\xff":
        return "truncated JPEG (ends inside the SOI marker)"
    return "neither a PNG nor a JPEG file"


def _too_large(width: int, height: int) -> str | None:
    if width * height > MAX_IMAGE_PIXELS:
        return f"too large ({width}x{height}; endo3d reads at most {MAX_IMAGE_PIXELS} pixels)"
    return None


def _png_problem(buf: bytes) -> str | None:
    """Walk a PNG's chunks: lengths inside the file, every CRC, IHDR first, IDATs together, IEND last."""
    mv = memoryview(buf)
    n, pos, prev = len(buf), 8, None
    colour, has_plte, idat = None, False, "none"  # idat: none -> open -> closed
    while True:
        if pos + 8 > n:
            if prev is None:
                return "truncated PNG (ends before the first chunk)"
            return (f"truncated PNG (ends after chunk {prev}, before IEND)" if pos == n
                    else f"truncated PNG (ends inside the header of the chunk after {prev})")
        length = int.from_bytes(mv[pos:pos + 4], "big")
        ctype = bytes(mv[pos + 4:pos + 8])
        if not ctype.isalpha():
            return f"corrupt PNG (invalid chunk type {ctype!r} at byte {pos + 4})"
        name = ctype.decode("ascii")
        if length > 0x7FFFFFFF:
            return f"corrupt PNG (chunk {name} at byte {pos} states an invalid length)"
        end = pos + 12 + length
        if end > n:
            return f"truncated PNG (ends inside chunk {name})"
        if zlib.crc32(mv[pos + 4:end - 4]) != int.from_bytes(mv[end - 4:end], "big"):
            return f"corrupt PNG (CRC error in chunk {name})"
        body = mv[pos + 8:end - 4]
        if colour is None and name != "IHDR":
            return f"corrupt PNG (the first chunk is {name}, not IHDR)"
        if name == "IHDR":
            if colour is not None:
                return "corrupt PNG (a second IHDR chunk)"
            problem = _ihdr_problem(body)
            if problem is not None:
                return problem
            colour = body[9]
        elif name == "PLTE":
            if has_plte or idat != "none":
                return "corrupt PNG (a PLTE chunk out of place)"
            if colour in (0, 4) or length == 0 or length % 3 or length > 768:
                return "corrupt PNG (invalid PLTE chunk)"
            has_plte = True
        elif name == "IDAT":
            if idat == "closed":
                return "corrupt PNG (the IDAT chunks are not consecutive)"
            if colour == 3 and not has_plte:
                return "corrupt PNG (a palette image without a PLTE chunk)"
            idat = "open"
        elif name == "IEND":
            if idat == "none":
                return "corrupt PNG (no IDAT chunk: no image data)"
            return "corrupt PNG (the IEND chunk is not empty)" if length else None
        elif not ctype[0] & 0x20:  # an upper-case first letter: a critical chunk, which cannot be skipped
            return f"unsupported PNG (unknown critical chunk {name})"
        if idat == "open" and name != "IDAT":
            idat = "closed"
        pos, prev = end, name


def _ihdr_problem(body: memoryview) -> str | None:
    if len(body) != 13:
        return f"corrupt PNG (an IHDR chunk of {len(body)} bytes, not 13)"
    width, height = int.from_bytes(body[0:4], "big"), int.from_bytes(body[4:8], "big")
    depth, colour, compression, filtering, interlace = body[8:13]
    if not (0 < width <= 0x7FFFFFFF and 0 < height <= 0x7FFFFFFF):
        return f"corrupt PNG (image size {width}x{height} in IHDR)"
    if colour not in _PNG_DEPTHS or depth not in _PNG_DEPTHS[colour]:
        return f"corrupt PNG (bit depth {depth} with colour type {colour} in IHDR)"
    if compression or filtering or interlace > 1:
        return "corrupt PNG (unknown compression, filter or interlace method in IHDR)"
    return _too_large(width, height)


def _jpeg_problem(buf: bytes) -> str | None:
    """Walk a JPEG's marker segments from SOI: lengths inside the file, one frame header (SOF) of a
    sane size before the first scan (SOS), each scan's data ending at a marker, and EOI after the scans.

    The entropy-coded data itself has no checksum: damage there is for the decoder to find.
    """
    n, pos, scans, has_sof = len(buf), 2, 0, False
    markers = None  # where the markers after the scans are (found when the first scan is reached)
    while True:
        if pos >= n:
            return "truncated JPEG (ends before the EOI marker)"
        if buf[pos] != 0xFF:
            return f"corrupt JPEG (no marker at byte {pos})"
        at = pos
        while pos < n and buf[pos] == 0xFF:  # fill bytes may precede a marker
            pos += 1
        if pos >= n:
            return "truncated JPEG (ends inside a marker)"
        m = buf[pos]
        pos += 1
        if m == 0xD9:
            return None if scans else "corrupt JPEG (EOI before any image data)"
        if m == 0xD8:
            return f"corrupt JPEG (a second SOI marker at byte {at})"
        if m < 0xC0 or 0xD0 <= m <= 0xD7:
            return f"corrupt JPEG (unexpected marker 0x{m:02X} at byte {at})"
        name = _jpeg_name(m)
        if pos + 2 > n:
            return f"truncated JPEG (ends inside the {name} segment)"
        length = buf[pos] << 8 | buf[pos + 1]
        if length < 2:
            return f"corrupt JPEG (the {name} segment at byte {at} states an invalid length)"
        if pos + length > n:
            return f"truncated JPEG (ends inside the {name} segment)"
        seg = buf[pos + 2:pos + length]
        if m in _JPEG_SOF:
            if has_sof:
                return f"corrupt JPEG (a second frame header at byte {at})"
            problem = _sof_problem(m, seg)
            if problem is not None:
                return problem
            has_sof = True
        elif m == 0xDA:
            if not has_sof:
                return "corrupt JPEG (a scan before the frame header)"
            if not seg or not 1 <= seg[0] <= 4 or len(seg) != 4 + 2 * seg[0]:
                return f"corrupt JPEG (an invalid scan header at byte {at})"
            scans += 1
            if markers is None:
                markers = _jpeg_markers(buf)
            k = int(np.searchsorted(markers, pos + length))
            if k == len(markers):
                return "truncated JPEG (ends inside the scan data, before the EOI marker)"
            pos = int(markers[k])
            continue
        pos += length


def _jpeg_name(m: int) -> str:
    if m in _JPEG_SOF:
        return f"SOF{m - 0xC0}"
    if 0xE0 <= m <= 0xEF:
        return f"APP{m - 0xE0}"
    return _JPEG_NAMES.get(m, f"0x{m:02X}")


def _sof_problem(m: int, seg: bytes) -> str | None:
    if m in _JPEG_HIERARCHICAL:
        return f"unsupported JPEG (hierarchical frame SOF{m - 0xC0})"
    if len(seg) < 6 or not 1 <= seg[5] <= 4 or len(seg) != 6 + 3 * seg[5]:
        return "corrupt JPEG (an invalid frame header)"
    height, width = seg[1] << 8 | seg[2], seg[3] << 8 | seg[4]
    if height == 0 or width == 0:
        return f"corrupt JPEG (image size {width}x{height} in the frame header)"
    for c in range(seg[5]):
        sampling, table = seg[7 + 3 * c], seg[8 + 3 * c]
        if not (1 <= sampling >> 4 <= 4 and 1 <= sampling & 15 <= 4) or table > 3:
            return f"corrupt JPEG (invalid sampling or table of component {c} in the frame header)"
    return _too_large(width, height)


def _jpeg_markers(buf: bytes) -> np.ndarray:
    """Sorted positions of the markers in ``buf`` that can end entropy-coded data: an 0xFF followed by
    neither a stuffed 0x00, a restart marker (0xD0-0xD7) nor another 0xFF (a fill byte)."""
    a = np.frombuffer(buf, np.uint8)
    ff = np.flatnonzero(a[:-1] == 0xFF)
    nxt = a[ff + 1]
    return ff[(nxt != 0x00) & (nxt != 0xFF) & ((nxt < 0xD0) | (nxt > 0xD7))]


@contextmanager
def _decoder_messages_dropped() -> Iterator[None]:
    """Run a decode with the decoders' own messages kept off the terminal.

    OpenCV's log is silenced by its level for the decode. libpng and libjpeg write to the process's
    stderr (fd 2) with no switch: fd 2 goes to a pipe meanwhile, and what came through it that is
    not theirs (another thread's output) is written to stderr afterwards.
    """
    with _decode_lock:
        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        try:
            with _stderr_captured() as captured:
                yield
        finally:
            cv2.utils.logging.setLogLevel(level)
        rest = b"".join(line for line in captured.splitlines(keepends=True) if not _DECODER_LINE.match(line))
        if rest:
            os.write(2, rest)


@contextmanager
def _stderr_captured() -> Iterator[bytearray]:
    """fd 2 into a pipe for the block; the bytearray yielded holds what was written, once it ends."""
    out = bytearray()
    try:
        saved = os.dup(2)
    except OSError:  # no stderr at all: nothing to keep clean
        yield out
        return
    try:
        read_end, write_end = os.pipe()
    except OSError:
        os.close(saved)
        yield out
        return
    try:
        if sys.stderr is not None:
            sys.stderr.flush()  # what Python holds goes out before, not into the pipe
        os.dup2(write_end, 2)
        os.close(write_end)
        try:
            yield out
        finally:
            os.dup2(saved, 2)  # the pipe's last write end closes: reading it ends
            while chunk := os.read(read_end, 65536):
                out += chunk
    finally:
        os.close(read_end)
        os.close(saved)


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
