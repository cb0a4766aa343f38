"""Analytic scenes for the virtual endoscope and their ray casting.

A scene is a set of solid primitives made of tissue (or metal, for an instrument). Free space is
what lies outside every solid, so the first surface a ray meets is the smallest *entry* parameter over
the primitives: a polyp (a sphere) on a wall (a half-space) is ``min(t_wall, t_sphere)``; a colon lumen
is a cylinder whose *outside* is tissue. Every primitive returns its entry ``t`` (inf where it is not
hit) and the outward unit normal there. Scenes are pydantic models, so ``scene.json`` is validated on
load and documents the truth (a polyp's true base diameter, for example).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from endo3d.io.errors import InputError, check_file_version, read_json_object, validate_file_model
from endo3d.sim import _kernels as _k

SCENE_FILE_VERSION = 1
Vec3 = tuple[float, float, float]


class SceneError(InputError):
    """An invalid scene description; the message names the field."""


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", a, b)


def _norm(v: np.ndarray) -> np.ndarray:
    """Row norms of (N, 3), faster than np.linalg.norm for this shape."""
    return np.sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1] + v[..., 2] * v[..., 2])


def _rows(*vals) -> np.ndarray:
    """One row of the kernels' parameter table (float64, padded to ``_k.N_PARAMS``)."""
    flat = np.concatenate([np.ravel(np.asarray(v, dtype=np.float64)) for v in vals])
    row = np.zeros(_k.N_PARAMS)
    row[:flat.size] = flat
    return row


def _ellipsoid_row(centre, R: np.ndarray, radii) -> np.ndarray:
    radii = np.asarray(radii, dtype=np.float64)
    return _rows(centre, R, 1.0 / radii, [float(np.max(radii))])


