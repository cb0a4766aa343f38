"""The bench's HTML report: the table against the targets, and the plots of the data behind it.

Written as one folder (``index.html``, ``bench.json`` and a PNG per plot), all or nothing; a plot
appears when its bench ran. Plots: the ruler's depth error per depth next to the seed's theoretical
error (eq. 2.12), distance errors against depth, polyp sizes against the 5/10/20 mm classes, the 3D
patterns' well-positioned points and coverage per scene, the live pipeline's throughput and memory.
"""

from __future__ import annotations

import html
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from endo3d import __version__
from endo3d.bench.sim import BenchResult
from endo3d.io.json_values import json_ready

REPORT_VERSION = 1
BENCH_KIND = "endo3d-bench"  # the "kind" of bench.json and of `endo3d bench --json` files


def _fig():
    """A figure and its axes (matplotlib's object API: no global pyplot state, nothing to close)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 3.8), dpi=110)
    return fig, fig.subplots()


def _save(fig, ax, path: Path, legend: dict | None = None, grid: bool = True) -> bool:
    """Legend (``legend``: its keyword arguments, None for none), grid, tight layout, PNG; True."""
    if legend is not None:
        ax.legend(**legend)
    if grid:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    return True


_LEGEND = {"fontsize": 8}


def _series_plot(key: str, legend: dict | None = _LEGEND, grid: bool = True, min_rows: int = 1):
    """A report plot of one series: ``draw(ax, rows)`` becomes ``plot(series, path) -> bool``, which
    draws the series ``key`` on a new figure and saves it (False, nothing written, where the bench
    did not make that series or it has fewer than ``min_rows`` rows)."""
    def wrap(draw):
        def plot(series: dict, path: Path) -> bool:
            rows = series.get(key)
            if not rows or len(rows) < min_rows:
                return False
            fig, ax = _fig()
            draw(ax, rows)
            return _save(fig, ax, path, legend, grid)
        plot.__name__ = plot.__qualname__ = draw.__name__
        return plot
    return wrap


def _plot_depth(series: dict, path: Path) -> bool:
    ruler, theory = series.get("ruler_depth"), series.get("ruler_theory") or series.get("3d_theory")
    three = series.get("3d_depth") or []
    if not theory or not (ruler or three):
        return False
    fig, ax = _fig()
    ax.plot([t["depth_mm"] for t in theory], [t["sigma_mm"] for t in theory], "k--",
            label="seed eq. 2.12, 0.1 px detection error")
    if ruler:
        ax.plot([m["depth_mm"] for m in ruler], [m["rms_mm"] for m in ruler], "o", color="tab:green",
                label="ruler: depth RMS per scene")
    for pattern, marker in (("direct", "s"), ("debruijn", "^")):
        pts = [m for m in three if m["pattern"] == pattern]
        if pts:
            ax.plot([m["depth_mm"] for m in pts], [m["rms_mm"] for m in pts], marker, mfc="none",
                    label=f"3D {pattern}: depth RMS per scene")
    ax.set(xlabel="depth (mm)", ylabel="depth error (mm)", title="Depth error against depth")
    return _save(fig, ax, path, _LEGEND)


@_series_plot("ruler_pairs")
def _plot_pairs(ax, pairs: list) -> None:
    z = np.array([p["depth_mm"] for p in pairs])
    e = np.array([p["measured_mm"] - p["true_mm"] for p in pairs])
    s = np.array([p["sigma_mm"] or np.nan for p in pairs])
    ax.scatter(z, e, s=6, alpha=0.6, label="measured - true")
    ax.scatter(z, 3 * s, s=3, color="tab:red", alpha=0.4, label="3 stated sigmas")
    ax.scatter(z, -3 * s, s=3, color="tab:red", alpha=0.4)
    ax.set(xlabel="depth of the scene (mm)", ylabel="distance error (mm)",
           title="Ruler: 2-25 mm distances, error against depth")


@_series_plot("polyps", grid=False)
def _plot_polyps(ax, polyps: list) -> None:
    for edge in (5.0, 10.0, 20.0):
        ax.axhline(edge, color="grey", lw=0.8, ls=":")
        ax.axvline(edge, color="grey", lw=0.8, ls=":")
    found = [p for p in polyps if p["measured_mm"] is not None]
    ax.errorbar([p["true_mm"] for p in found], [p["measured_mm"] for p in found],
                yerr=[p["sigma_mm"] for p in found], fmt="o", capsize=3, label="proposed size, 1 sigma")
    missed = [p["true_mm"] for p in polyps if p["measured_mm"] is None]
    if missed:
        ax.plot(missed, [0.5] * len(missed), "x", color="tab:red", label="not proposed")
    hi = max(25.0, max(p["true_mm"] for p in polyps) + 2)
    ax.plot([0, hi], [0, hi], "k-", lw=0.6)
    ax.set(xlim=(0, hi), ylim=(0, hi), xlabel="true size (mm)", ylabel="measured size (mm)",
           title="Polyp sizes against the 5 / 10 / 20 mm classes")


@_series_plot("3d_scenes", legend={"fontsize": 7, "loc": "lower left"}, grid=False)
def _plot_3d(ax, rows: list) -> None:
    patterns = sorted({r["pattern"] for r in rows})
    scenes = sorted({r["scene"] for r in rows})
    x = np.arange(len(scenes))
    w = 0.8 / len(patterns)
    for k, p in enumerate(patterns):
        by = {r["scene"]: r for r in rows if r["pattern"] == p}
        ax.bar(x + k * w, [100 * by[s]["coverage"] if s in by else 0 for s in scenes], w, alpha=0.35,
               label=f"{p}: coverage")
        ax.plot(x + k * w, [100 * by[s]["within"] if s in by else np.nan for s in scenes], "o",
                label=f"{p}: within 0.5 mm")
    ax.set_xticks(x + 0.4 - w / 2, scenes, rotation=70, fontsize=7)
    ax.set(ylabel="%", ylim=(0, 101), title="3D: well-positioned points and coverage per clean scene")


@_series_plot("reliability", legend={"fontsize": 7, "loc": "lower right"})
def _plot_reliability(ax, rows: list) -> None:
    for name in dict.fromkeys(r["set"] for r in rows):
        mine = [r for r in rows if r["set"] == name]
        n = np.array([r["count"] for r in mine], float)
        ax.plot([r["confidence"] for r in mine], [r["within"] for r in mine], "-", lw=0.8)
        ax.scatter([r["confidence"] for r in mine], [r["within"] for r in mine], s=8 + 40 * np.sqrt(n / n.max()),
                   label=name)
    ax.plot([0.5, 1.0], [0.5, 1.0], "k--", lw=0.8, label="perfectly calibrated")
    ax.set(xlim=(0.5, 1.0), ylim=(0.3, 1.01), xlabel="confidence (mean of the bin)",
           ylabel="share of the points within 0.5 mm", title="3D: reliability of the points' confidence "
           "(marker area: points in the bin)")


@_series_plot("live_throughput", grid=False)
def _plot_throughput(ax, rows: list) -> None:
    labels = [f"{r['kind']}\n{r['size']}" for r in rows]
    x = np.arange(len(rows))
    ax.bar(x - 0.2, [r["fps_1"] for r in rows], 0.4, label="one core")
    ax.bar(x + 0.2, [r["fps_2"] for r in rows], 0.4, label="two cores")
    ax.axhline(100, color="tab:red", ls="--", lw=0.8, label="25 frames/s with 4x headroom")
    ax.set_xticks(x, labels, fontsize=8)
    ax.set(ylabel="alternating stream (frames/s)", title="Live pipeline: sustained stream rate, nothing dropped")


@_series_plot("memory", min_rows=2)
def _plot_memory(ax, rows: list) -> None:
    for kind in dict.fromkeys(r.get("kind", "ruler") for r in rows):
        mine = [r for r in rows if r.get("kind", "ruler") == kind]
        ax.plot([r["frames"] / 25.0 / 60.0 for r in mine], [r["rss_mb"] for r in mine], label=kind)
    ax.set(xlabel="stream time at 25 frames/s (min)", ylabel="resident memory (MB)",
           title="Live pipeline: memory over a long run")


def bench_json(result: BenchResult, **extra) -> dict:
    """The bench's rows and series as a JSON-ready document (``bench.json``, ``endo3d bench --json``)."""
    return json_ready({"kind": BENCH_KIND, "version": REPORT_VERSION, "generator": f"endo3d {__version__}", **extra,
                       "rows": [asdict(r) for r in result.rows], "series": result.series})


