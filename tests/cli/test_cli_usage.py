"""The command line as a user meets it: the README's usage block against the CLI's own, --version,
--help, messages that stay one line, points outside the image, what a folder of frames means."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from endo3d import __version__
from endo3d.cli.main import app
from endo3d.patterns.builtin import BUILTIN

runner = CliRunner()
README = Path(__file__).resolve().parents[2] / "README.md"


def _run(args):
    return runner.invoke(app, [str(a) for a in args])


def _cli_commands() -> dict[str, set[frozenset[str]]]:
    """'simulate', 'pattern export', ... -> each option as the set of its names (--x, -x, --no-x)."""
    out = {}

    def walk(cmd, prefix):
        if hasattr(cmd, "commands"):
            for name, sub in cmd.commands.items():
                walk(sub, [*prefix, name])
        else:
            out[" ".join(prefix)] = {frozenset([*p.opts, *p.secondary_opts]) for p in cmd.params
                                     if p.param_type_name == "option"}
    walk(typer.main.get_command(app), [])
    return out


def _readme_usage() -> dict[str, set[str]]:
    """'simulate', ... -> the options the README's command-line block shows for it."""
    text = README.read_text()
    block = re.search(r"## Command line\n\n```\n(.*?)```", text, re.S).group(1)
    commands = _cli_commands()
    usage: dict[str, set[str]] = {}
    current = None
    for line in block.splitlines():
        if line.startswith("endo3d "):
            words = line.split()[1:]
            two = " ".join(words[:2])
            current = two if two in commands else words[0]
            usage.setdefault(current, set())
        assert current is not None, line
        usage[current] |= set(re.findall(r"(?<![\w-])(--[a-z][a-z-]*|-[a-z])\b", line))
    return usage


def test_readme_and_cli_agree_on_every_command_and_option():
    cli = _cli_commands()
    readme = _readme_usage()
    top = readme.pop("--version", None)
    assert top is not None, "the README shows endo3d --version"
    assert set(readme) == set(cli), (set(readme) ^ set(cli))
    for cmd, opts in cli.items():
        shown = readme[cmd]
        for names in opts:
            assert names & shown, f"README: `endo3d {cmd}` does not show {sorted(names)}"
        known = set().union(*opts) if opts else set()
        assert shown <= known, f"README: `endo3d {cmd}` shows {sorted(shown - known)}, which the CLI does not have"


def test_readme_lists_the_builtin_patterns():
    block = re.search(r"## Command line\n\n```\n(.*?)```", README.read_text(), re.S).group(1)
    for line in block.splitlines():
        for choices in re.findall(r"(line\|[a-z|]+)\|PATTERN_DIR", line):
            assert sorted(choices.split("|")) == sorted(BUILTIN), line


def test_version_flag_and_command():
    r = _run(["--version"])
    assert r.exit_code == 0 and r.stdout.strip() == f"endo3d {__version__}"
    assert _run(["version"]).stdout.strip() == __version__


@pytest.mark.parametrize("command", [["simulate"], ["pattern", "export"], ["calibrate"], ["reconstruct"]])
def test_help_names_every_builtin_pattern(command):
    r = _run([*command, "--help"])
    assert r.exit_code == 0
    text = " ".join(r.stdout.split())
    for name in BUILTIN:
        assert name in text, f"{' '.join(command)} --help does not name the built-in pattern {name!r}"


@pytest.fixture(scope="module")
def ruler(ruler_calibration):
    root, s, sysj, _ = ruler_calibration
    return s, sysj


def test_points_outside_the_image_say_so(ruler):
    s, sysj = ruler
    frame = s / "scenes" / "plane_30mm" / "pattern.png"
    w, h = json.loads(sysj.read_text())["image_size"]
    r = _run(["measure", "--system", sysj, frame, "--from", f"{w + 3000},200", "--to", "100,200"])
    assert r.exit_code == 2
    assert r.stderr.strip() == (f"error: --from: {w + 3000},200 is outside the image ({w}x{h} px: u in 0-{w - 1}, "
                                f"v in 0-{h - 1})")
    r = _run(["measure", "--system", sysj, frame, "--from", "100,200", "--to", "100,-5"])
    assert r.exit_code == 2 and "--to: 100,-5 is outside the image" in r.stderr
    r = _run(["measure", "--system", sysj, frame, "--from", "nan,3", "--to", "100,200"])
    assert r.exit_code == 2 and "--from: expected finite U,V" in r.stderr


def test_a_capture_set_is_measured_on_its_scenes_only(ruler):
    s, sysj = ruler
    r = _run(["measure", "--system", sysj, s, "--polyp", "--json"])
    frames = [json.loads(line)["frame"] for line in r.stdout.splitlines()]
    scenes = sorted(p.name for p in (s / "scenes").iterdir())
    assert sorted(Path(f).parent.name for f in frames) == scenes
    assert not any("calib" in Path(f).parts for f in frames)


def test_a_folder_of_frames_skips_calibration_folders(ruler, tmp_path):
    s, sysj = ruler
    shutil.copy(s / "scenes" / "plane_30mm" / "pattern.png", tmp_path / "a.png")
    shutil.copytree(s / "calib" / "projector", tmp_path / "calib" / "projector")
    r = _run(["measure", "--system", sysj, tmp_path, "--polyp", "--json"])
    assert [Path(json.loads(line)["frame"]).name for line in r.stdout.splitlines()] == ["a.png"]


def test_refusals_stay_on_one_line_in_a_log(ruler, tmp_path):
    """stderr is not a terminal under the test runner: rich would wrap at 80 columns there."""
    s, sysj = ruler
    deep = tmp_path / ("a-long-folder-name-" * 4) / "frames"
    deep.mkdir(parents=True)
    shutil.copy(s / "scenes" / "plane_30mm" / "pattern.png", deep / "pattern.png")
    r = _run(["measure", "--system", sysj, deep / "pattern.png", "--from", "0,0", "--to", "1,1"])
    assert r.exit_code == 1
    refusals = [line for line in r.stderr.splitlines() if "refused" in line]
    assert len(refusals) == 1 and len(refusals[0]) > 120  # the whole refusal, with its reason, on one line
    assert refusals[0].startswith(f"{deep / 'pattern.png'}: refused: ")


@pytest.mark.parametrize("source", ["0", "/no/such/clip.mp4", "/no/such/folder/"])
def test_a_source_that_cannot_open_is_one_line_without_simulator_progress(ruler, tmp_path, source):
    s, sysj = ruler
    r = _run(["run", "--system", sysj, "--source", source, "--out", tmp_path / "o"])
    assert r.exit_code == 2
    assert "rendering" not in r.output and "simulator" not in r.output
    assert len(r.stderr.strip().splitlines()) == 1 and r.stderr.startswith("error: ")
    assert not (tmp_path / "o").exists()


def test_progress_lines_in_a_log(ruler, tmp_path):
    """Not a terminal: a line when each stage starts and ends, with its count and the elapsed time."""
    s, sysj = ruler
    r = _run(["measure", "--system", sysj, s, "--polyp", "--overlay", tmp_path / "ov"])
    lines = [line for line in r.stderr.splitlines() if re.match(r"^\s*\d+\.\d s  measuring", line)]
    n = len(list((s / "scenes").iterdir()))
    assert lines[0].endswith(f"measuring: 0/{n}") and lines[-1].endswith(f"measuring: done ({n}/{n})")
