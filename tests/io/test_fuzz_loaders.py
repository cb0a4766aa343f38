"""Fuzzing every loader: corruptions of valid files give a clean error or a correct result.

Each loader reads hypothesis-generated corruptions of small valid seed files: byte-level damage
(flips, truncation, insertion, deletion, duplicated and zeroed ranges, overwritten words, garbage)
and, for the structured formats, damage that keeps the format's framing (JSON with keys deleted,
values of another type, extreme numbers, NaN, long lists, deep nesting; PNG chunks and JPEG
segments duplicated, dropped, swapped or altered with a valid checksum). A clean error is an
:class:`~endo3d.io.errors.InputError` of one line naming the file (a video source may instead end
its iteration as broken); a correct result is of the right type and passes what a valid file passes.
Nothing may be printed to the process's stderr by a native library. Runs are derandomised, so CI
sees the same 1000 examples per loader every time.
"""

from __future__ import annotations

import copy
import faulthandler
import json
import re
import struct
import zlib
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from endo3d.geometry.camera import Camera
from endo3d.io.board import Board, board_to_json, load_board
from endo3d.io.errors import InputError
from endo3d.io.images import read_image, write_png
from endo3d.io.pattern_files import export_pattern, load_pattern
from endo3d.io.system import (SYSTEM_FILE_VERSION, CameraEntry, LaserEntry, PatternEntry, ProjectorEntry,
                              SplineEntry, StripeEntry, SurfaceEntry, SystemFile, load_system, save_system)
from endo3d.patterns.builtin import render_stripes
from endo3d.patterns.pattern import Pattern, Stripe
from endo3d.sim.device import DeviceError, DeviceSpec, default_device, device_to_json, load_device
from endo3d.sim.scene import Scene, SceneError, cast_rays, load_scene
from endo3d.video.sources import FolderSource, SourceOptions, VideoFileSource
from png_chunks import png_chunk, png_chunks

N_EXAMPLES = 1000
FUZZ = settings(max_examples=N_EXAMPLES, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                       HealthCheck.data_too_large])
#: Longest a single example may take: past it the process dumps its threads' stacks and exits, so a
#: native library stuck on a corrupt file fails the run instead of hanging it.
EXAMPLE_TIME_LIMIT_S = 60.0
W, H = 48, 32


# ---------------------------------------------------------------------- checks
@contextmanager
def _time_limit():
    faulthandler.dump_traceback_later(EXAMPLE_TIME_LIMIT_S, exit=True)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()


def _check_clean(err: InputError, path: Path) -> None:
    """One line that starts with the file; fields as ``field 'a.b[0]': ...``, counted problems in English."""
    msg = str(err)
    assert "\n" not in msg and msg.startswith(f"{path}: "), msg
    for field in re.findall(r"field '([^']*)'", msg):
        assert field and not re.search(r"\.\d|\.\.|^\.|\.$", field), msg  # brackets for items, no empty parts
    assert "Field required" not in msg and "Value error" not in msg and "(root)" not in msg, msg
    if "more problem" in msg:
        assert re.search(r"; and (1 more problem|([2-9]|\d\d+) more problems)$", msg), msg


def _quiet(capfd) -> None:
    """Nothing reached the process's stdout or stderr (native libraries write to fd 1 and 2)."""
    out, err = capfd.readouterr()
    assert err == "" and out == "", (out, err)


# ---------------------------------------------------------------------- byte-level corruption
_BYTE_OPS = ("flip", "truncate", "insert", "delete", "duplicate", "zero", "overwrite", "word", "garbage")


