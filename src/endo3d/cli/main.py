"""The ``endo3d`` command line: a thin layer over the library (options objects, errors as one line).

Every command checks its outputs before the work starts (:mod:`endo3d.io.outputs`): a folder is
new, empty, or an earlier output of the same command, and only endo3d's own files are ever
replaced; a problem is one line on stderr and exit status 2, with nothing written.
"""

from __future__ import annotations

import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.console import Console

from endo3d import __version__
from endo3d.cli.progress import Reporter
from endo3d.patterns.builtin import BUILTIN

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="endo3d: 3D and true millimetres for flexible endoscopy (laser DOE + one camera).")
pattern_app = typer.Typer(add_completion=False, no_args_is_help=True, help="Built-in patterns and pattern folders.")
app.add_typer(pattern_app, name="pattern")

# soft_wrap: a message is one line whatever the width, also in a log (rich wraps at 80 columns there)
err_console = Console(stderr=True, soft_wrap=True)

PATTERN_NAMES = ", ".join(BUILTIN)
PATTERN_HELP = f"built-in pattern ({PATTERN_NAMES}) or a pattern folder"


class CliError(Exception):
    """An error to report as one line on stderr with a non-zero exit."""


def _say(text: str) -> None:
    err_console.print(text, highlight=False, markup=False)


@contextmanager
def _errors():
    """Turn the library's input and output errors into one clear line on stderr and exit status 2."""
    from pydantic import ValidationError

    from endo3d.io.errors import InputError
    try:
        yield
    except (InputError, CliError, ValidationError, FileExistsError) as err:
        _say(f"error: {err}")
        raise typer.Exit(2) from None
    except OSError as err:  # late output failures (a full disk): the partial output is already removed
        where = f"{err.filename}: " if err.filename else ""
        _say(f"error: {where}{err.strerror or err}; nothing was written")
        raise typer.Exit(2) from None
    except ValueError as err:  # validation errors of the geometry/pattern types name their field
        _say(f"error: {err}")
        raise typer.Exit(2) from None


def _version(value: bool) -> None:
    if value:
        print(f"endo3d {__version__}")
        raise typer.Exit()


@app.callback()
def _main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="print the version and exit")) -> None:
    """endo3d: 3D and true millimetres for flexible endoscopy (laser DOE + one camera)."""


def _pattern_inputs(name: Optional[str]) -> list[Path]:
    """The pattern folder among the inputs (a built-in name is not a path)."""
    return [Path(name)] if name and name not in BUILTIN else []


def _simulate_cb(rep: Reporter, stage: str):
    """A ``simulate_set`` progress callback that drives ``rep`` (first call: the total)."""
    started = False

    def cb(label: str, total: int) -> None:
        nonlocal started
        if not started:
            rep.stage(stage, total=total)
            started = True
        else:
            rep.advance(label=label)
    return cb


@app.command()
def simulate(
    out: Path = typer.Option(..., "--out", "-o", help="folder of the capture set to write (new, empty, or an "
                             "earlier set with --overwrite)"),
    pattern: str = typer.Option("line", "--pattern", help=PATTERN_HELP),
    preset: str = typer.Option("standard", "--preset", help="scene preset: standard or adverse"),
    seed: int = typer.Option(0, "--seed", min=0, help="random seed (same seed, same images)"),
    device: Optional[Path] = typer.Option(None, "--device", help="device.json of the device to simulate (default: the built-in HD endoscope)"),
    scene: list[Path] = typer.Option([], "--scene", help="extra scene.json to render (repeatable)"),
    only: list[str] = typer.Option([], "--only", help="render only these scenes of the preset (repeatable)"),
    camera_views: int = typer.Option(16, "--camera-views", min=0, max=200, help="number of camera calibration views"),
    projector_views: int = typer.Option(12, "--projector-views", min=0, max=200, help="number of board/pattern pairs"),
    charuco_views: int = typer.Option(0, "--charuco-views", min=0, max=200, help="extra ChArUco views (calib/camera_charuco)"),
    width: int = typer.Option(0, "--width", min=0, max=8192, help="resample the sensor to this width (0: the device's)"),
    line_placement: str = typer.Option("centre", "--line-placement", help="where the line meets the calibration "
                                       "boards: centre, or anywhere (on the paper margin, along square edges)"),
    laser_on_only: bool = typer.Option(False, "--laser-on-only", help="board/pattern pairs as a rig without a "
                                       "laser-off frame takes them: NN_pattern only, room light on"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an earlier set written by endo3d simulate "
                                   "(its files only)"),
) -> None:
    """Render a capture set of the virtual endoscope (calibration views, scenes, ground truth)."""
    from endo3d.io.outputs import check_output_folder
    from endo3d.io.pattern_files import resolve_pattern
    from endo3d.sim.dataset import SimulateOptions, simulate_set
    from endo3d.sim.device import default_device, load_device
    from endo3d.sim.presets import SceneJob
    from endo3d.sim.scene import load_scene

    with _errors():
        dev = load_device(device) if device else default_device()
        if width:
            dev = dev.scaled(width, round(width * dev.camera.height / dev.camera.width))
        pat = resolve_pattern(pattern)
        extra = tuple(SceneJob(load_scene(p)) for p in scene)
        target = check_output_folder(out, "simulate", inputs=[*([device] if device else []), *scene,
                                                               *_pattern_inputs(pattern)],
                                     overwrite=overwrite, needs_overwrite=True, option="--out")
        opts = SimulateOptions(preset=preset, seed=seed, n_camera_views=camera_views,
                               n_projector_views=projector_views, charuco_views=charuco_views, scenes=tuple(only),
                               extra_scenes=extra, overwrite=overwrite, line_placement=line_placement,
                               laser_on_only=laser_on_only)
        with Reporter(err_console) as rep:
            path = simulate_set(target, dev, pat, opts, progress=_simulate_cb(rep, "simulating"))
    _say(f"wrote {path}")


