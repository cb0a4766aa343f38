"""Frame sources: folders, video files, the simulator's settings; ends, breaks and unreadable input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from endo3d.io.errors import InputError
from endo3d.io.images import as_rgb8, write_png
from endo3d.video.sinks import BoundedQueue
from endo3d.video.sources import (FolderSource, SimSpec, SourceOptions, VideoFileSource, open_source,
                                  parse_sim_spec)

FAST = SourceOptions(pace=False)


def _frame(i: int, shape=(24, 32)) -> np.ndarray:
    img = np.zeros((*shape, 3), np.uint8)
    img[..., 0] = 10 * i
    img[..., 2] = 200
    return img


def test_folder_in_natural_order_at_the_declared_rate(tmp_path):
    for i in (10, 2, 1):
        write_png(tmp_path / f"frame_{i}.png", _frame(i))
    (tmp_path / "notes.txt").write_text("not a frame")
    src = open_source(str(tmp_path), SourceOptions(pace=False, fps=50.0))
    frames = list(src)
    assert [f.image[0, 0, 0] for f in frames] == [10, 20, 100]
    assert [f.timestamp_s for f in frames] == [0.0, 0.02, 0.04]
    assert not src.broken and "3 frames" in src.end_reason


def test_folder_breaks_at_a_corrupt_frame_and_at_a_size_change(tmp_path):
    write_png(tmp_path / "a_1.png", _frame(1))
    (tmp_path / "a_2.png").write_bytes(b"\x89PNG not really")
    src = FolderSource(tmp_path, FAST)
    assert len(list(src)) == 1 and src.broken and "a_2.png" in src.end_reason
    (tmp_path / "a_2.png").unlink()
    write_png(tmp_path / "a_3.png", _frame(3, (30, 32)))
    src = FolderSource(tmp_path, FAST)
    assert len(list(src)) == 1 and src.broken and "32x30" in src.end_reason


def test_video_file_round_trip_and_truncation(tmp_path):
    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, (32, 24))
    for i in range(12):
        w.write(cv2.cvtColor(_frame(i), cv2.COLOR_RGB2BGR))
    w.release()
    src = open_source(str(path), FAST)
    assert isinstance(src, VideoFileSource) and src.fps == pytest.approx(30.0)
    frames = list(src)
    assert len(frames) == 12 and not src.broken
    assert abs(int(frames[5].image[0, 0, 0]) - 50) <= 3 and abs(int(frames[5].image[0, 0, 2]) - 200) <= 3  # RGB
    assert np.allclose([f.timestamp_s for f in frames], np.arange(12) / 30.0, atol=1e-3)
    cut = tmp_path / "cut.avi"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size * 9 // 10])
    src = open_source(str(cut), FAST)
    n = len(list(src))
    # the container still states 12 frames: stopping short of them is a break, with the frames so far
    assert 0 < n < 12 and src.broken and "truncated" in src.end_reason


def test_unreadable_sources_are_one_clear_error(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        open_source(str(tmp_path / "missing.mp4"), FAST)
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"this is not a video" * 100)
    with pytest.raises(InputError, match="bad.mp4"):
        open_source(str(bad), FAST)
    with pytest.raises(InputError, match="no PNG or JPEG"):
        open_source(str(tmp_path), FAST)
    with pytest.raises(InputError, match="capture device"):
        open_source("/dev/video99", FAST)


def test_simulator_settings():
    spec = parse_sim_spec("sim:fps=60,poses=3,drop=0.05,flip_every=10,phase=even,pattern=ruler",
                          SourceOptions(size=(640, 360)))
    assert spec == SimSpec(fps=60.0, pattern="line", width=640, poses=3, drop=0.05, flip_every=10, phase="even")
    assert parse_sim_spec("sim").fps == 25.0
    for bad, what in [("sim:fps=1000", "fps"), ("sim:colour=red", "unknown simulator setting"),
                      ("sim:poses=many", "poses"), ("sim:phase=both", "phase"), ("sim:drop=0.9", "drop")]:
        with pytest.raises(InputError, match=what):
            parse_sim_spec(bad)


def test_frames_are_rgb8():
    assert as_rgb8(np.full((2, 3), 7, np.uint8)).shape == (2, 3, 3)
    assert as_rgb8(np.full((2, 3, 3), 0xABCD, np.uint16))[0, 0, 0] == 0xAB
    assert as_rgb8(np.zeros((2, 3, 4), np.uint8)).shape == (2, 3, 3)
    with pytest.raises(ValueError):
        as_rgb8(np.zeros((2, 3), np.float32))


def test_bounded_queue_drops_the_oldest_when_live():
    q = BoundedQueue(2)
    assert q.put(1) is None and q.put(2) is None
    assert q.put(3) == 1  # full: the oldest goes
    q.close()
    assert q.put(4) == 4  # closed: takes nothing
    assert [q.get(), q.get(), q.get()] == [2, 3, None]
    with pytest.raises(ValueError):
        BoundedQueue(0)


def test_simulator_source_alternates_drops_and_flips(tmp_path):
    from endo3d.video.alternation import laser_score
    from endo3d.video.sources import SimSource

    spec = parse_sim_spec("sim:width=320,poses=2,drop=0.2,flip_every=7,pattern=ruler")
    src = SimSource(spec, SourceOptions(pace=False, cache_dir=tmp_path))
    assert src.size == (320, 180) and len(list(tmp_path.glob("sim-*/*.png"))) == 4
    frames = []
    for f in src:
        frames.append(f)
        if len(frames) == 60:
            break
    idx = np.array([f.index for f in frames])
    assert (np.diff(idx) >= 1).all() and (np.diff(idx) > 1).any()  # lost frames show as index jumps
    assert np.allclose([f.timestamp_s for f in frames], idx / spec.fps)
    scores = np.array([laser_score(f.image, (1.0, 0.05, 0.0)) for f in frames])  # the default 650 nm laser
    kinds = np.array([src.kind_at(i) for i in idx])
    assert scores[kinds == "pattern"].min() > scores[kinds == "white"].max() + 1.0
    # a repeated kind every 7 slots: somewhere two neighbouring slots carry the same kind
    assert any(src.kind_at(s) == src.kind_at(s + 1) for s in range(20))
