"""Every command that writes: output problems are one line before the work starts, and no file that
endo3d did not write is ever deleted or changed (issue 16's two first targets)."""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest
from typer.testing import CliRunner

from endo3d.cli.main import app
from endo3d.io.outputs import MANIFEST_NAME

runner = CliRunner()


def _run(args):
    return runner.invoke(app, [str(a) for a in args])


def _state(root: Path) -> dict[str, str]:
    """Every entry under ``root``: files with their digest, folders as such (hidden ones too)."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        out[rel] = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() and not p.is_symlink() else "dir"
    return out


@dataclass
class World:
    """A ruler set and its calibration, a coded system and frame, all copied into the test's folder."""

    root: Path
    calib: Path
    system: Path
    frame: Path
    coded_system: Path
    coded_frame: Path


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A 480-px ruler set (12 views, 5 pairs) and its calibration: about 10 s."""
    root = tmp_path_factory.mktemp("tiny")
    r = _run(["simulate", "--out", root / "S", "--width", "480", "--camera-views", "12", "--projector-views", "5",
              "--only", "polyp_cap_8mm", "--seed", "5"])
    assert r.exit_code == 0, r.output
    r = _run(["calibrate", root / "S" / "calib", "-o", root / "system.json"])
    assert r.exit_code == 0, r.output
    return root


@pytest.fixture
def world(tmp_path, tiny, small_coded_calibration):
    croot, cset, csys, _ = small_coded_calibration
    (tmp_path / "frames").mkdir()
    shutil.copy(tiny / "S" / "scenes" / "polyp_cap_8mm" / "pattern.png", tmp_path / "frames" / "pattern.png")
    shutil.copy(tiny / "S" / "scenes" / "polyp_cap_8mm" / "white.png", tmp_path / "frames" / "white.png")
    shutil.copytree(tiny / "S" / "calib", tmp_path / "calib")
    shutil.copy(tiny / "system.json", tmp_path / "system.json")
    (tmp_path / "coded").mkdir()
    shutil.copy(csys, tmp_path / "coded" / "system.json")
    shutil.copy(cset / "scenes" / "plane_30mm" / "pattern.png", tmp_path / "coded" / "frame_pattern.png")
    return World(tmp_path, tmp_path / "calib", tmp_path / "system.json", tmp_path / "frames" / "pattern.png",
                 tmp_path / "coded" / "system.json", tmp_path / "coded" / "frame_pattern.png")


# --------------------------------------------------------------- output problems, before the work
# command -> (arguments with OUT where the output goes, what starts the work)
FOLDER_OUTPUTS = {
    "simulate --out": (lambda w: ["simulate", "--out", "OUT", "--width", "320", "--only", "plane_30mm"],
                       "endo3d.sim.dataset.simulate_set"),
    "pattern export --out": (lambda w: ["pattern", "export", "line", "--out", "OUT"],
                             "endo3d.io.pattern_files.export_pattern"),
    "calibrate --report": (lambda w: ["calibrate", w.calib, "-o", w.root / "new.json", "--report", "OUT"],
                           "endo3d.calib.system.calibrate_system"),
    "measure --overlay": (lambda w: ["measure", "--system", w.system, w.frame, "--polyp", "--overlay", "OUT"],
                          "endo3d.measure.pipeline.Ruler.profile"),
    "reconstruct -o": (lambda w: ["reconstruct", "--system", w.coded_system, w.coded_frame, "-o", "OUT"],
                       "endo3d.reconstruct.pipeline.Reconstructor.reconstruct"),
    "run --out": (lambda w: ["run", "--system", w.system, "--source", "sim:poses=1", "--out", "OUT",
                             "--max-frames", "2", "--no-pace"], "endo3d.video.sources.open_source"),
    "run --sim-cache": (lambda w: ["run", "--system", w.system, "--source", "sim:poses=1", "--out",
                                   w.root / "runout", "--sim-cache", "OUT", "--max-frames", "2", "--no-pace"],
                        "endo3d.video.sources.open_source"),
    "bench --work": (lambda w: ["bench", "ruler", "--quick", "--work", "OUT"], "endo3d.bench.ruler.run_ruler_bench"),
    "bench --report": (lambda w: ["bench", "ruler", "--quick", "--work", w.root / "bw", "--report", "OUT"],
                       "endo3d.bench.ruler.run_ruler_bench"),
    "demo --out": (lambda w: ["demo", "--out", "OUT", "--width", "320"], "endo3d.sim.dataset.simulate_set"),
}
FILE_OUTPUTS = {
    "calibrate -o": (lambda w: ["calibrate", w.calib, "-o", "OUT"], "endo3d.calib.system.calibrate_system"),
    "bench --json": (lambda w: ["bench", "ruler", "--quick", "--work", w.root / "bw", "--json", "OUT"],
                     "endo3d.bench.ruler.run_ruler_bench"),
}
# an input the output must stay apart from: command -> (arguments, the output)
INPUT_CASES = {
    "simulate --device": (lambda w: ["simulate", "--device", w.root / "dev" / "device.json", "--out", w.root / "dev",
                                     "--width", "320"], "endo3d.sim.dataset.simulate_set"),
    "pattern export onto itself": (lambda w: ["pattern", "export", w.root / "pat", "--out", w.root / "pat",
                                              "--overwrite"], "endo3d.io.pattern_files.export_pattern"),
    "calibrate -o inside calib": (lambda w: ["calibrate", w.calib, "-o", w.calib / "system.json"],
                                  "endo3d.calib.system.calibrate_system"),
    "calibrate --report = calib": (lambda w: ["calibrate", w.calib, "-o", w.root / "new.json", "--report", w.calib],
                                   "endo3d.calib.system.calibrate_system"),
    "measure --overlay = the frames' folder": (lambda w: ["measure", "--system", w.system, w.frame, "--polyp",
                                                          "--overlay", w.frame.parent],
                                               "endo3d.measure.pipeline.Ruler.profile"),
    "reconstruct -o inside the frames": (lambda w: ["reconstruct", "--system", w.coded_system, w.root / "coded",
                                                    "-o", w.root / "coded" / "out"],
                                         "endo3d.reconstruct.pipeline.Reconstructor.reconstruct"),
    "run --out holding the system": (lambda w: ["run", "--system", w.system, "--source", "sim:poses=1", "--out",
                                                w.root, "--overwrite"], "endo3d.video.sources.open_source"),
}


def _no_work(monkeypatch, target: str) -> None:
    def started(*a, **k):
        raise AssertionError(f"the work started ({target}) although an output is wrong")
    monkeypatch.setattr(target, started)


def _prepare(w: World, case: str) -> Path:
    """The output path of a problem ``case`` (and what makes it a problem)."""
    r = w.root
    (r / "afile").write_text("the user's")
    if case == "file":
        return r / "afile"
    if case == "folder":
        (r / "adir").mkdir()
        return r / "adir"
    if case == "missing parent":
        return r / "missing" / "out"
    if case == "parent is a file":
        return r / "afile" / "out"
    if case == "foreign folder":
        (r / "precious").mkdir()
        (r / "precious" / "thesis.docx").write_text("years of work")
        return r / "precious"
    if case == "foreign file":
        (r / "notes.json").write_text(json.dumps({"mine": True}))
        return r / "notes.json"
    if case == "read-only":
        (r / "ro").mkdir()
        return r / "ro" / "out"
    raise AssertionError(case)


EXPECT = {"file": "exists and is a file, not a folder", "folder": "is a folder;", "missing parent": "does not exist",
          "parent is a file": "afile is a file, not a folder", "foreign folder": "folder is not empty",
          "foreign file": "exists and is not an endo3d", "read-only": "cannot write in"}


def _refused_before_the_work(w: World, monkeypatch, make, work: str, case: str) -> None:
    """The command with its output at a problem ``case``: refused in one line, the work never started."""
    _no_work(monkeypatch, work)
    out = _prepare(w, case)
    if case == "read-only":  # root may write anywhere: the folder is read-only as far as the check knows
        import endo3d.io.outputs as o
        real = o._writable
        monkeypatch.setattr(o, "_writable", lambda p: Path(p).resolve() != out.parent.resolve() and real(p))
    args = [out if a == "OUT" else a for a in make(w)]
    _check_refused(w, args, out, _state(w.root), EXPECT[case])


def _check_refused(w: World, args, out: Path, before: dict, expect: str) -> None:
    r = _run(args)
    assert r.exit_code == 2, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(out) in lines[0], r.stderr
    assert expect in lines[0], lines[0]
    assert "Traceback" not in r.output
    assert _state(w.root) == before  # nothing written, nothing removed


@pytest.mark.parametrize("case", ["file", "missing parent", "parent is a file", "foreign folder", "read-only"])
@pytest.mark.parametrize("command", sorted(FOLDER_OUTPUTS))
def test_folder_output_problems_are_one_line_before_the_work(world, monkeypatch, command, case):
    _refused_before_the_work(world, monkeypatch, *FOLDER_OUTPUTS[command], case)


@pytest.mark.parametrize("case", ["folder", "missing parent", "parent is a file", "foreign file", "read-only"])
@pytest.mark.parametrize("command", sorted(FILE_OUTPUTS))
def test_file_output_problems_are_one_line_before_the_work(world, monkeypatch, command, case):
    _refused_before_the_work(world, monkeypatch, *FILE_OUTPUTS[command], case)


@pytest.mark.parametrize("command", sorted(INPUT_CASES))
def test_outputs_equal_to_inside_or_holding_an_input_are_refused(world, monkeypatch, command):
    make, work = INPUT_CASES[command]
    (world.root / "dev").mkdir()
    (world.root / "dev" / "device.json").write_text("{}")
    assert _run(["pattern", "export", "line", "--out", world.root / "pat"]).exit_code == 0
    _no_work(monkeypatch, work)
    before = _state(world.root)
    r = _run(make(world))
    assert r.exit_code == 2, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "the output (" in lines[0] and "input" in lines[0], r.stderr
    assert _state(world.root) == before


def test_a_full_disk_late_is_one_line_and_leaves_nothing(world, monkeypatch):
    import errno

    import endo3d.io.ply as ply

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(a[0]))
    monkeypatch.setattr(ply, "_write_atomic", full)
    before = _state(world.root)
    r = _run(["reconstruct", "--system", world.coded_system, world.coded_frame, "-o", world.root / "rec"])
    assert r.exit_code == 2
    lines = r.stderr.strip().splitlines()
    assert lines[-1].startswith("error: ") and "No space left on device; nothing was written" in lines[-1]
    assert "Traceback" not in r.output
    assert _state(world.root) == before


def test_a_full_disk_during_a_run_removes_the_runs_files(world, monkeypatch):
    import errno

    import endo3d.video.sinks as sinks
    real = sinks.ResultLog.write
    calls = {"n": 0}

    def fill(self, record):
        calls["n"] += 1
        if calls["n"] > 3:
            raise OSError(errno.ENOSPC, "No space left on device", str(self.path))
        return real(self, record)
    monkeypatch.setattr(sinks.ResultLog, "write", fill)
    (world.root / "run").mkdir()  # the user's empty folder: it stays, empty
    before = _state(world.root)
    r = _run(["run", "--system", world.system, "--source", "sim:poses=1", "--out", world.root / "run",
              "--max-frames", "12", "--no-pace", "--no-video"])
    assert r.exit_code == 1, r.output
    assert "results.jsonl: writing failed (No space left on device); this run's files were removed" in r.stderr
    assert "Traceback" not in r.output
    assert _state(world.root) == before


# ------------------------------------------------------------------ the user's files, for real
def _plant(root: Path, names: list[str]) -> dict[str, str]:
    """Files of the user's, beside and inside the outputs: their digests before the command runs."""
    for n in names:
        p = root / n
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(f"the user's {n}")
    return {n: hashlib.sha256((root / n).read_bytes()).hexdigest() for n in names}