@pattern_app.command("export")
def pattern_export(
    name: str = typer.Argument(..., help=f"built-in pattern ({PATTERN_NAMES}) or a pattern folder to copy"),
    out: Path = typer.Option(..., "--out", "-o", help="folder to write pattern.json and pattern.png into"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an earlier export (its files only)"),
) -> None:
    """Write a pattern folder (pattern.json + 16-bit PNG on the direction-cosine grid)."""
    from endo3d.io.outputs import check_output_folder
    from endo3d.io.pattern_files import export_pattern, resolve_pattern

    with _errors():
        pat = resolve_pattern(name)
        target = check_output_folder(out, "pattern export", inputs=_pattern_inputs(name), overwrite=overwrite,
                                     needs_overwrite=True)
        path = export_pattern(pat, target)
    _say(f"wrote {path}")


@pattern_app.command("list")
def pattern_list() -> None:
    """List the built-in patterns."""
    for name, fn in BUILTIN.items():
        p = fn()
        print(f"{name}\t{len(p.stripes)} stripe(s)\t{p.wavelength_nm:.0f} nm\t{p.shape[1]}x{p.shape[0]} grid")


@app.command()
def demo(
    out: Path = typer.Option(Path("endo3d-demo"), "--out", "-o", help="folder for the demo's outputs (new, "
                             "empty, or an earlier demo, replaced)"),
    seed: int = typer.Option(0, "--seed", min=0, help="random seed of the simulated sets"),
    width: int = typer.Option(0, "--width", min=0, max=8192, help="resample the sensor to this width (0: full HD)"),
) -> None:
    """The main job on the virtual endoscope: simulate, calibrate from the images, measure a polyp."""
    import json as _json

    from endo3d.calib.report import write_report
    from endo3d.calib.system import calibrate_system
    from endo3d.io.images import read_image, write_png
    from endo3d.io.outputs import check_output_folder, staged_output
    from endo3d.io.system import save_system
    from endo3d.measure.overlay import draw_scale
    from endo3d.measure.pipeline import Ruler
    from endo3d.patterns import line_pattern
    from endo3d.sim.dataset import SimulateOptions, simulate_set
    from endo3d.sim.device import default_device
    from endo3d.sim.sheet import contact_sheet, overview_figure

    with _errors():
        target = check_output_folder(out, "demo", option="--out")
        dev = default_device()
        if width:
            dev = dev.scaled(width, round(width * dev.camera.height / dev.camera.width))
        with staged_output(target) as tmp, Reporter(err_console) as rep:
            path = simulate_set(tmp / "data", dev, line_pattern(), SimulateOptions(seed=seed),
                                progress=_simulate_cb(rep, "simulating the ruler's capture set"))
            contact_sheet(path, tmp / "contact_sheet.png")
            overview_figure(path, tmp / "overview.png")
            rep.stage("calibrating the ruler from its images")
            cal = calibrate_system(path / "calib", line_pattern(), progress=lambda label: rep.update(label))
            save_system(cal.system, tmp / "system.json")
            write_report(cal, tmp / "calibration_report")
            ruler = Ruler(cal.system)
            # ground truth is read here only to print it next to the measurement
            rows = []
            (tmp / "overlays").mkdir()
            scenes = sorted((path / "scenes").iterdir())
            rep.stage("sizing the polyps on the line", total=len(scenes))
            for d in scenes:
                truth = _json.loads((d / "scene.json").read_text())
                rep.advance(label=d.name)
                if not truth.get("polyps"):
                    continue
                prof = ruler.profile(read_image(d / "pattern.png"), str(d))
                prop = ruler.polyp(prof)
                m = prop.as_measurement() if prop.found else None
                write_png(tmp / "overlays" / f"{d.name}.png", draw_scale(read_image(d / "white.png"), prof, m, prop))
                rows.append((d.name, truth["polyps"][0]["diameter_mm"], prop))
            three_d = _demo_3d(tmp, out, seed, width, rep)
            (tmp / "demo.json").write_text(_json.dumps({"version": 1, "generator": f"endo3d {__version__} demo",
                                                        "seed": seed}) + "\n")
    from rich.table import Table

    from endo3d.calib.report import summary_lines

    _say("the ruler, calibrated from its own images:")
    for line in summary_lines(cal):
        _say(f"  {line}")
    table = Table(title="polyp sizes: measured on the line vs true")
    for col in ("scene", "true (mm)", "measured (mm)", "1 sigma (mm)", "note"):
        table.add_column(col)
    for name, true, p in rows:
        table.add_row(name, f"{true:g}", f"{p.size_mm:.2f}" if p.found else "-",
                      f"{p.uncertainty_mm:.2f}" if p.found else "-", "" if p.found else (p.reason or ""))
    Console(width=160).print(table)
    _say(f"capture set: {out / 'data'}\ncontact sheet: {out / 'contact_sheet.png'}\noverview: {out / 'overview.png'}\n"
         f"calibration: {out / 'system.json'} (report {out / 'calibration_report' / 'index.html'})\n"
         f"overlays: {out / 'overlays'}")
    _say(three_d)


def _demo_3d(tmp: Path, out: Path, seed: int, width: int, rep: Reporter) -> str:
    """The 3D endoscope's part of the demo: a colon with a polyp, reconstructed from one pattern frame.

    Written into the demo's staging folder ``tmp``; the message names the files under ``out``.
    """
    from endo3d.calib.report import write_report
    from endo3d.calib.system import calibrate_system
    from endo3d.io.images import read_image
    from endo3d.io.ply import write_mesh_ply, write_point_cloud_ply
    from endo3d.io.system import save_system
    from endo3d.patterns import builtin_pattern
    from endo3d.patterns.coded import DEFAULT_3D_PATTERN
    from endo3d.reconstruct.dense import depth_figure, mesh_from_depth
    from endo3d.reconstruct.pipeline import Reconstructor
    from endo3d.sim.dataset import SimulateOptions, simulate_set
    from endo3d.sim.device import default_device

    pat = builtin_pattern(DEFAULT_3D_PATTERN)
    # the dashes must span a few pixels: below 1280 px across they are too short to read
    w3 = 0 if width == 0 else max(width, 1280)
    dev = default_device()
    if w3:
        dev = dev.scaled(w3, round(w3 * dev.camera.height / dev.camera.width))
    # the boards held anywhere across the pattern, as by hand: every stripe is seen, the zero order not always
    path = simulate_set(tmp / "data_3d", dev, pat, SimulateOptions(seed=seed, n_projector_views=20,
                                                                    scenes=("polyp_lumen_13mm",),
                                                                    line_placement="anywhere"),
                        progress=_simulate_cb(rep, "simulating the 3D endoscope's set"))
    rep.stage("calibrating every stripe of the 3D pattern")
    cal = calibrate_system(path / "calib", pat, progress=lambda label: rep.update(label))
    save_system(cal.system, tmp / "system_3d.json")
    write_report(cal, tmp / "calibration_report_3d")
    rep.stage("reconstructing the colon from one pattern frame")
    rec = Reconstructor(cal.system, pat)
    d = path / "scenes" / "polyp_lumen_13mm"
    r = rec.reconstruct(read_image(d / "pattern.png"), str(d))
    o = tmp / "reconstruction"
    o.mkdir()
    if r.refused:
        return f"3D: the colon frame was refused: {r.refused}"
    write_point_cloud_ply(o / "points.ply", r.points, stripe_id=r.stripe_id, confidence=r.confidence)
    dd = rec.dense(r)
    white = read_image(d / "white.png")
    m = mesh_from_depth(rec.camera, dd.depth_mm, white)
    write_mesh_ply(o / "mesh.ply", m.vertices, m.faces, m.colors)
    depth_figure(o / "depth.png", dd.depth_mm, tuple(cal.system.depth_range_mm), dd.measured,
                 title="colon with a 13 mm polyp: depth from one pattern frame (mm)")
    from endo3d.calib.report import summary_lines

    o = out / "reconstruction"
    calibrated = "\n".join(f"  {line}" for line in summary_lines(cal))
    return (f"the 3D endoscope ({pat.name} pattern), calibrated from its own images:\n{calibrated}\n"
            f"3D: {r.points.shape[0]} points on {np.unique(r.stripe_id).size} stripes from one frame, "
            f"{100 * np.isfinite(dd.depth_mm).mean():.0f} % of the image in the dense depth map\n"
            f"point cloud: {o / 'points.ply'}\nmesh: {o / 'mesh.ply'}\ndepth picture: {o / 'depth.png'}")


def _parse_uv(text: str, what: str, image_size: tuple[int, int] | None = None) -> tuple[float, float]:
    """(u, v) from ``U,V``; with ``image_size`` (width, height), a point outside the image is an error."""
    try:
        u, v = (float(x) for x in text.split(","))
    except ValueError:
        raise CliError(f"{what}: expected U,V in pixels (e.g. 640,360), got {text!r}") from None
    if not (np.isfinite(u) and np.isfinite(v)):
        raise CliError(f"{what}: expected finite U,V in pixels, got {text!r}")
    if image_size is not None:
        w, h = image_size
        if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
            raise CliError(f"{what}: {u:g},{v:g} is outside the image ({w}x{h} px: u in 0-{w - 1}, v in 0-{h - 1})")
    return (u, v)


@app.command()
def calibrate(
    calib_dir: Path = typer.Argument(..., help="the calib/ folder of a capture set (board.json, camera/, projector/)"),
    pattern: str = typer.Option("line", "--pattern", help=PATTERN_HELP),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="calibration file to write (new, or an earlier "
                                       "endo3d calibration, replaced; default system.json, with --camera-only "
                                       "camera.json)"),
    report: Optional[Path] = typer.Option(None, "--report", help="folder for the HTML calibration report "
                                          "(default: next to the output, <name>_report/)"),
    camera_only: bool = typer.Option(False, "--camera-only", help="calibrate the camera alone (camera/): write "
                                     "camera.json"),
    camera: Optional[Path] = typer.Option(None, "--camera", help="reuse a calibrated camera (camera.json, or a "
                                          "system.json's camera) instead of calibrating it again"),
    fix_aspect_ratio: bool = typer.Option(False, "--fix-aspect-ratio", help="camera: fx = fy (OpenCV's flag)"),
    stripe_identity: str = typer.Option("auto", "--stripe-identity", help="coded patterns: how the boards' stripes "
                                        "are identified: zero_order (the spot on 2 or more boards), code (the "
                                        "dashes), auto (the zero order where seen, else the code)"),
) -> None:
    """Calibrate the camera, then the laser or every stripe, from the images alone; write system.json and a report.

    When the laser or stripe stage fails, the camera's calibration is kept in <name>_camera.json
    (reuse it with --camera).
    """
    from endo3d.calib.camera import CameraCalibOptions
    from endo3d.calib.report import summary_lines, write_report
    from endo3d.calib.stripes import StripesCalibOptions
    from endo3d.calib.system import CalibrateOptions, ProjectorStageError, calibrate_camera_only, calibrate_system, \
        camera_file
    from endo3d.io.atomic import atomic_file
    from endo3d.io.outputs import check_output_folder
    from endo3d.io.pattern_files import resolve_pattern
    from endo3d.io.system import check_camera_output, check_system_output, load_camera, save_camera

    with _errors():
        if camera_only and camera is not None:
            raise CliError("calibrate: --camera-only calibrates the camera; --camera reuses one: give one of them")
        out = out or Path("camera.json" if camera_only else "system.json")
        pat = None if camera_only else resolve_pattern(pattern)
        cam_file = load_camera(camera) if camera is not None else None
        inputs = [calib_dir, *_pattern_inputs(None if camera_only else pattern), *([camera] if camera else [])]
        if camera_only:
            check_camera_output(out, inputs=inputs, option="-o")
        else:
            check_system_output(out, inputs=inputs, option="-o")
        # where the camera is kept when the laser or stripe stage fails (not when it was given)
        keep = None if camera_only or camera is not None else out.with_name(out.stem + "_camera.json")
        if keep is not None:
            check_camera_output(keep, inputs=inputs, option="-o")
        rep_dir = report or out.with_name(out.stem + "_report")
        if rep_dir.resolve() in out.resolve().parents:
            raise CliError(f"{rep_dir}: the report folder (--report) would hold the calibration file {out}; "
                           "choose another folder")
        rep_target = check_output_folder(rep_dir, "calibrate", inputs=inputs, option="--report")
        if stripe_identity not in ("auto", "zero_order", "code"):
            raise CliError(f"--stripe-identity: {stripe_identity!r} is not one of auto, zero_order, code")
        opts = CalibrateOptions(camera=CameraCalibOptions(fix_aspect_ratio=fix_aspect_ratio),
                                stripes=StripesCalibOptions(identity=stripe_identity))
        with Reporter(err_console) as rep:
            rep.stage("calibrating the camera" if camera_only else "calibrating")
            try:
                if camera_only:
                    res = calibrate_camera_only(calib_dir, opts, progress=lambda label: rep.update(label))
                else:
                    res = calibrate_system(calib_dir, pat, opts, progress=lambda label: rep.update(label),
                                           camera=cam_file, camera_source=str(camera))
            except ProjectorStageError as err:
                if keep is None:
                    raise
                save_camera(camera_file(err.camera), keep)
                raise CliError(f"{err}; the camera's calibration is kept in {keep} (reuse it: endo3d calibrate "
                               f"{calib_dir} --camera {keep} ...)") from None
        text = (res.camera_file if camera_only else res.system).model_dump_json(indent=2) + "\n"
        # the calibration file is renamed into place only once the report is written: both or neither
        with atomic_file(out) as tmp:
            tmp.write_text(text)
            page = write_report(res, rep_target)
    for line in summary_lines(res):
        _say(line)
    _say(f"wrote {out} and {page}")