def _position(data, n: int, label: str = "pos") -> int:
    """A place in 0..n: one time in eight near an end (headers, trailers), else spread over the range.

    hypothesis favours small integers; multiplying by a large odd number scatters them.
    """
    v = data.draw(st.integers(0, 2**31 - 1), label=label)
    if v % 8 == 0:
        k = (v // 8) % 32
        return min(k, n) if v % 16 == 0 else max(n - k, 0)
    return (v * 2654435761) % (n + 1)


def _byte_corruption(data, raw: bytes) -> bytes:
    """1-4 byte-level damages of ``raw`` drawn from ``data``."""
    b = bytearray(raw)
    for _ in range(data.draw(st.integers(1, 4), label="n_byte_ops")):
        op = data.draw(st.sampled_from(_BYTE_OPS), label="byte_op")
        n = len(b)
        pos = _position(data, n)
        if op == "flip" and n:
            i = min(pos, n - 1)
            b[i] ^= data.draw(st.integers(1, 255), label="xor")
        elif op == "truncate":
            del b[pos:]
        elif op == "insert":
            b[pos:pos] = data.draw(st.binary(min_size=1, max_size=16), label="inserted")
        elif op == "delete":
            del b[pos:pos + data.draw(st.integers(1, 64), label="length")]
        elif op == "duplicate" and n:
            start = _position(data, n - 1, "start")
            piece = b[start:start + data.draw(st.integers(1, 256), label="length")]
            b[pos:pos] = piece
        elif op == "zero":
            k = data.draw(st.integers(1, 64), label="length")
            b[pos:pos + k] = bytes(len(b[pos:pos + k]))
        elif op == "overwrite":
            piece = data.draw(st.binary(min_size=1, max_size=16), label="piece")
            b[pos:pos + len(piece)] = piece
        elif op == "word" and n >= 4:  # a size or count field set to an extreme value
            i = min(pos, n - 4)
            v = data.draw(st.sampled_from([0, 1, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF, 0xFFFF, 0x10000]), label="word")
            b[i:i + 4] = struct.pack(data.draw(st.sampled_from([">I", "<I"]), label="endian"), v)
        elif op == "garbage" and data.draw(st.integers(0, 3), label="really") == 0:
            b = bytearray(data.draw(st.binary(max_size=256), label="garbage"))
    return bytes(b)


# ---------------------------------------------------------------------- JSON corruption
_RAW_TOKENS = ("NaN", "Infinity", "-Infinity", "1e999", "-1e999", "1e-999", "-0", "1" * 5000, "-" + "9" * 400,
               "[" * 100_000 + "]" * 100_000, '{"a":' * 3000 + "1" + "}" * 3000, "[" * 900 + "]" * 900, "0x10", "01")
_EXTREME_NUMBERS = (0, -1, 1, 2, 3, 2**31, 2**53 + 1, 2**63, -(2**63), 10**30, 10**400, -(10**400), 1e308, -1e308,
                    5e-324, 1e-300, -0.0, 0.5, 1e16, 200.0, 2000.0)
_LABELS = ("", " ", "x" * 10_000, "1.5", "NaN", "inf", "\n", "plane", "sphere", "fisheye", "radtan", "charuco",
           "chessboard", "pattern.png", "../pattern.png", "/etc/passwd", "a\0b", "endo3d-system", "x" * 300)
_SCALARS = st.one_of(st.none(), st.booleans(), st.integers(), st.sampled_from(_EXTREME_NUMBERS),
                     st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12), st.sampled_from(_LABELS))
_VALUES = st.one_of(_SCALARS, st.lists(_SCALARS, max_size=6), st.just([]), st.just({}),
                    st.dictionaries(st.text(max_size=6), _SCALARS, max_size=3),
                    st.lists(st.sampled_from([0.0, 1.0, -1.0, 30.0, 1e9, 1e-12]), min_size=3, max_size=3),
                    st.sampled_from([[0, 0, 0], [0, 0, 1], [1, 0, 0], [1e300, 1e300, 1e300], [0, 0], [1, 2, 3, 4]]))
_JSON_OPS = ("delete", "delete", "replace", "replace", "replace", "extra_key", "empty_list", "long_list", "short_list",
             "raw", "deep", "type_swap", "type_swap", "version", "root", "number", "number", "number",
             "vector", "vector")  # repeated: drawn more often
#: What a number of the file becomes: the extremes, and nearby values that cross a range's edge.
_NUMBERS = st.one_of(st.sampled_from(_EXTREME_NUMBERS), st.floats(allow_nan=False, allow_infinity=False),
                     st.integers(-(2**70), 2**70))


def _value(data):
    """A drawn replacement value, copied (hypothesis hands out the same list or dict again)."""
    return copy.deepcopy(data.draw(_VALUES, label="value"))


def _pick_path(data, doc) -> list:
    """A random place in ``doc`` below the root: a walk that goes on deeper three times in four."""
    path, node = [], doc
    while isinstance(node, (dict, list)) and node and (not path or data.draw(st.integers(0, 3), label="deeper") > 0):
        k = data.draw(st.sampled_from(list(node) if isinstance(node, dict) else list(range(len(node)))), label="key")
        path.append(k)
        node = node[k]
    return path


