"""Multi-stripe calibration (calib.stripes): the joint DOE fit of the projector centre, axis and alpha
scale; per-stripe surfaces and splines compared on held-out poses; the calibration-file entries.

Synthetic light-sheet points, no rendering: every stripe's cone of a known projector meets board planes
at 18-55 mm with various tilts. Pixels get 0.05 px noise, the board plane 0.01 mm, and the 3D points are
the noisy pixels' rays on the noisy planes, as calib.system lifts detected line pixels onto the board.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from endo3d.calib.laser import PoseSheet, triangulate_surface
from endo3d.calib.stripes import (StripesCalibOptions, _ConeFamily, calibrate_stripes, fit_projector_pose,
                                  projector_entry, to_stripe_entries)
from endo3d.geometry.camera import Camera
from endo3d.geometry.projector import Projector
from endo3d.geometry.rays import intersect_ray_plane
from endo3d.io.system import (SYSTEM_FILE_VERSION, CameraEntry, LaserEntry, PatternEntry, ProjectorEntry, SystemFile,
                              load_system, pattern_fingerprint, save_system)
from endo3d.patterns import stripes_pattern
from endo3d.sim.device import DeviceSpec

ALPHAS = np.round(np.r_[-np.arange(0.03, 0.40, 0.06)[::-1], np.arange(0.03, 0.40, 0.06)], 12)  # +-0.03 ... +-0.39
ALPHA_BY = {i: float(a) for i, a in enumerate(ALPHAS)}
SCALE = 1.004  # the "laser" diffracts 0.4 % wider than designed
CAM = DeviceSpec().camera_model()
DEPTHS = tuple(np.linspace(18.0, 55.0, 10))  # board centres on the optical axis, mm

PROJECTORS = {
    "default": DeviceSpec().projector_model(),  # 5 mm to the right, ~9.5 degrees toward the camera axis
    "left-3mm": Projector.from_rotvec(np.array([-0.03, 0.12, 0.05]), np.array([-3.0, 0.3, 0.2])),
    "right-8mm-19deg": Projector.from_rotvec(np.array([0.1, -0.3, -0.1]), np.array([8.0, -0.5, 1.0])),
    "left-10mm": Projector.from_rotvec(np.array([0.05, 0.33, 0.0]), np.array([-10.0, 0.8, -0.5])),
    "right-2mm-rolled": Projector.from_rotvec(np.array([0.0, -0.05, 0.2]), np.array([2.0, 0.0, 0.0])),
}


# ------------------------------------------------------------------------------------------ data
def _board_normal(tilt_deg: float, azimuth_deg: float) -> np.ndarray:
    t, p = np.radians(tilt_deg), np.radians(azimuth_deg)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])


def make_poses(proj: Projector, cam: Camera, seed: int, *, depths=DEPTHS, tilts=None,
               scale: float = SCALE, alpha_by=ALPHA_BY, px_noise: float = 0.05, mm_noise: float = 0.01,
               board_radius_mm: float = 30.0, n_beta: int = 150) -> list[dict[int, PoseSheet]]:
    """Per board pose, each stripe's noisy pixels and board-plane points (a board of 30 mm radius)."""
    rng = np.random.default_rng(seed)
    if tilts is None:
        tilts = [(25 * np.sin(1.7 * i), 60.0 * i) for i in range(len(depths))]
    beta = np.linspace(-0.55, 0.55, n_beta)
    poses = []
    for k, (z, (tilt, az)) in enumerate(zip(depths, tilts)):
        n, centre = _board_normal(tilt, az), np.array([0.0, 0.0, z])
        pose = {}
        for sid, a in alpha_by.items():
            d = proj.rays_cam(np.full(beta.size, a * scale), beta)
            X = proj.centre_cam + intersect_ray_plane(proj.centre_cam, d, n, n @ centre)[:, None] * d
            X = X[np.isfinite(X).all(axis=1) & (np.linalg.norm(X - centre, axis=1) < board_radius_mm)]
            uv, ok = cam.project(X)
            ok &= cam.in_image(uv)
            if ok.sum() < 10:
                continue
            uv = uv[ok] + rng.normal(0, px_noise, (ok.sum(), 2))
            rays = cam.unproject(uv)
            off = n @ centre + rng.normal(0, mm_noise, rays.shape[0])
            pose[sid] = PoseSheet(f"{k:02d}", uv, rays * (off / (rays @ n))[:, None])
        poses.append(pose)
    return poses


