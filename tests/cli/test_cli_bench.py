"""``endo3d bench --quick`` (what CI runs): every bench runs, the table, the JSON and the HTML report."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from endo3d.cli.main import app

runner = CliRunner()
pytestmark = pytest.mark.slow


def test_quick_bench_writes_the_table_json_and_report(tmp_path):
    out = tmp_path / "bench.json"
    r = runner.invoke(app, ["bench", "--quick", "--work", str(tmp_path / "w"), "--report", str(tmp_path / "rep"),
                            "--json", str(out)])
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    assert data["version"] == 1 and data["quick"] is True
    rows = {row["what"]: row for row in data["rows"]}
    sections = {row["section"] for row in data["rows"]}
    assert {"calibration", "distances", "polyps", "clinical", "3d direct", "3d random devices", "live", "geometry",
            "speed"} <= sections
    # the figures the quick bench can be trusted on, at its small sizes
    assert next(v for k, v in rows.items() if k.startswith("camera reprojection RMS"))["ok"]
    assert next(v for k, v in rows.items() if k.startswith("2-25 mm distances"))["ok"]
    assert next(v for k, v in rows.items() if k.startswith("clean scenes: well-positioned"))["ok"]
    live = [row for row in data["rows"] if row["section"] == "live"]
    assert any("passthrough" in row["what"] for row in live) and any("memory" in row["what"] for row in live)
    page = (tmp_path / "rep" / "index.html").read_text()
    for png in ("depth_error.png", "polyp_sizes.png", "3d_scenes.png", "live_throughput.png", "live_memory.png"):
        assert (tmp_path / "rep" / png).stat().st_size > 1000 and png in page
    assert "bench.json" in page and json.loads((tmp_path / "rep" / "bench.json").read_text())["rows"]
