"""Scene presets of the virtual endoscope: ``standard`` (the clinical geometry) and ``adverse`` (bad visual conditions).

Scenes are placed with the device's projector so that the pattern's central stripe crosses the
polyps, as an endoscopist aims the ruler's line across the lesion: the scenes then work for any
device (other baselines, poses, lenses) and any pattern.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from endo3d.geometry.projector import Projector, rotation_from_rotvec, rotvec_from_rotation
from endo3d.sim.render import RenderOptions
from endo3d.sim.scene import (Bump, BumpyWall, Capsule, Ellipsoid, Lumen, Plane, Polyp, Scene, Sphere,
                              StepEdge, cast_rays)

PRESETS = ("standard", "adverse")


@dataclass(frozen=True)
class SceneJob:
    """A scene and how to render it."""

    scene: Scene
    options: RenderOptions = field(default_factory=RenderOptions)
    speckle_contrast: float | None = None


def _tilted_normal(tilt_deg: float, axis_deg: float) -> np.ndarray:
    """Normal (into the tissue) of a wall facing the camera, tilted by ``tilt_deg`` about an in-image axis."""
    a = np.radians(axis_deg)
    rv = np.radians(tilt_deg) * np.array([np.cos(a), np.sin(a), 0.0])
    return rotation_from_rotvec(rv) @ np.array([0.0, 0.0, 1.0])


def _stripe_alpha(projector: Projector) -> float:
    st = projector.pattern.stripes if projector.pattern is not None else ()
    return st[len(st) // 2].alpha if st else 0.0


def line_point(projector: Projector, host, beta: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Where the central stripe's ray at ``beta`` meets a host surface, and the line's direction there.

    Returns (point (3,), unit direction (3,) of the lit line on the surface).
    """
    a = _stripe_alpha(projector)
    scene = Scene(name="host", primitives=(host,))
    pts = []
    for b in (beta - 0.01, beta, beta + 0.01):
        d = projector.rays_cam(np.array([a]), np.array([b]))
        h = cast_rays(scene, projector.centre_cam, d)
        if not np.isfinite(h.t[0]):
            raise ValueError("the pattern's line misses the host surface of this scene")
        pts.append(projector.centre_cam + h.t[0] * d[0])
    direction = pts[2] - pts[0]
    return pts[1], direction / np.linalg.norm(direction)


def _frontal(depth: float, tilt: float = 0.0, axis: float = 0.0, name: str = "wall") -> Plane:
    return Plane(point=(0.0, 0.0, depth), normal=tuple(_tilted_normal(tilt, axis)), name=name)


def _chord_along_line(projector: Projector, host, sphere: Sphere) -> float:
    """True extent of a polyp along the line: the chord between the first and last lit wall points inside it.

    On a flat wall this is the base diameter; on the lumen's concave wall the sphere meets the wall
    in a smaller curve, so the truth is computed, not taken from the flat-wall formula.
    """
    a = _stripe_alpha(projector)
    betas = np.linspace(-0.7, 0.7, 28001)
    d = projector.rays_cam(np.full(betas.size, a), betas)
    ok = np.isfinite(d).all(axis=1)
    h = cast_rays(Scene(name="host", primitives=(host,)), projector.centre_cam, d[ok])
    X = projector.centre_cam + h.t[:, None] * d[ok]
    inside = np.nonzero(np.isfinite(h.t) & (np.linalg.norm(X - np.asarray(sphere.centre), axis=1) < sphere.radius_mm))[0]
    return float(np.linalg.norm(X[inside[-1]] - X[inside[0]])) if inside.size >= 2 else 0.0


def _cap_on(host, projector: Projector, beta: float, diameter: float, height_ratio: float, name: str):
    """A spherical-cap polyp of nominal base ``diameter`` on a host, centred under the line."""
    p, _ = line_point(projector, host, beta)
    a = diameter / 2
    h = height_ratio * a
    rho = (a * a + h * h) / (2 * h)
    e = rho - h
    n_out = _outward_normal(host, p)
    c = p - e * n_out
    sphere = Sphere(centre=tuple(c), radius_mm=rho, name=name)
    true_d = _chord_along_line(projector, host, sphere) if isinstance(host, Lumen) else diameter
    return sphere, Polyp(kind="cap", diameter_mm=round(true_d, 4), height_mm=h, base_centre=tuple(p))