def points_by_stripe(poses) -> dict[int, np.ndarray]:
    out: dict[int, list] = {}
    for p in poses:
        for sid, sh in p.items():
            out.setdefault(sid, []).append(sh.points)
    return {k: np.concatenate(v) for k, v in out.items()}


def axis_error_deg(a: Projector, b: Projector) -> float:
    return float(np.degrees(np.arccos(np.clip(a.R_cam_from_proj[:, 0] @ b.R_cam_from_proj[:, 0], -1, 1))))


def heldout_truth(result, poses, cam, proj, scale=SCALE):
    """Held-out pixels triangulated with the true cones: the noise floor, and the fitted-minus-true error."""
    names = set(result.heldout_poses)
    floor, model = [], []
    for p in poses:
        for sid, sh in p.items():
            if sh.name not in names or sid not in result.stripes:
                continue
            Xt = triangulate_surface(cam, sh.uv, proj.stripe_surface(ALPHA_BY[sid] * scale))
            Xf = triangulate_surface(cam, sh.uv, result.projector.surface(ALPHA_BY[sid]))
            floor.append(np.linalg.norm(Xt - sh.points, axis=1))
            model.append(np.linalg.norm(Xf - Xt, axis=1))
    rms = lambda e: float(np.sqrt(np.nanmean(np.concatenate(e) ** 2)))
    return rms(floor), rms(model)


@pytest.fixture(scope="module")
def default_poses():
    return make_poses(PROJECTORS["default"], CAM, seed=1)


@pytest.fixture(scope="module")
def default_result(default_poses):
    return calibrate_stripes(CAM, default_poses, ALPHA_BY)


# ------------------------------------------------------------------------------------------ the joint fit
@pytest.mark.parametrize("name", list(PROJECTORS))
def test_joint_fit_recovers_the_projector_without_a_start(name):
    """From the data alone, for projectors on either side, 2-10 mm baselines, rotations up to ~20 degrees."""
    true = PROJECTORS[name]
    pts = points_by_stripe(make_poses(true, CAM, seed=7))
    fit = fit_projector_pose(pts, ALPHA_BY)
    assert fit.ok, fit.reason
    assert np.linalg.norm(fit.projector.centre_cam - true.centre_cam) < 0.05
    assert axis_error_deg(fit.projector, true) < 0.05
    assert abs(fit.alpha_scale - SCALE) < 1e-4
    assert fit.rms_mm < 0.01 and fit.n_inliers == fit.n_points
    assert np.all(fit.centre_std_mm < 0.01) and fit.axis_std_deg < 0.01 and fit.alpha_scale_std < 1e-4
    assert set(fit.rms_by_stripe) == set(ALPHA_BY)
    for sid, r in fit.residuals_by_stripe.items():
        assert r.shape == (pts[sid].shape[0],) and np.sqrt(np.mean(r**2)) < 0.01


