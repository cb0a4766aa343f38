"""The camera model: OpenCV radial-tangential and OpenCV fisheye lenses.

One type, :class:`Camera`, is used everywhere in endo3d: by the simulator to cast rays, by the
calibration to hold its result, and by triangulation to lift pixels to rays.

Conventions (see ``docs/conventions.md``): camera frame x right, y down, z forward, millimetres.
Pixels are (u, v) = (column, row) with (0, 0) the centre of the top-left pixel. Images are arrays
(rows, cols).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Literal

import numpy as np

from endo3d.geometry._kernels import grid_rays

CameraModelName = Literal["radtan", "fisheye"]

#: Number of distortion coefficients of each model, in OpenCV's order.
N_DIST = {"radtan": 5, "fisheye": 4}

_NEWTON_ITERS = 30
#: Iterations of the safeguarded (Newton + bisection) inversion of the radial profile; bisection
#: alone needs ~55 to shrink [0, pi] to machine precision.
_BRACKET_ITERS = 100


@dataclass(frozen=True)
class Camera:
    """A central camera with an OpenCV lens model.

    Parameters
    ----------
    model : {"radtan", "fisheye"}
        ``"radtan"``: OpenCV's radial-tangential model, ``dist = (k1, k2, p1, p2, k3)``.
        ``"fisheye"``: OpenCV's fisheye (equidistant polynomial) model, ``dist = (k1, k2, k3, k4)``.
    width, height : int
        Image size in pixels.
    fx, fy : float
        Focal lengths in pixels.
    cx, cy : float
        Principal point in pixels, (u, v) convention.
    dist : tuple of float
        Distortion coefficients in OpenCV's order.
    circle : (u, v, radius) float, px, optional
        The image circle of a lens that images a disc smaller than the frame (a circular fisheye):
        nothing is imaged outside it. The lens model must then be one-to-one only over the part of
        the frame inside the circle (the frame's corners may lie beyond the model's fold), and
        :meth:`in_image` is False outside it. None (the default): the image fills the frame.

    Examples
    --------
    >>> cam = Camera("fisheye", 640, 480, 300.0, 300.0, 319.5, 239.5, (0.0, 0.0, 0.0, 0.0))
    >>> uv, ok = cam.project(np.array([[0.0, 0.0, 10.0]]))
    >>> uv.round(6).tolist(), ok.tolist()
    ([[319.5, 239.5]], [True])

    A circular fisheye, 220 degrees across a circle of 370 px: its frame corners would lie beyond
    the field angle of 180 degrees, where the model folds over, but they image nothing; only the
    circle must be one-to-one:

    >>> circ = Camera("fisheye", 1032, 778, 192.7, 192.7, 515.5, 388.5, (0.0,) * 4, (515.5, 388.5, 370.0))
    >>> round(float(np.degrees(circ.diagonal_fov_rad())))
    220
    >>> circ.in_image(np.array([[515.5, 388.5], [5.0, 5.0]])).tolist()
    [True, False]
    >>> Camera("fisheye", 1032, 778, 192.7, 192.7, 515.5, 388.5, (0.0,) * 4)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: dist: the lens model folds over inside the image (the corners need a distorted field angle 3.353, ...
    """

    model: CameraModelName
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = field(default=())
    circle: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        if self.model not in N_DIST:
            raise ValueError(f"model: must be 'radtan' or 'fisheye', got {self.model!r}")
        dist = tuple(float(d) for d in self.dist) if len(self.dist) else (0.0,) * N_DIST[self.model]
        if len(dist) != N_DIST[self.model]:
            raise ValueError(
                f"dist: the {self.model} model takes {N_DIST[self.model]} coefficients, got {len(dist)}"
            )
        object.__setattr__(self, "dist", dist)
        for name in ("width", "height"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"{name}: must be a positive number of pixels, got {getattr(self, name)}")
            object.__setattr__(self, name, int(getattr(self, name)))
        for name in ("fx", "fy"):
            val = float(getattr(self, name))
            if not (val > 0 and math.isfinite(val)):
                raise ValueError(f"{name}: focal length must be a positive number of pixels, got {val}")
            object.__setattr__(self, name, val)
        if not (-0.5 < float(self.cx) < self.width - 0.5):
            raise ValueError(f"cx: principal point must lie inside the image (-0.5, {self.width - 0.5}), got {self.cx}")
        if not (-0.5 < float(self.cy) < self.height - 0.5):
            raise ValueError(f"cy: principal point must lie inside the image (-0.5, {self.height - 0.5}), got {self.cy}")
        object.__setattr__(self, "cx", float(self.cx))
        object.__setattr__(self, "cy", float(self.cy))
        if self.circle is not None:
            try:
                c = tuple(float(x) for x in self.circle)
            except (TypeError, ValueError):
                c = ()
            if len(c) != 3 or not all(math.isfinite(x) for x in c) or not c[2] > 0:
                raise ValueError(f"circle: must be (u, v, radius) px with a positive radius, got {self.circle}")
            if not math.hypot(self.cx - c[0], self.cy - c[1]) < c[2]:
                raise ValueError(f"circle: the principal point ({self.cx:.1f}, {self.cy:.1f}) must lie inside the "
                                 f"image circle (centre ({c[0]:.1f}, {c[1]:.1f}), radius {c[2]:.1f} px)")
            object.__setattr__(self, "circle", c)
        # The lens must map the whole image one-to-one: every corner (or, with an image circle, every
        # point of the frame inside it) must lie inside the range where the distortion polynomial is
        # monotonic (otherwise unprojection is ambiguous).
        r_corner = self._max_corner_distorted_radius()
        if not r_corner < self._distorted_radius_limit:
            what = "field angle" if self.model == "fisheye" else "radius"
            where = "the corners need" if self.circle is None else "the rim of the image circle needs"
            raise ValueError(
                f"dist: the lens model folds over inside the image ({where} a distorted {what} "
                f"{r_corner:.4g}, the model is monotonic only up to {self._distorted_radius_limit:.4g}); "
                + ("a radial-tangential lens cannot see 180 degrees or more, use the fisheye model"
                   if self.model == "radtan" else "reduce the field of view or the distortion")
            )
        # The radial check above ignores the tangential terms, which can push the image border past
        # the fold of the radial polynomial or fold the lens where the radial profile is flat:
        # require that the whole border can be unprojected and that the distortion's Jacobian stays
        # positive over the disc of ideal coordinates the image covers.
        if self.model == "radtan" and (self.dist[2] != 0.0 or self.dist[3] != 0.0):
            border = self._image_border()
            rays = self.unproject(border)
            folded = not np.all(np.isfinite(rays))
            if not folded:
                r_img = float(np.max(np.hypot(rays[:, 0], rays[:, 1]) / rays[:, 2]))
                rho, phi = np.meshgrid(np.linspace(0.0, r_img, 65), np.linspace(0.0, 2 * np.pi, 181))
                det = self._radtan_jacobian_det(np.concatenate([(rho * np.cos(phi)).ravel(), rays[:, 0] / rays[:, 2]]),
                                                np.concatenate([(rho * np.sin(phi)).ravel(), rays[:, 1] / rays[:, 2]]))
                folded = not np.all(det > 0)
            if folded:
                raise ValueError(
                    f"dist: the lens model folds over inside the image (with the tangential terms "
                    f"p1={self.dist[2]:.4g}, p2={self.dist[3]:.4g} it is not one-to-one over the image); "
                    "a radial-tangential lens cannot see 180 degrees or more, use the fisheye model "
                    "or reduce the field of view or the distortion"
                )

    # ------------------------------------------------------------------ basic matrices
    @property
    def size(self) -> tuple[int, int]:
        """Image size as (width, height) in pixels, OpenCV's order."""
        return (self.width, self.height)

    @property
    def shape(self) -> tuple[int, int]:
        """Image array shape (rows, cols)."""
        return (self.height, self.width)

    @property
    def K(self) -> np.ndarray:
        """The (3, 3) intrinsic matrix, float64."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def D(self) -> np.ndarray:
        """Distortion coefficients as OpenCV wants them, (5,) or (4,) float64."""
        return np.asarray(self.dist, dtype=np.float64)

    @classmethod
    def from_opencv(cls, model: CameraModelName, K: np.ndarray, D: np.ndarray, size: tuple[int, int],
                    circle: tuple[float, float, float] | None = None) -> Camera:
        """Build a camera from OpenCV's ``K`` (3, 3), ``D`` and ``size = (width, height)`` (and the image
        circle (u, v, radius) px, if the lens has one)."""
        if model not in N_DIST:
            raise ValueError(f"model: must be 'radtan' or 'fisheye', got {model!r}")
        K = np.asarray(K, dtype=np.float64)
        D = np.asarray(D, dtype=np.float64).ravel()
        n = N_DIST[model]
        if model == "radtan" and D.size < n:
            D = np.concatenate([D, np.zeros(n - D.size)])
        if D.size > n and np.any(D[n:] != 0):
            # e.g. CALIB_RATIONAL_MODEL's k4..k6 or the thin-prism terms: not representable here.
            raise ValueError(f"D: the {model} model takes {n} coefficients, the extra ones must be zero, "
                             f"got {D[n:].tolist()}")
        return cls(model, int(size[0]), int(size[1]), K[0, 0], K[1, 1], K[0, 2], K[1, 2], tuple(D[:n]), circle)

    # ------------------------------------------------------------------ radial profile
    def _radial_profile(self, r: np.ndarray) -> np.ndarray:
        """Distorted radius as a function of the undistorted one, ignoring tangential terms.

        radtan: r is the normalised radius tan(theta); fisheye: r is the field angle theta.
        """
        r2 = r * r
        if self.model == "radtan":
            k1, k2, _, _, k3 = self.dist
            return r * (1 + r2 * (k1 + r2 * (k2 + r2 * k3)))
        k1, k2, k3, k4 = self.dist
        return r * (1 + r2 * (k1 + r2 * (k2 + r2 * (k3 + r2 * k4))))

    @cached_property
    def _undistorted_radius_limit(self) -> float:
        """Largest undistorted radius (tan theta, or theta) where the radial profile is increasing."""
        r_max = math.pi if self.model == "fisheye" else 50.0
        r = np.linspace(0.0, r_max, 200001)
        bad = np.nonzero(~(self._profile_derivative(r) > 0))[0]
        if not bad.size:
            return r_max
        # The derivative is 1 at r = 0, so it changes sign between r[bad[0] - 1] and r[bad[0]]:
        # refine its first root by bisection so that the profile increases on the whole [0, limit).
        lo, hi = float(r[bad[0] - 1]), float(r[bad[0]])
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if self._profile_derivative(np.array(mid)) > 0:
                lo = mid
            else:
                hi = mid
        return lo

    @cached_property
    def _distorted_radius_limit(self) -> float:
        return float(self._radial_profile(np.array(self._undistorted_radius_limit)))

    def _border_pixels(self) -> np.ndarray:
        """(M, 2) points along the outer edge of the image (pixel edges, corners included)."""
        w, h = self.width, self.height
        u = np.linspace(-0.5, w - 0.5, w + 1)
        v = np.linspace(-0.5, h - 0.5, h + 1)
        return np.concatenate([
            np.column_stack([u, np.full_like(u, -0.5)]), np.column_stack([u, np.full_like(u, h - 0.5)]),
            np.column_stack([np.full_like(v, -0.5), v]), np.column_stack([np.full_like(v, w - 0.5), v]),
        ])

    def _image_border(self) -> np.ndarray:
        """(M, 2) points along the edge of what the camera images, px.

        The frame's edge (:meth:`_border_pixels`) without an image circle; with one, the edge of the
        frame inside the circle and the rim of the circle inside the frame (about a point a pixel).
        """
        frame = self._border_pixels()
        if self.circle is None:
            return frame
        u0, v0, r = self.circle
        inside = np.hypot(frame[:, 0] - u0, frame[:, 1] - v0) <= r
        phi = np.linspace(0.0, 2 * np.pi, max(64, int(math.ceil(2 * np.pi * r))), endpoint=False)
        rim = np.column_stack([u0 + r * np.cos(phi), v0 + r * np.sin(phi)])
        rim = rim[(rim[:, 0] >= -0.5) & (rim[:, 0] <= self.width - 0.5)
                  & (rim[:, 1] >= -0.5) & (rim[:, 1] <= self.height - 0.5)]
        return np.concatenate([frame[inside], rim])

    def _max_corner_distorted_radius(self) -> float:
        """Largest distorted normalised radius of the image: at its corners, or on the edge of the part
        of the frame inside the image circle (the radius is convex in (u, v): its maximum is on the edge)."""
        if self.circle is None:
            pts = np.array([[-0.5, -0.5], [self.width - 0.5, -0.5], [-0.5, self.height - 0.5],
                            [self.width - 0.5, self.height - 0.5]])
        else:
            pts = self._image_border()
        xd = (pts[:, 0] - self.cx) / self.fx
        yd = (pts[:, 1] - self.cy) / self.fy
        return float(np.max(np.hypot(xd, yd)))

    # ------------------------------------------------------------------ projection
    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Apply the lens to ideal coordinates.

        Parameters
        ----------
        xy : (N, 2) float64
            radtan: normalised pinhole coordinates (x/z, y/z). fisheye: the same, as OpenCV does;
            use :meth:`project` for points at or beyond 90 degrees.

        Returns
        -------
        (N, 2) float64
            Distorted normalised coordinates (multiply by f and add c to get pixels).
        """
        xy = np.asarray(xy, dtype=np.float64)
        if self.model == "radtan":
            return self._distort_radtan(xy[..., 0], xy[..., 1])
        r = np.hypot(xy[..., 0], xy[..., 1])
        return self._distort_fisheye_angle(np.arctan(r), xy[..., 0], xy[..., 1], r)

    def _distort_radtan(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        k1, k2, p1, p2, k3 = self.dist
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def _distort_fisheye_angle(self, theta, a, b, r) -> np.ndarray:
        """Fisheye distortion from the field angle theta and the direction (a, b) of norm r."""
        theta_d = self._radial_profile(theta)
        with np.errstate(invalid="ignore", divide="ignore"):
            scale = np.where(r > 1e-15, theta_d / np.where(r > 1e-15, r, 1.0), 1.0)
        return np.stack([a * scale, b * scale], axis=-1)

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project 3D points in the camera frame to pixels.

        Parameters
        ----------
        points_cam : (N, 3) float64, mm
            Points in the camera frame.

        Returns
        -------
        uv : (N, 2) float64, px
            Pixel coordinates (u, v); NaN where the point cannot be imaged.
        valid : (N,) bool
            False where the point is behind the lens' domain (z <= 0 for radtan, beyond the
            monotonic range of the lens polynomial for either model). A valid point may still
            fall outside the image; see :meth:`in_image`.
        """
        X = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        x, y, z = X[:, 0], X[:, 1], X[:, 2]
        rho = np.hypot(x, y)
        if self.model == "radtan":
            with np.errstate(invalid="ignore", divide="ignore"):
                xn, yn = x / z, y / z
            valid = (z > 0) & (np.hypot(xn, yn) < self._undistorted_radius_limit)
            xn = np.where(valid, xn, 0.0)
            yn = np.where(valid, yn, 0.0)
            d = self._distort_radtan(xn, yn)
        else:
            theta = np.arctan2(rho, z)
            valid = (theta < self._undistorted_radius_limit) & np.isfinite(theta) & (rho + np.abs(z) > 0)
            d = self._distort_fisheye_angle(theta, x, y, rho)
        uv = np.empty((X.shape[0], 2))
        uv[:, 0] = self.fx * d[:, 0] + self.cx
        uv[:, 1] = self.fy * d[:, 1] + self.cy
        uv[~valid] = np.nan
        return uv, valid

    def unproject(self, uv: np.ndarray) -> np.ndarray:
        """Lift pixels to unit rays in the camera frame.

        Parameters
        ----------
        uv : (N, 2) float64, px

        Returns
        -------
        (N, 3) float64
            Unit direction of each pixel's ray; NaN where the pixel lies outside the lens' domain.

        Examples
        --------
        >>> cam = Camera("radtan", 640, 480, 500.0, 500.0, 320.0, 240.0, (-0.3, 0.1, 0.0, 0.0, 0.0))
        >>> uv = np.array([[10.0, 20.0], [600.0, 400.0]])
        >>> uv2, _ = cam.project(cam.unproject(uv))
        >>> bool(np.allclose(uv, uv2, atol=1e-8))
        True
        """
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        xd = (uv[:, 0] - self.cx) / self.fx
        yd = (uv[:, 1] - self.cy) / self.fy
        finite = np.isfinite(xd) & np.isfinite(yd)
        xd = np.where(finite, xd, 0.0)  # NaN / inf pixels: compute on 0, report NaN below
        yd = np.where(finite, yd, 0.0)
        if self.model == "radtan":
            x, y, ok = self._undistort_radtan(xd, yd)
            rays = np.stack([x, y, np.ones_like(x)], axis=-1)
            rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        else:
            rd = np.hypot(xd, yd)
            theta, ok = self._invert_profile(rd)
            with np.errstate(invalid="ignore", divide="ignore"):
                s = np.where(rd > 1e-15, np.sin(theta) / np.where(rd > 1e-15, rd, 1.0), 0.0)
            rays = np.stack([s * xd, s * yd, np.cos(theta)], axis=-1)
        ok &= finite
        rays[~ok] = np.nan
        return rays

    def _profile_derivative(self, r: np.ndarray) -> np.ndarray:
        """d(distorted radius)/d(undistorted radius) of :meth:`_radial_profile`."""
        r2 = r * r
        if self.model == "radtan":
            k1, k2, _, _, k3 = self.dist
            return 1 + r2 * (3 * k1 + r2 * (5 * k2 + 7 * k3 * r2))
        k1, k2, k3, k4 = self.dist
        return 1 + r2 * (3 * k1 + r2 * (5 * k2 + r2 * (7 * k3 + 9 * k4 * r2)))

    def _invert_profile(self, rd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Invert the radial profile by safeguarded Newton iterations; (r, ok)."""
        lim = self._undistorted_radius_limit
        ok = np.isfinite(rd) & (rd < self._distorted_radius_limit)
        rd_c = np.where(ok, rd, 0.0)
        lo = np.zeros_like(rd_c)
        hi = np.full_like(rd_c, lim)
        r = np.clip(rd_c, 0.0, lim)
        prev_step = np.full_like(rd_c, 2.0 * lim)
        for _ in range(_BRACKET_ITERS):
            f = self._radial_profile(r) - rd_c
            lo = np.where(f < 0, r, lo)
            hi = np.where(f > 0, r, hi)
            df = self._profile_derivative(r)
            with np.errstate(invalid="ignore", divide="ignore"):
                step = np.where(df > 0, f / df, np.nan)
            r_newton = r - step
            # Newton where it stays inside the bracket (the bounds included: a converged iterate
            # sits on one of them) and converges (each step at most half the previous one, so it
            # cannot cycle), bisection otherwise; an exact root stays where it is.
            use_newton = ((r_newton >= lo) & (r_newton <= hi)
                          & ((np.abs(step) <= 0.5 * np.abs(prev_step)) | (np.abs(step) <= 1e-14 * (1.0 + r))))
            r_next = np.where(f == 0, r, np.where(use_newton, r_newton, 0.5 * (lo + hi)))
            prev_step = r_next - r
            r = r_next
            if np.max(np.abs(prev_step) / (1.0 + r), initial=0.0) < 1e-15:
                break
        ok &= np.abs(self._radial_profile(r) - rd_c) <= 1e-12 * (1.0 + rd_c)
        return r, ok

    def _undistort_radtan(self, xd: np.ndarray, yd: np.ndarray):
        """Invert the radtan model: Newton's method in 2D, started from the radial-only inverse."""
        k1, k2, p1, p2, k3 = self.dist
        rd = np.hypot(xd, yd)
        r, ok = self._invert_profile(rd)
        # outside the lens' domain: iterate on the centre (harmless) instead of overflowing
        xd, yd, rd = np.where(ok, xd, 0.0), np.where(ok, yd, 0.0), np.where(ok, rd, 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(rd > 1e-15, r / np.where(rd > 1e-15, rd, 1.0), 1.0)
        x, y = xd * s, yd * s
        for _ in range(_NEWTON_ITERS):
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
            fx_ = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
            fy_ = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
            j11 = radial + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
            j12 = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
            j21 = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
            j22 = radial + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
            det = j11 * j22 - j12 * j21
            with np.errstate(invalid="ignore", divide="ignore"):
                dx = (j22 * fx_ - j12 * fy_) / det
                dy = (-j21 * fx_ + j11 * fy_) / det
            dx = np.where(np.isfinite(dx), dx, 0.0)
            dy = np.where(np.isfinite(dy), dy, 0.0)
            x = x - dx
            y = y - dy
            if max(np.max(np.abs(dx), initial=0.0), np.max(np.abs(dy), initial=0.0)) < 1e-13:
                break
        res = self._distort_radtan(x, y)
        ok = ok & (np.hypot(res[:, 0] - xd, res[:, 1] - yd) < 1e-9 * (1 + rd))
        ok &= np.hypot(x, y) < self._undistorted_radius_limit
        return x, y, ok

    def _radtan_jacobian_det(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Determinant of d(xd, yd)/d(x, y) of the radtan distortion at ideal coordinates (x, y)."""
        k1, k2, p1, p2, k3 = self.dist
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
        j11 = radial + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
        j12 = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
        j22 = radial + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
        return j11 * j22 - j12 * j12

    def undistort_points(self, uv: np.ndarray) -> np.ndarray:
        """Pixels to ideal normalised coordinates (x/z, y/z), (N, 2); NaN at or beyond 90 degrees."""
        rays = self.unproject(uv)
        with np.errstate(invalid="ignore", divide="ignore"):
            xy = rays[:, :2] / rays[:, 2:3]
        xy[~(rays[:, 2] > 1e-12)] = np.nan
        return xy

    def in_image(self, uv: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """(N,) bool: pixel positions inside the image, ``margin_px`` away from its border (and from the
        rim of the image circle, when the camera has one)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        lo = -0.5 + margin_px
        ok = ((uv[:, 0] >= lo) & (uv[:, 0] <= self.width - 0.5 - margin_px)
              & (uv[:, 1] >= lo) & (uv[:, 1] <= self.height - 0.5 - margin_px))
        if self.circle is not None:
            u0, v0, r = self.circle
            ok &= np.hypot(uv[:, 0] - u0, uv[:, 1] - v0) <= r - margin_px
        return ok

    # ------------------------------------------------------------------ whole-image helpers
    def pixel_grid(self) -> np.ndarray:
        """(H*W, 2) float64 pixel centres (u, v), row-major (row by row)."""
        v, u = np.mgrid[0:self.height, 0:self.width]
        return np.stack([u.ravel(), v.ravel()], axis=-1).astype(np.float64)

    def ray_grid(self, step_px: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit rays on a grid of pixel centres every ``step_px`` pixels (and the last column and row).

        Returns ``(rays, nodes_u, nodes_v)``: rays (Gv, Gu, 3) float64 at the nodes (nodes_u[i],
        nodes_v[j]) px (computed once per step, read-only). Bilinear interpolation on the 4-px grid
        is within 1.5e-6 rad of the lens model on the HD endoscope (0.002 px, a tenth of the
        detector's sigma floor) and small enough (3 MB) to stay in the cache where a per-pixel
        table (50 MB at HD) does not. Step 1 is :attr:`pixel_rays` itself, with the nodes at every
        pixel centre.
        """
        if step_px < 1:
            raise ValueError(f"step_px: must be >= 1, got {step_px}")
        step_px = int(step_px)
        if step_px not in self._ray_grids:
            if step_px == 1:  # every pixel centre: the per-pixel table itself, not a second copy
                nu = np.arange(self.width, dtype=np.float64)
                nv = np.arange(self.height, dtype=np.float64)
                for a in (nu, nv):
                    a.setflags(write=False)
                self._ray_grids[1] = (self.pixel_rays, nu, nv)
                return self._ray_grids[1]
            nu = np.unique(np.r_[np.arange(0, self.width - 1, step_px), self.width - 1]).astype(np.float64)
            nv = np.unique(np.r_[np.arange(0, self.height - 1, step_px), self.height - 1]).astype(np.float64)
            uu, vv = np.meshgrid(nu, nv)
            rays = np.ascontiguousarray(self.unproject(np.c_[uu.ravel(), vv.ravel()]).reshape(nv.size, nu.size, 3))
            for a in (rays, nu, nv):
                a.setflags(write=False)
            self._ray_grids[step_px] = (rays, nu, nv)
        return self._ray_grids[step_px]

    @cached_property
    def _ray_grids(self) -> dict:
        return {}

    def rays_at(self, uv: np.ndarray, grid_px: int = 1) -> np.ndarray:
        """(N, 3) unit rays of pixels ``uv`` (N, 2), interpolated from rays computed once.

        ``grid_px`` 1: bilinear between the per-pixel rays (:attr:`pixel_rays`), exact to ~1e-7 rad
        for lens distortions of endoscopes (the rays' second derivative across one pixel), far
        below the detection noise, and much faster than inverting the lens model for every frame.
        ``grid_px`` > 1: bilinear on :meth:`ray_grid` of that step (to ~1.5e-6 rad at 4 px on the
        HD endoscope), whose table stays in the cache: for a few thousand scattered pixels per
        frame. Beyond the outer pixel centres the lens is inverted; NaN where ``uv`` is not finite.
        """
        uv = np.ascontiguousarray(np.asarray(uv, dtype=np.float64).reshape(-1, 2))
        out = np.full((uv.shape[0], 3), np.nan)
        grid, nu, nv = self.ray_grid(grid_px)
        outside = grid_rays(grid, nu, nv, float(grid_px), uv, out)
        rest = outside & np.isfinite(uv).all(axis=1)
        if rest.any():  # the outer half pixel: invert the lens
            out[rest] = self.unproject(uv[rest])
        return out

    @cached_property
    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) float64 unit rays of every pixel centre (computed once, read-only)."""
        rays = self.unproject(self.pixel_grid()).reshape(self.height, self.width, 3)
        rays.setflags(write=False)
        return rays

    def diagonal_fov_rad(self) -> float:
        """Field of view across the image diagonal (through the principal point), radians.

        With an image circle, a corner of the frame outside it is replaced by the point of the rim on
        the way from the circle's centre to that corner (the diagonal as far as the image reaches).
        """
        c = np.array([[-0.5, -0.5], [self.width - 0.5, self.height - 0.5],
                      [self.width - 0.5, -0.5], [-0.5, self.height - 0.5]])
        if self.circle is not None:
            u0, v0, rad = self.circle
            d = c - [u0, v0]
            n = np.linalg.norm(d, axis=1, keepdims=True)
            c = np.where(n > rad, np.array([u0, v0]) + d * (rad / n), c)
        r = self.unproject(c)
        # field angles from the optical axis add up (also beyond 180 degrees, where the angle
        # between the two corner rays would fold back)
        theta = np.arccos(np.clip(r[:, 2], -1.0, 1.0))
        return float(max(theta[0] + theta[1], theta[2] + theta[3]))

    def undistort_maps(self, target: Camera) -> tuple[np.ndarray, np.ndarray]:
        """Maps for ``cv2.remap`` that resample this camera's image as seen by ``target``.

        ``target`` is usually a distortion-free radtan camera. Returns (map_u, map_v), each
        (target.height, target.width) float32, NaN-free (-1 where this camera does not see).
        """
        rays = target.pixel_rays.reshape(-1, 3)
        uv, ok = self.project(rays)
        uv[~ok] = -1.0
        return (uv[:, 0].reshape(target.shape).astype(np.float32),
                uv[:, 1].reshape(target.shape).astype(np.float32))

    def with_size(self, width: int, height: int) -> Camera:
        """The same lens on a sensor scaled to ``width`` x ``height`` (e.g. a 720p stream of a 1080p camera).

        An image circle scales with it (its radius by the geometric mean of the two scales: a
        non-uniform scale makes it an ellipse, which this camera does not describe).
        """
        sx, sy = width / self.width, height / self.height
        circle = None
        if self.circle is not None:
            u0, v0, r = self.circle
            circle = ((u0 + 0.5) * sx - 0.5, (v0 + 0.5) * sy - 0.5, r * math.sqrt(sx * sy))
        return Camera(self.model, width, height, self.fx * sx, self.fy * sy,
                      (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, self.dist, circle)