def kernel_entry(kind: int, P: np.ndarray, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry of rays into one primitive of the kernels' table (``kind``, its rows ``P``): the scene
    caster on a scene of that primitive alone.

    Parameters
    ----------
    kind : int — a ``KIND_*`` of :mod:`endo3d.sim._kernels`
    P : (R, N_PARAMS) float64 — its parameter rows (a capsule's end spheres follow it)
    o : (3,), (1, 3) or (N, 3) float64, mm — ray origins (one for all, or one per ray)
    d : (N, 3) float64 — directions

    Returns
    -------
    t : (N,) float64 — ray parameter of the entry, inf where the ray misses
    normal : (N, 3) float64 — outward unit normal there, NaN where the ray misses
    """
    O = np.ascontiguousarray(np.asarray(o, dtype=np.float64).reshape(-1, 3))
    D = np.ascontiguousarray(np.asarray(d, dtype=np.float64).reshape(-1, 3))
    t = np.empty(D.shape[0])
    n = np.empty((D.shape[0], 3))
    if D.shape[0]:
        _k.cast_scene(O, D, np.array([kind], np.int64), np.zeros(1, np.int64), np.ascontiguousarray(P, np.float64),
                      np.empty((1, 1)), np.empty((1, 1, 3)), t, n, np.empty(D.shape[0], np.int64))
    return t, n


def _kernel_entry(prim, o: np.ndarray, d: np.ndarray):
    """``entry`` of a primitive with a numba kernel: (t (N,), normal (N, 3)), both float64."""
    return kernel_entry(*prim._kernel_table(), o, d)


class _Prim(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    material: Literal["tissue", "metal"] = "tissue"
    name: str = ""

    @staticmethod
    def _nonzero(v: Vec3, what: str = "") -> Vec3:
        """``v``, or ValueError when it has no direction (``what``: the field, for a model-wide check)."""
        if not math.hypot(*v) >= 1e-9:
            raise ValueError(f"{what + ': ' if what else ''}must be a non-zero vector, got {list(v)}")
        return v


class Plane(_Prim):
    """Half-space of tissue behind a plane. ``normal`` points into the tissue (away from the camera)."""

    type: Literal["plane"] = "plane"
    point: Vec3
    normal: Vec3

    @field_validator("normal")
    @classmethod
    def _n(cls, v):
        return cls._nonzero(v)

    def _kernel_table(self):
        return _k.KIND_PLANE, _rows(_unit(self.normal), self.point)[None, :]

    def entry(self, o: np.ndarray, d: np.ndarray):
        return _kernel_entry(self, o, d)

    def signed(self, X: np.ndarray) -> np.ndarray:
        """Signed distance, positive inside the tissue, mm."""
        return (X - np.asarray(self.point)) @ _unit(self.normal)


class Sphere(_Prim):
    """A solid ball (a spherical-cap polyp when its centre sits below a wall)."""

    type: Literal["sphere"] = "sphere"
    centre: Vec3
    radius_mm: float = Field(gt=0.05, le=100.0)

    def _kernel_table(self):
        return _k.KIND_ELLIPSOID, _ellipsoid_row(self.centre, np.eye(3), (self.radius_mm,) * 3)[None, :]

    def entry(self, o: np.ndarray, d: np.ndarray):
        return _kernel_entry(self, o, d)


class Ellipsoid(_Prim):
    """A solid ellipsoid with semi-axes ``radii_mm`` along the columns of ``rotation``'s matrix."""

    type: Literal["ellipsoid"] = "ellipsoid"
    centre: Vec3
    radii_mm: Vec3
    rotvec_rad: Vec3 = (0.0, 0.0, 0.0)

    @field_validator("radii_mm")
    @classmethod
    def _r(cls, v):
        if min(v) <= 0.05 or max(v) > 100:
            raise ValueError("semi-axes must be within 0.05-100 mm")
        return v

    def _R(self) -> np.ndarray:
        from endo3d.geometry.projector import rotation_from_rotvec
        return rotation_from_rotvec(np.asarray(self.rotvec_rad))

    def _kernel_table(self):
        return _k.KIND_ELLIPSOID, _ellipsoid_row(self.centre, self._R(), self.radii_mm)[None, :]

    def entry(self, o: np.ndarray, d: np.ndarray):
        return _kernel_entry(self, o, d)


class Lumen(_Prim):
    """A colon lumen: the tissue is *outside* an infinite cylinder (the camera is inside it)."""

    type: Literal["lumen"] = "lumen"
    axis_point: Vec3
    axis_dir: Vec3
    radius_mm: float = Field(gt=1.0, le=60.0)

    @field_validator("axis_dir")
    @classmethod
    def _a(cls, v):
        return cls._nonzero(v)

    def _radial(self, X: np.ndarray) -> np.ndarray:
        a = _unit(self.axis_dir)
        q = X - np.asarray(self.axis_point)
        return q - (q @ a)[..., None] * a

    def signed(self, X: np.ndarray) -> np.ndarray:
        return _norm(self._radial(X)) - self.radius_mm

    def _kernel_table(self):
        return _k.KIND_LUMEN, _rows(_unit(self.axis_dir), self.axis_point, [self.radius_mm])[None, :]

    def entry(self, o: np.ndarray, d: np.ndarray):
        return _kernel_entry(self, o, d)


class Bump(BaseModel):
    """A Gaussian bump of tissue on a host surface: height ``height_mm`` toward free space."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    centre: Vec3 = Field(description="a point on the host surface")
    height_mm: float = Field(gt=0.0, le=30.0)
    sigma_mm: float = Field(gt=0.1, le=30.0)

    @property
    def diameter_mm(self) -> float:
        """Base diameter, taken as 4 sigma (where the height falls to 13.5 %)."""
        return 4.0 * self.sigma_mm


class BumpyWall(_Prim):
    """A plane or lumen host whose surface carries Gaussian bumps (flat polyps, folds)."""

    type: Literal["bumpy"] = "bumpy"
    host: Union[Plane, Lumen] = Field(discriminator="type")
    bumps: tuple[Bump, ...]

    def _f(self, X: np.ndarray) -> np.ndarray:
        """Implicit function, positive inside the tissue, mm-like."""
        f = self.host.signed(X)
        for b in self.bumps:
            c = np.asarray(b.centre)
            if isinstance(self.host, Plane):
                n = _unit(self.host.normal)
                q = X - c
                q = q - (q @ n)[..., None] * n
            else:
                # distance along the wall: project X radially onto the cylinder
                rad = self.host._radial(X)
                rn = np.linalg.norm(rad, axis=-1, keepdims=True)
                Xs = X - rad + rad / np.maximum(rn, 1e-12) * self.host.radius_mm
                q = Xs - c
            f = f + b.height_mm * np.exp(-0.5 * _dot(q, q) / b.sigma_mm ** 2)
        return f

    def entry(self, o: np.ndarray, d: np.ndarray):
        host_kind, HP = self.host._kernel_table()
        BP = np.array([[*b.centre, b.height_mm, b.sigma_mm] for b in self.bumps], np.float64).reshape(-1, 5)
        SP = np.array([_ellipsoid_row(b.centre, np.eye(3), (math.sqrt((4.5 * b.sigma_mm) ** 2 + b.height_mm ** 2),) * 3)
                       for b in self.bumps]).reshape(-1, _k.N_PARAMS)
        O = np.ascontiguousarray(np.asarray(o, dtype=np.float64).reshape(-1, 3))
        D = np.ascontiguousarray(np.asarray(d, dtype=np.float64).reshape(-1, 3))
        t = np.empty(D.shape[0])
        n = np.empty((D.shape[0], 3))
        if D.shape[0]:
            _k.bumpy_entry(O, D, host_kind, HP, BP, SP, O.shape[0] == 1, t, n)
        return t, n


class StepEdge(_Prim):
    """A wall with a step: the part on the +``step_dir`` side is raised by ``height_mm`` toward the camera."""

    type: Literal["step"] = "step"
    point: Vec3
    normal: Vec3
    step_dir: Vec3
    height_mm: float = Field(gt=0.0, le=30.0)

    @model_validator(mode="after")
    def _directions(self) -> StepEdge:
        # the step runs across the wall: step_dir needs a part along the wall, off the normal
        self._nonzero(self.normal, "normal")
        n = _unit(self.normal)
        s = np.asarray(self.step_dir, dtype=np.float64)
        if not np.linalg.norm(s - (s @ n) * n) >= 1e-9 * max(1.0, float(np.linalg.norm(s))):
            raise ValueError("step_dir: must have a part along the wall (not parallel to normal), "
                             f"got {list(self.step_dir)}")
        return self

    def _kernel_table(self):
        n = _unit(self.normal)
        s = _unit(np.asarray(self.step_dir) - (np.asarray(self.step_dir) @ n) * n)
        p = np.asarray(self.point, dtype=np.float64)
        return _k.KIND_STEP, _rows(n, s, p, [self.height_mm], p - self.height_mm * n)[None, :]

    def entry(self, o: np.ndarray, d: np.ndarray):
        return _kernel_entry(self, o, d)


class Capsule(_Prim):
    """A solid capsule (an instrument's shaft with a rounded tip), usually ``material="metal"``."""

    type: Literal["capsule"] = "capsule"
    p0: Vec3
    p1: Vec3
    radius_mm: float = Field(gt=0.1, le=20.0)

    @model_validator(mode="after")
    def _length(self) -> Capsule:
        if not math.dist(self.p0, self.p1) >= 1e-6:
            raise ValueError(f"p1: must differ from p0 (a capsule has a length), got {list(self.p1)}")
        return self

    def _kernel_table(self):
        p0, p1 = np.asarray(self.p0, dtype=np.float64), np.asarray(self.p1, dtype=np.float64)
        L = float(np.linalg.norm(p1 - p0))
        a = (p1 - p0) / L
        main = _rows(p0, p1, a, [L, self.radius_mm], 0.5 * (p0 + p1), [0.0, 0.5 * L + self.radius_mm])
        r3 = (self.radius_mm,) * 3
        return _k.KIND_CAPSULE, np.stack([main, _ellipsoid_row(p0, np.eye(3), r3), _ellipsoid_row(p1, np.eye(3), r3)])

    def entry(self, o: np.ndarray, d: np.ndarray):
        return _kernel_entry(self, o, d)


Primitive = Annotated[Union[Plane, Sphere, Ellipsoid, Lumen, BumpyWall, StepEdge, Capsule], Field(discriminator="type")]


class Polyp(BaseModel):
    """Ground truth of a polyp: the primitive that makes it and its true size."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["cap", "ellipsoid", "gaussian"]
    diameter_mm: float = Field(gt=0.0, le=60.0, description="true base diameter along the pattern line")
    height_mm: float = Field(gt=0.0, le=60.0)
    base_centre: Vec3


class Scene(BaseModel):
    """A scene: its primitives, the truth about its polyps, and texture settings; ``scene.json``."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    version: int = SCENE_FILE_VERSION
    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")
    description: str = ""
    primitives: tuple[Primitive, ...] = Field(min_length=1)
    polyps: tuple[Polyp, ...] = ()
    wet: float = Field(0.15, ge=0.0, le=1.0, description="share of the surface with a liquid film (specular)")
    texture_seed: int = Field(0, ge=0)
    motion_blur_px: float = Field(0.0, ge=0.0, le=50.0)
    motion_angle_deg: float = Field(0.0, ge=-180.0, le=180.0)

    @field_validator("version")
    @classmethod
    def _version(cls, v):
        return check_file_version(v, SCENE_FILE_VERSION, "scene")

    @model_validator(mode="after")
    def _origin_free(self) -> Scene:
        # the endoscope tip must be in free space
        o = np.zeros((1, 3))
        for p in self.primitives:
            if isinstance(p, (Plane, Lumen)) and p.signed(o)[0] > 0:
                raise ValueError(f"primitives: the camera (origin) lies inside the tissue of {p.type} {p.name!r}")
        return self


class Hit(BaseModel):
    model_config = ConfigDict(arbitrary_types_allowed=True)
    t: np.ndarray  # (N,) ray parameter, inf where nothing
    normal: np.ndarray  # (N, 3) outward unit normal
    prim: np.ndarray  # (N,) index of the primitive hit, -1 where nothing


def cast_rays(scene: Scene, origin: np.ndarray, dirs: np.ndarray) -> Hit:
    """First surface hit by each ray.

    Parameters
    ----------
    scene : Scene
    origin : (3,) float64, mm
        Common origin of the rays (the camera or the projector centre), in free space.
    dirs : (N, 3) float64
        Unit directions.

    Returns
    -------
    Hit
        ``t`` (N,) distance in mm (inf for no hit), ``normal`` (N, 3), ``prim`` (N,) int.
    """
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    d = np.ascontiguousarray(np.asarray(dirs, dtype=np.float64).reshape(-1, 3))
    t = np.empty(d.shape[0])
    normal = np.empty(d.shape)
    prim = np.empty(d.shape[0], np.int32)
    cast_rays_into(scene, o, d, t, normal, prim)
    return Hit(t=t, normal=normal, prim=prim)


def _scene_table(scene: Scene, o: np.ndarray, d: np.ndarray):
    """The kernels' view of a scene: kinds (P,), parameter rows (P,), table (R, N_PARAMS), and the
    (t, normal) of the primitives without a kernel, stacked (K, N) and (K, N, 3)."""
    kinds, rows, tables, pre = [], [], [], []
    n_rows = 0
    for p in scene.primitives:
        if hasattr(p, "_kernel_table"):
            kind, P = p._kernel_table()
        else:
            kind, P = _k.KIND_PRE, _rows([len(pre)])[None, :]
            pre.append(p)
        kinds.append(kind)
        rows.append(n_rows)
        tables.append(P)
        n_rows += P.shape[0]
    if pre:
        ok = np.all(np.isfinite(d), axis=1)
        d_safe = np.where(ok[:, None], d, np.array([0.0, 0.0, 1.0]))
        hits = [p.entry(o, d_safe) for p in pre]
        pre_t = np.ascontiguousarray(np.stack([h[0] for h in hits]), dtype=np.float64)
        pre_n = np.ascontiguousarray(np.stack([np.asarray(h[1], dtype=np.float64) for h in hits]))
    else:
        pre_t, pre_n = np.empty((1, 1)), np.empty((1, 1, 3))
    return np.array(kinds, np.int64), np.array(rows, np.int64), np.concatenate(tables, 0), pre_t, pre_n


def cast_rays_into(scene: Scene, origin: np.ndarray, dirs: np.ndarray, t: np.ndarray, normal: np.ndarray,
                   prim: np.ndarray) -> None:
    """:func:`cast_rays` writing into given arrays: t (N,) float64, normal (N, 3) float64 or float32,
    prim (N,) int; ``dirs`` (N, 3) C-contiguous float64."""
    o = np.asarray(origin, dtype=np.float64).reshape(1, 3)
    kinds, rows, P, pre_t, pre_n = _scene_table(scene, o[0], dirs)
    if dirs.shape[0]:
        _k.cast_scene(o, dirs, kinds, rows, P, pre_t, pre_n, t, normal, prim)


def scene_from_dict(data: dict, source: str = "scene") -> Scene:
    """Validate a scene description; :class:`SceneError` naming the field on failure."""
    return validate_file_model(Scene, data, source, SceneError)


def load_scene(path: str | Path) -> Scene:
    """Read and validate ``scene.json`` (:class:`SceneError` naming the file and field)."""
    path = Path(path)
    data = read_json_object(path, SceneError)
    return scene_from_dict(data, str(path))