def _outward_normal(host, p: np.ndarray) -> np.ndarray:
    """Unit normal of a host surface at p, toward free space."""
    if isinstance(host, Plane):
        n = np.asarray(host.normal, float)
        return -n / np.linalg.norm(n)
    rad = host._radial(p[None, :])[0]
    return -rad / np.linalg.norm(rad)


def _ellipsoid_on(host: Plane, projector: Projector, beta: float, diameter: float, across: float, height: float, name: str):
    p, line_dir = line_point(projector, host, beta)
    n_out = _outward_normal(host, p)
    u = line_dir - (line_dir @ n_out) * n_out
    u /= np.linalg.norm(u)
    w = np.cross(n_out, u)
    R = np.stack([u, w, n_out], axis=1)  # columns: along the line, across, normal
    rv = rotvec_from_rotation(R)
    ell = Ellipsoid(centre=tuple(p), radii_mm=(diameter / 2, across / 2, height), rotvec_rad=tuple(rv), name=name)
    return ell, Polyp(kind="ellipsoid", diameter_mm=diameter, height_mm=height, base_centre=tuple(p))


def _bump_on(host, projector: Projector, beta: float, diameter: float, height: float, name: str):
    p, _ = line_point(projector, host, beta)
    bump = Bump(centre=tuple(p), height_mm=height, sigma_mm=diameter / 4)
    wall = BumpyWall(host=host, bumps=(bump,), name=name)
    return wall, Polyp(kind="gaussian", diameter_mm=diameter, height_mm=height, base_centre=tuple(p))


def standard_scenes(projector: Projector) -> list[Scene]:
    """The standard preset: planes 15-60 mm, tilted walls up to 60 degrees, colon lumen along and across,
    polyps of 2-25 mm (caps, ellipsoids, Gaussian bumps) on walls and on the lumen, a step edge, an instrument."""
    sc: list[Scene] = []
    for z in (15, 30, 45, 60):
        sc.append(Scene(name=f"plane_{z}mm", description=f"frontal wall at {z} mm",
                        primitives=(_frontal(float(z)),), texture_seed=z))
    sc.append(Scene(name="tilted_30deg", description="wall at 30 mm tilted 30 degrees (depth changes along the line)",
                    primitives=(_frontal(30.0, 30.0, 0.0),), texture_seed=101))
    sc.append(Scene(name="tilted_60deg", description="wall at 30 mm tilted 60 degrees along the line",
                    primitives=(_frontal(30.0, 60.0, 0.0),), texture_seed=102))
    sc.append(Scene(name="tilted_45deg_oblique", description="wall at 25 mm tilted 45 degrees about an oblique axis",
                    primitives=(_frontal(25.0, 45.0, 35.0),), texture_seed=103))
    along = Lumen(axis_point=(3.0, -2.0, 0.0), axis_dir=(0.05, 0.12, 1.0), radius_mm=14.0, name="lumen")
    sc.append(Scene(name="lumen_along", description="colon lumen (radius 14 mm) seen along its axis",
                    primitives=(along,), texture_seed=104))
    across = Lumen(axis_point=(0.0, 0.0, 10.0), axis_dir=(1.0, 0.0, 0.1), radius_mm=18.0, name="lumen")
    sc.append(Scene(name="lumen_across", description="colon lumen (radius 18 mm) seen across its axis, wall at 28 mm",
                    primitives=(across,), texture_seed=105))

    wall = _frontal(25.0, 20.0, 10.0)
    polyp, truth = _cap_on(wall, projector, 0.05, 8.0, 0.6, "polyp")
    sc.append(Scene(name="polyp_cap_8mm", description="8 mm sessile polyp (spherical cap) on a wall at 25 mm",
                    primitives=(wall, polyp), polyps=(truth,), texture_seed=106))
    wall = _frontal(18.0, 10.0, 80.0)
    polyp, truth = _cap_on(wall, projector, -0.05, 2.5, 0.5, "polyp")
    sc.append(Scene(name="polyp_cap_2mm", description="2.5 mm diminutive polyp on a wall at 18 mm",
                    primitives=(wall, polyp), polyps=(truth,), texture_seed=107))
    wall = _frontal(45.0, 15.0, 0.0)
    polyp, truth = _cap_on(wall, projector, 0.0, 22.0, 0.45, "polyp")
    sc.append(Scene(name="polyp_cap_22mm", description="22 mm large polyp on a wall at 45 mm",
                    primitives=(wall, polyp), polyps=(truth,), texture_seed=108))
    wall = _frontal(35.0, 25.0, 0.0)
    polyp, truth = _ellipsoid_on(wall, projector, 0.0, 12.0, 9.0, 4.5, "polyp")
    sc.append(Scene(name="polyp_ellipsoid_12mm", description="12 x 9 mm ellipsoidal polyp on a tilted wall at 35 mm",
                    primitives=(wall, polyp), polyps=(truth,), texture_seed=109))
    wall = _frontal(22.0, 15.0, 45.0)
    bumpy, truth = _bump_on(wall, projector, 0.0, 4.0, 1.0, "wall")
    sc.append(Scene(name="polyp_flat_4mm", description="4 mm flat (Gaussian) lesion on a wall at 22 mm",
                    primitives=(bumpy,), polyps=(truth,), texture_seed=110))
    polyp, truth = _cap_on(across, projector, 0.1, 14.0, 0.6, "polyp")
    sc.append(Scene(name="polyp_lumen_13mm", description="13 mm polyp on the lumen wall, seen across the axis",
                    primitives=(across, polyp), polyps=(truth,), texture_seed=111))
    bumpy, truth = _bump_on(along, projector, -0.3, 7.0, 2.0, "lumen")
    sc.append(Scene(name="polyp_lumen_flat_7mm", description="7 mm flat lesion on the lumen wall, seen along the axis",
                    primitives=(bumpy,), polyps=(truth,), texture_seed=112))
    sc.append(Scene(name="step_edge", description="wall at 32 mm with a 3 mm step across the line",
                    primitives=(StepEdge(point=(0.0, 0.0, 32.0), normal=(0.0, 0.0, 1.0), step_dir=(0.0, 1.0, 0.0),
                                         height_mm=3.0),), texture_seed=113))
    wall = _frontal(35.0, 10.0, 0.0)
    p, _ = line_point(projector, wall, 0.12)
    tip = p * (14.0 / p[2])
    shaft_end = tip + np.array([12.0, 16.0, -8.0])
    tool = Capsule(p0=tuple(tip), p1=tuple(shaft_end), radius_mm=1.2, material="metal", name="instrument")
    sc.append(Scene(name="instrument", description="biopsy forceps (metal, 2.4 mm) occluding the line in front of a wall",
                    primitives=(wall, tool), texture_seed=114))
    return sc