def _number_paths(doc) -> list[list]:
    """Where ``doc`` holds numbers (not booleans)."""
    out, stack = [], [([], doc)]
    while stack:
        path, node = stack.pop()
        if isinstance(node, (int, float)) and not isinstance(node, bool):
            out.append(path)
        elif isinstance(node, dict):
            stack.extend(([*path, k], v) for k, v in node.items())
        elif isinstance(node, list):
            stack.extend(([*path, i], v) for i, v in enumerate(node))
    return sorted(out, key=str)


def _vector_paths(doc) -> list[list]:
    """Where ``doc`` holds lists of 2-4 numbers inside an object (points, directions, ranges)."""
    out, stack = [], [([], doc)]
    while stack:
        path, node = stack.pop()
        if isinstance(node, dict):
            for k, v in node.items():
                if isinstance(v, list) and 2 <= len(v) <= 4 and all(
                        isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
                    out.append([*path, k])
                else:
                    stack.append(([*path, k], v))
        elif isinstance(node, list):
            stack.extend(([*path, i], v) for i, v in enumerate(node))
    return sorted(out, key=str)


def _get(doc, path):
    for k in path:
        doc = doc[k]
    return doc


def _set(doc, path, value):
    if not path:
        return value
    _get(doc, path[:-1])[path[-1]] = value
    return doc


def _json_corruption(data, seed: dict, keys: tuple[str, ...]) -> bytes:
    """The text of ``seed`` after 1-3 structure-aware changes (and sometimes byte damage on top)."""
    doc = copy.deepcopy(seed)
    raws: dict[str, str] = {}
    for _ in range(data.draw(st.integers(1, 3), label="n_json_ops")):
        op = data.draw(st.sampled_from(_JSON_OPS), label="json_op")
        path = _pick_path(data, doc)
        node = _get(doc, path) if isinstance(doc, (dict, list)) else doc
        if op == "delete" and path:
            parent = _get(doc, path[:-1])
            del parent[path[-1]]
        elif op == "replace":
            doc = _set(doc, path, _value(data))
        elif op == "extra_key" and isinstance(node, dict):
            key = data.draw(st.one_of(st.sampled_from(keys), st.text(max_size=8)), label="extra_key")
            node[key] = _value(data)
        elif op in ("empty_list", "long_list", "short_list") and isinstance(node, list):
            if op == "empty_list":
                node.clear()
            elif op == "short_list":
                del node[-1:]
            else:
                k = data.draw(st.sampled_from([2, 3, 10, 1000, 20_000]), label="times")
                item = node[0] if node and data.draw(st.booleans(), label="repeat") else data.draw(_SCALARS)
                node[:] = [copy.deepcopy(item) for _ in range(min(k, 1000))] if isinstance(item, (dict, list)) \
                    else [item] * k
        elif op in ("raw", "deep"):
            token = f"@@raw{len(raws)}@@"
            raws[token] = data.draw(st.sampled_from(_RAW_TOKENS), label="raw")
            doc = _set(doc, path, token)
        elif op == "type_swap":  # a number as a string, a string as a number, a list as an object
            if isinstance(node, bool) or node is None:
                new = str(node).lower()
            elif isinstance(node, (int, float)):
                new = json.dumps(node)
            elif isinstance(node, str):
                new = data.draw(st.sampled_from([0, 1.5, -1, True, None]))
            elif isinstance(node, list):
                new = {str(i): v for i, v in enumerate(node)}
            else:
                new = list(node.values())
            doc = _set(doc, path, new)
        elif op == "version" and isinstance(doc, dict):
            key = data.draw(st.sampled_from([k for k in ("version", "kind") if k in seed] or ["version"]))
            doc[key] = data.draw(st.one_of(st.integers(-3, 5), _SCALARS), label="version")
        elif op == "number" and isinstance(doc, (dict, list)):  # a number of the file: extreme, or scaled
            places = _number_paths(doc)
            if places:
                where = data.draw(st.sampled_from(places), label="number_at")
                old = _get(doc, where)
                new = data.draw(st.one_of(_NUMBERS, st.sampled_from([-old, old * 1e6, old * 1e-6, old + 1, old - 1,
                                                                      old * 1.0000001])), label="number")
                doc = _set(doc, where, new)
        elif op == "vector" and isinstance(doc, (dict, list)):  # degenerate geometry: zero, tiny, a sibling's copy
            places = _vector_paths(doc)
            if places:
                where = data.draw(st.sampled_from(places), label="vector_at")
                old, parent = _get(doc, where), _get(doc, where[:-1])
                siblings = [v for k, v in parent.items() if k != where[-1] and isinstance(v, list) and len(v) == len(old)]
                choices = [[0] * len(old), [x * 1e-12 for x in old], [-x for x in old], old[::-1], *siblings]
                doc = _set(doc, where, copy.deepcopy(data.draw(st.sampled_from(choices), label="vector")))
        elif op == "root":
            doc = copy.deepcopy(data.draw(st.one_of(_VALUES, st.just([seed])), label="root"))
    text = json.dumps(doc)
    for token, raw in raws.items():
        text = text.replace(json.dumps(token), raw)
    out = text.encode("utf-8", "surrogatepass")
    if data.draw(st.integers(0, 9), label="and_bytes") == 0:
        out = _byte_corruption(data, out)
    return out


def _json_keys(doc) -> tuple[str, ...]:
    """Every key of ``doc`` (an extra key that names another part's field is a likely mistake)."""
    keys, stack = set(), [doc]
    while stack:
        node = stack.pop()
        if isinstance(node, dict):
            keys.update(node)
            stack.extend(node.values())
        elif isinstance(node, list):
            stack.extend(node)
    return tuple(sorted(keys))


def _corrupt_json(data, seed: dict) -> bytes:
    if data.draw(st.integers(0, 4), label="level") == 0:  # a fifth: damage to the text's bytes
        return _byte_corruption(data, json.dumps(seed, indent=2).encode())
    return _json_corruption(data, seed, _json_keys(seed))


# ---------------------------------------------------------------------- PNG and JPEG corruption


def _png_corruption(data, raw: bytes) -> bytes:
    """Chunk-level damage with valid CRCs: what byte-level damage cannot reach past the checksums."""
    chunks = png_chunks(raw)
    op = data.draw(st.sampled_from(["dup", "drop", "swap", "body", "ihdr", "extra"]), label="png_op")
    i = data.draw(st.integers(0, len(chunks) - 1), label="chunk")
    if op == "dup":
        chunks.insert(i, chunks[i])
    elif op == "drop":
        del chunks[i]
    elif op == "swap":
        j = data.draw(st.integers(0, len(chunks) - 1), label="other")
        chunks[i], chunks[j] = chunks[j], chunks[i]
    elif op == "body":  # damage inside a chunk, checksum recomputed
        c = chunks[i]
        body = _byte_corruption(data, c[8:-4])
        chunks[i] = png_chunk(c[4:8], body)
    elif op == "ihdr":
        body = bytearray(chunks[0][8:-4])
        field = data.draw(st.sampled_from([(0, 4), (4, 4), (8, 1), (9, 1), (10, 1), (11, 1), (12, 1)]), label="field")
        value = data.draw(st.sampled_from([0, 1, 2, 3, 4, 6, 7, 8, 16, 255, 2**16, 2**31 - 1, 2**31, 2**32 - 1]))
        body[field[0]:field[0] + field[1]] = (value % 2 ** (8 * field[1])).to_bytes(field[1], "big")
        chunks[0] = png_chunk(b"IHDR", bytes(body))
    else:  # an extra chunk: known ancillary, unknown critical or ancillary, or a palette
        ctype = data.draw(st.sampled_from([b"tEXt", b"gAMA", b"PLTE", b"tRNS", b"XYZW", b"abCd", b"IDAT", b"IEND"]))
        chunks.insert(i, png_chunk(ctype, data.draw(st.binary(max_size=40), label="body")))
    return raw[:8] + b"".join(chunks)


def _jpeg_segments(raw: bytes) -> list[bytes]:
    """SOI, the marker segments up to the first scan, then the scan (with the rest) as one piece."""
    out, pos = [raw[:2]], 2
    while raw[pos + 1] != 0xDA:
        n = struct.unpack(">H", raw[pos + 2:pos + 4])[0]
        out.append(raw[pos:pos + 2 + n])
        pos += 2 + n
    out.append(raw[pos:])
    return out


def _jpeg_corruption(data, raw: bytes) -> bytes:
    """Segment-level damage: segments duplicated, dropped, swapped, and the frame header's fields."""
    segs = _jpeg_segments(raw)
    op = data.draw(st.sampled_from(["dup", "drop", "swap", "sof"]), label="jpeg_op")
    i = data.draw(st.integers(1, len(segs) - 1), label="segment")
    if op == "dup":
        segs.insert(i, segs[i])
    elif op == "drop":
        del segs[i]
    elif op == "swap":
        j = data.draw(st.integers(1, len(segs) - 1), label="other")
        segs[i], segs[j] = segs[j], segs[i]
    else:
        k = next(n for n, s in enumerate(segs) if s[1] in (0xC0, 0xC1, 0xC2))
        sof = bytearray(segs[k])
        at = data.draw(st.sampled_from([4, 5, 7, 9, 11, 12]), label="field")  # precision, height, width, count, ...
        sof[at] = data.draw(st.integers(0, 255), label="value")
        segs[k] = bytes(sof)
    return b"".join(segs)


def _corrupt_image(data, raw: bytes) -> bytes:
    level = data.draw(st.integers(0, 9), label="level")
    if level < 7:
        return _byte_corruption(data, raw)
    if raw[:4] == b"\x89PNG":
        return _png_corruption(data, raw)
    return _jpeg_corruption(data, raw)


def _check_image(img, expect_size=None) -> None:
    assert isinstance(img, np.ndarray) and img.dtype in (np.uint8, np.uint16)
    assert img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3), img.shape
    assert min(img.shape[:2]) >= 1
    if expect_size is not None:
        assert (img.shape[1], img.shape[0]) == tuple(expect_size)


