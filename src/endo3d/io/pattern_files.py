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

import os
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from endo3d.io.errors import InputError, field_error, read_json_object, validate_file_model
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
    data = read_json_object(jpath, missing_hint="a pattern folder holds pattern.json and its image")
    pf = validate_file_model(PatternFile, data, str(jpath))
    if pf.version != PATTERN_FILE_VERSION:
        raise InputError(field_error(str(jpath), "version", f"unsupported pattern file version {pf.version}, "
                                     f"this endo3d reads version {PATTERN_FILE_VERSION}"))
    img = _pattern_image(jpath, pf.image)
    try:
        return Pattern(pf.name, img, pf.alpha_range, pf.beta_range, pf.wavelength_nm,
                       tuple(Stripe(**s.model_dump()) for s in pf.stripes))
    except ValueError as err:
        raise InputError(field_error(str(jpath), "", str(err))) from None


def _pattern_image(jpath: Path, name: str) -> np.ndarray:
    """The intensity image ``name`` of ``jpath``'s folder as (rows, cols) float32 in [0, 1].

    The name must stay inside the folder (a pattern folder is copied and moved whole).
    """
    rel = Path(name)
    if "\0" in name or rel.is_absolute() or ".." in rel.parts:
        raise InputError(field_error(str(jpath), "image", f"must name a file inside the pattern folder, got {name!r}"))
    ipath = jpath.parent / rel
    if ipath.suffix == ".npy":
        img = _read_npy(ipath, jpath)
        if img.ndim == 2 and not (np.all(np.isfinite(img)) and img.min() >= 0):
            raise InputError(f"{ipath}: intensities must be finite and non-negative")
    else:
        if not ipath.exists():
            raise InputError(f"{ipath}: no such file (named by {jpath})")
        raw = read_image(ipath)
        if raw.ndim != 2:
            raise InputError(f"{ipath}: a pattern image must be single-channel (grey)")
        img = raw.astype(np.float32) / (65535.0 if raw.dtype == np.uint16 else 255.0)
    if img.ndim != 2 or min(img.shape) < 2:
        raise InputError(f"{ipath}: a pattern image must be 2D and at least 2x2, got shape {img.shape}")
    return img


def _read_npy(ipath: Path, jpath: Path) -> np.ndarray:
    """A ``.npy`` array of real numbers as float32, its header checked against the file's size first
    (a damaged header may state any shape, and numpy would allocate it)."""
    fmt = np.lib.format
    try:
        with open(ipath, "rb") as f:
            version = fmt.read_magic(f)
            if version not in ((1, 0), (2, 0)):
                raise InputError(f"{ipath}: unsupported .npy format version {version}")
            read_header = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
            shape, fortran, dtype = read_header(f)
            if dtype.kind not in "biuf":
                raise InputError(f"{ipath}: a pattern array must hold real numbers, got dtype {dtype}")
            count = int(np.prod(shape, dtype=object))
            left = os.fstat(f.fileno()).st_size - f.tell()
            if count * dtype.itemsize != left:
                raise InputError(f"{ipath}: not a readable .npy array (its header states shape {shape}, "
                                 f"{count * dtype.itemsize} bytes; the file holds {left})")
            arr = np.fromfile(f, dtype=dtype, count=count)
    except FileNotFoundError:
        raise InputError(f"{ipath}: no such file (named by {jpath})") from None
    except InputError:
        raise
    except Exception as err:  # noqa: BLE001 - numpy parses the header with ast and tokenize: it raises theirs
        why = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise InputError(f"{ipath}: not a readable .npy array ({why})") from None
    return arr.reshape(shape, order="F" if fortran else "C").astype(np.float32)


def resolve_pattern(spec: str) -> Pattern:
    """A ``--pattern`` argument: a built-in name, or a pattern folder written by ``endo3d pattern export``."""
    if spec in BUILTIN:
        return builtin_pattern(spec)
    p = Path(spec)
    if p.exists():
        return load_pattern(p)
    raise InputError(f"pattern: {spec!r} is neither a built-in pattern ({', '.join(sorted(BUILTIN))}) "
                     "nor a pattern folder")
