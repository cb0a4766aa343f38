"""The live pipeline with a stand-in processor: pattern frames never shown, the oldest dropped when the
worker is slow, outputs complete after a break, a frame size error before anything is written."""

from __future__ import annotations

import json
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from endo3d.io.errors import InputError
from endo3d.video.overlay import SparseOverlay
from endo3d.video.pipeline import LivePipeline, RunOptions
from endo3d.video.process import PatternResult
from endo3d.video.sources import FrameSource, SourceBroken

SHAPE = (36, 64)


class ListSource(FrameSource):
    """Frames from a list of kinds; remembers which array was which kind. ``break_at``: fail there."""

    def __init__(self, kinds, rng, fps=25.0, pace=False, break_at=None, shape=SHAPE, read_only=False):
        super().__init__("list", fps, pace)
        self.kinds, self.break_at, self.read_only = kinds, break_at, read_only
        self.kind_of: dict[int, str] = {}
        self._keep = []  # the arrays stay alive, so their ids stay theirs
        self.rng, self.shape = rng, shape

    def _read(self):
        for i, k in enumerate(self.kinds):
            if i == self.break_at:
                raise SourceBroken("list: the cable was pulled")
            tissue = np.clip(self.rng.normal((150, 90, 80), 30, (*self.shape, 3)), 0, 255).astype(np.uint8)
            if k == "pattern":
                img = (0.05 * tissue).astype(np.uint8)
                img[:, 20:22] = (240, 40, 30)
            else:
                img = tissue
            self.kind_of[id(img)] = k
            self._keep.append(img)
            img.setflags(write=not self.read_only)
            yield i, i / self.fps, img
        self.end_reason = "end of the list"


class FakeProcessor:
    """Stands in for the ruler: a fixed record and a one-pixel overlay, ``delay_s`` per frame."""

    kind = "fake"

    def __init__(self, delay_s=0.0, shape=SHAPE):
        self.system = SimpleNamespace(laser=SimpleNamespace(channel_weights=(1.0, 0.05, 0.0), line_axis="rows"),
                                      pattern=SimpleNamespace(name="line"))
        self.delay_s, self.shape, self.n = delay_s, shape, 0

    def check_frame(self, image, name="frame"):
        if image.shape[:2] != self.shape:
            raise InputError(f"{name}: {image.shape[1]}x{image.shape[0]}, the calibration is "
                             f"{self.shape[1]}x{self.shape[0]}")

    def process(self, image):
        time.sleep(self.delay_s)
        self.n += 1
        ov = SparseOverlay(self.shape, np.array([0]), np.zeros((1, 1), np.float32), np.full((1, 3), 255.0, np.float32))
        return PatternResult({"refused": None, "n": self.n}, ov, np.zeros((3, 3)), {"confidence": np.ones(3)})


class Recorder:
    """A frame sink that remembers what it was given."""

    def __init__(self):
        self.frames = []

    def put(self, image):
        self.frames.append(image)

    def close(self):
        pass


def _lines(path):
    return [json.loads(x) for x in path.read_text().splitlines()]


def test_white_frames_out_with_the_overlay_pattern_frames_processed(tmp_path, rng):
    kinds = ["white", "pattern"] * 15
    src, rec = ListSource(kinds, rng), Recorder()
    res = LivePipeline(FakeProcessor(), RunOptions(out=tmp_path / "o", lossless=True, clouds_every=5),
                       sinks=[rec]).run(src)
    assert res.ok and res.reason == "end of the list"
    st = res.stats
    assert st.frames_in == 30 and st.pattern_processed == st.pattern_in >= 14 and st.pattern_dropped == 0
    assert st.white_out + st.pattern_in + st.held_back == 30 and st.held_back <= 3  # the first frames
    assert {src.kind_of[id(f)] for f in rec.frames} == {"white"}
    assert any((f[0, 0] == 255).all() for f in rec.frames)  # the overlay was drawn
    lines = _lines(tmp_path / "o" / "results.jsonl")
    assert lines[0]["record"] == "run" and lines[-1]["record"] == "end" and not lines[-1]["broken"]
    frames = [x for x in lines if x["record"] == "frame"]
    assert len(frames) == st.pattern_in and all(x["index"] % 2 == 1 for x in frames)
    assert res.stats.clouds_written == 3 and len(list((tmp_path / "o" / "clouds").glob("*.ply"))) == 3
    assert (tmp_path / "o" / "annotated.mp4").stat().st_size > 0