def _frames(paths: list[Path]) -> list[Path]:
    """The pattern frames given: files as they are; in a folder, its images and the ``pattern`` frames
    below it. A capture set's calibration views are not frames to measure: in a set only its
    ``scenes/`` are searched, elsewhere ``calib`` folders are skipped."""
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            root = p / "scenes" if (p / "scenes").is_dir() and (p / "calib").is_dir() else p
            found = sorted(q for q in root.rglob("*") if q.suffix.lower() in (".png", ".jpg", ".jpeg")
                           and ("pattern" in q.stem or q.parent == root)
                           and "calib" not in q.relative_to(root).parts[:-1])
            if not found:
                raise CliError(f"{p}: no frames in this folder")
            out += found
        else:
            out.append(p)
    return out


@app.command("measure")
def measure_cmd(
    frames: list[Path] = typer.Argument(..., help="pattern frame(s), or folders of them (a capture set: its scenes)"),
    system: Path = typer.Option(..., "--system", help="system.json from endo3d calibrate"),
    from_: Optional[str] = typer.Option(None, "--from", help="first point U,V (px), snapped to the line"),
    to: Optional[str] = typer.Option(None, "--to", help="second point U,V (px), snapped to the line"),
    polyp: bool = typer.Option(False, "--polyp", help="propose the polyp on the line and measure its base"),
    as_json: bool = typer.Option(False, "--json", help="one JSON object per frame on stdout"),
    overlay: Optional[Path] = typer.Option(None, "--overlay", help="folder for the overlays on the white frames "
                                           "(new, empty, or earlier overlays, replaced)"),
    max_snap_px: float = typer.Option(12.0, "--max-snap-px", min=0.5, max=200.0,
                                      help="farthest a point is snapped to the line (px)"),
) -> None:
    """Distances on the laser line (straight and along the surface) with their uncertainty, or refusals."""
    import json as _json

    from endo3d.io.images import read_image, write_png
    from endo3d.io.outputs import check_output_folder, staged_output
    from endo3d.io.system import load_system
    from endo3d.measure.overlay import draw_scale
    from endo3d.measure.pipeline import Ruler, RulerOptions
    from endo3d.measure.ruler import MeasureOptions, format_length

    refused_any = False
    lines: list[tuple[str, bool]] = []  # (text, to stdout) in frame order, printed once all is written
    pm = "+/-"  # the terminal may not print a ±
    with _errors():
        if not polyp and (from_ is None or to is None):
            raise CliError("measure: give --from U,V and --to U,V, or --polyp")
        sysf = load_system(system)
        size = tuple(sysf.image_size)
        a = _parse_uv(from_, "--from", size) if from_ else None
        b = _parse_uv(to, "--to", size) if to else None
        target = None
        if overlay is not None:
            target = check_output_folder(overlay, "measure", inputs=[*frames, system], option="--overlay")
        ruler = Ruler(sysf, RulerOptions(measure=MeasureOptions(max_snap_px=max_snap_px)), source=str(system))
        paths = _frames(frames)
        images = [(p, read_image(p)) for p in paths]  # read all first: a bad file stops before any output
        for p, img in images:
            ruler.check_frame(img, str(p))
        names = [f"{p.parent.name}_{p.stem}" for p in paths]
        if len(set(names)) != len(names):
            names = [f"{i:03d}_{n}" for i, n in enumerate(names)]
        with (staged_output(target) if target else _no_output()) as tmp, Reporter(err_console) as rep:
            rep.stage("measuring", total=len(images))
            for (p, img), name in zip(images, names):
                prof = ruler.profile(img, str(p))
                prop = ruler.polyp(prof) if polyp else None
                if polyp and (a is None or b is None):
                    m = prop.as_measurement()  # the size between the proposed base points
                else:
                    m = ruler.measure(prof, a, b)
                rec = {"frame": str(p), **m.to_json()}
                if prop is not None:
                    rec["polyp"] = {"found": prop.found, "reason": prop.reason, "size_mm": prop.size_mm,
                                    "uncertainty_mm": prop.uncertainty_mm, "height_mm": prop.height_mm,
                                    "base_from_px": prop.base_from_px, "base_to_px": prop.base_to_px}
                refused_any |= m.refused is not None
                if as_json:
                    lines.append((_json.dumps(rec), True))
                elif m.refused is None:
                    if m.along_surface_mm is not None:
                        al = format_length(m.along_surface_mm, m.along_uncertainty_mm, pm=pm)
                        along = f", along the surface {al}"
                    else:
                        along = f" (along the surface: {m.along_refused})" if m.along_refused else ""
                    lines.append((f"{p}: {format_length(m.distance_mm, m.uncertainty_mm, pm=pm)}{along}", True))
                else:
                    lines.append((f"{p}: refused: {m.refused}", False))
                if tmp is not None:
                    white = _white_next_to(p)
                    base = read_image(white) if white is not None else img
                    write_png(tmp / f"{name}_overlay.png", draw_scale(base, prof, m, prop))
                rep.advance(label=str(p))
    _print_lines(lines)
    if overlay:
        _say(f"wrote {overlay}")
    if refused_any:
        raise typer.Exit(1)