PLOTS = (("depth_error.png", _plot_depth), ("distance_errors.png", _plot_pairs), ("polyp_sizes.png", _plot_polyps),
         ("3d_scenes.png", _plot_3d), ("3d_reliability.png", _plot_reliability), ("live_throughput.png", _plot_throughput),
         ("live_memory.png", _plot_memory))


def write_bench_report(result: BenchResult, out: str | Path, title: str = "endo3d bench") -> Path:
    """Write the report folder ``out``; returns its ``index.html``.

    Parameters
    ----------
    result : BenchResult
        The rows and series of one or more benches.
    out : path or OutputFolder
        The report's folder: new, empty, or an earlier bench report (replaced); see
        :func:`endo3d.io.outputs.check_output_folder`.
    title : str
    """
    from endo3d.io.outputs import as_output_folder, staged_output

    target = as_output_folder(out, "bench", option="--report")
    out = target.path
    with staged_output(target) as tmp:
        figs = [name for name, plot in PLOTS if plot(result.series, tmp / name)]
        rows = []
        for r in result.rows:
            ok = "" if r.ok is None else ("yes" if r.ok else "NO")
            cls = "" if r.ok is None else (' class="ok"' if r.ok else ' class="no"')
            rows.append(f"<tr{cls}><td>{html.escape(r.section)}</td><td>{html.escape(r.what)}</td>"
                        f"<td>{r.value:.4g}</td><td>{html.escape(r.unit)}</td><td>{html.escape(r.target)}</td>"
                        f"<td>{ok}</td></tr>")
        n_ok = sum(1 for r in result.rows if r.ok)
        n_no = sum(1 for r in result.rows if r.ok is False)
        page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1100px}}table{{border-collapse:collapse;font-size:13px}}
td,th{{border:1px solid #ccc;padding:3px 6px;text-align:left}}tr.ok td:last-child{{color:#070}}
tr.no td:last-child{{color:#b00;font-weight:bold}}img{{max-width:100%;margin:1em 0}}</style></head><body>
<h1>{html.escape(title)}</h1>
<p>endo3d {__version__}: {n_ok} targets met, {n_no} not met, {len(result.rows)} rows. Data: <a href="bench.json">bench.json</a>.</p>
{''.join(f'<img src="{f}" alt="{f}">' for f in figs)}
<table><tr><th>section</th><th>what</th><th>value</th><th>unit</th><th>target</th><th>ok</th></tr>
{chr(10).join(rows)}
</table></body></html>
"""
        (tmp / "index.html").write_text(page, encoding="utf-8")
        (tmp / "bench.json").write_text(json.dumps(bench_json(result), indent=1, allow_nan=False) + "\n")
    return out / "index.html"
