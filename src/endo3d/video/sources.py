"""Frame sources of the live pipeline: video files, capture devices, folders of frames and the simulator.

Every source is an iterator of :class:`Frame` (index, timestamp in seconds, an (H, W, 3) uint8 RGB
image: the project's channel order, see ``docs/conventions.md``; OpenCV's BGR is converted on
reading). A source that cannot be opened raises :class:`~endo3d.io.errors.InputError` with one line
naming it. A source that ends or breaks mid-stream ends the iteration; ``end_reason`` says why and
``broken`` tells a failure from a normal end. Frames of files, folders and the simulator are
released in real time (frame ``i`` at ``t0 + (t_i - t_0)``) unless ``pace`` is off; a capture device
is live by nature.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import sys
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from endo3d import __version__
from endo3d.io.errors import InputError
from endo3d.io.images import as_rgb8

VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".m4v")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
SIM_CACHE = "sim-cache"  # the command name in the manifests of the simulator's clip cache


@dataclass(frozen=True)
class Frame:
    """One frame of a stream.

    Attributes
    ----------
    index : int
        Position in the stream as the source counts it; frames the source knows were lost are
        skipped (the simulator's dropped frames), so the index may jump.
    timestamp_s : float
        Stream time of the frame, seconds.
    image : (H, W, 3) uint8
        RGB. The pipeline draws the overlays on it in place: a source hands out a fresh array per frame,
        or a read-only one (its own buffer, which the pipeline copies before it draws).
    """

    index: int
    timestamp_s: float
    image: np.ndarray


@dataclass(frozen=True)
class SourceOptions:
    """How to open a source (shared by the API and ``endo3d run``).

    Attributes
    ----------
    fps : float, optional
        Declared frame rate: of a folder of frames (default 25), of the simulator (default 25), of a
        video file that does not state its own, requested from a capture device.
    pace : bool
        Release the frames of files, folders and the simulator in real time; off: as fast as they are read.
    size : (width, height), optional
        The calibration's image size: requested from a capture device; the simulator's default size.
    pattern : str, optional
        The simulator's default pattern (the calibration's pattern name).
    cache_dir : path, optional
        Where the simulator keeps its pre-rendered camera path (None: in memory only).
    """

    fps: float | None = None
    pace: bool = True
    size: tuple[int, int] | None = None
    pattern: str | None = None
    cache_dir: Path | None = None


class SourceBroken(Exception):
    """Raised inside a source's reader when the stream fails; ends the iteration as a break."""


@contextmanager
def _quiet_native_stderr() -> Iterator[None]:
    """Silence the native libraries' own messages (FFmpeg, V4L2) while a stream is opened: the
    failure is reported as one line by the caller instead."""
    try:
        saved = os.dup(2)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


class FrameSource(ABC):
    """A stream of frames; iterate it once.

    Subclasses implement :meth:`_read`, a generator of ``(index, timestamp_s, image)`` that returns
    at the normal end of the stream (after setting ``end_reason``) and raises :class:`SourceBroken`
    when it fails. This class checks that the frame size stays the same and paces the frames.

    Attributes
    ----------
    name : str
        What the user gave (a path, a device, ``sim:...``), for messages.
    fps : float or None
        Nominal frame rate.
    end_reason : str or None
        Why the iteration ended; None while it runs or when the consumer stopped it.
    broken : bool
        The stream failed (rather than ended).
    """

    live = False  # a capture device delivers in real time by itself: never paced

    def __init__(self, name: str, fps: float | None, pace: bool):
        self.name = name
        self.fps = fps
        self.pace = pace
        self.end_reason: str | None = None
        self.broken = False
        self.n_read = 0

    @abstractmethod
    def _read(self) -> Iterator[tuple[int, float, np.ndarray]]:
        """``(index, timestamp_s, image)`` of each frame in order (see the class description)."""

    def close(self) -> None:
        """Release the underlying stream (idempotent)."""

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def restart_clock(self) -> None:
        """Play the frames that follow in real time from now on (the consumer has finished starting:
        the frames must not come in a burst to catch up with the time it took)."""
        self._anchor = None

    def __iter__(self) -> Iterator[Frame]:
        shape = None
        self._anchor: tuple[float, float] | None = None  # (perf_counter, stream time) the pacing counts from
        try:
            for index, ts, image in self._read():
                img = as_rgb8(image)
                if shape is None:
                    shape = img.shape
                elif img.shape != shape:
                    raise SourceBroken(f"{self.name}: frame {index} is {img.shape[1]}x{img.shape[0]}, the stream "
                                       f"started at {shape[1]}x{shape[0]}")
                if self.pace and not self.live:
                    now = time.perf_counter()
                    if self._anchor is None:
                        self._anchor = (now, ts)
                    elif (wait := self._anchor[0] + (ts - self._anchor[1]) - now) > 0:
                        time.sleep(wait)
                self.n_read += 1
                yield Frame(int(index), float(ts), img)
        except SourceBroken as err:
            self.end_reason, self.broken = str(err), True
        else:
            if self.end_reason is None:
                self.end_reason = "end of stream"
        finally:
            self.close()


