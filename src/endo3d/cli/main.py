"""The ``endo3d`` command line: a thin layer over the library (options objects, errors as one line)."""

from __future__ import annotations

import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

import typer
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
    """The main job on the virtual endoscope: simulate the default device and show what it captured."""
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
        (out / "demo.json").write_text(f'{{"version": 1, "generator": "endo3d {__version__} demo", "seed": {seed}}}\n')
    err_console.print(f"capture set: {path}\ncontact sheet: {sheet}\noverview: {overview}")


@app.command()
def bench(
    what: str = typer.Argument("all", help="which bench: all, or sim (geometry and simulator)"),
    quick: bool = typer.Option(False, "--quick", help="fewer runs and scenes (what CI runs)"),
    json_out: Optional[Path] = typer.Option(None, "--json", help="also write the results as JSON"),
) -> None:
    """Accuracy and speed figures against the targets, as a table."""
    import json as _json
    from dataclasses import asdict

    from rich.table import Table

    from endo3d.bench.sim import run_sim_bench

    with _errors():
        if what not in ("all", "sim"):
            raise CliError(f"bench: unknown bench {what!r}; choose all or sim")
        with err_console.status("benchmarking") as status:
            res = run_sim_bench(quick=quick, progress=lambda label: status.update(f"bench: {label}"))
    table = Table(title=f"endo3d bench ({'quick' if quick else 'full'})")
    for col in ("section", "what", "value", "unit", "target", "ok"):
        table.add_column(col)
    for r in res.rows:
        ok = "" if r.ok is None else ("yes" if r.ok else "NO")
        table.add_row(r.section, r.what, f"{r.value:.4g}", r.unit, r.target, ok)
    Console().print(table)
    if json_out:
        json_out.write_text(_json.dumps({"version": 1, "quick": quick, "rows": [asdict(r) for r in res.rows]},
                                        indent=2) + "\n")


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