@contextmanager
def _no_output():
    yield None


def _print_lines(lines: list[tuple[str, bool]]) -> None:
    """The per-frame results, once the outputs are in place: results on stdout, refusals on stderr."""
    for text, to_stdout in lines:
        if to_stdout:
            print(text)
        else:
            _say(text)


def _white_next_to(p: Path) -> Path | None:
    """The white-light frame next to a pattern frame (``pattern.png`` -> ``white.png``, ``NN_pattern`` -> ``NN_white``)."""
    if p.stem == "pattern":
        q = p.with_name("white" + p.suffix)
    elif p.stem.endswith("_pattern"):
        q = p.with_name(p.stem[: -len("pattern")] + "white" + p.suffix)
    else:
        return None
    return q if q.exists() else None


@app.command()
def reconstruct(
    frames: list[Path] = typer.Argument(..., help="pattern frames (PNG/JPEG) or folders of them (a capture set: "
                                        "its scenes)"),
    system: Path = typer.Option(..., "--system", help="system.json of a coded pattern (endo3d calibrate)"),
    pattern: Optional[str] = typer.Option(None, "--pattern", help=f"{PATTERN_HELP} (default: the calibration's "
                                          "pattern, if built in)"),
    out: Path = typer.Option(Path("reconstruction"), "-o", "--out", help="output folder (new, empty, or an earlier "
                             "reconstruction, whose files are replaced)"),
    dense: bool = typer.Option(True, "--dense/--no-dense", help="dense depth map between the stripes"),
    mesh: bool = typer.Option(True, "--mesh/--no-mesh", help="surface mesh textured with the white frame"),
    as_json: bool = typer.Option(False, "--json", help="one JSON summary line per frame on stdout"),
    min_confidence: float = typer.Option(0.5, "--min-confidence", help="keep only points of at least this "
                                         "confidence (the probability that a point lies within 0.5 mm of the "
                                         "surface), 0.5-1"),
) -> None:
    """3D point clouds (PLY with stripe id and confidence), dense depth maps and meshes of pattern frames."""
    import json as _json

    from endo3d.io.images import read_image, write_png
    from endo3d.io.outputs import check_output_folder, staged_output
    from endo3d.io.pattern_files import resolve_pattern
    from endo3d.io.ply import write_mesh_ply, write_point_cloud_ply
    from endo3d.io.system import load_system
    from endo3d.reconstruct.dense import depth_picture_with_bar, mesh_from_depth
    from endo3d.reconstruct.pipeline import ReconstructOptions, Reconstructor

    refused_any = False
    lines: list[tuple[str, bool]] = []
    with _errors():
        if not 0.5 <= min_confidence <= 1.0:
            raise CliError(f"--min-confidence: {min_confidence:g} is outside 0.5-1 (below 0.5 a point is more "
                           "likely off than on the surface)")
        sysf = load_system(system)
        pat = resolve_pattern(pattern or sysf.pattern.name)
        target = check_output_folder(out, "reconstruct", inputs=[*frames, system, *_pattern_inputs(pattern)],
                                     option="-o")
        rec = Reconstructor(sysf, pat, ReconstructOptions(min_confidence=min_confidence), source=str(system))
        paths = _frames(frames)
        images = [(p, read_image(p)) for p in paths]  # read all first: a bad file stops before any output
        for p, img in images:
            rec.check_frame(img, str(p))
        names = [p.parent.name if p.stem == "pattern" else p.stem for p in paths]
        if len(set(names)) != len(names):
            names = [f"{i:03d}_{n}" for i, n in enumerate(names)]
        with staged_output(target) as tmp, Reporter(err_console) as rep:
            rep.stage("reconstructing", total=len(images))
            for (p, img), name in zip(images, names):
                r = rec.reconstruct(img, str(p))
                d = tmp / name
                d.mkdir()
                summary = {"frame": str(p), **r.summary()}
                if r.refused is None:
                    write_point_cloud_ply(d / "points.ply", r.points, stripe_id=r.stripe_id, confidence=r.confidence)
                    wp = _white_next_to(p)
                    white = read_image(wp) if wp is not None else None
                    if dense:
                        dd = rec.dense(r)
                        np.save(d / "depth.npy", dd.depth_mm)
                        write_png(d / "depth.png", depth_picture_with_bar(dd.depth_mm, tuple(sysf.depth_range_mm),
                                                                          dd.measured))
                        summary["dense_share"] = float(np.isfinite(dd.depth_mm).mean())
                        if mesh:
                            m = mesh_from_depth(rec.camera, dd.depth_mm, white)
                            write_mesh_ply(d / "mesh.ply", m.vertices, m.faces, m.colors)
                            summary["mesh_faces"] = int(m.faces.shape[0])
                else:
                    refused_any = True
                (d / "result.json").write_text(_json.dumps(summary, indent=2) + "\n")
                if as_json:
                    lines.append((_json.dumps(summary), True))
                elif r.refused is None:
                    lines.append((f"{p}: {summary['n_points']} points on {summary['n_stripes']} stripes "
                                  f"({100 * summary['identified_share']:.0f} % of the stripe points), depth "
                                  f"{summary['depth_mm'][0]:.1f}-{summary['depth_mm'][1]:.1f} mm", True))
                else:
                    lines.append((f"{p}: refused: {r.refused}", False))
                rep.advance(label=name)
    _print_lines(lines)
    _say(f"wrote {out}")
    if refused_any:
        raise typer.Exit(1)