# ---------------------------------------------------------------------- video files and devices
class VideoFileSource(FrameSource):
    """A video file (mp4, avi, mkv, ... whatever OpenCV's FFmpeg reads)."""

    def __init__(self, path: str | Path, options: SourceOptions = SourceOptions()):
        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path}: no such file")
        with _quiet_native_stderr():
            cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise InputError(f"{path}: not a readable video (corrupt, truncated or an unsupported format)")
        fps = cap.get(cv2.CAP_PROP_FPS)
        if not (np.isfinite(fps) and 0 < fps < 1000):
            if options.fps is None:
                cap.release()
                raise InputError(f"{path}: the file does not state its frame rate; give --fps")
            fps = options.fps
        super().__init__(str(path), float(fps), options.pace)
        self._cap = cap
        self.n_frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))  # from the container; <= 0 when unknown

    def _read(self) -> Iterator[tuple[int, float, np.ndarray]]:
        i, last_ms, ts = 0, -1.0, 0.0
        while True:
            ok, bgr = self._cap.read()
            if not ok or bgr is None:
                # the container states its length: stopping well short of it is a break, not the end
                if self.n_frames > 0 and i < self.n_frames - 1:
                    raise SourceBroken(f"{self.name}: reading failed at frame {i} of {self.n_frames} "
                                       "(the file is truncated or corrupt)")
                self.end_reason = f"end of file ({i} frames)"
                return
            ms = self._cap.get(cv2.CAP_PROP_POS_MSEC)
            # the container's timestamps where they advance; the nominal rate where they do not
            ts = ms / 1e3 if np.isfinite(ms) and (i == 0 or ms > last_ms) else ts + 1.0 / self.fps
            last_ms = max(last_ms, ms) if np.isfinite(ms) else last_ms
            yield i, ts, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            i += 1

    def close(self) -> None:
        self._cap.release()


class DeviceSource(FrameSource):
    """A capture device by index (``0``) or path (``/dev/video0``); V4L2 on Linux."""

    live = True

    def __init__(self, spec: str, options: SourceOptions = SourceOptions()):
        if spec.isdigit():
            target: int | str = int(spec)
            label = f"capture device {spec}"
        else:
            if not Path(spec).exists():
                raise InputError(f"{spec}: no such capture device")
            target, label = spec, spec
        api = cv2.CAP_V4L2 if sys.platform.startswith("linux") and hasattr(cv2, "CAP_V4L2") else cv2.CAP_ANY
        backend = "V4L2" if api != cv2.CAP_ANY else "OpenCV"
        with _quiet_native_stderr():
            cap = cv2.VideoCapture(target, api)
            if cap.isOpened() and options.size is not None:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, options.size[0])
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, options.size[1])
            if cap.isOpened() and options.fps is not None:
                cap.set(cv2.CAP_PROP_FPS, options.fps)
        if not cap.isOpened():
            raise InputError(f"{label}: cannot open the capture device ({backend}): not connected, busy or not a camera")
        fps = cap.get(cv2.CAP_PROP_FPS)
        fps = float(fps) if np.isfinite(fps) and 0 < fps < 1000 else options.fps
        super().__init__(label, fps, pace=False)
        self._cap = cap

    def _read(self) -> Iterator[tuple[int, float, np.ndarray]]:
        t0 = time.monotonic()
        i = 0
        while True:
            ok, bgr = self._cap.read()
            if not ok or bgr is None:
                raise SourceBroken(f"{self.name}: the device stopped delivering frames")
            yield i, time.monotonic() - t0, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            i += 1

    def close(self) -> None:
        self._cap.release()