# ---------------------------------------------------------------------- seeds
class Seeds(list):
    """Seed files, (suffix, bytes) pairs; shown by their count when hypothesis reports a failing case."""

    def __repr__(self) -> str:
        return f"<{len(self)} seed files>"


def _picture(channels: int, dtype) -> np.ndarray:
    """A smooth test picture (one IDAT chunk, a JPEG that compresses to a few segments)."""
    y, x = np.mgrid[0:H, 0:W]
    top = 65535 if dtype == np.uint16 else 255
    base = (0.5 + 0.5 * np.sin(x / 5.0) * np.cos(y / 7.0)) * top
    img = np.stack([base, base[::-1], base[:, ::-1]], -1)[..., :channels] if channels > 1 else base
    return np.ascontiguousarray(img.astype(dtype))


def _encoded(ext: str, img: np.ndarray, params=()) -> bytes:
    ok, buf = cv2.imencode(ext, img, list(params))
    assert ok
    return buf.tobytes()


@pytest.fixture(scope="module")
def image_seeds() -> list[tuple[str, bytes]]:
    """PNG grey/colour/alpha 8/16-bit, a palette PNG, baseline and progressive JPEG grey/colour."""
    seeds = [(".png", _encoded(".png", _picture(c, dt))) for c in (1, 3, 4) for dt in (np.uint8, np.uint16)]
    seeds.append((".png", _palette_png()))
    seeds += [(".jpg", _encoded(".jpg", _picture(c, np.uint8), (cv2.IMWRITE_JPEG_QUALITY, 90))) for c in (1, 3)]
    seeds.append((".jpg", _encoded(".jpg", _picture(3, np.uint8), (cv2.IMWRITE_JPEG_PROGRESSIVE, 1))))
    return Seeds(seeds)


