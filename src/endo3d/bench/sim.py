"""Benchmark of the foundation: lens round trips, the simulator's accuracy against its geometry, render speed.

Speed is measured on one core (the process is pinned to one CPU, OpenCV to one thread; the numba
kernels are single-threaded), as medians of several runs after a warm-up.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from endo3d.geometry.camera import Camera
from endo3d.patterns import line_pattern
from endo3d.sim.boards import board_texture, camera_views, render_board
from endo3d.sim.dataset import DEFAULT_BOARD
from endo3d.sim.device import DeviceSpec, default_device
from endo3d.sim.presets import standard_scenes
from endo3d.sim.render import RenderOptions, render_pair
from endo3d.sim.scene import Plane, Scene
from endo3d.sim.truth import row_centroids, stripe_u_on_plane

CLEAN = RenderOptions(speckle=False, noise=False, quantize=False, vignetting=False, texture=False,
                      specular=False, ambient=False)


@dataclass
class BenchRow:
    section: str
    what: str
    value: float
    unit: str
    target: str = ""
    ok: bool | None = None


@dataclass
class BenchResult:
    """The rows of a bench table, and the data behind its plots (JSON-ready lists of dicts by name)."""

    rows: list[BenchRow] = field(default_factory=list)
    series: dict[str, list] = field(default_factory=dict)

    def extend(self, other: BenchResult) -> None:
        self.rows += other.rows
        self.series.update(other.series)

    def add(self, *a, **k) -> None:
        self.rows.append(BenchRow(*a, **k))


#: ``--quick`` (what CI runs, under 2 minutes): smaller sensors, these scenes, fewer views. The
#: full bench runs the default HD device on every scene of both presets.
QUICK_STANDARD = ("plane_30mm", "tilted_30deg", "lumen_across", "polyp_cap_2mm", "polyp_cap_8mm", "polyp_cap_22mm",
                  "polyp_lumen_13mm")
QUICK_ADVERSE = ("adverse_plane_30mm", "adverse_polyp_cap_8mm", "adverse_instrument")


def bench_device(quick: bool, width: int) -> DeviceSpec:
    """The default device; for ``--quick`` resampled to ``width`` (same lens and geometry)."""
    dev = default_device()
    if quick and width != dev.camera.width:
        dev = dev.scaled(width, round(width * dev.camera.height / dev.camera.width))
    return dev


def size_label(dev: DeviceSpec) -> str:
    """``HD`` for 1920x1080, else ``WxH``."""
    w, h = dev.camera.width, dev.camera.height
    return "HD" if (w, h) == (1920, 1080) else f"{w}x{h}"


@contextmanager
def cores(n: int) -> Iterator[None]:
    """Run the block on ``n`` CPUs (the first ones this process may use) with OpenCV on ``n`` threads,
    then restore both; for speed figures "on one core" (the numba kernels are single-threaded)."""
    import cv2

    threads = cv2.getNumThreads()
    allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    cv2.setNumThreads(n)
    if allowed is not None:
        os.sched_setaffinity(0, set(allowed[:n]))
    try:
        yield
    finally:
        cv2.setNumThreads(threads)
        if allowed is not None:
            os.sched_setaffinity(0, set(allowed))


def lens_round_trip_px(cam: Camera, step: int = 7) -> float:
    """Worst |project(unproject(uv)) - uv| over a grid of the whole image, corners included (px)."""
    u = np.unique(np.r_[np.arange(0, cam.width, step), cam.width - 1, -0.5, cam.width - 0.5])
    v = np.unique(np.r_[np.arange(0, cam.height, step), cam.height - 1, -0.5, cam.height - 0.5])
    uu, vv = np.meshgrid(u, v)
    uv = np.stack([uu.ravel(), vv.ravel()], -1)
    back, _ = cam.project(cam.unproject(uv))
    return float(np.nanmax(np.linalg.norm(back - uv, axis=1)))


def line_centre_error_px(device: DeviceSpec, depth_mm: float, tilt_deg: float = 0.0) -> tuple[float, float]:
    """RMS and max of (rendered line centre - geometric line position) on a noise-free plane (px)."""
    cam = device.camera_model()
    proj = device.projector_model(line_pattern())
    t = np.radians(tilt_deg)
    plane = Plane(point=(0.0, 0.0, depth_mm), normal=(0.0, np.sin(t), np.cos(t)))
    fr = render_pair(device, proj, Scene(name="p", primitives=(plane,)), np.random.default_rng(0), CLEAN, camera=cam)
    rows, cols = row_centroids(fr.pattern[..., 0] - device.sensor.black_level_dn, half=8)
    keep = (rows > 30) & (rows < cam.height - 30)
    rows, cols = rows[keep][::13], cols[keep][::13]
    err = np.array([c - stripe_u_on_plane(cam, proj, plane, 0.0, float(v), c) for v, c in zip(rows, cols)])
    err = err[np.isfinite(err)]
    return float(np.sqrt(np.mean(err ** 2))), float(np.max(np.abs(err)))


def _median_time(fn, runs: int) -> float:
    fn()  # warm-up (numba compile, caches)
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def run_sim_bench(quick: bool = False, progress=None) -> BenchResult:
    """The foundation's figures: round trips, line centre vs geometry, render time per HD frame."""
    res = BenchResult()
    dev = default_device()
    cam = dev.camera_model()
    step = lambda label: progress(label) if progress else None  # noqa: E731

    step("lens round trips")
    cams = {
        "default device fisheye 1920x1080": cam,
        "fisheye 1920x1080": Camera("fisheye", 1920, 1080, 929.43, 929.43, 959.5, 539.5,
                                    (-0.03, 0.01, -0.003, 0.0005)),
        "radtan strong barrel 1920x1080": Camera("radtan", 1920, 1080, 1089.0, 1089.0, 959.5, 539.5,
                                                 (-0.3, 0.1, 5e-4, -3e-4, -0.015)),
    }
    for name, c in cams.items():
        e = lens_round_trip_px(c, step=13 if quick else 5)
        fov = np.degrees(c.diagonal_fov_rad())
        res.add("geometry", f"round trip over the whole image, {name}, {fov:.0f} deg diagonal", e, "px",
                "< 0.001", e < 1e-3)

    step("line centre vs geometry")
    for z, tilt in ((20.0, 0.0), (30.0, 0.0), (50.0, 0.0), (30.0, 40.0)):
        rms, mx = line_centre_error_px(dev, z, tilt)
        res.add("simulator", f"line centre vs geometry, plane {z:.0f} mm tilt {tilt:.0f} deg (RMS / max {mx:.3f})",
                rms, "px", "<= 0.05", rms <= 0.05)

    step("render speed")
    with cores(1):
        t0 = time.perf_counter()
        _ = Camera(cam.model, cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, cam.dist).pixel_rays
        res.add("speed", "pixel rays of an HD camera (once per camera)", time.perf_counter() - t0, "s")
        proj = dev.projector_model(line_pattern())
        scenes = {s.name: s for s in standard_scenes(proj)}
        runs = 2 if quick else 5
        names = ["plane_30mm", "polyp_cap_8mm"] if quick else ["plane_30mm", "polyp_cap_8mm", "lumen_along",
                                                                "polyp_flat_4mm", "instrument"]
        rng = np.random.default_rng(0)
        for name in names:
            t = _median_time(lambda: render_pair(dev, proj, scenes[name], rng, camera=cam), runs) / 2
            res.add("speed", f"HD frame, {name} (pattern + white pair / 2)", t, "s", "<= 1.0", t <= 1.0)
        tex = board_texture(DEFAULT_BOARD)
        pose = camera_views(cam, DEFAULT_BOARD, 1, np.random.default_rng(1))[0]
        t = _median_time(lambda: render_board(dev, cam, DEFAULT_BOARD, tex, pose, rng), runs)
        res.add("speed", "HD calibration board view", t, "s", "<= 1.0", t <= 1.0)
    return res
