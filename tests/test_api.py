"""The public API: ``from endo3d import ...`` gives the objects of the stage packages, loaded lazily."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

import endo3d


@pytest.mark.parametrize("name", sorted(set(endo3d.__all__) - {"__version__"}))
def test_every_public_name_is_its_stage_object(name):
    module, attr = endo3d._PUBLIC[name]
    assert getattr(endo3d, name) is getattr(importlib.import_module(module), attr)
    assert getattr(endo3d, name).__doc__  # documented


def test_the_names_the_quickstart_uses():
    from endo3d import Camera, Projector, Reconstructor, Ruler, calibrate_system, load_system, simulate  # noqa: F401


def test_importing_endo3d_loads_no_stage():
    code = "import sys, endo3d; print(sorted(m for m in sys.modules if m.startswith('endo3d.')))"
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    assert out.strip() == "[]"


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'Rulers'"):
        endo3d.Rulers  # noqa: B018