def _palette_png() -> bytes:
    """An 8-bit palette PNG (OpenCV writes none), assembled chunk by chunk."""
    idx = (np.arange(H * W).reshape(H, W) % 16).astype(np.uint8)
    raw = b"".join(b"\x00" + row.tobytes() for row in idx)
    palette = bytes(np.repeat(np.arange(16, dtype=np.uint8) * 16, 3))
    return (b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", struct.pack(">IIBBBBB", W, H, 8, 3, 0, 0, 0))
            + png_chunk(b"PLTE", palette) + png_chunk(b"IDAT", zlib.compress(raw)) + png_chunk(b"IEND", b""))


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


def _small_system() -> SystemFile:
    cam = Camera("fisheye", 640, 360, 370.0, 370.0, 320.0, 180.0, (-0.04, 0.01, 0.0, 0.0))
    spline = SplineEntry(tx=[-1.0] * 4 + [1.0] * 4, ty=[-1.0] * 4 + [1.0] * 4, coeffs=[0.03] * 16, kx=3, ky=3,
                         bbox=(-0.9, 0.9, -0.9, 0.9), rms_mm=0.01)
    return SystemFile(
        version=SYSTEM_FILE_VERSION, generator="fuzz", created="2026-01-01T00:00:00+00:00", image_size=(640, 360),
        camera=CameraEntry.from_camera(cam, 0.05, {"fisheye": 0.06}, 12),
        laser=LaserEntry(wavelength_nm=650.0, channel_weights=(0.9, 0.08, 0.02), line_sigma_px=1.5),
        pattern=PatternEntry(name="line", n_stripes=2, fingerprint="0123456789abcdef"),
        stripes=[StripeEntry(id=0, alpha=0.0, surface=SurfaceEntry(model="plane", normal=(0.98, 0.0, 0.16),
                                                                   offset_mm=4.9, rms_mm=0.004),
                             spline=spline, default_method="spline", heldout_rms_mm={"plane": 0.01}),
                 StripeEntry(id=1, alpha=0.05, surface=SurfaceEntry(model="cone", apex_mm=(5.0, 0.0, 0.0),
                                                                    axis=(1.0, 0.0, 0.0), alpha=0.05, rms_mm=0.005))],
        projector=ProjectorEntry(rotvec_rad=(0.01, -0.16, 0.02), t_mm=(5.0, 0.2, 0.4), alpha_scale=1.0, rms_mm=0.01,
                                 n_points=100, n_stripes=2),
        depth_range_mm=(18.0, 52.0), quality={"views": 12, "note": "ok", "rms": 0.1}, warnings=["a warning"])


