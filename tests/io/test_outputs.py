"""Output folders and files: checked before the work, written all or nothing, never a user's file lost."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import stat
import tempfile
from contextlib import contextmanager
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from endo3d.io.atomic import atomic_file, write_text_atomic
from endo3d.io.outputs import (MANIFEST_NAME, OutputError, StreamedOutput, check_apart, check_output_file,
                               check_output_folder, claim_folder, json_kind_is, read_manifest, staged_output)


def _tree(root: Path) -> dict[str, str]:
    """Every file under ``root`` with its digest (the state a test compares before and after)."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            out[p.relative_to(root).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _write(target, files: dict[str, str]) -> None:
    with staged_output(target) as tmp:
        for rel, text in files.items():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp / rel).write_text(text)


@contextmanager
def _umask(mask: int):
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


@contextmanager
def _as_nobody():
    """Run the block without root's right to write anywhere (the checks use the effective ids)."""
    if os.geteuid() != 0:
        yield
        return
    os.setegid(65534)
    os.seteuid(65534)
    try:
        yield
    finally:
        os.seteuid(0)
        os.setegid(0)


@pytest.fixture
def open_tmp():
    """A folder every user can enter (pytest's own tmp_path is private to root)."""
    d = Path(tempfile.mkdtemp(prefix="endo3d-outputs-"))
    os.chmod(d, 0o755)
    yield d
    import shutil
    shutil.rmtree(d, ignore_errors=True)


def test_new_folder_is_written_whole_with_a_manifest(tmp_path):
    t = check_output_folder(tmp_path / "out", "reconstruct")
    assert not t.exists
    _write(t, {"a/points.ply": "ply", "result.json": "{}"})
    m = read_manifest(tmp_path / "out")
    assert m.command == "reconstruct" and set(m.files) == {"a/points.ply", "result.json"} and m.folders == ["a"]
    assert m.files["result.json"].sha256 == hashlib.sha256(b"{}").hexdigest()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no staging left beside it


@pytest.mark.parametrize("mask, dmode, fmode", [(0o022, 0o755, 0o644), (0o077, 0o700, 0o600), (0o002, 0o775, 0o664)])
def test_permissions_follow_the_umask(tmp_path, mask, dmode, fmode):
    with _umask(mask):
        _write(check_output_folder(tmp_path / "out", "reconstruct"), {"a/points.ply": "ply"})
        write_text_atomic(tmp_path / "system.json", "{}")
    out = tmp_path / "out"
    assert stat.S_IMODE(out.stat().st_mode) == dmode
    assert stat.S_IMODE((out / "a").stat().st_mode) == dmode
    assert stat.S_IMODE((out / "a" / "points.ply").stat().st_mode) == fmode
    assert stat.S_IMODE((out / MANIFEST_NAME).stat().st_mode) == fmode
    assert stat.S_IMODE((tmp_path / "system.json").stat().st_mode) == fmode


def test_empty_folder_is_filled_and_kept(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    ino = out.stat().st_ino
    t = check_output_folder(out, "reconstruct")
    assert t.exists and t.earlier is None
    _write(t, {"x.txt": "1"})
    assert out.stat().st_ino == ino and (out / "x.txt").read_text() == "1"
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST_NAME, "x.txt"]


def test_a_foreign_folder_is_refused_and_untouched(tmp_path):
    out = tmp_path / "precious"
    out.mkdir()
    (out / "thesis.docx").write_text("years")
    before = _tree(tmp_path)
    for overwrite in (False, True):
        with pytest.raises(OutputError, match=r"precious: folder is not empty and endo3d did not write it "
                                              r"\(it holds 'thesis.docx'\)"):
            check_output_folder(out, "reconstruct", overwrite=overwrite)
    assert _tree(tmp_path) == before


