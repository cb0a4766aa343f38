"""``endo3d calibrate`` for a coded stripe pattern: the camera, then every stripe and the projector.

For each ``NN_white`` / ``NN_pattern`` pair the board pose comes from the white frame and the
stripes from the pattern frame (:func:`endo3d.detect.stripes.detect_stripes`), lifted onto the
board's paper. The zero-order spots (on the projector's z axis) and the stripe through them (the
plane alpha = 0) give a first projector pose (:func:`bootstrap_projector`); each track is labelled
with the stripe whose alpha is nearest to its points' direction cosine from that pose, and
:func:`endo3d.calib.stripes.calibrate_stripes` fits the projector jointly (DOE cones), each stripe
on its own, and the depth splines, compared on held-out poses. The boards are then labelled again
with the fitted projector (views whose stripes lie far from its cones are left out) and fitted once
more.

The stripes fix the projector's centre and its x axis but not its roll about that axis; the roll
matters for reading the dash codes (they are read in the projector's ``beta``). The zero-order spots
lifted onto the boards lie on the projector's z axis: their mean direction from the centre, made
perpendicular to x, fixes the roll.
"""

from __future__ import annotations

import numpy as np

from endo3d import __version__
from endo3d.calib.coded_identity import CodeTrack, code_search, identify_by_code, projector_axes
from endo3d.calib.laser import PoseSheet
from endo3d.calib.pairs import board_line_points, flat_field, pair_board_pose
from endo3d.calib.result import CalibrationResult, PairResult
from endo3d.calib.stripes import calibrate_stripes, projector_entry, to_stripe_entries
from endo3d.decode.reference import track_samples
from endo3d.decode.stripes import DecodeOptions
from endo3d.detect.stripes import detect_stripes, find_zero_order, relative_amplitude
from endo3d.geometry.projector import rotvec_from_rotation
from endo3d.io.errors import InputError
from endo3d.io.system import (SYSTEM_FILE_VERSION, CameraEntry, LaserEntry, PatternEntry, SystemFile, now_iso,
                              pattern_fingerprint)
from endo3d.patterns.pattern import Pattern


def bootstrap_projector(zero_pts: list[np.ndarray], central_pts: list[np.ndarray], track_pts: list[np.ndarray],
                        alphas: np.ndarray, search_mm: float = 25.0):
    """A first projector pose from the boards alone, to label the stripes; (R_cam_from_proj, centre) or None.

    The zero-order spots (3D, on the boards) lie on the projector's z axis; the central stripe's
    points and the spots lie in its plane alpha = 0, whose normal is the x axis. The centre lies on
    the z axis: it is the point where the direction cosines of all the stripe points cluster best
    on the pattern's alphas (a 1D search along the axis).
    """
    Z = np.array(zero_pts)
    C = np.concatenate(central_pts + [Z])
    if Z.shape[0] < 2 or C.shape[0] < 20:
        return None
    m = C.mean(axis=0)
    _, _, vt = np.linalg.svd(C - m, full_matrices=False)
    x = vt[-1]
    zm = Z.mean(axis=0)
    _, _, vz = np.linalg.svd(Z - zm, full_matrices=False)
    z = vz[0] - (vz[0] @ x) * x
    z /= np.linalg.norm(z)
    if z @ zm < 0:
        z = -z  # toward the boards
    y = np.cross(z, x)
    P = np.concatenate(track_pts)
    lam0 = -float(zm @ z)  # the point of the axis nearest to the camera
    spacing = float(np.median(np.diff(np.sort(alphas))))
    best = None
    for lam in np.linspace(lam0 - search_mm, lam0 + search_mm, 401):
        c = zm + lam * z
        V = P - c
        a = (V @ x) / np.linalg.norm(V, axis=1)
        r = np.min(np.abs(a[:, None] - alphas[None, :]), axis=1)
        cost = float(np.mean(np.minimum(r, 0.5 * spacing) ** 2))
        if best is None or cost < best[0]:
            best = (cost, c)
    c = best[1]
    # a centrosymmetric pattern looks the same turned by 180 degrees about its axis: by convention the
    # x axis points from the camera toward the projector's side (stripe ids then follow the design
    # when the projector sits at +x of the camera)
    if x @ c < 0:
        x, y = -x, -y
    return np.stack([x, y, z], axis=1), c


