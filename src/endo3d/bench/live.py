"""``endo3d bench live``: the live pipeline's throughput, passthrough latency, drops and memory.

For the ruler (the line) and the 3D endoscope (the direct-coded stripes), at 1920x1080 and 1280x720, a
system is calibrated from its own simulated board views (cached in the work folder) and the moving
simulator (:class:`endo3d.video.sources.SimSource`) is played through :class:`LivePipeline`:

* throughput: the stream rate sustained in lossless mode (no pacing, nothing dropped: every pattern
  frame processed): stream frames per second whose pattern frames were processed, from 40 % of the
  run until the source loop ends (the start-up and the workers' shutdown left out), with the
  process on one core (one worker thread) and on two (two worker processes,
  :mod:`endo3d.video.workers`);
* real time: the HD stream paced at 25 frames/s for a while, two worker processes on two cores:
  pattern frames dropped, the latency
  the passthrough adds to a white-light frame (classification and overlay), the headroom (the
  sustained rate over 25);
* memory: the resident set over a long lossless run (10 minutes of stream at 25 frames/s in the full
  bench), its growth after the warm-up.

Frames go to no file (results go to a callback): the figures are the pipeline's, not the disk's or
the video encoder's; one more run writes the annotated MPEG-4 video for comparison.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from endo3d.bench.sim import BenchResult, cores
from endo3d.io.atomic import folder_mode, write_text_atomic
from endo3d.io.json_values import json_ready
from endo3d.io.outputs import check_output_file, claim_folder, json_kind_is
from endo3d.sim.device import default_device

STREAM_FPS = 25.0
LIVE_BENCH_KIND = "endo3d-live-bench"


def _ensure_system(work: Path, pattern: str, width: int, log) -> Path:
    """A system calibrated from simulated board views of the default device at ``width`` (cached)."""
    from endo3d.calib.system import calibrate_system
    from endo3d.io.system import save_system
    from endo3d.patterns import builtin_pattern
    from endo3d.sim.dataset import SimulateOptions, simulate_set

    folder = work / f"live_{pattern}_{width}"
    sysj = folder / "system.json"
    if sysj.is_file():
        return sysj
    folder.mkdir(mode=folder_mode(), exist_ok=True)
    dev = default_device()
    if width != dev.camera.width:
        dev = dev.scaled(width, round(width * dev.camera.height / dev.camera.width))
    pat = builtin_pattern(pattern)
    log(f"live: simulating and calibrating the {pattern} system at {dev.camera.width}x{dev.camera.height}")
    opts = SimulateOptions(seed=7, n_camera_views=12, n_projector_views=9 if pattern == "line" else 16,
                           scenes=("plane_30mm",), overwrite=True)
    s = simulate_set(folder / "set", dev, pat, opts)
    cal = calibrate_system(s / "calib", pat)
    save_system(cal.system, sysj)
    return sysj


def _sustained_fps(trace: list[tuple[float, int, int]], stats) -> float:
    """Stream frames per second whose pattern frames were processed, after the first 40 % of the run
    (the start-up left out: a worker process's first pattern frames load its compiled kernels) and
    before the source loop ended (the drain and the shutdown of the worker processes left out).

    ``trace``: (elapsed_s, frames_in, pattern_processed) at each progress report. Counting processed
    pattern frames, not frames handed in, keeps the frames waiting in the queue out of the rate. The
    whole run's rate when the trace is too short.
    """
    live = [x for x in trace if x[0] <= stats.streaming_s]
    start = next((x for x in live if x[1] >= 0.4 * stats.frames_in), None)
    per_pattern = stats.frames_in / max(stats.pattern_in, 1)  # stream frames per pattern frame (~2)
    if start is None or live[-1][0] - start[0] < 0.5 or live[-1][2] <= start[2]:
        return stats.frames_in / stats.elapsed_s
    return (live[-1][2] - start[2]) * per_pattern / (live[-1][0] - start[0])


def _rss_mb() -> float:
    """Resident set of this process, MB (Linux /proc; NaN elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return float("nan")


class _Live:
    """A calibrated processor and the simulator's pre-rendered path for one pattern and size."""

    def __init__(self, sysj: Path, poses: int, cache: Path):
        from endo3d.io.system import load_system
        from endo3d.video.process import make_processor
        from endo3d.video.sources import SourceOptions, parse_sim_spec, render_clip

        self.system = load_system(sysj)
        self.processor = make_processor(self.system, source=str(sysj))
        self.size = (self.system.camera.width, self.system.camera.height)
        self._opts = SourceOptions(fps=STREAM_FPS, size=self.size, pattern=self.system.pattern.name, cache_dir=cache)
        self._spec = parse_sim_spec(f"sim:poses={poses}", self._opts)
        render_clip(self._spec, self._opts)  # rendered once into the cache; each run loads it

    def source(self, pace: bool):
        from dataclasses import replace

        from endo3d.video.sources import SimSource

        return SimSource(self._spec, replace(self._opts, pace=pace))

    def run(self, n_frames: int, pace: bool, workers: int = 1, out: Path | None = None, video: bool = False,
            progress=None):
        """A run of ``n_frames``; several workers run in processes of their own (one core each)."""
        from endo3d.video.pipeline import LivePipeline, RunOptions

        opts = RunOptions(out=out, video=video, max_frames=n_frames, lossless=not pace, overwrite=True,
                          workers=workers, processes=workers > 1)
        return LivePipeline(self.processor, opts, on_record=lambda rec: None).run(self.source(pace), progress)


def run_live_bench(work: Path, quick: bool = False, progress=None) -> BenchResult:
    """The live pipeline's bench table (see the module docstring).

    ``--quick``: 1280x720 only, the ruler, and the 3D pattern when the quick 3D bench has calibrated
    it in the same work folder; shorter runs.
    """
    log = progress or (lambda s: None)
    work = claim_folder(work, "bench")
    res = BenchResult()
    cache = work / "live_clips"
    configs = [("ruler", "line", 1920), ("ruler", "line", 1280), ("3d", "direct", 1920), ("3d", "direct", 1280)]
    if quick:
        configs = [("ruler", "line", 1280)]
        if (work / "quick_3d_direct_system.json").is_file():
            configs.append(("3d", "direct", 1280))
    n_thr = 200 if quick else 960
    through: dict[tuple[str, int, int], float] = {}
    lives: dict[tuple[str, int], _Live] = {}
    for kind, pattern, width in configs:
        sysj = work / "quick_3d_direct_system.json" if quick and kind == "3d" else _ensure_system(work, pattern, width,
                                                                                                   log)
        live = lives[kind, width] = _Live(sysj, 2 if quick else 4, cache)
        w, h = live.size
        for n_cores in (1, 2):
            log(f"live: {kind} {w}x{h} throughput on {n_cores} core(s)")
            trace: list[tuple[float, int, int]] = []
            with cores(n_cores):
                live.run(8, pace=False)  # warm-up: compiled kernels, caches
                r = live.run(n_thr, pace=False, workers=n_cores,
                             progress=lambda st: trace.append((st.elapsed_s, st.frames_in, st.pattern_processed)))
            st = r.stats
            fps = _sustained_fps(trace, st)
            through[kind, width, n_cores] = fps
            hd = width == 1920
            how = "1 core, 1 worker thread" if n_cores == 1 else f"{n_cores} cores, {n_cores} worker processes"
            res.add("live", f"{kind} {w}x{h}: alternating stream sustained, {how} "
                    f"(pattern frame {st.processing.percentile(50) * 1e3:.1f} ms median)", fps, "frames/s",
                    ">= 100" if hd else "", (fps >= 4 * STREAM_FPS) if hd else None)
        res.series.setdefault("live_throughput", []).append(
            {"kind": kind, "size": f"{w}x{h}", "fps_1": through[kind, width, 1], "fps_2": through[kind, width, 2]})

    # real time at 25 frames/s (HD; 1280x720 in the quick bench)
    width = 1280 if quick else 1920
    t_run = 6.0 if quick else 60.0
    for (kind, wd), live in lives.items():
        if wd != width:
            continue
        label = f"{kind} {live.size[0]}x{live.size[1]}"
        log(f"live: {label} stream at 25 frames/s for {t_run:.0f} s")
        drops: list[tuple[float, int]] = []
        with cores(2):
            r = live.run(int(t_run * STREAM_FPS), pace=True, workers=2,
                         progress=lambda st: drops.append((st.elapsed_s, st.pattern_dropped)))
        st = r.stats
        pt = st.passthrough.summary_ms()
        # the first second is the start-up (the workers' first frames): counted apart
        early = max((d for t, d in drops if t <= 1.0), default=0)
        res.add("live", f"{label} at 25 frames/s: pattern frames dropped after the first second ({st.pattern_in} in, "
                f"{st.pattern_processed} processed; {early} dropped in the first second)",
                float(st.pattern_dropped - early), "frames", "0", st.pattern_dropped - early == 0)
        res.add("live", f"{label} at 25 frames/s: latency added to the white-light passthrough (median; p95 "
                f"{pt['p95']:.2f} ms)", pt["median"], "ms", "<= 2", pt["median"] <= 2.0)
        headroom = max(through[kind, wd, 1], through[kind, wd, 2]) / STREAM_FPS
        res.add("live", f"{label}: headroom over a 25 frames/s stream (sustained rate / 25, best of 1 and 2 cores)",
                headroom, "x", ">= 4", headroom >= 4)
        res.series.setdefault("passthrough_ms", []).append({"kind": kind, "median": pt["median"], "p95": pt["p95"],
                                                           "max": pt["max"]})

    live = lives["ruler", width]
    label = f"ruler {live.size[0]}x{live.size[1]}"
    # the annotated video written as well (MPEG-4 encoding in its own thread)
    with cores(2):
        r = live.run(n_thr, pace=False, workers=2, out=work / "live_video_run", video=True)
    res.add("live", f"{label} with the annotated MPEG-4 video written, 2 cores", r.stats.frames_in / r.stats.elapsed_s,
            "frames/s")

    # memory over a long run: 10 minutes of stream at 25 frames/s for each kind (quick: 30 s, the ruler)
    n_long = int((30 if quick else 600) * STREAM_FPS)
    res.series["memory"] = []
    for (kind, wd), live in lives.items():
        if wd != width or (quick and kind != "ruler"):
            continue
        label = f"{kind} {live.size[0]}x{live.size[1]}"
        log(f"live: {label} memory over {n_long} frames")
        trace: list[tuple[int, float]] = []
        with cores(2):
            # one process (the worker a thread in it), so that its resident set is the whole pipeline's
            r = live.run(n_long, pace=False, workers=1, progress=lambda st: trace.append((st.frames_in, _rss_mb())))
        trace.append((r.stats.frames_in, _rss_mb()))
        fr = np.array([t[0] for t in trace], float)
        mb = np.array([t[1] for t in trace], float)
        warm = fr >= 0.2 * fr[-1]
        if warm.sum() >= 2 and np.isfinite(mb[warm]).all():
            growth = float(mb[warm][-1] - mb[warm][0])
            minutes = r.stats.frames_in / STREAM_FPS / 60
            res.add("live", f"{label}, one process: memory over {r.stats.frames_in} frames ({minutes:.1f} min at 25 "
                    f"frames/s), growth after the first 20 % (resident {mb[-1]:.0f} MB)", growth, "MB", "flat (< 20)",
                    abs(growth) < 20)
        res.series["memory"] += [{"kind": kind, "frames": int(f), "rss_mb": float(m)} for f, m in zip(fr, mb)]
    f = check_output_file(work / "live_bench.json", "an endo3d bench file", json_kind_is(LIVE_BENCH_KIND))
    write_text_atomic(f, json.dumps(json_ready({"kind": LIVE_BENCH_KIND, "version": 1, "series": res.series}),
                                    indent=1) + "\n")
    return res