def test_an_earlier_output_is_replaced_file_by_file_and_the_users_files_are_kept(tmp_path):
    out = tmp_path / "out"
    _write(check_output_folder(out, "reconstruct"), {"f1/points.ply": "old", "f2/points.ply": "old2", "r.json": "1"})
    (out / "notes.txt").write_text("mine")  # the user adds files to an earlier output
    (out / "f2" / "my_annotation.txt").write_text("mine too")
    t = check_output_folder(out, "reconstruct")
    assert t.earlier is not None
    _write(t, {"f1/points.ply": "new", "r.json": "2"})
    assert (out / "f1" / "points.ply").read_text() == "new" and (out / "r.json").read_text() == "2"
    assert (out / "notes.txt").read_text() == "mine" and (out / "f2" / "my_annotation.txt").read_text() == "mine too"
    assert not (out / "f2" / "points.ply").exists()  # endo3d's own earlier file, not in the new output
    assert set(read_manifest(out).files) == {"f1/points.ply", "r.json"}


def test_an_emptied_folder_of_the_earlier_output_is_removed(tmp_path):
    out = tmp_path / "out"
    _write(check_output_folder(out, "reconstruct"), {"f1/points.ply": "old", "r.json": "1"})
    _write(check_output_folder(out, "reconstruct"), {"r.json": "2"})
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST_NAME, "r.json"]


def test_a_changed_earlier_file_is_not_replaced(tmp_path):
    out = tmp_path / "out"
    _write(check_output_folder(out, "reconstruct"), {"r.json": "1"})
    (out / "r.json").write_text("edited by hand")
    with pytest.raises(OutputError, match=r"r.json: changed since endo3d wrote it"):
        check_output_folder(out, "reconstruct")
    assert (out / "r.json").read_text() == "edited by hand"


def test_a_users_file_taking_a_new_files_place_stops_the_commit_and_changes_nothing(tmp_path):
    out = tmp_path / "out"
    _write(check_output_folder(out, "reconstruct"), {"r.json": "1"})
    t = check_output_folder(out, "reconstruct")
    (out / "b.json").write_text("the user's")  # appears after the check, under a name the new output uses
    before = _tree(tmp_path)
    with pytest.raises(OutputError, match=r"b.json: was not written by endo3d and would be replaced; nothing was changed"):
        _write(t, {"r.json": "2", "b.json": "endo3d's"})
    assert _tree(tmp_path) == before
    assert sorted(p.name for p in out.iterdir()) == ["b.json", MANIFEST_NAME, "r.json"]


def test_another_commands_output_is_refused(tmp_path):
    out = tmp_path / "set"
    _write(check_output_folder(out, "simulate"), {"set.json": "{}"})
    with pytest.raises(OutputError, match=r"holds the output of `endo3d simulate`, not of `endo3d reconstruct`"):
        check_output_folder(out, "reconstruct")


def test_needs_overwrite(tmp_path):
    out = tmp_path / "set"
    _write(check_output_folder(out, "simulate"), {"set.json": "{}"})
    with pytest.raises(OutputError, match=r"holds an earlier `endo3d simulate` output; add --overwrite"):
        check_output_folder(out, "simulate", needs_overwrite=True)
    assert check_output_folder(out, "simulate", needs_overwrite=True, overwrite=True).earlier is not None


def test_a_damaged_manifest_makes_the_folder_foreign(tmp_path):
    out = tmp_path / "out"
    _write(check_output_folder(out, "reconstruct"), {"r.json": "1"})
    (out / MANIFEST_NAME).write_text("{not json")
    with pytest.raises(OutputError, match="is damaged"):
        check_output_folder(out, "reconstruct")
    (out / MANIFEST_NAME).write_text(json.dumps({"kind": "endo3d-output", "version": 1, "command": "reconstruct",
                                                  "files": {"../../etc/passwd": {"size": 1, "sha256": None}}}))
    with pytest.raises(OutputError, match="outside the folder"):
        check_output_folder(out, "reconstruct")


@pytest.mark.parametrize("rel, inp, why", [(".", ".", "is the input itself"), ("frames/out", "frames", "is inside"),
                                           (".", "frames/a.png", "contains the input")])
def test_inputs_and_outputs_stay_apart(tmp_path, rel, inp, why):
    (tmp_path / "frames").mkdir()
    (tmp_path / "frames" / "a.png").write_bytes(b"x")
    with pytest.raises(OutputError, match=why):
        check_output_folder(tmp_path / rel, "reconstruct", inputs=[tmp_path / inp])
    check_apart(tmp_path / "elsewhere", [tmp_path / "frames", tmp_path / "frames" / "a.png"])


