"""endo3d: 3D and true millimetres for flexible endoscopy with a laser DOE projector and one camera.

The public API is flat: everything a researcher needs to calibrate a device, measure with the
ruler, reconstruct with the 3D endoscope and simulate devices is importable from here (see
``docs/api.md`` for a quickstart). The names are loaded on first use, so that ``import endo3d``
(and the command line's start-up) stays fast.

>>> import endo3d
>>> {"Camera", "Projector", "calibrate_system", "Ruler", "Reconstructor", "simulate"} <= set(endo3d.__all__)
True
>>> endo3d.Camera is endo3d.geometry.camera.Camera
True
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

#: public name -> (module, name in the module)
_PUBLIC = {
    # geometry: the one camera model and the one projector model
    "Camera": ("endo3d.geometry.camera", "Camera"),
    "Projector": ("endo3d.geometry.projector", "Projector"),
    # patterns
    "Pattern": ("endo3d.patterns.pattern", "Pattern"),
    "builtin_pattern": ("endo3d.patterns.builtin", "builtin_pattern"),
    "line_pattern": ("endo3d.patterns.builtin", "line_pattern"),
    # files
    "read_image": ("endo3d.io.images", "read_image"),
    "write_png": ("endo3d.io.images", "write_png"),
    "SystemFile": ("endo3d.io.system", "SystemFile"),
    "load_system": ("endo3d.io.system", "load_system"),
    "save_system": ("endo3d.io.system", "save_system"),
    "load_camera": ("endo3d.io.system", "load_camera"),
    "write_point_cloud_ply": ("endo3d.io.ply", "write_point_cloud_ply"),
    "write_mesh_ply": ("endo3d.io.ply", "write_mesh_ply"),
    "InputError": ("endo3d.io.errors", "InputError"),
    # calibration
    "CalibrateOptions": ("endo3d.calib.system", "CalibrateOptions"),
    "calibrate_system": ("endo3d.calib.system", "calibrate_system"),
    "calibrate_camera_only": ("endo3d.calib.system", "calibrate_camera_only"),
    # detection and decoding, frame by frame
    "LineDetectOptions": ("endo3d.detect.line", "LineDetectOptions"),
    "detect_line": ("endo3d.detect.line", "detect_line"),
    "StripeDetectOptions": ("endo3d.detect.stripes", "StripeDetectOptions"),
    "detect_stripes": ("endo3d.detect.stripes", "detect_stripes"),
    "CodedModel": ("endo3d.decode.stripes", "CodedModel"),
    "DecodeOptions": ("endo3d.decode.stripes", "DecodeOptions"),
    "decode_stripes": ("endo3d.decode.stripes", "decode_stripes"),
    # measuring (the ruler) and reconstructing (the 3D endoscope)
    "Ruler": ("endo3d.measure.pipeline", "Ruler"),
    "RulerOptions": ("endo3d.measure.pipeline", "RulerOptions"),
    "format_length": ("endo3d.measure.ruler", "format_length"),
    "Reconstructor": ("endo3d.reconstruct.pipeline", "Reconstructor"),
    "ReconstructOptions": ("endo3d.reconstruct.pipeline", "ReconstructOptions"),
    # the virtual endoscope
    "DeviceSpec": ("endo3d.sim.device", "DeviceSpec"),
    "default_device": ("endo3d.sim.device", "default_device"),
    "load_device": ("endo3d.sim.device", "load_device"),
    "Scene": ("endo3d.sim.scene", "Scene"),
    "render_pair": ("endo3d.sim.render", "render_pair"),
    "SimulateOptions": ("endo3d.sim.dataset", "SimulateOptions"),
    "simulate": ("endo3d.sim.dataset", "simulate_set"),
}

__all__ = sorted(_PUBLIC, key=str.lower) + ["__version__"]
_SUBPACKAGES = ("bench", "calib", "cli", "decode", "detect", "geometry", "io", "measure", "patterns", "reconstruct",
                "sim", "video")


def __getattr__(name: str):
    if name in _PUBLIC:
        module, attr = _PUBLIC[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value  # once loaded, a plain attribute
        return value
    if name in _SUBPACKAGES:
        return importlib.import_module(f"endo3d.{name}")
    raise AttributeError(f"module 'endo3d' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PUBLIC))