def test_read_only_source_frames_are_copied_before_the_overlay_is_drawn(rng):
    # a source that hands out its own buffers (the simulator's clip) read-only: they stay as they
    # were, and the white frames still go out with the overlay
    kinds = ["white", "pattern"] * 10
    src, rec = ListSource(kinds, rng, read_only=True), Recorder()
    res = LivePipeline(FakeProcessor(), RunOptions(lossless=True), sinks=[rec]).run(src)
    assert res.ok and res.stats.white_out >= 8
    drawn = [f for f in rec.frames if (f[0, 0] == 255).all()]
    assert drawn and all(id(f) not in src.kind_of for f in drawn)
    assert not any((f[0, 0] == 255).all() for f in src._keep)
    assert all(not f.flags.writeable for f in src._keep)


def test_a_slow_worker_drops_the_oldest_pattern_frame_and_never_delays_the_passthrough(rng):
    kinds = ["white", "pattern"] * 40
    src = ListSource(kinds, rng, fps=100.0, pace=True)
    proc = FakeProcessor(delay_s=0.05)  # 5 pattern frames arrive while one is processed
    res = LivePipeline(proc, RunOptions(pattern_queue=1)).run(src)
    st = res.stats
    assert st.pattern_dropped > 10 and st.pattern_processed + st.pattern_dropped == st.pattern_in
    assert st.passthrough.percentile(50) < 0.005


def test_a_broken_source_stops_cleanly_with_the_outputs_so_far(tmp_path, rng):
    src = ListSource(["white", "pattern"] * 10, rng, break_at=9)
    res = LivePipeline(FakeProcessor(), RunOptions(out=tmp_path, lossless=True)).run(src)
    assert res.broken and not res.ok and "cable" in res.reason
    lines = _lines(tmp_path / "results.jsonl")
    assert lines[-1]["record"] == "end" and lines[-1]["broken"] and "cable" in lines[-1]["reason"]
    assert 3 <= sum(x["record"] == "frame" for x in lines) <= 4  # frames 1, 3, 5, 7 (the first may be held back)


def test_wrong_frame_size_is_an_error_before_anything_is_written(tmp_path, rng):
    src = ListSource(["white", "pattern"], rng, shape=(40, 64))
    with pytest.raises(InputError, match="64x40"):
        LivePipeline(FakeProcessor(), RunOptions(out=tmp_path / "o")).run(src)
    assert not (tmp_path / "o").exists()


def test_an_earlier_run_is_not_replaced_without_overwrite(tmp_path, rng):
    LivePipeline(FakeProcessor(), RunOptions(out=tmp_path, lossless=True)).run(ListSource(["white"] * 3, rng))
    with pytest.raises(InputError, match="earlier `endo3d run` output"):
        LivePipeline(FakeProcessor(), RunOptions(out=tmp_path)).run(ListSource(["white"] * 3, rng))
    res = LivePipeline(FakeProcessor(), RunOptions(out=tmp_path, overwrite=True, lossless=True)).run(
        ListSource(["white"] * 3, rng))
    assert res.ok


def test_options_are_validated():
    with pytest.raises(ValueError, match="pattern_queue"):
        RunOptions(pattern_queue=0)
    with pytest.raises(ValueError, match="overlay_max_age_s"):
        RunOptions(overlay_max_age_s=0.0)


def test_no_thread_is_left_running(rng):
    before = threading.active_count()
    LivePipeline(FakeProcessor(), RunOptions(lossless=True)).run(ListSource(["white", "pattern"] * 5, rng))
    assert threading.active_count() == before


def test_two_workers_process_every_frame_once(tmp_path, rng):
    src = ListSource(["white", "pattern"] * 20, rng)
    res = LivePipeline(FakeProcessor(delay_s=0.002), RunOptions(out=tmp_path, lossless=True, workers=2)).run(src)
    frames = [x for x in _lines(tmp_path / "results.jsonl") if x["record"] == "frame"]
    assert res.ok and len(frames) == res.stats.pattern_processed == res.stats.pattern_in >= 19
    assert len({x["index"] for x in frames}) == len(frames)


def test_worker_processes_need_a_rebuildable_processor(rng):
    src = ListSource(["white", "pattern"] * 3, rng)
    with pytest.raises(ValueError, match="make_processor"):
        LivePipeline(FakeProcessor(), RunOptions(processes=True)).run(src)