def _intact(root: Path, planted: dict[str, str]) -> None:
    for n, digest in planted.items():
        assert (root / n).is_file(), f"{n} was removed"
        assert hashlib.sha256((root / n).read_bytes()).hexdigest() == digest, f"{n} was changed"


def _twice(root: Path, args, again=None, inside: list[str] = (), beside: list[str] = ()):
    """Run a command, add the user's files inside its outputs and beside them, run it again (``again``:
    the second run's arguments), and check that no file of the user's was touched."""
    r = _run(args)
    assert r.exit_code in (0, 1), r.output
    planted = _plant(root, [*inside, *beside])
    before = _state(root)
    r2 = _run(again or args)
    assert r2.exit_code in (0, 1), r2.output
    _intact(root, planted)
    return before, _state(root)


def test_simulate_and_pattern_export_keep_the_users_files(tmp_path):
    small = ["--width", "320", "--camera-views", "2", "--projector-views", "1", "--only", "plane_30mm"]
    _twice(tmp_path, ["simulate", "--out", tmp_path / "S", *small], [
        "simulate", "--out", tmp_path / "S", *small, "--overwrite"],
        inside=["S/my_notes.txt", "S/scenes/plane_30mm/annotation.json"], beside=["other.png"])
    assert (tmp_path / "S" / MANIFEST_NAME).is_file()
    _twice(tmp_path, ["pattern", "export", "line", "--out", tmp_path / "P"],
           ["pattern", "export", "debruijn", "--out", tmp_path / "P", "--overwrite"], inside=["P/readme.txt"])
    assert json.loads((tmp_path / "P" / "pattern.json").read_text())["name"] == "debruijn"


