"""The ``endo3d`` command line: a thin layer over the library (options objects, errors as one line)."""

from __future__ import annotations

import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

import typer
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from endo3d import __version__

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="endo3d: 3D and true millimetres for flexible endoscopy (laser DOE + one camera).")
pattern_app = typer.Typer(add_completion=False, no_args_is_help=True, help="Built-in patterns and pattern folders.")
app.add_typer(pattern_app, name="pattern")

err_console = Console(stderr=True)


class CliError(Exception):
    """An error to report as one line on stderr with a non-zero exit."""


@contextmanager
def _errors():
    """Turn the library's input errors into one clear line on stderr and exit status 2."""
    from pydantic import ValidationError

    from endo3d.io.errors import InputError
    try:
        yield
    except (InputError, CliError, ValidationError, FileExistsError) as err:
        err_console.print(f"[bold red]error:[/] {err}", highlight=False, soft_wrap=True)
        raise typer.Exit(2) from None
    except ValueError as err:  # validation errors of the geometry/pattern types name their field
        err_console.print(f"[bold red]error:[/] {err}", highlight=False, soft_wrap=True)
        raise typer.Exit(2) from None


def _progress() -> Progress:
    return Progress(TextColumn("{task.description:<34}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), TimeRemainingColumn(), console=err_console, transient=False)


def _simulate(out: Path, pattern: str, preset: str, seed: int, device: Optional[Path], scene: list[Path],
              overwrite: bool, n_camera: int, n_projector: int, charuco: int, only: list[str], width: int = 0) -> Path:
    from endo3d.io.pattern_files import resolve_pattern
    from endo3d.sim.dataset import SimulateOptions, simulate_set
    from endo3d.sim.device import default_device, load_device
    from endo3d.sim.presets import SceneJob
    from endo3d.sim.scene import load_scene

    dev = load_device(device) if device else default_device()
    if width:
        dev = dev.scaled(width, round(width * dev.camera.height / dev.camera.width))
    pat = resolve_pattern(pattern)
    extra = tuple(SceneJob(load_scene(p)) for p in scene)
    opts = SimulateOptions(preset=preset, seed=seed, n_camera_views=n_camera, n_projector_views=n_projector,
                           charuco_views=charuco, scenes=tuple(only), extra_scenes=extra, overwrite=overwrite)
    with _progress() as prog:
        task = None

        def cb(label: str, total: int) -> None:
            nonlocal task
            if task is None:
                task = prog.add_task("simulating", total=total)
            else:
                prog.update(task, advance=1, description=label)

        return simulate_set(out, dev, pat, opts, progress=cb)


@app.command()
def simulate(
    out: Path = typer.Option(..., "--out", "-o", help="folder of the capture set to write"),
    pattern: str = typer.Option("line", "--pattern", help="built-in pattern name (line, stripes) or a pattern folder"),
    preset: str = typer.Option("standard", "--preset", help="scene preset: standard or adverse"),
    seed: int = typer.Option(0, "--seed", min=0, help="random seed (same seed, same images)"),
    device: Optional[Path] = typer.Option(None, "--device", help="device.json of the device to simulate (default: the built-in HD endoscope)"),
    scene: list[Path] = typer.Option([], "--scene", help="extra scene.json to render (repeatable)"),
    only: list[str] = typer.Option([], "--only", help="render only these scenes of the preset (repeatable)"),
    camera_views: int = typer.Option(16, "--camera-views", min=0, max=200, help="number of camera calibration views"),
    projector_views: int = typer.Option(12, "--projector-views", min=0, max=200, help="number of board/pattern pairs"),
    charuco_views: int = typer.Option(0, "--charuco-views", min=0, max=200, help="extra ChArUco views (calib/camera_charuco)"),
    width: int = typer.Option(0, "--width", min=0, max=8192, help="resample the sensor to this width (0: the device's)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing set"),
) -> None:
    """Render a capture set of the virtual endoscope (calibration views, scenes, ground truth)."""
    with _errors():
        path = _simulate(out, pattern, preset, seed, device, scene, overwrite, camera_views, projector_views,
                         charuco_views, only, width)
    err_console.print(f"wrote {path}")


@pattern_app.command("export")
def pattern_export(
    name: str = typer.Argument(..., help="built-in pattern (line, stripes) or a pattern folder to copy"),
    out: Path = typer.Option(..., "--out", "-o", help="folder to write pattern.json and pattern.png into"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace a non-empty folder"),
) -> None:
    """Write a pattern folder (pattern.json + 16-bit PNG on the direction-cosine grid)."""
    from endo3d.io.pattern_files import export_pattern, resolve_pattern

    with _errors():
        path = export_pattern(resolve_pattern(name), out, overwrite=overwrite)
    err_console.print(f"wrote {path}")


@pattern_app.command("list")
def pattern_list() -> None:
    """List the built-in patterns."""
    from endo3d.patterns.builtin import BUILTIN

    for name, fn in BUILTIN.items():
        p = fn()
        print(f"{name}\t{len(p.stripes)} stripe(s)\t{p.wavelength_nm:.0f} nm\t{p.shape[1]}x{p.shape[0]} grid")


@app.command()
def demo(
    out: Path = typer.Option(Path("endo3d-demo"), "--out", "-o", help="folder for the demo's outputs"),
    seed: int = typer.Option(0, "--seed", min=0),
    width: int = typer.Option(0, "--width", min=0, max=8192, help="resample the sensor to this width (0: full HD)"),
) -> None:
    """The main job on the virtual endoscope: simulate, calibrate from the images, measure a polyp."""
    import json as _json

    from endo3d.calib.report import write_report
    from endo3d.calib.system import calibrate_system
    from endo3d.io.images import read_image, write_png
    from endo3d.io.system import save_system
    from endo3d.measure.overlay import draw_scale
    from endo3d.measure.pipeline import Ruler
    from endo3d.patterns import line_pattern
    from endo3d.sim.dataset import is_capture_set
    from endo3d.sim.sheet import contact_sheet, overview_figure

    with _errors():
        data = out / "data"
        if out.exists() and any(out.iterdir()) and not (out / "demo.json").exists():
            raise CliError(f"{out}: folder exists and is not an endo3d demo folder; choose another --out")
        out.mkdir(parents=True, exist_ok=True)
        path = _simulate(data, "line", "standard", seed, None, [], is_capture_set(data), 16, 12, 0, [], width)
        sheet = contact_sheet(path, out / "contact_sheet.png")
        overview = overview_figure(path, out / "overview.png")
        with err_console.status("calibrating from the calibration images") as status:
            cal = calibrate_system(path / "calib", line_pattern(), progress=lambda label: status.update(label))
        save_system(cal.system, out / "system.json")
        report = write_report(cal, out / "calibration_report")
        ruler = Ruler(cal.system)
        # ground truth is read here only to print it next to the measurement
        rows = []
        ov_dir = out / "overlays"
        ov_dir.mkdir(exist_ok=True)
        for d in sorted((path / "scenes").iterdir()):
            truth = _json.loads((d / "scene.json").read_text())
            if not truth.get("polyps"):
                continue
            prof = ruler.profile(read_image(d / "pattern.png"), str(d))
            prop = ruler.polyp(prof)
            m = prop.as_measurement() if prop.found else None
            write_png(ov_dir / f"{d.name}.png", draw_scale(read_image(d / "white.png"), prof, m, prop))
            rows.append((d.name, truth["polyps"][0]["diameter_mm"], prop))
        three_d = _demo_3d(out, seed, width)
        (out / "demo.json").write_text(_json.dumps({"version": 1, "generator": f"endo3d {__version__} demo",
                                                    "seed": seed}) + "\n")
    from rich.table import Table

    c = cal.camera
    err_console.print(f"camera calibrated from its own images: {c.model}, reprojection RMS {c.rms_px:.3f} px; laser: "
                      + ", ".join(f"{k} {v * 1e3:.0f} um" for k, v in cal.laser.heldout_rms_mm.items())
                      + f" held-out RMS (default {cal.laser.default_method})")
    table = Table(title="polyp sizes: measured on the line vs true")
    for col in ("scene", "true (mm)", "measured (mm)", "1 sigma (mm)", "note"):
        table.add_column(col)
    for name, true, p in rows:
        table.add_row(name, f"{true:g}", f"{p.size_mm:.2f}" if p.found else "-",
                      f"{p.uncertainty_mm:.2f}" if p.found else "-", "" if p.found else (p.reason or ""))
    Console(width=160).print(table)
    err_console.print(f"capture set: {path}\ncontact sheet: {sheet}\noverview: {overview}\n"
                      f"calibration: {out / 'system.json'} (report {report})\noverlays: {ov_dir}")
    err_console.print(three_d, highlight=False)


def _demo_3d(out: Path, seed: int, width: int) -> str:
    """The 3D endoscope's part of the demo: a colon with a polyp, reconstructed from one pattern frame."""
    from endo3d.calib.report import write_report
    from endo3d.calib.system import calibrate_system
    from endo3d.io.images import read_image
    from endo3d.io.ply import write_mesh_ply, write_point_cloud_ply
    from endo3d.io.system import save_system
    from endo3d.patterns import builtin_pattern
    from endo3d.patterns.coded import DEFAULT_3D_PATTERN
    from endo3d.reconstruct.dense import depth_figure, mesh_from_depth
    from endo3d.reconstruct.pipeline import Reconstructor
    from endo3d.sim.dataset import is_capture_set

    data = out / "data_3d"
    pat = builtin_pattern(DEFAULT_3D_PATTERN)
    # the dashes must span a few pixels: below 1280 px across they are too short to read
    w3 = 0 if width == 0 else max(width, 1280)
    path = _simulate(data, DEFAULT_3D_PATTERN, "standard", seed, None, [], is_capture_set(data), 16, 20, 0,
                     ["polyp_lumen_13mm"], w3)
    with err_console.status("calibrating every stripe of the 3D pattern") as status:
        cal = calibrate_system(path / "calib", pat, progress=lambda label: status.update(label))
    save_system(cal.system, out / "system_3d.json")
    write_report(cal, out / "calibration_report_3d")
    rec = Reconstructor(cal.system, pat)
    d = path / "scenes" / "polyp_lumen_13mm"
    r = rec.reconstruct(read_image(d / "pattern.png"), str(d))
    o = out / "reconstruction"
    o.mkdir(exist_ok=True)
    if r.refused:
        return f"3D: the colon frame was refused: {r.refused}"
    write_point_cloud_ply(o / "points.ply", r.points, stripe_id=r.stripe_id, confidence=r.confidence)
    dd = rec.dense(r)
    white = read_image(d / "white.png")
    m = mesh_from_depth(rec.camera, dd.depth_mm, white)
    write_mesh_ply(o / "mesh.ply", m.vertices, m.faces, m.colors)
    depth_figure(o / "depth.png", dd.depth_mm, tuple(cal.system.depth_range_mm), dd.measured,
                 title="colon with a 13 mm polyp: depth from one pattern frame (mm)")
    st = cal.stripes
    e = st.heldout_errors_mm.get(st.default_method)
    med = f"median {np.median(e) * 1e3:.0f} um, " if e is not None and len(e) else ""
    held = f"{st.default_method} model: {med}RMS {st.heldout_rms_mm[st.default_method] * 1e3:.0f} um"
    return (f"3D ({pat.name} pattern): {len(st.stripes)} stripes calibrated (held-out error, {held}); "
            f"{r.points.shape[0]} points on {np.unique(r.stripe_id).size} stripes from one frame, "
            f"{100 * np.isfinite(dd.depth_mm).mean():.0f} % of the image in the dense depth map\n"
            f"point cloud: {o / 'points.ply'}\nmesh: {o / 'mesh.ply'}\ndepth picture: {o / 'depth.png'}")


def _parse_uv(text: str, what: str) -> tuple[float, float]:
    try:
        u, v = (float(x) for x in text.split(","))
    except ValueError:
        raise CliError(f"{what}: expected U,V in pixels (e.g. 640,360), got {text!r}") from None
    return (u, v)


@app.command()
def calibrate(
    calib_dir: Path = typer.Argument(..., help="the calib/ folder of a capture set (board.json, camera/, projector/)"),
    pattern: str = typer.Option("line", "--pattern", help="built-in pattern name or pattern folder"),
    out: Path = typer.Option(Path("system.json"), "-o", "--out", help="calibration file to write"),
    report: Optional[Path] = typer.Option(None, "--report", help="folder for the HTML calibration report "
                                          "(default: next to the output, <name>_report/)"),
    fix_aspect_ratio: bool = typer.Option(False, "--fix-aspect-ratio", help="camera: fx = fy (OpenCV's flag)"),
) -> None:
    """Calibrate the camera, then the laser, from the images alone; write system.json and a report."""
    from endo3d.calib.camera import CameraCalibOptions
    from endo3d.calib.report import write_report
    from endo3d.calib.system import CalibrateOptions, calibrate_system
    from endo3d.io.pattern_files import resolve_pattern
    from endo3d.io.system import save_system

    with _errors():
        pat = resolve_pattern(pattern)
        opts = CalibrateOptions(camera=CameraCalibOptions(fix_aspect_ratio=fix_aspect_ratio))
        with err_console.status("calibrating") as status:
            res = calibrate_system(calib_dir, pat, opts, progress=lambda label: status.update(label))
        rep_dir = report or out.with_name(out.stem + "_report")
        rep = write_report(res, rep_dir)
        save_system(res.system, out)
    q = res.system.quality
    err_console.print(f"camera: {res.camera.model}, reprojection RMS {res.camera.rms_px:.3f} px over "
                      f"{len(res.camera.accepted)} views" + (f" ({len(res.camera.rejected)} rejected)" if res.camera.rejected else ""))
    for name, why in res.camera.rejected:
        err_console.print(f"  rejected view {name}: {why}")
    if hasattr(res, "laser"):
        held = ", ".join(f"{k} {v:.4f} mm" for k, v in res.laser.heldout_rms_mm.items())
        err_console.print(f"laser: {q['laser_pairs_used']}/{q['laser_pairs']} pairs, held-out triangulation RMS: "
                          f"{held}; default {res.laser.default_method} ({res.laser.surface_model} surface); depth "
                          f"range {res.laser.depth_range_mm[0]:.1f}-{res.laser.depth_range_mm[1]:.1f} mm")
    else:
        st = res.stripes
        held = ", ".join(f"{k} {v:.4f} mm" for k, v in st.heldout_rms_mm.items())
        err_console.print(f"stripes: {len(st.stripes)} calibrated from {q['stripe_pairs_used']}/{q['stripe_pairs']} "
                          f"pairs, held-out triangulation RMS: {held}; default {st.default_method}; depth range "
                          f"{st.depth_range_mm[0]:.1f}-{st.depth_range_mm[1]:.1f} mm")
    for w in res.system.warnings:
        err_console.print(f"[yellow]warning:[/] {w}", highlight=False)
    err_console.print(f"wrote {out} and {rep}")


def _frames(paths: list[Path]) -> list[Path]:
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            found = sorted(q for q in p.rglob("*") if q.suffix.lower() in (".png", ".jpg", ".jpeg")
                           and ("pattern" in q.stem or q.parent == p))
            if not found:
                raise CliError(f"{p}: no frames in this folder")
            out += found
        else:
            out.append(p)
    return out


@app.command("measure")
def measure_cmd(
    frames: list[Path] = typer.Argument(..., help="pattern frame(s), or folders of them"),
    system: Path = typer.Option(..., "--system", help="system.json from endo3d calibrate"),
    from_: Optional[str] = typer.Option(None, "--from", help="first point U,V (px), snapped to the line"),
    to: Optional[str] = typer.Option(None, "--to", help="second point U,V (px), snapped to the line"),
    polyp: bool = typer.Option(False, "--polyp", help="propose the polyp on the line and measure its base"),
    as_json: bool = typer.Option(False, "--json", help="one JSON object per frame on stdout"),
    overlay: Optional[Path] = typer.Option(None, "--overlay", help="folder for the overlays on the white frames"),
    max_snap_px: float = typer.Option(12.0, "--max-snap-px", min=0.5, max=200.0),
) -> None:
    """Distances on the laser line (straight and along the surface) with their uncertainty, or refusals."""
    import json as _json

    from endo3d.io.images import read_image, write_png
    from endo3d.io.system import load_system
    from endo3d.measure.overlay import draw_scale
    from endo3d.measure.pipeline import Ruler, RulerOptions
    from endo3d.measure.ruler import MeasureOptions

    refused_any = False
    with _errors():
        if not polyp and (from_ is None or to is None):
            raise CliError("measure: give --from U,V and --to U,V, or --polyp")
        a = _parse_uv(from_, "--from") if from_ else None
        b = _parse_uv(to, "--to") if to else None
        sysf = load_system(system)
        ruler = Ruler(sysf, RulerOptions(measure=MeasureOptions(max_snap_px=max_snap_px)), source=str(system))
        paths = _frames(frames)
        images = [(p, read_image(p)) for p in paths]  # read all first: a bad file stops before any output
        for p, img in images:
            ruler.check_frame(img, str(p))
        if overlay:
            overlay.mkdir(parents=True, exist_ok=True)
        for p, img in images:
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
                print(_json.dumps(rec))
            elif m.refused is None:
                along = f", along the surface {m.along_surface_mm:.2f} mm" if m.along_surface_mm is not None else ""
                print(f"{p}: {m.distance_mm:.2f} +/- {m.uncertainty_mm:.2f} mm{along}")
            else:
                err_console.print(f"{p}: refused: {m.refused}", highlight=False)
            if overlay:
                white = p.with_name("white" + p.suffix) if p.stem == "pattern" else None
                base = read_image(white) if white is not None and white.exists() else img
                write_png(overlay / f"{p.parent.name}_{p.stem}_overlay.png", draw_scale(base, prof, m, prop))
    if refused_any:
        raise typer.Exit(1)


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
    frames: list[Path] = typer.Argument(..., help="pattern frames (PNG/JPEG) or folders of them"),
    system: Path = typer.Option(..., "--system", help="system.json of a coded pattern (endo3d calibrate)"),
    pattern: Optional[str] = typer.Option(None, "--pattern", help="built-in pattern name or pattern folder "
                                          "(default: the calibration's pattern, if built in)"),
    out: Path = typer.Option(Path("reconstruction"), "-o", "--out", help="output folder (replaced as a whole)"),
    dense: bool = typer.Option(True, "--dense/--no-dense", help="dense depth map between the stripes"),
    mesh: bool = typer.Option(True, "--mesh/--no-mesh", help="surface mesh textured with the white frame"),
    as_json: bool = typer.Option(False, "--json", help="one JSON summary line per frame on stdout"),
) -> None:
    """3D point clouds (PLY with stripe id and confidence), dense depth maps and meshes of pattern frames."""
    import json as _json

    from endo3d.io.atomic import staged_folder
    from endo3d.io.images import read_image, write_png
    from endo3d.io.pattern_files import resolve_pattern
    from endo3d.io.ply import write_mesh_ply, write_point_cloud_ply
    from endo3d.io.system import load_system
    from endo3d.reconstruct.dense import depth_picture, mesh_from_depth
    from endo3d.reconstruct.pipeline import Reconstructor

    refused_any = False
    with _errors():
        sysf = load_system(system)
        pat = resolve_pattern(pattern or sysf.pattern.name)
        rec = Reconstructor(sysf, pat, source=str(system))
        paths = _frames(frames)
        images = [(p, read_image(p)) for p in paths]  # read all first: a bad file stops before any output
        for p, img in images:
            rec.check_frame(img, str(p))
        names = [p.parent.name if p.stem == "pattern" else p.stem for p in paths]
        if len(set(names)) != len(names):
            names = [f"{i:03d}_{n}" for i, n in enumerate(names)]
        with staged_folder(out) as tmp, Progress(console=err_console, transient=True) as prog:
            task = prog.add_task("reconstructing", total=len(images))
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
                        write_png(d / "depth.png", depth_picture(dd.depth_mm, tuple(sysf.depth_range_mm),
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
                    print(_json.dumps(summary))
                elif r.refused is None:
                    print(f"{p}: {summary['n_points']} points on {summary['n_stripes']} stripes "
                          f"({100 * summary['identified_share']:.0f} % of the stripe points), depth "
                          f"{summary['depth_mm'][0]:.1f}-{summary['depth_mm'][1]:.1f} mm")
                else:
                    err_console.print(f"{p}: refused: {r.refused}", highlight=False)
                prog.advance(task)
        err_console.print(f"wrote {out}")
    if refused_any:
        raise typer.Exit(1)


@app.command("run")
def run_cmd(
    system: Path = typer.Option(..., "--system", help="system.json (endo3d calibrate): the ruler or a coded pattern"),
    source: str = typer.Option(..., "--source", help="video file (mp4/avi/mkv), capture device (0, /dev/video0), "
                               "folder of frames, or the simulator: sim or sim:fps=30,poses=8,drop=0.02,..."),
    out: Optional[Path] = typer.Option(Path("endo3d-run"), "-o", "--out", help="folder for results.jsonl, the "
                                       "annotated video and clouds/"),
    pattern: Optional[str] = typer.Option(None, "--pattern", help="coded pattern (default: the calibration's)"),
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
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an earlier run's results in --out"),
    sim_cache: Optional[Path] = typer.Option(None, "--sim-cache", help="keep the simulator's rendered "
                                             "camera path here (reused)"),
) -> None:
    """Live pipeline: pattern frames processed, white-light frames passed through with the overlays."""
    from endo3d.io.pattern_files import resolve_pattern
    from endo3d.io.system import load_system
    from endo3d.video.alternation import AlternationOptions
    from endo3d.video.pipeline import LivePipeline, RunOptions
    from endo3d.video.process import make_processor
    from endo3d.video.sources import SourceOptions, open_source

    with _errors():
        sysf = load_system(system)
        opts = RunOptions(out=out, video=video, video_name=video_name, window=window, clouds_every=clouds_every,
                          max_frames=max_frames, lossless=not pace, overwrite=overwrite, workers=workers,
                          processes=processes,
                          alternation=AlternationOptions(phase=phase))
        pat = resolve_pattern(pattern) if pattern else None
        processor = make_processor(sysf, pat, source=str(system))
        sopt = SourceOptions(fps=fps, pace=pace, size=(sysf.camera.width, sysf.camera.height),
                             pattern=pattern or sysf.pattern.name, cache_dir=sim_cache)
        with _progress() as prog:
            task = prog.add_task("rendering the simulator's path", total=None)

            def rendered(done: int, total: int) -> None:
                prog.update(task, completed=done, total=total)
            src = open_source(source, sopt, progress=rendered)
            prog.remove_task(task)
        pipe = LivePipeline(processor, opts, system_source=str(system))
        from rich.live import Live

        def line(st) -> str:
            p = st.processing.percentile(50)
            return (f"{st.frames_in} frames in, {st.white_out} shown, {st.pattern_processed} pattern frames "
                    f"processed ({st.pattern_dropped} dropped, {st.held_back} held back)"
                    + (f", {p * 1e3:.1f} ms each" if p is not None else ""))
        with Live("starting", console=err_console, transient=True, refresh_per_second=4) as live:
            res = pipe.run(src, progress=lambda st: live.update(line(st)))
        err_console.print(line(res.stats), highlight=False)
    for note in pipe.notes:
        err_console.print(f"note: {note}", highlight=False)
    s = res.stats.summary()
    pt = s["passthrough_ms"]["median"]
    err_console.print(f"{res.reason}; passthrough {pt:.2f} ms median" if pt is not None else res.reason,
                      highlight=False)
    for k, v in res.outputs.items():
        err_console.print(f"{k}: {v}", highlight=False)
    if not res.ok:
        raise typer.Exit(1)


@app.command()
def bench(
    what: str = typer.Argument("all", help="which bench: all, sim (geometry and simulator), ruler, 3d or live"),
    quick: bool = typer.Option(False, "--quick", help="fewer runs, views, pairs and sizes (what CI runs)"),
    work: Path = typer.Option(Path("endo3d-bench"), "--work", help="folder for the simulated sets (reused)"),
    report: Optional[Path] = typer.Option(None, "--report", help="folder of the HTML report "
                                          "(default: WORK/report)"),
    json_out: Optional[Path] = typer.Option(None, "--json", help="also write the results as JSON"),
) -> None:
    """Accuracy, robustness and speed figures against the targets: one table, one HTML report."""
    import json as _json

    from rich.table import Table

    from endo3d.bench.report import bench_json, write_bench_report
    from endo3d.bench.sim import BenchResult, run_sim_bench

    benches = ("ruler", "3d", "live", "sim")
    with _errors():
        if what not in ("all", *benches):
            raise CliError(f"bench: unknown bench {what!r}; choose all, {', '.join(benches)}")
        res = BenchResult()
        with err_console.status("benchmarking") as status:
            def log(label: str) -> None:
                status.update(f"bench: {label}")
            if what in ("all", "ruler"):
                from endo3d.bench.ruler import run_ruler_bench
                res.extend(run_ruler_bench(work, quick=quick, progress=log))
            if what in ("all", "3d"):
                from endo3d.bench.threed import run_3d_bench
                res.extend(run_3d_bench(work, quick=quick, progress=log))
            if what in ("all", "live"):
                from endo3d.bench.live import run_live_bench
                res.extend(run_live_bench(work, quick=quick, progress=log))
            if what in ("all", "sim"):
                res.extend(run_sim_bench(quick=quick, progress=log))
        title = f"endo3d bench {what} ({'quick' if quick else 'full'})"
        page = write_bench_report(res, report or work / "report", title)
    table = Table(title=title)
    for col in ("section", "what", "value", "unit", "target", "ok"):
        table.add_column(col)
    for r in res.rows:
        ok = "" if r.ok is None else ("yes" if r.ok else "NO")
        table.add_row(r.section, r.what, f"{r.value:.4g}", r.unit, r.target, ok)
    Console(width=200).print(table)
    err_console.print(f"report: {page}", highlight=False)
    if json_out:
        json_out.write_text(_json.dumps(bench_json(res, bench=what, quick=quick), indent=2, allow_nan=False) + "\n")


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
