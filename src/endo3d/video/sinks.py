"""Where the live pipeline's outputs go: the annotated video, a window, the JSON-lines results.

Every frame sink runs in its own thread behind a bounded queue, so a slow encoder or display never
delays the passthrough: live, the oldest waiting frame is dropped (and counted); in lossless mode
(offline runs, benchmarks) the producer waits instead.
"""

from __future__ import annotations

import json
import os
import sys
import threading
from abc import ABC, abstractmethod
from collections import deque
from pathlib import Path

import cv2
import numpy as np

from endo3d.io.errors import InputError
from endo3d.io.json_values import json_ready

#: The container's codec: MPEG-4 part 2 in mp4/mkv, Motion-JPEG in avi (both in every OpenCV build with FFmpeg).
FOURCC = {".mp4": "mp4v", ".m4v": "mp4v", ".mkv": "mp4v", ".avi": "MJPG"}


class BoundedQueue:
    """A FIFO between threads holding at most ``maxsize`` items.

    When full, :meth:`put` drops the oldest item and returns it (``drop_oldest``), or waits for room.
    After :meth:`close`, :meth:`get` drains what is left, then returns None.
    """

    def __init__(self, maxsize: int, drop_oldest: bool = True):
        if maxsize < 1:
            raise ValueError(f"maxsize: must be >= 1, got {maxsize}")
        self.maxsize = maxsize
        self.drop_oldest = drop_oldest
        self._items: deque = deque()
        self._cond = threading.Condition()
        self._closed = False

    def put(self, item) -> object | None:
        """Add an item; the dropped oldest one if the queue was full (live), else None.

        A closed queue takes nothing: the item itself comes back as dropped.
        """
        with self._cond:
            if self._closed:
                return item
            dropped = None
            if len(self._items) >= self.maxsize:
                if self.drop_oldest:
                    dropped = self._items.popleft()
                else:
                    while len(self._items) >= self.maxsize and not self._closed:
                        self._cond.wait()
            self._items.append(item)
            self._cond.notify_all()
            return dropped

    def get(self):
        """The oldest item, waiting for one; None once closed and empty."""
        with self._cond:
            while not self._items and not self._closed:
                self._cond.wait()
            if not self._items:
                return None
            item = self._items.popleft()
            self._cond.notify_all()
            return item

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def __len__(self) -> int:
        return len(self._items)


class _ThreadSink(ABC):
    """A frame sink consuming a bounded queue in its own thread (subclasses implement ``_consume``)."""

    def __init__(self, name: str, queue_size: int, lossless: bool):
        self.queue = BoundedQueue(queue_size, drop_oldest=not lossless)
        self.n_written = 0
        self.n_dropped = 0
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def put(self, image: np.ndarray) -> None:
        """Hand over an annotated frame (H, W, 3) uint8 RGB; the sink does not modify it."""
        if self.error is not None:
            return
        if self.queue.put(image) is not None:
            self.n_dropped += 1

    def _run(self) -> None:
        try:
            self._open()
            while (img := self.queue.get()) is not None:
                self._consume(img)
                self.n_written += 1
        except BaseException as err:  # reported by the pipeline, which stops cleanly
            self.error = err
            self.queue.close()
            while self.queue.get() is not None:  # free a producer waiting for room
                pass
        finally:
            self._release()

    def _open(self) -> None:
        pass

    @abstractmethod
    def _consume(self, image: np.ndarray) -> None:
        """Write or show one frame (in the sink's thread)."""

    def _release(self) -> None:
        pass

    def close(self) -> None:
        """Write what is queued, then stop the thread and release the output."""
        self.queue.close()
        if self._thread.is_alive():
            self._thread.join()


class VideoFileSink(_ThreadSink):
    """The annotated white-light stream as a video file (``.mp4``/``.mkv``: MPEG-4, ``.avi``: Motion-JPEG).

    Parameters
    ----------
    path : path of the file (replaced)
    size : (width, height)
    fps : frame rate written in the file (the white-light rate)
    queue_size : frames waiting for the encoder
    lossless : wait for the encoder instead of dropping frames

    Raises
    ------
    InputError
        When this OpenCV build cannot write the format.
    """

    def __init__(self, path: str | Path, size: tuple[int, int], fps: float, queue_size: int = 8,
                 lossless: bool = False):
        super().__init__("endo3d-video-writer", queue_size, lossless)
        self.path = Path(path)
        suffix = self.path.suffix.lower()
        if suffix not in FOURCC:
            raise InputError(f"{self.path}: video format {suffix or '(none)'} is not supported; "
                             f"use {', '.join(sorted(FOURCC))}")
        self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter.fourcc(*FOURCC[suffix]), float(fps),
                                       tuple(int(x) for x in size))
        if not self._writer.isOpened():
            raise InputError(f"{self.path}: OpenCV cannot write {FOURCC[suffix]} video here")
        self.start()

    def _consume(self, image: np.ndarray) -> None:
        self._writer.write(cv2.cvtColor(image, cv2.COLOR_RGB2BGR))

    def _release(self) -> None:
        self._writer.release()


def window_support() -> str | None:
    """None when frames can be shown in a window; else why not (one line)."""
    info = cv2.getBuildInformation()
    gui = next((ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.strip().startswith("GUI:")), "")
    if not gui or gui.upper() == "NONE":
        return "this OpenCV has no GUI support (opencv-python-headless); install opencv-python to get a window"
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display (DISPLAY is not set)"
    return None


class WindowSink(_ThreadSink):
    """The annotated stream in a window (OpenCV HighGUI); ``q`` or Esc asks the pipeline to stop.

    Only the newest frame matters on a screen: the queue holds one.
    """

    def __init__(self, title: str = "endo3d"):
        why = window_support()
        if why is not None:
            raise InputError(f"window: {why}")
        super().__init__("endo3d-window", 1, lossless=False)
        self.title = title
        self.stop_requested = False
        self.start()

    def _open(self) -> None:
        cv2.namedWindow(self.title, cv2.WINDOW_NORMAL)  # created by the thread that draws into it

    def _consume(self, image: np.ndarray) -> None:
        cv2.imshow(self.title, cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        if cv2.waitKey(1) & 0xFF in (27, ord("q")):
            self.stop_requested = True

    def _release(self) -> None:
        try:
            cv2.destroyWindow(self.title)
        except cv2.error:
            pass


class ResultLog:
    """``results.jsonl``: one JSON object per line, each written through at once (safe from several threads).

    A run that stops for any reason leaves every line written so far complete.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._file = open(self.path, "w", encoding="utf-8", buffering=1)
        self._lock = threading.Lock()
        self.n_lines = 0

    def write(self, record: dict) -> None:
        line = json.dumps(json_ready(record), allow_nan=False, separators=(",", ":"))
        with self._lock:
            self._file.write(line + "\n")
            self.n_lines += 1

    def close(self) -> None:
        with self._lock:
            if not self._file.closed:
                self._file.close()
