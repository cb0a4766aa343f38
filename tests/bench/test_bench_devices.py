"""``endo3d bench devices`` end to end on one small random device: simulated, calibrated from its own
images, reconstructed, and scored against its truth (the device's projector sits on the camera's -x
side: its stripes are named in the mirror of the design's order, which the score must not count as
wrong)."""

from __future__ import annotations

import numpy as np
import pytest

from endo3d.bench.devices import run_devices_bench


@pytest.mark.slow
def test_one_random_device_is_calibrated_and_reconstructed(tmp_path):
    res = run_devices_bench(tmp_path / "bench", quick=True, n_devices=1)
    dev = res.series["devices"][0]
    assert dev["calibrated"] and dev["name"].startswith("random-") and "--" in dev["name"]  # at -x
    s = dev["standard"]
    assert s["wrong_points"] == 0 and not s["refused"]
    assert s["coverage"] > 0.5 and s["within"] > 0.95
    assert dev["adverse"]["high_conf_2mm"] == 0
    rows = {r.what: r for r in res.rows}
    assert rows["devices calibrated from their own images"].ok
    assert np.isfinite(rows["clean coverage over the devices: worst (median)"].value)
