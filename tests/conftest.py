"""Shared fixtures: small simulated devices (the size does not matter for most checks)."""

from __future__ import annotations

import numpy as np
import pytest

from endo3d.sim.device import DeviceSpec, default_device, device_from_dict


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
    d = device_from_dict({
        "name": "other-radtan-green",
        "camera": {"model": "radtan", "width": 1280, "height": 720, "fx": 700.0, "fy": 702.0, "cx": 641.0,
                   "cy": 358.5, "dist": [-0.28, 0.09, 0.0008, -0.0005, -0.012]},
        "projector": {"rotvec_rad": [-0.02, 0.11, -0.03], "t_mm": [-3.2, 0.4, 0.2]},
        "laser": {"wavelength_nm": 520.0},
    })
    return d.scaled(640, 360)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)