def _small_scene() -> dict:
    return {"version": 1, "name": "fuzz-scene", "description": "every primitive", "primitives": [
        {"type": "plane", "point": [0, 0, 30], "normal": [0, 0, 1]},
        {"type": "sphere", "centre": [0, 0, 28], "radius_mm": 3.0, "name": "polyp"},
        {"type": "ellipsoid", "centre": [2, 1, 27], "radii_mm": [2, 1.5, 1], "rotvec_rad": [0.1, 0.2, 0.3]},
        {"type": "lumen", "axis_point": [0, 0, 0], "axis_dir": [0, 0, 1], "radius_mm": 12.0},
        {"type": "bumpy", "host": {"type": "plane", "point": [0, 0, 40], "normal": [0, 0.1, 1]},
         "bumps": [{"centre": [1, 1, 40], "height_mm": 2.0, "sigma_mm": 1.5}]},
        {"type": "step", "point": [0, 0, 35], "normal": [0, 0, 1], "step_dir": [1, 0, 0], "height_mm": 1.0},
        {"type": "capsule", "p0": [-3, 0, 20], "p1": [3, 1, 22], "radius_mm": 1.0, "material": "metal"}],
        "polyps": [{"kind": "cap", "diameter_mm": 6.0, "height_mm": 2.0, "base_centre": [0, 0, 30]}],
        "wet": 0.2, "texture_seed": 3, "motion_blur_px": 1.0, "motion_angle_deg": 10.0}


def _small_pattern() -> Pattern:
    stripes = (Stripe(0, -0.2, -0.4, 0.4, 0.02), Stripe(1, 0.2, -0.4, 0.4, 0.02, "d", period=0.1, duty=0.5))
    a, b = (-0.6, 0.6), (-0.5, 0.5)
    return Pattern("fuzz", render_stripes(stripes, a, b, (H, W)), a, b, 650.0, stripes)


def _video(path: Path, fourcc: str, n: int = 6) -> bytes:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*fourcc), 25.0, (32, 24))
    assert w.isOpened(), fourcc
    for i in range(n):
        img = np.zeros((24, 32, 3), np.uint8)
        img[..., 0] = 20 * i
        img[4:12, 3 * i:3 * i + 8] = 255
        w.write(img)
    w.release()
    return path.read_bytes()


# ---------------------------------------------------------------------- the loaders
@FUZZ
@given(data=st.data())
def test_fuzz_read_image(data, image_seeds, work, capfd):
    ext, seed = data.draw(st.sampled_from(image_seeds), label="seed")
    path = work / f"image{ext}"
    path.write_bytes(_corrupt_image(data, seed))
    expect = data.draw(st.sampled_from([None, (W, H)]), label="expect_size")
    capfd.readouterr()
    with _time_limit():
        try:
            _check_image(read_image(path, expect_size=expect), expect)
        except InputError as err:
            _check_clean(err, path)
    _quiet(capfd)