def test_joint_fit_conventions_roll_scale_and_init():
    true = PROJECTORS["right-8mm-19deg"]
    pts = points_by_stripe(make_poses(true, CAM, seed=3, scale=1.0))
    # the roll about the x axis is not observable: z is the direction perpendicular to x closest to the camera's z
    fit = fit_projector_pose(pts, ALPHA_BY)
    R = fit.projector.R_cam_from_proj
    z_ref = np.array([0.0, 0.0, 1.0]) - R[2, 0] * R[:, 0]
    np.testing.assert_allclose(R[:, 2], z_ref / np.linalg.norm(z_ref), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # the scale can be held at the design
    fixed = fit_projector_pose(pts, ALPHA_BY, fit_alpha_scale=False)
    assert fixed.ok and fixed.alpha_scale == 1.0
    assert np.linalg.norm(fixed.projector.centre_cam - true.centre_cam) < 0.05
    # with a start, its z axis fixes the roll
    start = Projector.from_rotvec(np.array([0.12, -0.27, -0.08]), true.centre_cam + [0.5, -0.3, 0.4])
    init = fit_projector_pose(pts, ALPHA_BY, init=start)
    assert init.ok and np.linalg.norm(init.projector.centre_cam - true.centre_cam) < 0.05
    R = init.projector.R_cam_from_proj
    z_ref = start.R_cam_from_proj[:, 2] - (start.R_cam_from_proj[:, 2] @ R[:, 0]) * R[:, 0]
    np.testing.assert_allclose(R[:, 2], z_ref / np.linalg.norm(z_ref), atol=1e-12)
    # so a start with the true roll gives the whole rotation back
    start = Projector(true.R_cam_from_proj, true.centre_cam + [0.5, -0.3, 0.4])
    dR = fit_projector_pose(pts, ALPHA_BY, init=start).projector.R_cam_from_proj.T @ true.R_cam_from_proj
    assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 0.05


def test_cone_family_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    P = rng.uniform([-20, -20, 15], [20, 20, 60], (50, 3))
    al = rng.uniform(-0.4, 0.4, 50)
    fam = _ConeFamily(P, al, np.array([0.98, 0.0, 0.2]), fit_scale=True)
    x = np.array([5.0, 0.2, 0.3, 0.01, -0.02, 1.01])
    J = fam.jacobian(x)
    h = 1e-6
    num = np.stack([(fam.residual(x + h * e) - fam.residual(x - h * e)) / (2 * h) for e in np.eye(6)], axis=1)
    np.testing.assert_allclose(J, num, atol=1e-6)


def test_outliers_do_not_spoil_the_fit():
    """5 % of the points 2 mm off their cone (stray detections): the robust loss ignores them."""
    true = PROJECTORS["default"]
    poses = make_poses(true, CAM, seed=11)
    rng = np.random.default_rng(12)
    for p in poses:
        for sh in p.values():
            bad = rng.random(sh.points.shape[0]) < 0.05
            sh.points[bad] += 2.0 * rng.choice([-1.0, 1.0], bad.sum())[:, None] * true.R_cam_from_proj[:, 0]
    fit = fit_projector_pose(points_by_stripe(poses), ALPHA_BY)
    assert fit.ok, fit.reason
    assert np.linalg.norm(fit.projector.centre_cam - true.centre_cam) < 0.05
    assert axis_error_deg(fit.projector, true) < 0.05
    assert abs(fit.alpha_scale - SCALE) < 1e-4
    assert 0.93 < fit.n_inliers / fit.n_points < 0.97 and fit.rms_mm < 0.01
    res = calibrate_stripes(CAM, poses, ALPHA_BY)
    floor, model = heldout_truth(res, poses, CAM, true)
    assert res.default_method == "projector"
    assert model < 0.002 and res.heldout_rms_mm["projector"] < 1.02 * floor
    assert any("held-out point(s) no method brings" in w for w in res.warnings)


def test_degenerate_inputs_say_why():
    true = PROJECTORS["default"]
    one = points_by_stripe(make_poses(true, CAM, seed=2, depths=[30.0], tilts=[(20.0, 40.0)]))
    fit = fit_projector_pose(one, ALPHA_BY)
    assert not fit.ok and "one plane" in fit.reason
    pts = points_by_stripe(make_poses(true, CAM, seed=2))
    fit = fit_projector_pose({5: pts[5]}, ALPHA_BY)
    assert not fit.ok and "at least 2 stripes" in fit.reason
    fit = fit_projector_pose({}, ALPHA_BY)
    assert not fit.ok and fit.projector is None
    fit = fit_projector_pose({5: pts[5], 6: pts[6]}, {5: 0.1, 6: 0.1})
    assert not fit.ok and "same alpha" in fit.reason
    fit = fit_projector_pose({5: pts[5], 6: pts[6], 99: pts[7]}, ALPHA_BY)
    assert fit.ok and any("stripe 99: no designed alpha" in w for w in fit.warnings)
    nan_rows = pts[5].copy()
    nan_rows[::7] = np.nan
    fit = fit_projector_pose({5: nan_rows, 6: pts[6], 7: pts[7]}, ALPHA_BY)
    assert fit.ok and np.isnan(fit.residuals_by_stripe[5][::7]).all() and not fit.inliers_by_stripe[5][0]
    with pytest.raises(ValueError, match="usable board poses"):
        calibrate_stripes(CAM, make_poses(true, CAM, seed=2, depths=[20.0, 40.0], tilts=[(0, 0), (10, 0)]), ALPHA_BY)


# ------------------------------------------------------------------------------------------ the whole stage
def test_calibrate_stripes_default_device(default_result, default_poses):
    res, true = default_result, PROJECTORS["default"]
    assert res.default_method == "projector" and res.surface_method == "projector"
    assert np.linalg.norm(res.projector.projector.centre_cam - true.centre_cam) < 0.05
    assert axis_error_deg(res.projector.projector, true) < 0.05 and abs(res.alpha_scale - SCALE) < 1e-4
    assert res.heldout_poses == ["01", "05", "09"] and len(res.train_poses) == 7
    floor, model = heldout_truth(res, default_poses, CAM, true)
    # the held-out error is the noise floor (0.05 px at 55 mm with a 5 mm baseline is ~0.03 mm in depth)
    assert model < 0.005
    assert res.heldout_rms_mm["projector"] < min(1.02 * floor, 0.03)
    assert set(res.heldout_rms_mm) == {"projector", "surface", "spline"}
    assert res.heldout_rms_mm["projector"] <= res.heldout_rms_mm["spline"]
    assert 15.0 < res.depth_range_mm[0] < 19.0 and 55.0 < res.depth_range_mm[1] < 65.0
    assert sorted(res.stripes) == list(ALPHA_BY) and not res.left_out and not res.warnings
    for st in res.stripes.values():
        assert st.surface_model == "projector" and st.default_method == "surface" and st.n_poses >= 9
        assert st.own_model == ("cone" if abs(st.alpha) > 0.05 else st.own_model)  # curved stripes need their cone
        assert st.spline is not None and {"projector", "plane", "cone", "surface", "spline"} <= set(st.heldout_rms_mm)
        assert st.heldout_rms_mm["projector"] < 0.035


def test_heldout_rms_below_0_02_mm_without_pixel_noise():
    """With the board noise alone (0.01 mm) the projector model's held-out RMS is that noise."""
    true = PROJECTORS["left-3mm"]
    poses = make_poses(true, CAM, seed=5, px_noise=0.0)
    res = calibrate_stripes(CAM, poses, ALPHA_BY)
    assert res.default_method == "projector"
    assert res.heldout_rms_mm["projector"] < 0.02
    assert heldout_truth(res, poses, CAM, true)[1] < 0.005


def test_calibrate_stripes_other_device(other_device):
    """A radtan lens with 640x360 pixels (pixel noise is 3x larger in angle) and a 3.2 mm baseline to the left."""
    cam, true = other_device.camera_model(), other_device.projector_model()
    poses = make_poses(true, cam, seed=21, scale=0.997)
    res = calibrate_stripes(cam, poses, ALPHA_BY)
    assert res.projector.ok and res.surface_method == "projector"
    assert np.linalg.norm(res.projector.projector.centre_cam - true.centre_cam) < 0.05
    assert axis_error_deg(res.projector.projector, true) < 0.05 and abs(res.alpha_scale - 0.997) < 1e-4
    floor, model = heldout_truth(res, poses, cam, true, scale=0.997)
    assert model < 0.01 and res.heldout_rms_mm["projector"] < 1.02 * floor
    assert res.heldout_rms_mm["projector"] <= min(res.heldout_rms_mm["surface"], res.heldout_rms_mm["spline"]) * 1.05


def test_few_point_and_unseen_stripes_get_the_joint_model():
    """A stripe seen in two poses with 12 points each still gets a surface as good as the others; a stripe
    never seen gets one from the DOE model (flagged as not validated)."""
    true = PROJECTORS["default"]
    poses = make_poses(true, CAM, seed=9)
    for i, p in enumerate(poses):
        p.pop(6, None)  # alpha -0.03: never seen
        if i in (2, 7):
            sh = p[13]
            p[13] = PoseSheet(sh.name, sh.uv[::max(1, len(sh.uv) // 12)][:12], sh.points[::max(1, len(sh.uv) // 12)][:12])
        else:
            p.pop(13, None)  # alpha 0.39: only in poses 2 and 7
    res = calibrate_stripes(CAM, poses, ALPHA_BY)
    few, unseen = res.stripes[13], res.stripes[6]
    assert few.n_poses == 2 and few.n_points == 24 and few.own_model is None and few.spline is None
    assert few.surface_model == "projector" and unseen.surface_model == "projector" and unseen.n_poses == 0
    # one warning per kind of note, naming its stripes
    assert any(w.startswith("stripe 13: seen in 2 pose(s)") for w in res.warnings), res.warnings
    assert any(w.startswith("stripe 6: not seen in any calibration pose") for w in res.warnings), res.warnings
    # their surfaces against the truth, on noise-free points of the whole working range
    clean = points_by_stripe(make_poses(true, CAM, seed=0, px_noise=0.0, mm_noise=0.0, depths=np.linspace(15, 60, 12)))
    for sid in (13, 6):
        dist = res.stripes[sid].surface.residual(clean[sid])
        assert np.sqrt(np.mean(dist**2)) < 0.005, sid
    entries = {e.id: e for e in to_stripe_entries(res)}
    assert entries[13].spline is None and entries[13].default_method == "surface" and entries[13].surface.model == "cone"


def test_stripe_entries_and_projector_round_trip_through_the_system_file(default_result, tmp_path):
    res = default_result
    entries = to_stripe_entries(res)
    pe = projector_entry(res)
    assert [e.id for e in entries] == list(ALPHA_BY)
    for e in entries:
        assert e.surface.model == "cone" and e.alpha == ALPHA_BY[e.id]
        assert e.surface.alpha == pytest.approx(e.alpha * res.alpha_scale, abs=1e-15)
        np.testing.assert_allclose(e.surface.apex_mm, res.projector.projector.centre_cam)
        assert e.spline is not None and set(e.heldout_rms_mm) >= {"projector", "surface", "spline"}
    assert pe.alpha_scale == res.alpha_scale and pe.heldout_rms_mm == res.heldout_rms_mm["projector"]
    assert pe.n_stripes == len(ALPHA_BY)
    cam = CAM
    pat = stripes_pattern(len(ALPHAS))
    sysf = SystemFile(version=SYSTEM_FILE_VERSION, image_size=cam.size,
                      camera=CameraEntry.from_camera(cam, 0.05, {}, 12),
                      laser=LaserEntry(wavelength_nm=650.0, channel_weights=(0.9, 0.08, 0.02), line_sigma_px=1.5),
                      pattern=PatternEntry(name=pat.name, n_stripes=len(pat.stripes), fingerprint=pattern_fingerprint(pat)),
                      stripes=entries, projector=pe, depth_range_mm=res.depth_range_mm)
    loaded = load_system(save_system(sysf, tmp_path / "system.json"))
    assert loaded == sysf
    back = loaded.projector.to_projector()
    np.testing.assert_allclose(back.R_cam_from_proj, res.projector.projector.R_cam_from_proj, atol=1e-12)
    np.testing.assert_allclose(back.centre_cam, res.projector.projector.centre_cam, atol=1e-12)
    # a stored stripe triangulates like the result
    uv, _ = cam.project(np.array([[1.0, 2.0, 30.0], [-3.0, 1.0, 40.0]]))
    for e in loaded.stripes[:3]:
        a = triangulate_surface(cam, uv, e.surface.to_surface())
        b = triangulate_surface(cam, uv, res.stripes[e.id].surface)
        np.testing.assert_allclose(a, b, atol=1e-9, equal_nan=True)
    # files without the projector entry (single-line calibrations, older files) still load
    d = json.loads(sysf.model_dump_json())
    del d["projector"]
    (tmp_path / "old.json").write_text(json.dumps(d))
    assert load_system(tmp_path / "old.json").projector is None
    with pytest.raises(ValueError):
        ProjectorEntry(rotvec_rad=(0.0, float("nan"), 0.0), t_mm=(5.0, 0.0, 0.0), alpha_scale=1.0, rms_mm=0.01)


def test_options_min_poses_per_stripe_gives_projector_only():
    """Raising min_poses_per_stripe above the poses seen: every stripe has the projector model only."""
    poses = make_poses(PROJECTORS["left-10mm"], CAM, seed=4, depths=np.linspace(18, 55, 5))
    res = calibrate_stripes(CAM, poses, ALPHA_BY, StripesCalibOptions(min_poses_per_stripe=99))
    assert res.default_method == "projector" and set(res.heldout_rms_mm) == {"projector"}
    assert all(st.own_model is None and st.surface_model == "projector" for st in res.stripes.values())
