"""Shared fixtures: small simulated devices (the size does not matter for most checks), and two
systems calibrated from their simulated images (the ruler's line and the direct-coded stripes), made
once per test session."""

from __future__ import annotations

import numpy as np
import pytest

from endo3d.sim import device as sim_device
from endo3d.sim.device import DeviceSpec, default_device


@pytest.fixture(scope="session")
def hd_device() -> DeviceSpec:
    return default_device()


@pytest.fixture(scope="session")
def small_device() -> DeviceSpec:
    """The default device resampled to 480x270 (same lens and geometry)."""
    return default_device().scaled(480, 270)


@pytest.fixture(scope="session")
def other_device() -> DeviceSpec:
    """A different device: radtan lens, 1280x720 resampled to 640x360, 3.2 mm baseline, green 520 nm laser."""
    return sim_device.other_device().scaled(640, 360)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def _simulate_and_calibrate(root, pattern: str, width: int, projector_views: int, seed: int):
    """Simulate a capture set and calibrate it through the public API (the command line is tested on
    its own); the system and its report are written where ``endo3d calibrate -o`` would put them."""
    import endo3d
    from endo3d.calib.report import summary_lines, write_report

    dev = endo3d.default_device()
    dev = dev.scaled(width, round(width * dev.camera.height / dev.camera.width))
    pat = endo3d.builtin_pattern(pattern)
    s = endo3d.simulate(root / "S", dev, pat, endo3d.SimulateOptions(
        seed=seed, n_camera_views=12, n_projector_views=projector_views, scenes=("plane_30mm", "polyp_cap_8mm")))
    res = endo3d.calibrate_system(s / "calib", pat)
    sysj = endo3d.save_system(res.system, root / "system.json")
    write_report(res, root / "system_report")
    return root, s, sysj, "\n".join(summary_lines(res))


@pytest.fixture(scope="session")
def ruler_calibration(tmp_path_factory):
    """(root, capture set, system.json, calibrate's output) of the ruler at 960x540."""
    return _simulate_and_calibrate(tmp_path_factory.mktemp("ruler"), "line", 960, 9, 5)


@pytest.fixture(scope="session")
def small_coded_calibration(tmp_path_factory):
    """The same for the direct-coded pattern at 640x360 and 10 pairs (~13 s): a valid coded system
    for tests of the command line's checks and outputs, not of accuracy."""
    return _simulate_and_calibrate(tmp_path_factory.mktemp("threed_small"), "direct", 640, 10, 3)


@pytest.fixture(scope="session")
def coded_calibration(tmp_path_factory):
    """(root, capture set, system.json, calibrate's output) of the direct-coded pattern at 1280x720."""
    return _simulate_and_calibrate(tmp_path_factory.mktemp("threed"), "direct", 1280, 16, 3)


def _real_data_dir(*parts: str):
    """``shared/data/real/<parts>``: from $ENDO3D_SHARED (the shared folder, or its data/ or real/), or
    ../shared beside the clone; None when absent (CI has no shared folder)."""
    import os
    from pathlib import Path

    cands = []
    if os.environ.get("ENDO3D_SHARED"):
        env = Path(os.environ["ENDO3D_SHARED"])
        cands += [env / "data" / "real", env / "real", env]
    cands.append(Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real")
    for c in cands:
        if c.joinpath(*parts).exists():
            return c.joinpath(*parts)
    return None


@pytest.fixture(scope="session")
def real_data():
    """``real_data("opencv-left", "calib")``: a folder of the licensed real photographs, or the test skips."""
    def find(*parts: str):
        p = _real_data_dir(*parts)
        if p is None:
            pytest.skip(f"the real photographs (shared/data/real/{'/'.join(parts)}) are not here; set ENDO3D_SHARED")
        return p
    return find


@pytest.fixture(scope="session")
def coded_frames():
    """``coded_frames(width)``: {(device, pattern, scene): (pattern frame, laser weights, camera,
    projector, pattern)} for the default and the other device resampled to ``width``, both coded
    patterns, a tilted wall and a polyp on a wall (seed 7); rendered once per width."""
    from endo3d.detect.line import laser_weights_from_wavelength
    from endo3d.patterns import builtin_pattern
    from endo3d.sim.render import render_pair
    from endo3d.sim.scene import Plane, Scene, Sphere

    scenes = {
        "wall": Scene(name="wall", primitives=(Plane(point=(0.0, 0.0, 30.0), normal=(0.0, 0.2, 1.0)),)),
        "polyp": Scene(name="polyp", primitives=(Plane(point=(0.0, 0.0, 28.0), normal=(0.1, 0.0, 1.0)),
                                                 Sphere(centre=(1.0, 0.5, 29.5), radius_mm=4.0, name="polyp"))),
    }
    cache: dict[int, dict] = {}

    def frames(width: int) -> dict:
        if width not in cache:
            out = {}
            for dname, base in (("default", default_device()), ("other", sim_device.other_device())):
                dev = base.scaled(width, round(width * base.camera.height / base.camera.width))
                cam = dev.camera_model()
                w = laser_weights_from_wavelength(dev.laser.wavelength_nm)
                for pname in ("direct", "debruijn"):
                    pat = builtin_pattern(pname)
                    proj = dev.projector_model(pat)
                    for sname, scene in scenes.items():
                        img = render_pair(dev, proj, scene, np.random.default_rng(7), camera=cam).pattern
                        out[dname, pname, sname] = (img, w, cam, proj, pat)
            cache[width] = out
        return cache[width]
    return frames