def adverse_jobs(projector: Projector) -> list[SceneJob]:
    """The adverse preset: the clinical scenes under strong speckle, specular highlights, liquid, an
    occluder, low signal-to-noise and motion blur."""
    jobs: list[SceneJob] = []
    base = {s.name: s for s in standard_scenes(projector)}
    picks = ["plane_30mm", "tilted_60deg", "lumen_along", "polyp_cap_8mm", "polyp_ellipsoid_12mm",
             "polyp_lumen_13mm", "polyp_flat_4mm", "instrument"]
    for i, name in enumerate(picks):
        s = base[name]
        prims = list(s.primitives)
        if name in ("polyp_cap_8mm", "plane_30mm"):
            # an instrument crossing the line
            wall = prims[0]
            p, _ = line_point(projector, wall, -0.1)
            tip = p * (12.0 / p[2])
            prims.append(Capsule(p0=tuple(tip), p1=tuple(tip + np.array([-14.0, 10.0, -6.0])), radius_mm=1.0,
                                 material="metal", name="occluder"))
        upd = dict(name=f"adverse_{name}", description=f"{s.description}; adverse conditions",
                   primitives=tuple(prims), wet=0.35,
                   motion_blur_px=6.0 if i % 3 == 1 else 0.0, motion_angle_deg=-90.0 + 30.0 * i)
        scene = Scene.model_validate({**s.model_dump(), **upd})
        opts = RenderOptions(speckle_contrast=0.9, specular_gain=3.0, liquid=0.05,
                             snr_scale=0.35 if i % 2 else 0.6)
        jobs.append(SceneJob(scene, opts))
    return jobs


def preset_jobs(preset: str, projector: Projector) -> list[SceneJob]:
    """Scenes and render options of a preset by name."""
    if preset == "standard":
        return [SceneJob(s) for s in standard_scenes(projector)]
    if preset == "adverse":
        return adverse_jobs(projector)
    raise ValueError(f"preset: unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