@app.command("run")
def run_cmd(
    system: Path = typer.Option(..., "--system", help="system.json (endo3d calibrate): the ruler or a coded pattern"),
    source: str = typer.Option(..., "--source", help="video file (mp4/avi/mkv), capture device (0, /dev/video0), "
                               "folder of frames, or the simulator: sim or sim:fps=30,poses=8,drop=0.02,..."),
    out: Optional[Path] = typer.Option(Path("endo3d-run"), "-o", "--out", help="folder for results.jsonl, the "
                                       "annotated video and clouds/ (new, empty, or an earlier run with "
                                       "--overwrite)"),
    pattern: Optional[str] = typer.Option(None, "--pattern", help=f"coded pattern: {PATTERN_HELP} (default: the "
                                          "calibration's)"),
    phase: str = typer.Option("auto", "--phase", help="pattern frames: auto (laser energy), even or odd slots"),
    fps: Optional[float] = typer.Option(None, "--fps", min=1.0, max=240.0,
                                        help="frame rate of a folder, the simulator or a file without one"),
    pace: bool = typer.Option(True, "--pace/--no-pace", help="play files, folders and the simulator in real "
                              "time; --no-pace: as fast as possible, nothing dropped (offline)"),
    max_frames: int = typer.Option(0, "--max-frames", min=0, help="stop after this many frames (0: the end; "
                                   "the simulator and devices never end by themselves)"),
    video: bool = typer.Option(True, "--video/--no-video", help="write the annotated white-light video"),
    video_name: str = typer.Option("annotated.mp4", "--video-name", help="annotated.mp4, .mkv or .avi"),
    window: bool = typer.Option(False, "--window", help="show the annotated stream in a window"),
    clouds_every: int = typer.Option(0, "--clouds-every", min=0, help="write the points of every N-th "
                                     "processed pattern frame as PLY (0: none)"),
    workers: int = typer.Option(1, "--workers", min=1, max=8, help="workers processing pattern frames"),
    processes: bool = typer.Option(False, "--processes", help="each worker in a process of its own (the way to "
                                   "use several cores: --workers 2 --processes on two)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an earlier run's files in --out (its files "
                                   "only)"),
    sim_cache: Optional[Path] = typer.Option(None, "--sim-cache", help="keep the simulator's rendered "
                                             "camera path here (reused)"),
) -> None:
    """Live pipeline: pattern frames processed, white-light frames passed through with the overlays."""
    from endo3d.io.outputs import claim_folder
    from endo3d.io.pattern_files import resolve_pattern
    from endo3d.io.system import load_system
    from endo3d.video.alternation import AlternationOptions
    from endo3d.video.pipeline import LivePipeline, RunOptions
    from endo3d.video.process import make_processor
    from endo3d.video.sources import SIM_CACHE, SourceOptions, open_source

    with _errors():
        sysf = load_system(system)
        opts = RunOptions(out=out, video=video, video_name=video_name, window=window, clouds_every=clouds_every,
                          max_frames=max_frames, lossless=not pace, overwrite=overwrite, workers=workers,
                          processes=processes,
                          alternation=AlternationOptions(phase=phase))
        pat = resolve_pattern(pattern) if pattern else None
        source_path = [] if source == "sim" or source.startswith("sim:") or source.isdigit() else [Path(source)]
        inputs = [system, *source_path, *_pattern_inputs(pattern)]
        if sim_cache is not None:
            claim_folder(sim_cache, SIM_CACHE, inputs=inputs, option="--sim-cache", create=False)
        processor = make_processor(sysf, pat, source=str(system))
        pipe = LivePipeline(processor, opts, system_source=str(system))
        pipe.check_out(inputs)
        sopt = SourceOptions(fps=fps, pace=pace, size=(sysf.camera.width, sysf.camera.height),
                             pattern=pattern or sysf.pattern.name, cache_dir=sim_cache)
        with Reporter(err_console) as rep:
            started = False

            def rendered(done: int, total: int) -> None:  # called by the simulator only
                nonlocal started
                if not started:
                    rep.stage("rendering the simulator's camera path", total=total)
                    started = True
                rep.update(f"pose {done}", done=done)
            src = open_source(source, sopt, progress=rendered)

        def line(st) -> str:
            p = st.processing.percentile(50)
            return (f"{st.frames_in} frames in, {st.white_out} shown, {st.pattern_processed} pattern frames "
                    f"processed ({st.pattern_dropped} dropped, {st.held_back} held back)"
                    + (f", {p * 1e3:.1f} ms each" if p is not None else ""))
        with Reporter(err_console, interval_s=10.0) as rep:
            rep.stage("running")
            res = pipe.run(src, progress=lambda st: rep.update(line(st), done=st.frames_in))
        _say(line(res.stats))
    for note in pipe.notes:
        _say(f"note: {note}")
    s = res.stats.summary()
    pt = s["passthrough_ms"]["median"]
    _say(f"{res.reason}; passthrough {pt:.2f} ms median" if pt is not None else res.reason)
    for k, v in res.outputs.items():
        _say(f"{k}: {v}")
    if not res.ok:
        raise typer.Exit(1)


