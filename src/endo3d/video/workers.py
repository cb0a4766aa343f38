"""Pattern-frame processing in worker processes: one core each, free of the main process's GIL.

Threads share one interpreter lock, and the per-frame work is partly Python (decoding, the polyp
rule, drawing), so two worker threads barely beat one. A :class:`RemoteProcessor` runs its own
processor in a child process instead: the frame goes through a shared-memory buffer (no pickling
of the image), the result comes back through a pipe. It has the processor's ``process(image)``,
so the pipeline's worker threads use it exactly as they use a local processor; each such thread
waits on its child with the GIL released.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from dataclasses import dataclass
from multiprocessing.shared_memory import SharedMemory

import numpy as np

_ONE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}

#: How long a child may take to build its processor (rays, lookup tables, compiled kernels from the cache).
START_TIMEOUT_S = 120.0


@dataclass(frozen=True)
class ProcessorSpec:
    """What a child process needs to build the same processor (see :func:`endo3d.video.process.make_processor`)."""

    system: object  # SystemFile
    pattern: object | None  # Pattern
    source: str
    overlay: bool

    def build(self):
        from endo3d.video.process import make_processor

        return make_processor(self.system, self.pattern, self.source, self.overlay)


def _serve(spec: ProcessorSpec, shm_name: str, shape: tuple[int, ...], conn) -> None:
    """The child's loop: build the processor, then process the frame in shared memory on each request."""
    import cv2

    cv2.setNumThreads(1)  # one core per child
    shm = SharedMemory(name=shm_name)
    try:
        frame = np.ndarray(shape, np.uint8, buffer=shm.buf)
        try:
            proc = spec.build()
        except BaseException as err:  # noqa: BLE001 - reported to the parent, which raises it
            conn.send(("error", f"{type(err).__name__}: {err}"))
            return
        # the first frame of the stream, processed once: the compiled kernels load from the cache now,
        # not on the first frames of the run (which would then be late, and dropped)
        try:
            proc.process(frame)
        except BaseException:  # noqa: BLE001 - a frame it cannot process is the run's business, not the start's
            pass
        conn.send(("ready", None))
        while True:
            msg = conn.recv()
            if msg is None:
                return
            try:
                t0 = time.perf_counter()
                res = proc.process(frame)
                if not msg:  # the points are not wanted: do not send them
                    res.points, res.point_fields = None, {}
                conn.send(("done", (res, time.perf_counter() - t0)))
            except BaseException as err:  # noqa: BLE001
                conn.send(("error", f"{type(err).__name__}: {err}"))
    finally:
        del frame
        shm.close()


class RemoteProcessor:
    """A processor running in its own process, for frames of one shape.

    Parameters
    ----------
    spec : ProcessorSpec
    shape : (H, W, 3)
        The stream's frame shape.
    warm_up : (H, W, 3) uint8, optional
        A frame the child processes once before it is ready (the stream's first frame).

    Call :meth:`wait_ready` before the first frame and :meth:`close` at the end.
    """

    def __init__(self, spec: ProcessorSpec, shape: tuple[int, ...], warm_up: np.ndarray | None = None):
        ctx = mp.get_context("spawn")  # never fork a process that runs threads
        self.shape = tuple(int(s) for s in shape)
        self._shm = SharedMemory(create=True, size=int(np.prod(self.shape)))
        self._frame = np.ndarray(self.shape, np.uint8, buffer=self._shm.buf)
        self._frame[...] = 0 if warm_up is None else warm_up
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(spec, self._shm.name, self.shape, child),
                                 name="endo3d-worker-process", daemon=True)
        # one thread per child in the native libraries too: the BLAS behind NumPy's fits would
        # otherwise start a thread per core in every child and they would fight over the cores
        saved = {k: os.environ.get(k) for k in _ONE_THREAD}
        os.environ.update(_ONE_THREAD)
        try:
            self._proc.start()
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        child.close()
        self._closed = False

    def _recv(self, timeout_s: float | None = None):
        t_end = None if timeout_s is None else time.monotonic() + timeout_s
        while not self._conn.poll(0.2):
            if not self._proc.is_alive():
                raise RuntimeError(f"the worker process stopped (exit code {self._proc.exitcode})")
            if t_end is not None and time.monotonic() > t_end:
                raise RuntimeError("the worker process did not start in time")
        kind, payload = self._conn.recv()
        if kind == "error":
            raise RuntimeError(f"in the worker process: {payload}")
        return payload

    def wait_ready(self) -> None:
        """Wait until the child has built its processor (raises RuntimeError if it failed)."""
        self._recv(START_TIMEOUT_S)

    def process(self, image: np.ndarray, want_points: bool = True):
        """The child's ``process(image)``: a :class:`~endo3d.video.process.PatternResult` (points only if wanted)."""
        if image.shape != self.shape:
            raise ValueError(f"image: expected shape {self.shape}, got {image.shape}")
        np.copyto(self._frame, image)
        self._conn.send(bool(want_points))
        res, _dt = self._recv()
        return res

    def close(self) -> None:
        """Stop the child and free the shared memory (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._proc.is_alive():
                self._conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self._proc.join(10.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
        self._conn.close()
        del self._frame
        self._shm.close()
        self._shm.unlink()
