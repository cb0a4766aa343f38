"""Pattern folders: ``pattern.json`` plus its 16-bit PNG intensity image on the direction-cosine grid.

``pattern.json`` (version 1)::

    {"version": 1, "name": "line", "image": "pattern.png", "wavelength_nm": 650.0,
     "alpha_range": [-0.8, 0.8], "beta_range": [-0.58, 0.58],
     "stripes": [{"id": 0, "alpha": 0.0, "beta_min": -0.55, "beta_max": 0.55,
                  "sigma_alpha": 0.0012, "code": "continuous"}]}

The image's columns run over alpha and its rows over beta; the ranges give the direction cosines of
the first and last pixel centres. Intensity is the PNG value / 65535 (or a float32 ``.npy``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from endo3d.io.errors import InputError, format_validation_error
from endo3d.io.images import read_image, write_png
from endo3d.io.outputs import OutputFolder, as_output_folder, staged_output
from endo3d.patterns.builtin import BUILTIN, builtin_pattern
from endo3d.patterns.pattern import Pattern, Stripe

PATTERN_FILE_VERSION = 1


class StripeFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    id: int = Field(ge=0)
    alpha: float = Field(gt=-1.0, lt=1.0)
    beta_min: float = Field(gt=-1.0, lt=1.0)
    beta_max: float = Field(gt=-1.0, lt=1.0)
    sigma_alpha: float = Field(gt=0.0, lt=0.5)
    code: str = "continuous"
    period: float = Field(default=0.0, ge=0.0, lt=1.0)
    duty: float = Field(default=1.0, gt=0.0, le=1.0)
    phase: float = Field(default=0.0, gt=-1.0, lt=1.0)


class PatternFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    version: int
    name: str = Field(min_length=1)
    image: str = Field(min_length=1)
    wavelength_nm: float = Field(ge=200.0, le=2000.0)
    alpha_range: tuple[float, float]
    beta_range: tuple[float, float]
    stripes: list[StripeFile] = []


def pattern_to_file(pattern: Pattern, image_name: str = "pattern.png") -> PatternFile:
    return PatternFile(version=PATTERN_FILE_VERSION, name=pattern.name, image=image_name,
                       wavelength_nm=pattern.wavelength_nm, alpha_range=pattern.alpha_range,
                       beta_range=pattern.beta_range,
                       stripes=[StripeFile(**s.__dict__) for s in pattern.stripes])


def export_pattern(pattern: Pattern, out_dir: str | Path | OutputFolder, overwrite: bool = False) -> Path:
    """Write ``pattern.json`` and ``pattern.png`` into ``out_dir`` (all or nothing).

    ``out_dir`` is new, empty, or an earlier export (replaced only with ``overwrite``); see
    :func:`endo3d.io.outputs.check_output_folder`.
    """
    target = as_output_folder(out_dir, "pattern export", overwrite=overwrite, needs_overwrite=True)
    with staged_output(target) as tmp:
        img16 = np.clip(np.rint(pattern.image * 65535.0), 0, 65535).astype(np.uint16)
        write_png(tmp / "pattern.png", img16)
        (tmp / "pattern.json").write_text(pattern_to_file(pattern).model_dump_json(indent=2) + "\n")
    return target.path


def load_pattern(path: str | Path) -> Pattern:
    """Read a pattern folder (or its ``pattern.json``); :class:`InputError` naming the file and field."""
    path = Path(path)
    jpath = path / "pattern.json" if path.is_dir() else path
    try:
        data = json.loads(jpath.read_text())
    except FileNotFoundError:
        raise InputError(f"{jpath}: no such file (a pattern folder holds pattern.json and its image)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"{jpath}: not valid JSON ({err})") from None
    try:
        pf = PatternFile.model_validate(data)
    except ValidationError as err:
        raise InputError(format_validation_error(err, str(jpath))) from None
    if pf.version != PATTERN_FILE_VERSION:
        raise InputError(f"{jpath}: version: unsupported pattern file version {pf.version}, "
                         f"this endo3d reads version {PATTERN_FILE_VERSION}")
    ipath = jpath.parent / pf.image
    if ipath.suffix == ".npy":
        try:
            img = np.load(ipath, allow_pickle=False).astype(np.float32)
        except (OSError, ValueError) as err:
            raise InputError(f"{ipath}: not a readable .npy array ({err})") from None
    else:
        raw = read_image(ipath)
        if raw.ndim != 2:
            raise InputError(f"{ipath}: a pattern image must be single-channel (grey)")
        img = raw.astype(np.float32) / (65535.0 if raw.dtype == np.uint16 else 255.0)
    try:
        return Pattern(pf.name, img, pf.alpha_range, pf.beta_range, pf.wavelength_nm,
                       tuple(Stripe(**s.model_dump()) for s in pf.stripes))
    except ValueError as err:
        raise InputError(f"{jpath}: {err}") from None


def resolve_pattern(spec: str) -> Pattern:
    """A ``--pattern`` argument: a built-in name, or a pattern folder written by ``endo3d pattern export``."""
    if spec in BUILTIN:
        return builtin_pattern(spec)
    p = Path(spec)
    if p.exists():
        return load_pattern(p)
    raise InputError(f"pattern: {spec!r} is neither a built-in pattern ({', '.join(sorted(BUILTIN))}) "
                     "nor a pattern folder")