# ---------------------------------------------------------------------- folders
def _natural_key(p: Path) -> list:
    """Sort key putting ``frame_2`` before ``frame_10``."""
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", p.name)]


class FolderSource(FrameSource):
    """A folder of frames (PNG or JPEG, 8- or 16-bit, grey or colour) in natural name order, at a declared rate."""

    def __init__(self, path: str | Path, options: SourceOptions = SourceOptions()):
        path = Path(path)
        files = sorted((p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
                       key=_natural_key)
        if not files:
            raise InputError(f"{path}: no PNG or JPEG frames in this folder")
        super().__init__(str(path), float(options.fps or 25.0), options.pace)
        self.files = files

    def _read(self) -> Iterator[tuple[int, float, np.ndarray]]:
        from endo3d.io.images import read_image

        for i, p in enumerate(self.files):
            try:
                img = read_image(p)
            except InputError as err:
                raise SourceBroken(str(err)) from None
            yield i, i / self.fps, img
        self.end_reason = f"end of the folder ({len(self.files)} frames)"


# ---------------------------------------------------------------------- the simulator
@dataclass(frozen=True)
class SimSpec:
    """Settings of the simulator as a source: ``sim:fps=30,pattern=ruler,width=960,...``.

    Attributes
    ----------
    fps : frame rate (25, 30, 50 or 60 in an endoscopy room)
    pattern : ``ruler`` (the line), ``direct``, ``debruijn``, ... or a pattern folder; default the calibration's
    width : sensor width in px (height from the device's aspect ratio); default the calibration's
    device : device.json of the device to simulate (default: the built-in HD endoscope)
    scene : a scene of the standard preset to travel through (default: a colon with a 13 mm polyp)
    poses : distinct tip poses on the camera path (pre-rendered, then played in a loop)
    seed : random seed of the rendering (speckle, noise)
    phase : ``odd`` (white first) or ``even``: the slots of the pattern frames
    drop : share of frames lost at random (the index and the timestamp jump over them)
    flip_every : every this many frames the device repeats a frame kind (the alternation's phase flips); 0: never
    """

    fps: float = 25.0
    pattern: str | None = None
    width: int | None = None
    device: str | None = None
    scene: str = "polyp_lumen_13mm"
    poses: int = 8
    seed: int = 0
    phase: str = "odd"
    drop: float = 0.0
    flip_every: int = 0


_SIM_TYPES = {"fps": float, "pattern": str, "width": int, "device": str, "scene": str, "poses": int, "seed": int,
              "phase": str, "drop": float, "flip_every": int}
_SIM_LIMITS = {"fps": (1.0, 240.0), "width": (64, 8192), "poses": (1, 64), "seed": (0, 2**31 - 1),
               "drop": (0.0, 0.5), "flip_every": (0, 10**9)}


def parse_sim_spec(spec: str, options: SourceOptions = SourceOptions()) -> SimSpec:
    """Parse ``sim`` or ``sim:key=value,...``; InputError naming the setting on a bad one."""
    fields = _SIM_TYPES
    values: dict = {"fps": options.fps or 25.0, "pattern": options.pattern,
                    "width": options.size[0] if options.size else None}
    body = spec[len("sim"):].removeprefix(":")
    for item in filter(None, (s.strip() for s in body.split(","))):
        key, eq, raw = item.partition("=")
        key = key.strip()
        if key not in fields or not eq:
            raise InputError(f"{spec}: unknown simulator setting {item!r}; settings are "
                             f"{', '.join(f'{k}=...' for k in fields)}")
        kind = _SIM_TYPES[key]
        try:
            val = kind(raw.strip())
        except ValueError:
            raise InputError(f"{spec}: {key}: expected a {kind.__name__}, got {raw!r}") from None
        if key in _SIM_LIMITS:
            lo, hi = _SIM_LIMITS[key]
            if not lo <= val <= hi:
                raise InputError(f"{spec}: {key}: must be within {lo:g}-{hi:g}, got {raw}")
        values[key] = val
    if values.get("phase", "odd") not in ("even", "odd"):
        raise InputError(f"{spec}: phase: must be even or odd, got {values['phase']!r}")
    if values.get("pattern") == "ruler":
        values["pattern"] = "line"
    return SimSpec(**{k: v for k, v in values.items() if v is not None})


def _clip_key(device, pattern, scene, poses, seed: int, options) -> str:
    """Hash of everything a pre-rendered clip depends on."""
    from endo3d.io.system import pattern_fingerprint

    h = hashlib.sha256()
    h.update(json.dumps({"format": 1, "endo3d": __version__, "device": device.model_dump(mode="json"),
                         "pattern": pattern_fingerprint(pattern), "scene": scene.model_dump(mode="json"),
                         "poses": [[p.R_scene_from_cam.round(12).tolist(), p.centre_mm.round(12).tolist()]
                                   for p in poses],
                         "seed": seed, "render": asdict(options)}, sort_keys=True).encode())
    return h.hexdigest()[:16]


def render_clip(spec: SimSpec, options: SourceOptions = SourceOptions(),
                progress: Callable[[int, int], None] | None = None) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The white-light and pattern frames of every pose on the simulator's camera path.

    Rendered once (about a second a pose at 1920x1080) and kept in ``options.cache_dir`` when given,
    keyed by the device, pattern, scene, path, seed and renderer version. The cache folder must be
    new, empty or such a cache (:func:`endo3d.io.outputs.claim_folder`); it is checked before the
    rendering.

    Returns
    -------
    white, pattern : lists of (H, W, 3) uint8 RGB, one per pose
    """
    from endo3d.io.images import read_image, write_png
    from endo3d.io.outputs import check_output_folder, claim_folder, staged_output
    from endo3d.io.pattern_files import resolve_pattern
    from endo3d.sim.device import default_device, load_device
    from endo3d.sim.motion import scene_from_pose, tip_path
    from endo3d.sim.presets import preset_jobs
    from endo3d.sim.render import render_pair

    dev = load_device(spec.device) if spec.device else default_device()
    if spec.width is not None and spec.width != dev.camera.width:
        dev = dev.scaled(spec.width, round(spec.width * dev.camera.height / dev.camera.width))
    pattern = resolve_pattern(spec.pattern or "line")
    projector = dev.projector_model(pattern)
    jobs = {j.scene.name: j for j in preset_jobs("standard", projector)}
    if spec.scene not in jobs:
        raise InputError(f"sim: scene: unknown scene {spec.scene!r}; the standard preset has {', '.join(sorted(jobs))}")
    job = jobs[spec.scene]
    poses = tip_path(spec.poses)
    target = None
    if options.cache_dir is not None:
        cache = claim_folder(options.cache_dir, SIM_CACHE, option="--sim-cache")
        folder = cache / f"sim-{_clip_key(dev, pattern, job.scene, poses, spec.seed, job.options)}"
        if (folder / "clip.json").is_file():
            n = len(poses)
            return ([read_image(folder / f"{k:02d}_white.png") for k in range(n)],
                    [read_image(folder / f"{k:02d}_pattern.png") for k in range(n)])
        target = check_output_folder(folder, SIM_CACHE, option="--sim-cache")
    cam = dev.camera_model()
    rng = np.random.default_rng(spec.seed)
    white, pat = [], []
    for k, pose in enumerate(poses):
        if progress:
            progress(k, len(poses))
        fr = render_pair(dev, projector, scene_from_pose(job.scene, pose), rng, job.options, camera=cam)
        white.append(fr.white)
        pat.append(fr.pattern)
    if progress:
        progress(len(poses), len(poses))
    if target is not None:
        with staged_output(target) as tmp:
            for k in range(len(poses)):
                write_png(tmp / f"{k:02d}_white.png", white[k])
                write_png(tmp / f"{k:02d}_pattern.png", pat[k])
            (tmp / "clip.json").write_text(json.dumps({"version": 1, "generator": f"endo3d {__version__}",
                                                       "device": dev.name, "pattern": pattern.name,
                                                       "scene": job.scene.name, "poses": len(poses),
                                                       "seed": spec.seed}, indent=2) + "\n")
    return white, pat


class SimSource(FrameSource):
    """The virtual endoscope as a live source: the tip moving through a colon with a polyp,
    white-light and pattern frames alternating.

    The camera path (``spec.poses`` distinct poses, see :func:`endo3d.sim.motion.tip_path`) is
    rendered once and played in a loop, a white/pattern pair per pose. The stream never ends by
    itself (stop it with ``max_frames`` or Ctrl-C), like a device.
    """

    def __init__(self, spec: SimSpec, options: SourceOptions = SourceOptions(),
                 progress: Callable[[int, int], None] | None = None, name: str = "sim"):
        super().__init__(name, float(spec.fps), options.pace)
        self.spec = spec
        self.white, self.pattern = render_clip(spec, options, progress)

    @property
    def size(self) -> tuple[int, int]:
        h, w = self.white[0].shape[:2]
        return (w, h)

    def kind_at(self, slot: int) -> str:
        """``"pattern"`` or ``"white"``: what the device shows in a slot (for tests and benches)."""
        flips = slot // self.spec.flip_every if self.spec.flip_every else 0
        pattern_parity = 0 if self.spec.phase == "even" else 1
        return "pattern" if (slot + flips) % 2 == pattern_parity else "white"

    def _read(self) -> Iterator[tuple[int, float, np.ndarray]]:
        rng = np.random.default_rng(self.spec.seed + 1)
        n = len(self.white)
        slot = 0
        while True:
            if not (self.spec.drop and rng.random() < self.spec.drop):
                frames = self.pattern if self.kind_at(slot) == "pattern" else self.white
                # a fresh buffer per frame, as a device delivers (its cost is the capture's, outside
                # the passthrough latency)
                yield slot, slot / self.fps, frames[(slot // 2) % n].copy()
            slot += 1


def open_source(spec: str, options: SourceOptions = SourceOptions(),
                progress: Callable[[int, int], None] | None = None) -> FrameSource:
    """Open a source from what the user typed.

    Parameters
    ----------
    spec : str
        ``sim`` or ``sim:key=value,...`` (see :class:`SimSpec`); a device index (``0``) or path
        (``/dev/video0``); a folder of frames; a video file.
    options : SourceOptions
    progress : callable(done, total), optional
        The simulator's rendering progress (poses).

    Raises
    ------
    InputError
        One line naming the source: missing, unreadable, not a camera, a bad simulator setting.
    """
    if spec == "sim" or spec.startswith("sim:"):
        return SimSource(parse_sim_spec(spec, options), options, progress, name=spec)
    if spec.isdigit() or spec.startswith("/dev/video"):
        return DeviceSource(spec, options)
    p = Path(spec)
    if p.is_dir():
        return FolderSource(p, options)
    if p.is_file() or p.suffix.lower() in VIDEO_SUFFIXES:
        return VideoFileSource(p, options)
    raise InputError(f"{spec}: no such file, folder or capture device")