def _label_poses(found, pattern: Pattern, al: np.ndarray, R: np.ndarray, c: np.ndarray, scale: float):
    """Stripe sheets of every board view: each track labelled with the stripe whose alpha (times
    ``scale``) is nearest to its points' direction cosine from a projector pose (R_cam_from_proj, centre)."""
    spacing = float(np.median(np.diff(np.sort(al))))
    poses, ok_pairs = [], []
    for name, lifted, _ in found:
        sheets: dict[int, PoseSheet] = {}
        for uv, X in lifted.values():
            V = X - c
            ap = (V @ R[:, 0]) / np.linalg.norm(V, axis=1)
            a = np.median(ap)
            k = int(np.argmin(np.abs(al * scale - a)))
            if abs(al[k] * scale - a) > 0.25 * spacing:
                continue  # between two stripes: not trusted
            # only the points of the track that lie on that stripe (a track can have picked up a
            # piece of its neighbour where ink squares broke the stripes)
            keep = np.abs(ap - al[k] * scale) <= 0.25 * spacing
            if keep.sum() < 10:
                continue
            uv, X = uv[keep], X[keep]
            sid = pattern.stripes[k].id
            if sid in sheets:  # two tracks of one stripe (broken on an ink square)
                sheets[sid] = PoseSheet(name, np.r_[sheets[sid].uv, uv], np.r_[sheets[sid].points, X])
            else:
                sheets[sid] = PoseSheet(name, uv, X)
        if len(sheets) >= 3:
            poses.append(sheets)
            ok_pairs.append((name, sheets))
    return poses, ok_pairs


def check_coded_pattern(pattern: Pattern) -> None:
    """InputError when a pattern of several stripes cannot be calibrated (no code, no stripe at alpha = 0)."""
    if not any(s.dashed for s in pattern.stripes):
        raise InputError(f"pattern: {pattern.name!r} has {len(pattern.stripes)} stripes and no code: it cannot be "
                         "decoded; calibrate a coded pattern (debruijn, direct) or the single-line ruler (line)")
    if np.min(np.abs([s.alpha for s in pattern.stripes])) > 1e-9:
        raise InputError(f"pattern: {pattern.name!r} has no stripe at alpha = 0 to anchor the count on the boards")


