"""Progress in a log (not a terminal): lines at each stage and at intervals, also when the work is silent."""

from __future__ import annotations

import io
import time

from rich.console import Console

from endo3d.cli.progress import Reporter


def _log() -> Console:
    return Console(file=io.StringIO(), force_terminal=False, soft_wrap=True)


def test_a_silent_stage_still_prints_lines_at_intervals():
    c = _log()
    with Reporter(c, interval_s=0.05) as rep:
        rep.stage("calibrating")
        rep.update("laser pair 03 (4/12)")
        time.sleep(0.4)
    lines = c.file.getvalue().splitlines()
    beats = [ln for ln in lines if ln.endswith("calibrating: laser pair 03 (4/12)")]
    assert len(beats) >= 3, lines
    assert lines[-1].endswith("calibrating: done")
    elapsed = [float(ln.split(" s  ")[0]) for ln in lines]
    assert elapsed == sorted(elapsed) and elapsed[-1] >= 0.3


def test_updates_between_intervals_are_not_printed():
    c = _log()
    with Reporter(c, interval_s=60.0) as rep:
        rep.stage("reconstructing", total=500)
        for k in range(500):
            rep.advance(label=f"frame {k}")
    lines = c.file.getvalue().splitlines()
    assert [ln.split(" s  ")[1] for ln in lines] == ["reconstructing: 0/500", "reconstructing: done (500/500)"]


def test_a_failed_stage_does_not_say_done():
    c = _log()
    try:
        with Reporter(c, interval_s=60.0) as rep:
            rep.stage("simulating", total=3)
            raise RuntimeError("boom")
    except RuntimeError:
        pass
    assert "done" not in c.file.getvalue()


def test_on_a_terminal_nothing_is_left_behind():
    c = Console(file=io.StringIO(), force_terminal=True, width=100)
    with Reporter(c) as rep:
        rep.stage("simulating", total=2)
        rep.advance(label="camera view 00")
        rep.advance(label="camera view 01")
    assert "done" not in c.file.getvalue()  # the bar is transient; the command prints its result
