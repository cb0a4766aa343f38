"""The exact synthetic ruler of the measure tests: a 640x480 camera, the light plane 5 mm beside it,
and the line's pixels on a surface found by marching along the projector's rays."""

from __future__ import annotations

import numpy as np

from endo3d.geometry.camera import Camera
from endo3d.geometry.projector import Projector
from endo3d.measure.profile import RulerModel

CAM = Camera("radtan", 640, 480, 500.0, 500.0, 319.5, 239.5, (-0.1, 0.01, 0.0, 0.0, 0.0))
PROJ = Projector.from_rotvec(np.array([0.0, -0.1651, 0.0]), np.array([5.0, 0.0, 0.0]))
MODEL = RulerModel(CAM, PROJ.stripe_surface(0.0), None, "surface", (15.0, 60.0), 0.0)


def line_on(surface_fn, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The light plane on a surface given as z = surface_fn(X) (X (n, 3), mm): its pixels (n, 2) by
    row, and their points (n, 3), mm, by exact projection (Newton steps along each ray)."""
    betas = np.linspace(-0.45, 0.45, n)
    d = PROJ.rays_cam(np.zeros(n), betas)
    t = np.full(n, 30.0)
    for _ in range(60):
        X = PROJ.centre_cam + t[:, None] * d
        t -= (X[:, 2] - surface_fn(X)) / d[:, 2]
    X = PROJ.centre_cam + t[:, None] * d
    uv, _ = CAM.project(X)
    order = np.argsort(uv[:, 1])
    return uv[order], X[order]
