"""The live pipeline: pattern frames to processing, white-light frames to the screen with the overlays.

Three kinds of threads, joined by bounded queues:

* the *passthrough* (the caller's thread) reads the source, classifies each frame
  (:mod:`endo3d.video.alternation`), composites the latest overlay on each white-light frame
  (:class:`~endo3d.video.overlay.SparseOverlay`, a fraction of a millisecond) and hands it to the
  frame sinks; a pattern frame goes to the processing queue, never to the screen;
* the *workers* (one, or one per core) take pattern frames from a queue of one or two: live, when a
  frame arrives while the queue is full, the oldest waiting one is dropped and counted, so a slow
  frame never delays the passthrough; they write one JSON line per frame and, on request, point
  clouds, and pre-render the overlay for the white-light frames that follow;
* each *frame sink* (the annotated video, a window) encodes or shows in its own thread.

In lossless mode (offline runs, benchmarks: ``endo3d run --no-pace``) the queues wait instead of
dropping, so every pattern frame is processed and the rate reached is the sustained one.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from endo3d import __version__
from endo3d.io.errors import InputError
from endo3d.io.outputs import OutputFolder, StreamedOutput, check_output_folder
from endo3d.video.alternation import AlternationOptions, AlternationTracker
from endo3d.video.sinks import BoundedQueue, ResultLog, VideoFileSink, WindowSink
from endo3d.video.sources import Frame, FrameSource

RESULTS_FILE_VERSION = 1
RESULTS_NAME = "results.jsonl"
CLOUDS_DIR = "clouds"


@dataclass(frozen=True)
class RunOptions:
    """Options of ``endo3d run`` (shared by the API and the command line).

    Attributes
    ----------
    out : path, optional
        Folder for ``results.jsonl``, the annotated video and ``clouds/``; None: no files (results
        go to the ``on_record`` callback only).
    video : bool
        Write the annotated white-light stream to ``out / video_name``.
    video_name : str
        ``.mp4`` / ``.mkv`` (MPEG-4) or ``.avi`` (Motion-JPEG).
    window : bool
        Show the annotated stream in a window (skipped, with the reason, where there is no GUI).
    clouds_every : int
        Write the points of every N-th processed pattern frame as PLY (0: none).
    max_frames : int
        Stop after this many frames read (0: at the end of the source).
    lossless : bool
        Wait for the worker and the encoder instead of dropping frames (offline, benchmarks).
    workers : int
        Workers processing pattern frames; with several, results may come in a slightly different
        order (each has its index).
    processes : bool
        Each worker runs its processor in a process of its own (:mod:`endo3d.video.workers`): the
        way to use several cores, as threads share the interpreter lock. Needs a processor made by
        :func:`endo3d.video.process.make_processor`.
    pattern_queue : int
        Pattern frames waiting for the workers (1 or 2 keeps the results current).
    output_queue : int
        Annotated frames waiting for the video encoder.
    overlay_max_age_s : float
        An overlay older than this (stream time) is no longer drawn: the scene has moved on.
    overwrite : bool
        Replace the files of an earlier run in ``out`` (only those; see
        :func:`endo3d.io.outputs.check_output_folder`).
    alternation : AlternationOptions
    """

    out: Path | None = None
    video: bool = True
    video_name: str = "annotated.mp4"
    window: bool = False
    clouds_every: int = 0
    max_frames: int = 0
    lossless: bool = False
    workers: int = 1
    processes: bool = False
    pattern_queue: int = 2
    output_queue: int = 8
    overlay_max_age_s: float = 0.5
    overwrite: bool = False
    alternation: AlternationOptions = field(default_factory=AlternationOptions)

    def __post_init__(self) -> None:
        if self.clouds_every < 0 or self.max_frames < 0:
            raise ValueError("clouds_every and max_frames must be >= 0")
        if not (1 <= self.pattern_queue <= 16 and 1 <= self.output_queue <= 256 and 1 <= self.workers <= 8):
            raise ValueError("pattern_queue must be within 1-16, output_queue within 1-256 and workers within 1-8")
        if not self.overlay_max_age_s > 0:
            raise ValueError(f"overlay_max_age_s: must be > 0, got {self.overlay_max_age_s}")


class Samples:
    """The last ``n`` values of a timing (a ring: memory stays flat over any run length)."""

    def __init__(self, n: int = 8192):
        self._v = np.zeros(n)
        self.count = 0

    def add(self, x: float) -> None:
        self._v[self.count % self._v.size] = x
        self.count += 1

    def percentile(self, q: float) -> float | None:
        """The q-th percentile of the kept values, None before the first."""
        if self.count == 0:
            return None
        return float(np.percentile(self._v[:min(self.count, self._v.size)], q))

    def summary_ms(self) -> dict:
        """Median, 95th percentile and maximum in milliseconds (of the kept values), and the count."""
        if self.count == 0:
            return {"median": None, "p95": None, "max": None, "n": 0}
        v = self._v[:min(self.count, self._v.size)] * 1e3
        return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "max": float(v.max()),
                "n": self.count}


@dataclass
class RunStats:
    """Counters and timings of a run (updated live; read them from any thread)."""

    frames_in: int = 0
    white_out: int = 0
    pattern_in: int = 0
    pattern_processed: int = 0
    pattern_dropped: int = 0
    held_back: int = 0
    phase_flips: int = 0
    video_written: int = 0
    video_dropped: int = 0
    clouds_written: int = 0
    elapsed_s: float = 0.0
    # seconds until the source loop ended; the rest of elapsed_s is the drain of the pattern queue
    # and the shutdown of the workers
    streaming_s: float = 0.0
    passthrough: Samples = field(default_factory=Samples)  # arrival to hand-over of a white frame, s
    processing: Samples = field(default_factory=Samples)  # one pattern frame in the worker, s

    def summary(self) -> dict:
        """JSON-ready counters, rates and timings (ms)."""
        return {"frames_in": self.frames_in, "white_out": self.white_out, "pattern_in": self.pattern_in,
                "pattern_processed": self.pattern_processed, "pattern_dropped": self.pattern_dropped,
                "held_back": self.held_back, "phase_flips": self.phase_flips, "video_written": self.video_written,
                "video_dropped": self.video_dropped, "clouds_written": self.clouds_written,
                "elapsed_s": self.elapsed_s, "streaming_s": self.streaming_s,
                "input_fps": self.frames_in / self.elapsed_s if self.elapsed_s > 0 else None,
                "passthrough_ms": self.passthrough.summary_ms(), "processing_ms": self.processing.summary_ms()}


@dataclass
class RunResult:
    """How a run ended.

    Attributes
    ----------
    reason : str
        Why it stopped (the source's end or failure, ``--max-frames``, Ctrl-C, a failed output).
    broken : bool
        The source (or an output) failed mid-stream; the outputs so far are complete.
    interrupted : bool
        Stopped by Ctrl-C.
    stats : RunStats
    outputs : dict of str to Path
        ``results``, ``video``, ``clouds`` as written.
    """

    reason: str
    broken: bool
    interrupted: bool
    stats: RunStats
    outputs: dict[str, Path]

    @property
    def ok(self) -> bool:
        """The stream ended normally or was stopped on purpose (``max_frames``)."""
        return not (self.broken or self.interrupted)


class LivePipeline:
    """Runs a processor over an alternating stream (see the module's description).

    Parameters
    ----------
    processor : RulerProcessor or ReconstructProcessor (:mod:`endo3d.video.process`)
        Anything with ``kind``, ``system``, ``check_frame(image, name)`` and ``process(image)``.
    options : RunOptions
    sinks : sequence of frame sinks, optional
        More consumers of the annotated white-light frames (``put(image)``, ``close()``), e.g. the
        web viewer; they must not modify the frames and must not block.
    on_record : callable(dict), optional
        Called from the worker with each record also written to ``results.jsonl``.
    system_source : str
        The calibration's file name, for the records.
    """

    def __init__(self, processor, options: RunOptions = RunOptions(), sinks: Sequence = (),
                 on_record: Callable[[dict], None] | None = None, system_source: str = "system.json"):
        self.processor = processor
        self.options = options
        self.extra_sinks = list(sinks)
        self.on_record = on_record
        self.system_source = system_source
        self.stats = RunStats()
        self._overlay = None  # (SparseOverlay, timestamp_s) of the newest processed pattern frame
        self._lock = threading.Lock()  # the workers' updates of the stats and the overlay
        self._started = 0  # pattern frames taken by the workers (numbers them for --clouds-every)
        self._worker_error: BaseException | None = None
        self._output_error: OSError | None = None  # writing results or clouds failed (e.g. a full disk)
        self._stream: StreamedOutput | None = None
        self.notes: list[str] = []  # what was skipped and why (e.g. the window), for the caller to show

    # ------------------------------------------------------------------ set-up
    def check_out(self, inputs=()) -> OutputFolder | None:
        """The output folder checked (new, empty, or an earlier run's with ``overwrite``); None: no files.

        Raises
        ------
        OutputError
            One line naming the folder and the problem.
        """
        out = self.options.out
        if out is None:
            return None
        return check_output_folder(out, "run", inputs=inputs, overwrite=self.options.overwrite,
                                   needs_overwrite=True)

    def _open_outputs(self, target: OutputFolder | None, source: FrameSource, first: Frame):
        opt = self.options
        outputs: dict[str, Path] = {}
        sinks = []
        log = None
        if target is not None:
            self._stream = stream = StreamedOutput(target)
            stream.begin()
            try:
                log = ResultLog(stream.file(RESULTS_NAME))
                outputs["results"] = log.path
                if opt.video:
                    h, w = first.image.shape[:2]
                    fps = (source.fps or 25.0) / 2.0  # the white-light half of the alternating stream
                    sinks.append(VideoFileSink(stream.file(opt.video_name), (w, h), fps, opt.output_queue,
                                               opt.lossless))
                    outputs["video"] = target.path / opt.video_name
            except BaseException:
                if log is not None:
                    log.close()
                stream.abort()
                raise
            if opt.clouds_every:
                outputs["clouds"] = target.path / CLOUDS_DIR
        if opt.window:
            try:
                sinks.append(WindowSink(f"endo3d - {source.name}"))
            except InputError as err:
                self.notes.append(f"{err}; window output skipped")
        return log, sinks + self.extra_sinks, outputs

    # ------------------------------------------------------------------ the run
    def run(self, source: FrameSource, progress: Callable[[RunStats], None] | None = None,
            progress_every_s: float = 0.25) -> RunResult:
        """Process the stream until it ends, breaks, ``max_frames`` or Ctrl-C; flush every output.

        The first frame is checked against the calibration's image size before anything is
        written or processed.

        A failure to write the outputs (a full disk) ends the run as broken, with this run's files
        removed; the reason names the file.

        Raises
        ------
        InputError
            The output folder cannot be written (:meth:`check_out`), the source gives no frame, or
            its frames are not the calibration's size.
        """
        opt = self.options
        target = self.check_out()
        out = target.path if target is not None else None
        it = iter(source)
        try:
            first = next(it, None)
            if first is None:
                raise InputError(f"{source.name}: no frames ({source.end_reason or 'empty stream'})")
            self.processor.check_frame(first.image, f"{source.name} (frame {first.index})")
            procs = self._processors(first.image)
        except BaseException:
            source.close()
            raise
        try:
            log, sinks, outputs = self._open_outputs(target, source, first)
        except BaseException:
            source.close()
            self._close_processors(procs)
            raise
        system = self.processor.system
        if log is not None:
            h, w = first.image.shape[:2]
            log.write({"record": "run", "version": RESULTS_FILE_VERSION, "generator": f"endo3d {__version__} run",
                       "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "system": self.system_source,
                       "source": source.name, "kind": self.processor.kind, "pattern": system.pattern.name,
                       "image_size": [w, h], "fps": source.fps, "phase": opt.alternation.phase,
                       "lossless": opt.lossless})
        tracker = AlternationTracker(opt.alternation, system.laser.channel_weights, system.laser.line_axis,
                                     fps=source.fps)
        queue = BoundedQueue(opt.pattern_queue, drop_oldest=not opt.lossless)
        workers = [threading.Thread(target=self._work, args=(queue, log, out, p), name=f"endo3d-worker-{k}",
                                    daemon=True) for k, p in enumerate(procs)]
        st = self.stats
        source.restart_clock()  # the workers are ready: real time starts now, not at the first frame
        t_start = time.perf_counter()
        t_progress = t_start
        reason, broken, interrupted = "", False, False
        for w in workers:
            w.start()
        try:
            for frame in itertools.chain([first], it):
                self._dispatch(frame, tracker, queue, sinks, log)
                failed = self._failure(sinks)
                if failed:
                    reason, broken = failed, True
                    break
                if any(getattr(s, "stop_requested", False) for s in sinks):
                    reason = "stopped from the window"
                    break
                if opt.max_frames and st.frames_in >= opt.max_frames:
                    reason = f"stopped after {st.frames_in} frames (max frames)"
                    break
                if progress is not None and (now := time.perf_counter()) - t_progress >= progress_every_s:
                    st.elapsed_s, t_progress = now - t_start, now
                    progress(st)
            else:
                reason, broken = source.end_reason or "end of stream", source.broken
        except KeyboardInterrupt:
            reason, interrupted = "interrupted (Ctrl-C)", True
        finally:
            st.streaming_s = time.perf_counter() - t_start
            close = getattr(it, "close", None)
            if close is not None:
                close()
            source.close()
            queue.close()
            for w in workers:
                w.join()
            self._close_processors(procs)
            for s in sinks:
                s.close()
            st.elapsed_s = time.perf_counter() - t_start
            failed = self._failure(sinks)
            if failed and not broken:
                reason, broken = failed, True
            video = next((s for s in sinks if isinstance(s, VideoFileSink)), None)
            if video is not None:
                st.video_written, st.video_dropped = video.n_written, video.n_dropped
            if log is not None:
                try:
                    log.write({"record": "end", "reason": reason, "broken": broken, "interrupted": interrupted,
                               "stats": st.summary()})
                except OSError as err:
                    self._output_error = self._output_error or err
                log.close()
            outputs = self._close_stream(outputs)
            if self._output_error is not None:
                reason, broken = self._output_failure(), True
        if isinstance(self._worker_error, Exception) and not isinstance(self._worker_error, InputError):
            raise self._worker_error  # a bug, not a stream problem: the outputs are closed, show it
        if progress is not None:
            progress(st)
        return RunResult(reason, broken, interrupted, st, outputs)

    def _processors(self, first: np.ndarray) -> list:
        """One processor per worker: the local one, or one in a process of its own each (warmed up
        on the stream's first frame)."""
        if not self.options.processes:
            return [self.processor] * self.options.workers
        from endo3d.video.workers import RemoteProcessor

        spec = getattr(self.processor, "spec", None)
        if spec is None:
            raise ValueError("processes: the processor was not made by make_processor; it cannot be rebuilt")
        procs = [RemoteProcessor(spec, first.shape, first) for _ in range(self.options.workers)]
        try:
            for p in procs:  # they start in parallel; wait for all
                p.wait_ready()
        except BaseException:
            self._close_processors(procs)
            raise
        return procs

    def _close_processors(self, procs: list) -> None:
        for p in procs:
            if p is not self.processor:
                p.close()

    def _failure(self, sinks) -> str | None:
        """Why the run cannot go on (the worker, an output or a sink failed), or None."""
        if self._output_error is not None:
            return self._output_failure()
        if self._worker_error is not None:
            return f"processing failed: {self._worker_error}"
        for s in sinks:
            err = getattr(s, "error", None)
            if err is not None:
                if isinstance(err, OSError) and getattr(s, "path", None) is not None:
                    self._output_error = err
                    return self._output_failure()
                return f"{getattr(s, 'path', 'output')}: writing failed: {err}"
        return None

    def _output_failure(self) -> str:
        err = self._output_error
        where = err.filename or (self.options.out if self.options.out is not None else "output")
        return f"{where}: writing failed ({err.strerror or err}); this run's files were removed"

    def _close_stream(self, outputs: dict[str, Path]) -> dict[str, Path]:
        """Finish the output folder's manifest, or remove this run's files when writing failed."""
        stream = self._stream
        if stream is None:
            return outputs
        if self._output_error is None:
            try:
                stream.finish()
                return outputs
            except OSError as err:
                self._output_error = err
        stream.abort()
        return {}

    def _dispatch(self, frame: Frame, tracker: AlternationTracker, queue: BoundedQueue, sinks, log) -> None:
        """The passthrough: classify, composite and hand over a white frame; queue a pattern frame."""
        t0 = time.perf_counter()
        st = self.stats
        st.frames_in += 1
        d = tracker.update(frame.index, frame.timestamp_s, frame.image)
        if d.kind == "white":
            ov = self._overlay
            if ov is not None and frame.timestamp_s - ov[1] <= self.options.overlay_max_age_s:
                if ov[0].n_pixels and not frame.image.flags.writeable:  # a source's own buffer
                    frame = Frame(frame.index, frame.timestamp_s, frame.image.copy())
                ov[0].composite(frame.image)
            st.passthrough.add(time.perf_counter() - t0)
            for s in sinks:
                s.put(frame.image)
            st.white_out += 1
        elif d.kind == "pattern":
            st.pattern_in += 1
            old = queue.put((frame, d))
            if old is not None:
                st.pattern_dropped += 1
                if log is not None:
                    of, od = old
                    log.write({"record": "dropped", "index": of.index, "slot": od.slot,
                               "timestamp_s": of.timestamp_s})
        else:
            st.held_back += 1
        st.phase_flips = tracker.flips

    def _work(self, queue: BoundedQueue, log: ResultLog | None, out: Path | None, processor) -> None:
        """A worker: process pattern frames until the queue is closed and empty."""
        from endo3d.io.ply import write_point_cloud_ply

        st = self.stats
        every = self.options.clouds_every
        remote = processor is not self.processor
        try:
            while (item := queue.get()) is not None:
                frame, d = item
                with self._lock:
                    n = self._started
                    self._started += 1
                cloud = bool(every) and out is not None and n % every == 0
                t0 = time.perf_counter()
                res = processor.process(frame.image, cloud) if remote else processor.process(frame.image)
                dt = time.perf_counter() - t0
                rec = {"record": "frame", "index": frame.index, "slot": d.slot, "timestamp_s": frame.timestamp_s,
                       "kind": self.processor.kind, "laser_score": d.score, "processing_ms": dt * 1e3, **res.record}
                with self._lock:
                    # with several workers a frame may finish after a newer one: keep the newest overlay
                    if res.overlay is not None and (self._overlay is None or frame.timestamp_s >= self._overlay[1]):
                        self._overlay = (res.overlay, frame.timestamp_s)
                    st.processing.add(dt)
                    st.pattern_processed += 1
                if cloud and res.points is not None:
                    rel = f"{CLOUDS_DIR}/frame_{frame.index:06d}.ply"
                    write_point_cloud_ply(self._stream.file(rel), res.points, **res.point_fields)
                    rec["cloud"] = rel
                    with self._lock:
                        st.clouds_written += 1
                if log is not None:
                    log.write(rec)
                if self.on_record is not None:
                    self.on_record(rec)
        except BaseException as err:  # stops the run cleanly; the passthrough reports it
            if isinstance(err, OSError):
                self._output_error = err  # results or a cloud could not be written
            else:
                self._worker_error = err
            queue.close()
            while queue.get() is not None:  # free a passthrough waiting for room
                pass