def calibrate_coded_pairs(cam_res, board, loaded, w: np.ndarray, proj_dir, pattern: Pattern, options,
                          step) -> CalibrationResult:
    """Every stripe of a coded pattern from the board/pattern pairs, the camera calibrated (see the
    module docstring; called by :func:`endo3d.calib.system.calibrate_system`).

    Parameters
    ----------
    cam_res : CameraCalibResult
    board : Board
    loaded : list of CalibPair (frames read)
    w : (3,) the laser's colour weights
    proj_dir : Path, for the messages
    pattern : Pattern, coded
    options : CalibrateOptions — its ``camera``, ``detect`` (the board poses), ``stripe_detect`` and
        ``stripes`` stages
    step : callable(label)

    Raises
    ------
    InputError
        The zero order found on fewer than 2 boards, or too few usable pairs.
    """
    check_coded_pattern(pattern)
    cam = cam_res.camera
    al = np.array([s.alpha for s in pattern.stripes])
    results: list[PairResult] = []
    poses: list[dict[int, PoseSheet]] = []
    zero_pts = []
    found = []  # (name, lifted tracks, central track) of the boards with the zero order: the bootstrap
    found_all = []  # (name, lifted tracks, None) of every board with tracks: labelled by the projector
    no_zero: dict[str, str] = {}  # why a board gave no zero order (it is labelled by the projector then)
    code_tracks: list[CodeTrack] = []  # every board's tracks, sampled for their dashes
    sopt = options.stripe_detect
    copt = options.stripes
    for k, pair in enumerate(loaded):
        name, pat = pair.name, pair.pattern
        step(f"stripe pair {name} ({k + 1}/{len(loaded)})")
        det = detect_stripes(pat, w, sopt)
        # a laser-on photo: every stripe is painted out before the board's corners are looked for
        pose = pair_board_pose(pair, board, cam, w, options.camera, options.detect,
                               centres=det.uv if pair.laser_on_only else None)
        if isinstance(pose, str):
            results.append(PairResult(name, False, pose))
            continue
        R, t = pose
        # the stripes read in the flat-fielded frame (the board's print divided out: they read alike
        # on paper, on ink and across edges), each track's points kept where they lie on its trace
        det = detect_stripes(flat_field(pair, sopt.line_sigma_px), w, sopt)
        tri = det.track_indices()
        # not the faint ends of dashes, nor uncertain centres
        strong = (relative_amplitude(det) >= 0.35) & (det.sigma_px <= 0.2)
        lifted = {}
        for tr, idx in enumerate(tri):
            if idx.size < 20:
                continue
            idx = idx[strong[idx]]
            uv, X, _ = board_line_points(cam, board, R, t, det.uv[idx])
            if X.shape[0] >= 10:
                lifted[tr] = (uv, X)
                # (the decoder's lit rule, every 2nd row: the boards' tracks are few)
                rows, uu, lit = track_samples(det, tri[tr], 2, DecodeOptions().rel_lit)
                _, Xc, kc = board_line_points(cam, board, R, t, np.c_[uu, rows])
                if Xc.shape[0] >= 8:
                    code_tracks.append(CodeTrack(name, Xc, lit[kc]))
        if not lifted:
            results.append(PairResult(name, False, f"{pair.label}: no stripe on the board's paper"))
            continue
        found_all.append((name, lifted, None))
        zo = find_zero_order(pat, w, min_ratio=1.5)
        if not zo.found:
            no_zero[name] = zo.reason
            continue
        # the central track: through the zero order
        u0, v0 = zo.uv
        cen, bd = None, 4.0
        for tr, idx in enumerate(tri):
            if tr in lifted:
                v = det.uv[idx, 1]
                if v[0] - 40 <= v0 <= v[-1] + 40:
                    d = abs(float(np.interp(v0, v, det.uv[idx, 0])) - u0)
                    if d < bd:
                        cen, bd = tr, d
        _, Xz, _ = board_line_points(cam, board, R, t, np.array([zo.uv]))
        if cen is None or Xz.shape[0] == 0:
            no_zero[name] = "the central stripe or the zero order is not on the board's paper"
            continue
        zero_pts.append(Xz[0])
        found.append((name, lifted, cen))
    identity = copt.identity
    rp = None
    if identity in ("auto", "zero_order"):
        rp = bootstrap_projector(zero_pts, [f[1][f[2]][1] for f in found],
                                 [X for f in found for (_, X) in f[1].values()], al)
    how = "zero order"
    if rp is None:
        if identity == "zero_order":
            raise InputError(f"{proj_dir}: the zero order and the central stripe were found on fewer than 2 boards: "
                             "capture the board with the pattern's centre on it at 2 or more distances")
        # no anchor on the boards: the projector's pose, stripe count and roll from the dashes
        step("stripe identities from the pattern's code")
        ci = identify_by_code(code_tracks, pattern)
        if not ci.ok:
            zero = "" if identity == "code" else f"the zero order was found on {len(zero_pts)} board(s) (2 needed) and "
            raise InputError(f"{proj_dir}: the stripes on the boards could not be identified: {zero}{ci.reason}; "
                             "capture the board with the pattern's centre on it at 2 or more distances, or more "
                             "boards filled with stripes")
        rp = (ci.R_cam_from_proj, ci.centre_cam)
        how = "code"
        zero_pts = []  # the roll comes from the dashes, not from one spot
    R0, c0 = rp
    # every board is labelled by the projector's pose: those without the zero order too (their stripes'
    # identities follow from the geometry the zero-order boards fixed)
    poses, ok_pairs = _label_poses(found_all, pattern, al, R0, c0, 1.0)
    labelled = {n for n, _ in ok_pairs}
    label_of = {p.name: p.label for p in loaded}
    for name, _, _ in found_all:
        if name not in labelled:
            extra = f" (and no zero order: {no_zero[name]})" if name in no_zero else ""
            results.append(PairResult(name, False, f"{label_of[name]}: fewer than 3 stripes identified on the "
                                                        f"board{extra}"))
    alphas = {s.id: s.alpha for s in pattern.stripes}
    warnings: list[str] = []
    try:
        res = calibrate_stripes(cam, poses, alphas, copt)
        # the first labels came from the bootstrap pose: label again with the fitted projector (its
        # direction cosines are exact to a small share of the spacing) and fit once more
        if res.projector is not None and res.projector.ok:
            Pf = res.projector.projector
            poses2, ok2 = _label_poses(found_all, pattern, al, Pf.R_cam_from_proj, Pf.centre_cam,
                                       float(res.projector.alpha_scale))
            # a board whose pose is off (a poor white frame) puts all its stripes off the cones: drop
            # the views whose median distance to the fitted cones is far above the others'
            med = np.array([np.median(np.concatenate([np.abs(res.projector.surface(
                pattern.stripe(sid).alpha).residual(sh.points)) for sid, sh in pz.items()])) for pz in poses2])
            lim = max(4.0 * float(np.median(med)), 0.02)
            keep = med <= lim
            odd = [PairResult(nm, False, f"its stripes lie {m_ * 1e3:.0f} um from the fitted cones (the "
                                              f"others' median {np.median(med) * 1e3:.0f} um): a poor board pose")
                   for (nm, _), m_, k_ in zip(ok2, med, keep) if not k_]
            poses2 = [p_ for p_, k_ in zip(poses2, keep) if k_]
            ok2 = [o_ for o_, k_ in zip(ok2, keep) if k_]
            if len(poses2) >= copt.min_poses:
                res2 = calibrate_stripes(cam, poses2, alphas, copt)
                if res2.projector is not None and res2.projector.ok:
                    res, poses, ok_pairs = res2, poses2, ok2
                    results += odd
    except ValueError as err:
        bad = "; ".join(f"{r.name}: {r.reason}" for r in results if not r.ok)
        raise InputError(f"{proj_dir}: {err}" + (f" (rejected: {bad})" if bad else "")) from None
    for name, sheets in ok_pairs:
        n = sum(sh.points.shape[0] for sh in sheets.values())
        zmed = float(np.median(np.concatenate([sh.points[:, 2] for sh in sheets.values()])))
        results.append(PairResult(name, True, None, n, zmed, n_stripes=len(sheets)))
    by_name = {p.name: p for p in loaded}
    for r in results:
        r.note, r.file = by_name[r.name].note, by_name[r.name].label
        if r.reason and not r.reason.startswith(f"{r.name}_"):  # name the pair's file
            r.reason = f"{r.file}: {r.reason}"
    results.sort(key=lambda r: r.name)
    pe = projector_entry(res)
    warnings = list(cam_res.warnings) + list(res.warnings) + warnings + [f"pair {r.name} skipped: {r.reason}"
                                                                         for r in results if not r.ok]
    if pe is not None:
        if len(zero_pts) >= 2:
            P = pe.to_projector()
            x = P.R_cam_from_proj[:, 0]
            d = np.array(zero_pts) - P.centre_cam
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            z = d.mean(axis=0)
            z -= (z @ x) * x
            z /= np.linalg.norm(z)
            Rn = np.stack([x, np.cross(z, x), z], axis=1)
            pe = pe.model_copy(update={"rotvec_rad": tuple(map(float, rotvec_from_rotation(Rn)))})
        else:
            # the roll about the x axis from the dashes on the boards, the stripes' identities now fixed
            P = pe.to_projector()
            _, roll, _ = code_search(code_tracks, pattern, P.centre_cam, P.R_cam_from_proj[:, 0], shifts=range(0, 1))
            Rn = projector_axes(P.R_cam_from_proj[:, 0], roll)
            pe = pe.model_copy(update={"rotvec_rad": tuple(map(float, rotvec_from_rotation(Rn)))})
    sysf = SystemFile(
        version=SYSTEM_FILE_VERSION, generator=f"endo3d {__version__} calibrate", created=now_iso(),
        image_size=cam.size,
        camera=CameraEntry.from_camera(cam, cam_res.rms_px, {k: float(v) for k, v in cam_res.heldout_rms_px.items()},
                                       len(cam_res.accepted)),
        laser=LaserEntry(wavelength_nm=pattern.wavelength_nm, channel_weights=tuple(map(float, w)), line_axis="rows",
                         line_sigma_px=sopt.line_sigma_px),
        pattern=PatternEntry(name=pattern.name, n_stripes=len(pattern.stripes), fingerprint=pattern_fingerprint(pattern)),
        stripes=to_stripe_entries(res),
        projector=pe,
        depth_range_mm=res.depth_range_mm,
        quality={"camera_rms_px": float(cam_res.rms_px), "camera_model": cam_res.model,
                 "stripe_points": int(res.n_points), "stripe_pairs_used": len(poses), "stripe_pairs": len(loaded),
                 "stripe_identity": how,
                 "stripes_default_method": str(res.default_method),
                 **{f"stripes_heldout_rms_mm_{k}": float(v) for k, v in res.heldout_rms_mm.items()}},
        warnings=warnings,
    )
    return CalibrationResult(sysf, cam_res, results, stripes=res, poses=poses)