@FUZZ
@given(data=st.data())
def test_fuzz_load_board(data, work, capfd):
    seed = json.loads(board_to_json(data.draw(st.sampled_from([
        Board(type="charuco", inner_corners=(5, 4), square_mm=2.0, dictionary="DICT_5X5_100", marker_mm=1.4),
        Board(type="chessboard", inner_corners=(9, 6), square_mm=1.5)]), label="seed")))
    path = work / "board.json"
    path.write_bytes(_corrupt_json(data, seed))
    capfd.readouterr()
    try:
        board = load_board(path)
    except InputError as err:
        _check_clean(err, path)
    else:
        assert isinstance(board, Board) and Board.model_validate_json(board_to_json(board)) == board
        assert np.all(np.isfinite(board.corner_points_mm()))
    _quiet(capfd)


@FUZZ
@given(data=st.data())
def test_fuzz_load_device(data, work, capfd):
    fov = {"camera": {"model": "radtan", "fov_deg": 110.0, "width": 640, "height": 480,
                      "dist": [-0.1, 0.01, 0.0, 0.0, 0.0]}, "name": "fov"}
    seed = data.draw(st.sampled_from([json.loads(device_to_json(default_device())), fov]), label="seed")
    path = work / "device.json"
    path.write_bytes(_corrupt_json(data, seed))
    capfd.readouterr()
    try:
        dev = load_device(path)
    except DeviceError as err:
        _check_clean(err, path)
    else:
        assert isinstance(dev, DeviceSpec) and DeviceSpec.model_validate_json(device_to_json(dev)) == dev
        cam = dev.camera_model()
        assert np.isfinite(cam.diagonal_fov_rad())
        assert np.all(np.isfinite(dev.projector_model().R_cam_from_proj))
    _quiet(capfd)


_RAYS = np.array([[0.0, 0.0, 1.0], [0.3, -0.2, 0.93], [-0.5, 0.5, 0.71], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])


@FUZZ
@given(data=st.data())
def test_fuzz_load_scene(data, work, capfd):
    path = work / "scene.json"
    path.write_bytes(_corrupt_json(data, _small_scene()))
    capfd.readouterr()
    try:
        scene = load_scene(path)
    except SceneError as err:
        _check_clean(err, path)
    else:
        assert isinstance(scene, Scene) and Scene.model_validate_json(scene.model_dump_json()) == scene
        hit = cast_rays(scene, np.zeros(3), _RAYS / np.linalg.norm(_RAYS, axis=1, keepdims=True))
        assert not np.any(np.isnan(hit.t)) and np.all(np.isfinite(hit.normal[np.isfinite(hit.t)]))
    _quiet(capfd)


@FUZZ
@given(data=st.data())
def test_fuzz_load_system(data, work, capfd):
    path = work / "system.json"
    path.write_bytes(_corrupt_json(data, json.loads(_small_system().model_dump_json())))
    capfd.readouterr()
    try:
        sf = load_system(path)
    except InputError as err:
        _check_clean(err, path)
    else:
        assert isinstance(sf, SystemFile)
        (work / "again").mkdir(exist_ok=True)
        again = save_system(sf, work / "again" / "system.json")
        assert load_system(again) == sf
        sf.camera.to_camera()
        for s in sf.stripes:
            s.surface.to_surface()
            if s.spline is not None:
                _check_spline(s.spline)
        if sf.projector is not None:
            assert np.all(np.isfinite(sf.projector.to_projector().R_cam_from_proj))
    _quiet(capfd)


def _check_spline(s: SplineEntry) -> None:
    """The spline evaluates where it was fitted, as the reconstruction does."""
    from endo3d.calib.laser import DepthSpline

    sp = DepthSpline(np.array(s.tx), np.array(s.ty), np.array(s.coeffs), s.kx, s.ky, tuple(s.bbox), s.rms_mm)
    x0, x1, y0, y1 = s.bbox
    sp.inverse_depth(np.array([[0.5 * (x0 + x1), 0.5 * (y0 + y1)]]))


@pytest.fixture(scope="module")
def pattern_seed(tmp_path_factory) -> Seeds:
    """pattern.json (parsed), pattern.png and the same intensities as a float32 .npy (bytes)."""
    d = export_pattern(_small_pattern(), tmp_path_factory.mktemp("pattern") / "P")
    np.save(d / "pattern.npy", _small_pattern().image)
    return Seeds([json.loads((d / "pattern.json").read_text()), (d / "pattern.png").read_bytes(),
                  (d / "pattern.npy").read_bytes()])


