"""The live bench's sustained rate: start-up, the queue and the workers' shutdown left out."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from endo3d.bench.live import _sustained_fps


def _run(rate_fps, start_s, end_s, teardown_s, queued=4, step_s=0.25):
    """A trace of an alternating stream at ``rate_fps`` after ``start_s`` of start-up (nothing
    processed), ``queued`` pattern frames handed in ahead of processing, then ``teardown_s`` of
    shutdown after the source loop ends at ``end_s``."""
    trace = []
    t = step_s
    while t <= end_s:
        done = max(0.0, (t - start_s) * rate_fps / 2)
        trace.append((t, int(2 * done + 2 * queued), int(done)))
        t += step_s
    frames_in, processed = trace[-1][1], trace[-1][2] + queued
    trace.append((end_s + teardown_s, frames_in, processed))  # the last report, after the shutdown
    stats = SimpleNamespace(frames_in=frames_in, pattern_in=frames_in // 2, streaming_s=end_s,
                            elapsed_s=end_s + teardown_s)
    return trace, stats


def test_rate_leaves_out_start_up_queue_and_shutdown():
    trace, stats = _run(100.0, start_s=1.0, end_s=9.0, teardown_s=0.5)
    assert _sustained_fps(trace, stats) == pytest.approx(100.0, rel=0.02)
    # what the frames handed in over the whole run would have said
    assert stats.frames_in / stats.elapsed_s < 90.0


def test_short_trace_falls_back_to_the_whole_run():
    trace, stats = _run(100.0, start_s=0.0, end_s=0.5, teardown_s=0.5)
    assert _sustained_fps(trace, stats) == pytest.approx(stats.frames_in / stats.elapsed_s)