def test_apart_sees_through_symlinks(tmp_path):
    (tmp_path / "frames").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "frames")
    with pytest.raises(OutputError, match="is the input itself"):
        check_apart(tmp_path / "link", [tmp_path / "frames"])


def test_path_problems_are_one_line_each(tmp_path):
    (tmp_path / "afile").write_text("x")
    cases = [(tmp_path / "afile", r"exists and is a file, not a folder"),
             (tmp_path / "missing" / "out", r"its folder .*missing does not exist"),
             (tmp_path / "afile" / "out", r"afile is a file, not a folder"),
             (tmp_path / "afile" / "deeper" / "out", r"afile is a file, not a folder")]
    for path, msg in cases:
        with pytest.raises(OutputError, match=msg) as e:
            check_output_folder(path, "reconstruct")
        assert "\n" not in str(e.value) and str(path) in str(e.value)


def test_read_only_folders_are_refused(open_tmp):
    ro = open_tmp / "ro"
    ro.mkdir()
    os.chmod(ro, 0o555)
    with _as_nobody():
        with pytest.raises(OutputError, match="cannot write in this folder"):
            check_output_folder(ro, "reconstruct")
        with pytest.raises(OutputError, match="cannot write in .*ro"):
            check_output_folder(ro / "new", "reconstruct")
        with pytest.raises(OutputError, match="cannot write in .*ro"):
            check_output_file(ro / "system.json", "an endo3d calibration", json_kind_is("endo3d-system"))


def test_output_files(tmp_path):
    owned = json_kind_is("endo3d-system")
    assert check_output_file(tmp_path / "system.json", "an endo3d calibration", owned) == tmp_path / "system.json"
    (tmp_path / "system.json").write_text(json.dumps({"kind": "endo3d-system"}))
    check_output_file(tmp_path / "system.json", "an endo3d calibration", owned)  # endo3d's own: replaced
    (tmp_path / "notes.json").write_text(json.dumps({"kind": "mine"}))
    with pytest.raises(OutputError, match=r"notes.json: exists and is not an endo3d calibration"):
        check_output_file(tmp_path / "notes.json", "an endo3d calibration", owned)
    with pytest.raises(OutputError, match=r"is a folder; -o names a file"):
        check_output_file(tmp_path, "an endo3d calibration", owned)
    with pytest.raises(OutputError, match=r"notes.json is a file, not a folder"):
        check_output_file(tmp_path / "notes.json" / "x.json", "an endo3d calibration", owned)


def test_an_error_inside_leaves_nothing(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(OSError):
        with staged_output(check_output_folder(out, "reconstruct")) as tmp:
            (tmp / "half.ply").write_text("ha")
            raise OSError(errno.ENOSPC, "No space left on device", str(tmp / "half.ply"))
    assert list(tmp_path.iterdir()) == []
    out.mkdir()
    _write(check_output_folder(out, "reconstruct"), {"r.json": "1"})
    before = _tree(tmp_path)
    with pytest.raises(OSError):
        with staged_output(check_output_folder(out, "reconstruct")) as tmp:
            (tmp / "r.json").write_text("2")
            raise OSError(errno.ENOSPC, "No space left on device")
    assert _tree(tmp_path) == before and sorted(p.name for p in out.iterdir()) == [MANIFEST_NAME, "r.json"]


def test_atomic_file_leaves_the_target_on_error(tmp_path):
    (tmp_path / "a.txt").write_text("old")
    (tmp_path / "a.txt.part").write_text("the user's, named like an old temporary file")
    with pytest.raises(RuntimeError):
        with atomic_file(tmp_path / "a.txt") as tmp:
            tmp.write_text("new")
            raise RuntimeError
    assert (tmp_path / "a.txt").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "a.txt.part"]