def test_calibrate_keeps_the_users_files(world):
    r = world.root
    (r / "out").mkdir()
    _twice(r, ["calibrate", world.calib, "-o", r / "out" / "system.json"],
           inside=["out/system_report/my_comment.txt"], beside=["out/other_system.json", "calib/camera/notes.txt"])
    assert json.loads((r / "out" / "system.json").read_text())["kind"] == "endo3d-system"


def test_measure_and_reconstruct_keep_the_users_files(world):
    r = world.root
    _twice(r, ["measure", "--system", world.system, world.frame, "--polyp", "--overlay", r / "ov"],
           inside=["ov/mine.png"], beside=["frames/extra.txt"])
    assert (r / "ov" / "frames_pattern_overlay.png").is_file()
    _twice(r, ["reconstruct", "--system", world.coded_system, world.coded_frame, "-o", r / "rec"],
           inside=["rec/summary_by_hand.csv", "rec/frame_pattern/notes.txt"])
    assert (r / "rec" / "frame_pattern" / "points.ply").is_file()


def test_run_keeps_the_users_files(world):
    r = world.root
    args = ["run", "--system", world.system, "--source", "sim:poses=1", "--out", r / "run", "--max-frames", "6",
            "--no-pace", "--sim-cache", r / "cache", "--clouds-every", "1"]
    _twice(r, args, [*args, "--overwrite"], inside=["run/mine.txt", "run/clouds/mine.ply", "cache/mine.txt"])
    m = json.loads((r / "run" / MANIFEST_NAME).read_text())
    assert m["complete"] and "results.jsonl" in m["files"] and "annotated.mp4" in m["files"]


def test_bench_keeps_the_users_files(tmp_path):
    args = ["bench", "sim", "--quick", "--work", tmp_path / "w", "--json", tmp_path / "b.json"]
    _twice(tmp_path, args, inside=["w/mine.txt", "w/report/mine.txt"], beside=["other.json"])
    assert (tmp_path / "w" / "report" / "index.html").is_file()
    assert json.loads((tmp_path / "b.json").read_text())["kind"] == "endo3d-bench"