@FUZZ
@given(data=st.data())
def test_fuzz_load_pattern(data, pattern_seed, work, capfd):
    doc, png, npy = pattern_seed
    folder = work / "pattern"
    folder.mkdir(exist_ok=True)
    for p in folder.iterdir():
        p.unlink()
    what = data.draw(st.sampled_from(["json", "json", "image", "image", "npy", "missing", "other_image"]), label="what")
    if what == "npy":
        doc = {**doc, "image": "pattern.npy"}
    text = _corrupt_json(data, doc) if what == "json" else json.dumps(doc).encode()
    (folder / "pattern.json").write_bytes(text)
    if what == "image":
        (folder / "pattern.png").write_bytes(_corrupt_image(data, png))
    elif what == "npy":
        (folder / "pattern.npy").write_bytes(_byte_corruption(data, npy))
    elif what == "other_image":  # a colour image, an 8-bit one, or one of another size
        img = data.draw(st.sampled_from([_picture(3, np.uint8), _picture(1, np.uint8), np.zeros((1, 9), np.uint16),
                                         np.zeros((300, 2), np.uint16)]), label="image")
        write_png(folder / "pattern.png", img)
    capfd.readouterr()
    try:
        pat = load_pattern(folder)
    except InputError as err:
        msg = str(err)
        assert "\n" not in msg and str(folder) in msg, msg
    else:
        assert isinstance(pat, Pattern) and pat.image.dtype == np.float32 and pat.image.ndim == 2
        assert np.all(np.isfinite(pat.image)) and pat.image.min() >= 0
    _quiet(capfd)


@pytest.fixture(scope="module")
def video_seeds(tmp_path_factory) -> list[tuple[str, bytes]]:
    d = tmp_path_factory.mktemp("video")
    return Seeds([(".avi", _video(d / "seed.avi", "MJPG")), (".mp4", _video(d / "seed.mp4", "mp4v"))])


MAX_FRAMES = 40  # a corrupt container may state any length; the test reads no further


@FUZZ
@given(data=st.data())
def test_fuzz_video_file_source(data, video_seeds, work):
    ext, seed = data.draw(st.sampled_from(video_seeds), label="seed")
    path = work / f"clip{ext}"
    path.write_bytes(_byte_corruption(data, seed))
    fps = data.draw(st.sampled_from([None, 30.0]), label="fps")
    with _time_limit():
        try:
            src = VideoFileSource(path, SourceOptions(pace=False, fps=fps))
        except InputError as err:
            _check_clean(err, path)
            return
        shape = None
        for n, frame in enumerate(src, 1):
            assert frame.image.dtype == np.uint8 and frame.image.ndim == 3 and frame.image.shape[2] == 3
            assert shape is None or frame.image.shape == shape
            assert np.isfinite(frame.timestamp_s)
            shape = frame.image.shape
            if n == MAX_FRAMES:
                break
        else:
            assert src.end_reason is not None
            if src.broken:
                assert "\n" not in src.end_reason and str(path) in src.end_reason
        src.close()


@pytest.fixture(scope="module")
def frame_seeds(image_seeds) -> list[tuple[str, bytes]]:
    """Colour 8-bit frames as the folder source's files: PNG and JPEG of one size."""
    return Seeds([image_seeds[2], image_seeds[1], image_seeds[8]])


@FUZZ
@given(data=st.data())
def test_fuzz_folder_source(data, frame_seeds, work, capfd):
    folder = work / "frames"
    folder.mkdir(exist_ok=True)
    for p in folder.iterdir():
        p.unlink()
    bad = data.draw(st.integers(0, len(frame_seeds) - 1), label="corrupt_frame")
    for i, (ext, raw) in enumerate(frame_seeds):
        (folder / f"f_{i}{ext}").write_bytes(_corrupt_image(data, raw) if i == bad else raw)
    capfd.readouterr()
    src = FolderSource(folder, SourceOptions(pace=False))
    frames = list(src)
    assert all(f.image.dtype == np.uint8 and f.image.shape[2:] == (3,) for f in frames)
    assert src.end_reason is not None and "\n" not in src.end_reason
    if src.broken:  # at the corrupt frame (its name), or at a size change there (the frame's index)
        assert len(frames) <= bad and (f"f_{bad}" in src.end_reason or f"frame {bad} is" in src.end_reason)
    else:
        assert len(frames) == len(frame_seeds)
    _quiet(capfd)
