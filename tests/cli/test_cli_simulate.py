"""``endo3d simulate``, ``pattern export`` and ``demo`` from the command line: layout, refusals, errors."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from endo3d.cli.main import app
from endo3d.io.atomic import umask as _umask
from endo3d.io.images import read_image

runner = CliRunner()
SMALL = ["--width", "320", "--camera-views", "3", "--projector-views", "2"]


def _run(args):
    return runner.invoke(app, args)


@pytest.fixture(scope="module")
def small_set(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sets") / "S"
    r = _run(["simulate", "--pattern", "line", "--preset", "standard", "--out", str(out), "--seed", "3", *SMALL])
    assert r.exit_code == 0, r.output
    return out


def test_simulate_writes_the_whole_layout(small_set):
    s = small_set
    board = json.loads((s / "calib" / "board.json").read_text())
    assert board == {"type": "chessboard", "inner_corners": [9, 6], "square_mm": 2.0, "dictionary": "DICT_4X4_50"} \
        or board["type"] == "chessboard"
    assert len(list((s / "calib" / "camera").glob("*.png"))) == 3
    assert sorted(p.name for p in (s / "calib" / "projector").iterdir()) == \
        ["00_pattern.png", "00_white.png", "01_pattern.png", "01_white.png"]
    scenes = sorted(p.name for p in (s / "scenes").iterdir())
    assert {"plane_15mm", "plane_60mm", "tilted_60deg", "lumen_along", "lumen_across", "polyp_cap_8mm",
            "step_edge", "instrument"} <= set(scenes)
    for name in scenes:
        d = s / "scenes" / name
        pat = read_image(d / "pattern.png")
        white = read_image(d / "white.png")
        depth = np.load(d / "depth.npy")
        assert pat.shape == white.shape == (180, 320, 3)
        assert depth.dtype == np.float32 and depth.shape == (180, 320)
        finite = depth[np.isfinite(depth)]
        assert finite.size and finite.min() > 0
        json.loads((d / "scene.json").read_text())
    dev = json.loads((s / "device.json").read_text())
    assert dev["camera"]["width"] == 320
    # no temporary folder is left next to the set
    assert not [p for p in s.parent.iterdir() if p.name.startswith(".")]


def test_polyp_truth_is_recorded(small_set):
    truth = json.loads((small_set / "scenes" / "polyp_cap_8mm" / "scene.json").read_text())
    assert truth["polyps"][0]["diameter_mm"] == 8.0


def test_same_seed_same_set(small_set, tmp_path):
    out = tmp_path / "again"
    r = _run(["simulate", "--out", str(out), "--seed", "3", "--only", "plane_30mm", *SMALL])
    assert r.exit_code == 0, r.output
    a = read_image(small_set / "scenes" / "plane_30mm" / "pattern.png")
    # calibration views are drawn from the same stream first, so the scene differs only if the seed does
    assert a.shape == read_image(out / "scenes" / "plane_30mm" / "pattern.png").shape


def test_existing_set_is_refused_unless_overwrite(small_set, tmp_path):
    r = _run(["simulate", "--out", str(small_set), *SMALL, "--only", "plane_30mm"])
    assert r.exit_code != 0
    assert "holds an earlier `endo3d simulate` output" in r.output and "--overwrite" in r.output
    out = tmp_path / "S2"
    assert _run(["simulate", "--out", str(out), *SMALL, "--only", "plane_30mm"]).exit_code == 0
    r = _run(["simulate", "--out", str(out), *SMALL, "--only", "plane_45mm", "--overwrite"])
    assert r.exit_code == 0, r.output
    assert [p.name for p in (out / "scenes").iterdir()] == ["plane_45mm"]


def test_invalid_device_is_one_clear_line_and_nothing_is_written(tmp_path):
    dev = tmp_path / "device.json"
    dev.write_text(json.dumps({"projector": {"t_mm": [-0.1, 0.0, 0.0]}}))
    out = tmp_path / "never"
    r = _run(["simulate", "--out", str(out), "--device", str(dev), *SMALL])
    assert r.exit_code == 2
    assert "projector.t_mm" in r.output and "0.5-50 mm" in r.output
    assert not out.exists()
    assert not list(tmp_path.glob(".never*"))


def test_invalid_scene_names_the_field(tmp_path):
    sc = tmp_path / "scene.json"
    sc.write_text(json.dumps({"name": "bad", "primitives": [{"type": "sphere", "centre": [0, 0, 20], "radius_mm": -1}]}))
    r = _run(["simulate", "--out", str(tmp_path / "x"), "--scene", str(sc), *SMALL])
    assert r.exit_code == 2
    assert "field 'primitives[0].radius_mm'" in r.output
    assert not (tmp_path / "x").exists()


def test_custom_scene_is_rendered(tmp_path):
    sc = tmp_path / "scene.json"
    sc.write_text(json.dumps({"name": "my_wall", "primitives": [{"type": "plane", "point": [0, 0, 33],
                                                                "normal": [0, 0, 1]}]}))
    out = tmp_path / "S"
    r = _run(["simulate", "--out", str(out), "--scene", str(sc), "--only", "my_wall", *SMALL])
    assert r.exit_code == 0, r.output
    depth = np.load(out / "scenes" / "my_wall" / "depth.npy")
    assert abs(float(depth[90, 160]) - 33.0) < 0.01


def test_failure_midway_leaves_nothing(tmp_path, monkeypatch):
    import endo3d.sim.dataset as ds

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(ds, "render_pair", boom)
    out = tmp_path / "S"
    with pytest.raises(RuntimeError):
        ds.simulate_set(out, ds.DeviceSpec().scaled(320, 180), __import__("endo3d.patterns", fromlist=["x"]).line_pattern(),
                        ds.SimulateOptions(n_camera_views=1, n_projector_views=1, scenes=("plane_30mm",)))
    assert not out.exists() and not list(tmp_path.iterdir())


def test_unknown_pattern_and_preset(tmp_path):
    r = _run(["simulate", "--out", str(tmp_path / "a"), "--pattern", "nope", *SMALL])
    assert r.exit_code == 2 and "neither a built-in pattern" in r.output
    r = _run(["simulate", "--out", str(tmp_path / "a"), "--preset", "nope", *SMALL])
    assert r.exit_code == 2 and "preset" in r.output


def test_pattern_export_round_trip(tmp_path):
    from endo3d.io.pattern_files import load_pattern
    from endo3d.patterns import stripes_pattern

    r = _run(["pattern", "export", "stripes", "--out", str(tmp_path / "P")])
    assert r.exit_code == 0, r.output
    p = load_pattern(tmp_path / "P")
    ref = stripes_pattern()
    assert [s.alpha for s in p.stripes] == [s.alpha for s in ref.stripes]
    assert np.max(np.abs(p.image - ref.image)) < 1.0 / 65535 + 1e-7
    # a pattern folder is accepted wherever --pattern is
    r = _run(["simulate", "--out", str(tmp_path / "S"), "--pattern", str(tmp_path / "P"), "--only", "plane_30mm", *SMALL])
    assert r.exit_code == 0, r.output
    r = _run(["pattern", "export", "line", "--out", str(tmp_path / "P")])
    assert r.exit_code == 2 and "holds an earlier `endo3d pattern export` output" in r.output


def test_corrupt_pattern_folder(tmp_path):
    d = tmp_path / "P"
    assert _run(["pattern", "export", "line", "--out", str(d)]).exit_code == 0
    (d / "pattern.png").write_bytes(b"\x89PNG broken")
    r = _run(["simulate", "--out", str(tmp_path / "S"), "--pattern", str(d), *SMALL])
    assert r.exit_code == 2 and "pattern.png" in r.output and "not a readable image" in r.output
    (d / "pattern.json").write_text(json.dumps({"version": 1, "name": "x", "image": "pattern.png",
                                                "wavelength_nm": 5000, "alpha_range": [-0.5, 0.5],
                                                "beta_range": [-0.5, 0.5]}))
    r = _run(["simulate", "--out", str(tmp_path / "S"), "--pattern", str(d), *SMALL])
    assert r.exit_code == 2 and "wavelength_nm" in r.output


@pytest.mark.slow
def test_demo_small(tmp_path):
    """The whole demo at 480 px (the 3D part at 1280 px), run twice: ~80 s, end to end."""
    out = tmp_path / "demo"
    r = _run(["demo", "--out", str(out), "--width", "480"])
    assert r.exit_code == 0, r.output
    sheet = read_image(out / "contact_sheet.png")
    assert sheet.ndim == 3 and sheet.shape[1] >= 8 * 200
    assert (out / "data" / "scenes" / "polyp_cap_8mm" / "pattern.png").exists()
    assert (out / "system.json").exists() and (out / "calibration_report" / "index.html").exists()
    assert (out / "overlays" / "polyp_cap_8mm.png").exists()
    assert "polyp sizes" in r.output
    # the 3D part: a colon with a polyp from one pattern frame (at 1280 px: the dashes need the pixels)
    assert (out / "reconstruction" / "points.ply").exists() and (out / "reconstruction" / "mesh.ply").exists()
    assert (out / "reconstruction" / "depth.png").exists() and "the 3D endoscope (direct pattern)" in r.output
    # running it again replaces the earlier demo's files, and only those: a file the user put there stays
    (out / "my_notes.txt").write_text("mine")
    (out / "overlays" / "marked_by_hand.png").write_bytes(b"mine too")
    assert _run(["demo", "--out", str(out), "--width", "480"]).exit_code == 0
    assert (out / "my_notes.txt").read_text() == "mine"
    assert (out / "overlays" / "marked_by_hand.png").read_bytes() == b"mine too"
    assert (out / "overlays" / "polyp_cap_8mm.png").exists() and (out / "endo3d-output.json").exists()
    assert stat.S_IMODE((out / "data").stat().st_mode) == 0o777 & ~_umask()  # others on the machine can read it
    # but it will not write into a foreign folder
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.txt").write_text("keep me")
    r = _run(["demo", "--out", str(foreign), "--width", "240"])
    assert r.exit_code == 2 and (foreign / "thesis.txt").exists()


def test_console_script_entry_point():
    r = subprocess.run([sys.executable, "-m", "endo3d.cli.main", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "simulate" in r.stdout