@app.command()
def bench(
    what: str = typer.Argument("all", help="which bench: all, sim (geometry and simulator), ruler, 3d, devices (the 3D "
                               "endoscope on devices drawn at random) or live"),
    quick: bool = typer.Option(False, "--quick", help="fewer runs, views, pairs and sizes (what CI runs)"),
    work: Path = typer.Option(Path("endo3d-bench"), "--work", help="work folder for the simulated sets (new, "
                              "empty, or an earlier bench's: reused)"),
    report: Optional[Path] = typer.Option(None, "--report", help="folder of the HTML report "
                                          "(default: WORK/report)"),
    json_out: Optional[Path] = typer.Option(None, "--json", help="also write the results as JSON (a new file, or "
                                            "an earlier bench's)"),
) -> None:
    """Accuracy, robustness and speed figures against the targets: one table, one HTML report."""
    from rich.table import Table

    from endo3d.bench.report import BENCH_KIND, bench_json, write_bench_report
    from endo3d.bench.sim import BenchResult, run_sim_bench
    import json as _json

    from endo3d.io.atomic import write_text_atomic
    from endo3d.io.outputs import check_output_file, check_output_folder, claim_folder, json_kind_is

    benches = ("ruler", "3d", "devices", "live", "sim")
    with _errors():
        if what not in ("all", *benches):
            raise CliError(f"bench: unknown bench {what!r}; choose all, {', '.join(benches)}")
        needs_work = what != "sim"
        if needs_work or report is None:
            claim_folder(work, "bench", option="--work", create=False)
        rep_target = None
        if report is not None or work.is_dir():  # else the report is new inside the new work folder
            rep_target = check_output_folder(report or work / "report", "bench", option="--report")
        if json_out is not None:
            check_output_file(json_out, "an endo3d bench file", json_kind_is(BENCH_KIND), option="--json")
        if needs_work or report is None:
            claim_folder(work, "bench", option="--work")
        res = BenchResult()
        with Reporter(err_console) as rep:
            def log(label: str) -> None:
                rep.stage(f"bench: {label}")
            if what in ("all", "ruler"):
                from endo3d.bench.ruler import run_ruler_bench
                res.extend(run_ruler_bench(work, quick=quick, progress=log))
            if what in ("all", "3d"):
                from endo3d.bench.threed import run_3d_bench
                res.extend(run_3d_bench(work, quick=quick, progress=log))
            if what in ("all", "devices"):
                from endo3d.bench.devices import run_devices_bench
                res.extend(run_devices_bench(work, quick=quick, progress=log))
            if what in ("all", "live"):
                from endo3d.bench.live import run_live_bench
                res.extend(run_live_bench(work, quick=quick, progress=log))
            if what in ("all", "sim"):
                res.extend(run_sim_bench(quick=quick, progress=log))
        title = f"endo3d bench {what} ({'quick' if quick else 'full'})"
        page = write_bench_report(res, rep_target or work / "report", title)
        if json_out:
            write_text_atomic(json_out, _json.dumps(bench_json(res, bench=what, quick=quick), indent=2,
                                                    allow_nan=False) + "\n")
    table = Table(title=title)
    for col in ("section", "what", "value", "unit", "target", "ok"):
        table.add_column(col)
    for r in res.rows:
        ok = "" if r.ok is None else ("yes" if r.ok else "NO")
        table.add_row(r.section, r.what, f"{r.value:.4g}", r.unit, r.target, ok)
    Console(width=200).print(table)
    _say(f"report: {page}")


@app.command()
def version() -> None:
    """Print the version."""
    print(__version__)


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        err_console.print("interrupted")
        sys.exit(130)


if __name__ == "__main__":
    main()