def test_streamed_output(tmp_path):
    t = check_output_folder(tmp_path / "run", "run", needs_overwrite=True)
    s = StreamedOutput(t)
    s.begin()
    assert read_manifest(tmp_path / "run").complete is False  # a killed run's folder is still endo3d's
    s.file("results.jsonl").write_text("a\n")
    s.file("clouds/frame_000001.ply").write_text("ply")
    s.finish()
    m = read_manifest(tmp_path / "run")
    assert m.complete and set(m.files) == {"results.jsonl", "clouds/frame_000001.ply"} and m.folders == ["clouds"]
    (tmp_path / "run" / "mine.txt").write_text("mine")
    t2 = check_output_folder(tmp_path / "run", "run", needs_overwrite=True, overwrite=True)
    s2 = StreamedOutput(t2)
    s2.begin()
    s2.file("results.jsonl").write_text("b\n")
    s2.abort()  # e.g. the disk filled up
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["mine.txt"]
    s3 = StreamedOutput(check_output_folder(tmp_path / "new", "run"))
    s3.begin()
    s3.abort()
    assert not (tmp_path / "new").exists()


def test_claimed_work_folders(tmp_path):
    w = claim_folder(tmp_path / "work", "bench")
    assert read_manifest(w).container
    assert claim_folder(w, "bench") == w
    with pytest.raises(OutputError, match="holds the work folder of `endo3d bench`"):
        check_output_folder(w, "bench")
    _write(check_output_folder(w / "set", "simulate"), {"set.json": "{}"})  # entries have manifests of their own
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "a.txt").write_text("x")
    with pytest.raises(OutputError, match="is not an endo3d bench work folder"):
        claim_folder(tmp_path / "mine", "bench")
    with pytest.raises(OutputError, match="not a sim-cache work folder"):
        claim_folder(w / "set", "sim-cache")


_names = st.sampled_from(["a.txt", "b.json", "c/d.ply", "c/e.png", "f/g/h.npy", MANIFEST_NAME + ".bak"])
_texts = st.text(alphabet="abcxyz01", max_size=5)


@settings(max_examples=60, deadline=None)
@given(first=st.dictionaries(_names, _texts, min_size=1, max_size=5),
       second=st.dictionaries(_names, _texts, min_size=1, max_size=5),
       user=st.dictionaries(st.sampled_from(["a.txt", "mine.txt", "c/mine.txt", "c/d.ply", "z/zz.txt"]),
                            st.text(alphabet="mine", min_size=1, max_size=5), max_size=3))
def test_property_no_users_file_is_ever_lost(first, second, user):
    """Whatever the earlier output, the user's additions and the new output: a user's file is never
    changed or removed; either the new output is complete or nothing changed."""
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "out"
        _write(check_output_folder(out, "reconstruct"), first)
        placed = {}
        for rel, text in user.items():
            p = out / rel
            if os.path.lexists(p) or any(os.path.lexists(q) and not q.is_dir() for q in p.parents):
                continue
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(text)
            placed[rel] = text
        before = _tree(out)
        try:
            _write(check_output_folder(out, "reconstruct"), second)
        except OutputError:
            assert _tree(out) == before
        else:
            for rel, text in second.items():
                assert (out / rel).read_text() == text
            for rel in set(first) - set(second) - set(placed):
                assert not (out / rel).exists()
        for rel, text in placed.items():
            assert (out / rel).read_text() == text


def test_a_killed_runs_folder_can_be_replaced(tmp_path):
    """A run killed midway leaves an incomplete manifest and files that grew after it was written."""
    s = StreamedOutput(check_output_folder(tmp_path / "run", "run", needs_overwrite=True))
    s.begin()
    s.file("results.jsonl").write_text("a\n")  # registered while empty-ish, then it grew: no finish()
    with open(tmp_path / "run" / "results.jsonl", "a") as f:
        f.write("b\n" * 100)
    t = check_output_folder(tmp_path / "run", "run", needs_overwrite=True, overwrite=True)
    s2 = StreamedOutput(t)
    s2.begin()
    assert not (tmp_path / "run" / "results.jsonl").exists()
    s2.file("results.jsonl").write_text("new\n")
    s2.finish()
    assert read_manifest(tmp_path / "run").complete
