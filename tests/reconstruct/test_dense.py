"""Dense depth from stripe points (exact on planes, no bridging of wide gaps or depth edges, masks),
3D points from depth (round trip through the camera), grid meshes (on the plane, cut at steps,
coloured by the texture) and depth pictures."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from endo3d.geometry.camera import Camera
from endo3d.io.images import read_image
from endo3d.reconstruct import (DenseDepth, DenseOptions, Mesh, dense_depth, depth_figure, depth_picture,
                                mesh_from_depth, points_from_depth)
from endo3d.reconstruct import reference as R

CAM = Camera("radtan", 320, 240, 300.0, 300.0, 160.0, 120.0, (0.0,) * 5)
SHAPE = CAM.shape
# tilted 20 deg about the y axis and a little about x; its steepest relative depth gradient along
# a row is ~0.16 per 100 px, inside the default max_rel_jump
NORMAL = np.array([np.sin(np.radians(20.0)), 0.1, np.cos(np.radians(20.0))])
NORMAL /= np.linalg.norm(NORMAL)
POINT = np.array([0.0, 0.0, 30.0])


def plane_z(uv: np.ndarray, cam: Camera = CAM, normal=NORMAL, point=POINT) -> np.ndarray:
    """z of the plane n . X = n . point along the rays of the pixels ``uv`` (N, 2)."""
    rays = cam.unproject(uv)
    return (rays * (normal @ point / (rays @ normal))[:, None])[:, 2]


def stripe_points(spacing: float = 40.0, first: float = 17.3, slant: float = 0.05, rows=None):
    """Points of near-vertical stripes (one per row), stripe by stripe; (uv (N, 2), stripe (N,))."""
    v = np.arange(SHAPE[0], dtype=float) if rows is None else np.asarray(rows, dtype=float)
    uv, sid = [], []
    k = 0
    while first + spacing * k + slant * (v.max() - 120.0) < SHAPE[1] - 4:
        u = first + spacing * k + slant * (v - 120.0)
        ok = (u > 0) & (u < SHAPE[1] - 1)
        uv.append(np.column_stack([u[ok], v[ok]]))
        sid.append(np.full(ok.sum(), k))
        k += 1
    return np.concatenate(uv), np.concatenate(sid)


def pixel_centres(mask: np.ndarray) -> np.ndarray:
    r, c = np.nonzero(mask)
    return np.column_stack([c, r]).astype(float)


def rounded_mask(uv: np.ndarray, shape=SHAPE) -> np.ndarray:
    m = np.zeros(shape, bool)
    c = np.floor(uv[:, 0] + 0.5).astype(int)
    r = np.floor(uv[:, 1] + 0.5).astype(int)
    ok = (r >= 0) & (r < shape[0]) & (c >= 0) & (c < shape[1])
    m[r[ok], c[ok]] = True
    return m


def check_masks(dd: DenseDepth) -> None:
    assert dd.depth_mm.dtype == np.float32 and dd.depth_mm.shape == dd.measured.shape == dd.interpolated.shape
    assert not np.any(dd.measured & dd.interpolated)
    np.testing.assert_array_equal(np.isfinite(dd.depth_mm), dd.measured | dd.interpolated)
    np.testing.assert_array_equal(dd.known, dd.measured | dd.interpolated)


# ---------------------------------------------------------------------- dense_depth
def test_tilted_plane_is_recovered_exactly_between_stripes():
    uv, _ = stripe_points()
    z = plane_z(uv)
    dd = dense_depth(uv, z, SHAPE)
    check_masks(dd)
    np.testing.assert_array_equal(dd.measured, rounded_mask(uv))
    # the measured pixels hold the measured depths
    r = np.floor(uv[:, 1] + 0.5).astype(int)
    c = np.floor(uv[:, 0] + 0.5).astype(int)
    np.testing.assert_allclose(dd.depth_mm[r, c], z, rtol=1e-6)
    # every pixel between the first and the last stripe of its row is filled, the others are not
    for row in range(SHAPE[0]):
        cols = c[r == row]
        span = np.zeros(SHAPE[1], bool)
        span[cols.min():cols.max() + 1] = True
        np.testing.assert_array_equal(dd.known[row], span)
    truth = plane_z(pixel_centres(dd.interpolated))
    rel = np.abs(dd.depth_mm[dd.interpolated] - truth) / truth
    assert dd.interpolated.sum() > 0.8 * SHAPE[0] * SHAPE[1]
    assert rel.max() < 1e-3, rel.max()
    assert rel.max() < 1e-6  # linear in 1/z is exact on a plane for a pinhole camera (float32 output)


def test_dropouts_and_dashes_are_filled_on_the_plane():
    rng = np.random.default_rng(11)
    uv, sid = stripe_points()
    keep = rng.random(len(uv)) > 0.2
    keep &= ~((sid == 0) & (uv[:, 1] >= 100) & (uv[:, 1] <= 120))  # a dash of the first stripe
    uv = uv[keep]
    dd = dense_depth(uv, plane_z(uv), SHAPE)
    check_masks(dd)
    # the dash's rows start at the second stripe; the column pass fills the corner left of it
    c0 = int(np.floor(17.3 + 0.05 * (110 - 120.0) + 0.5))
    assert dd.interpolated[110, c0:c0 + 30].all()
    truth = plane_z(pixel_centres(dd.interpolated))
    rel = np.abs(dd.depth_mm[dd.interpolated] - truth) / truth
    assert rel.max() < 1e-3, rel.max()


def test_depth_step_between_two_stripes_is_not_bridged():
    uv, _ = stripe_points(first=20.0, slant=0.0)
    z = np.where(uv[:, 0] < 150.0, 30.0, 40.0)  # the step lies between the stripes at 140 and 180
    dd = dense_depth(uv, z, SHAPE)
    check_masks(dd)
    assert not dd.known[:, 141:180].any()
    assert dd.known[:, 20:141].all() and dd.known[:, 180:301].all()
    np.testing.assert_allclose(dd.depth_mm[:, 20:141], 30.0, rtol=1e-6)
    np.testing.assert_allclose(dd.depth_mm[:, 180:301], 40.0, rtol=1e-6)
    # a gentle slope over the same distance is bridged
    dd2 = dense_depth(uv, np.where(uv[:, 0] < 150.0, 30.0, 31.0), SHAPE)
    assert dd2.interpolated[:, 141:180].all()


def test_gaps_wider_than_max_gap_are_not_bridged():
    uv, sid = stripe_points(first=20.0, slant=0.0)
    z = np.full(len(uv), 30.0)
    dd = dense_depth(uv, z, SHAPE, DenseOptions(max_gap_px=39.0))
    check_masks(dd)
    assert not dd.interpolated.any()
    np.testing.assert_array_equal(dd.measured, rounded_mask(uv))
    # default 120 px: one or two missing stripes are bridged (80, 120 px), three (160 px) are not
    for missing, bridged in (((3,), True), ((3, 4), True), ((3, 4, 5), False)):
        keep = ~np.isin(sid, missing)
        dd = dense_depth(uv[keep], z[keep], SHAPE)
        check_masks(dd)
        lo, hi = 20 + 40 * (missing[0] - 1), 20 + 40 * (missing[-1] + 1)
        assert dd.known[:, lo + 1:hi].all() == bridged and dd.known[:, lo + 1:hi].any() == bridged


def test_vertical_gaps_of_a_dashed_stripe():
    v = np.concatenate([np.arange(0, 51), np.arange(60, 101), np.arange(150, 201)]).astype(float)
    uv = np.column_stack([np.full(v.size, 100.0), v])
    z = 30.0 + 0.02 * v
    dd = dense_depth(uv, z, SHAPE)
    check_masks(dd)
    col = dd.interpolated[:, 100]
    assert col[51:60].all() and not col[101:150].any()  # 10 px bridged, 50 px (> 40) not
    assert dd.known.sum() == v.size + 9 and dd.known[:, 100].sum() == v.size + 9
    # linear in inverse depth between the two ends
    t = (np.arange(51, 60) - 50) / 10.0
    expect = 1.0 / ((1 - t) / (30.0 + 0.02 * 50) + t / (30.0 + 0.02 * 60))
    np.testing.assert_allclose(dd.depth_mm[51:60, 100], expect, rtol=1e-6)
    assert not dense_depth(uv, z, SHAPE, DenseOptions(max_vertical_gap_px=0.0)).interpolated.any()
    # a depth edge across the gap is not bridged either
    z_step = np.where(v < 55, 30.0, 40.0)
    assert not dense_depth(uv, z_step, SHAPE).interpolated.any()


def test_points_sharing_a_pixel_are_averaged_in_inverse_depth():
    uv = np.array([[10.2, 5.0], [9.9, 5.3], [30.0, 5.0]])
    dd = dense_depth(uv, np.array([20.0, 30.0, 24.0]), SHAPE)
    check_masks(dd)
    assert dd.measured.sum() == 2
    assert dd.depth_mm[5, 10] == pytest.approx(24.0, rel=1e-6)
    np.testing.assert_allclose(dd.depth_mm[5, 11:30], 24.0, rtol=1e-6)


def test_missing_and_outside_points_are_ignored():
    uv = np.array([[np.nan, 3.0], [5.0, np.nan], [5.0, 3.0], [9.0, 3.0], [-0.6, 3.0], [319.5, 3.0],
                   [-0.5, 4.0], [319.49, 4.0], [7.0, 239.5], [7.0, -0.5]])
    z = np.array([30.0, 30.0, np.nan, -1.0, 30.0, 30.0, 30.0, 30.0, 30.0, 30.0])
    dd = dense_depth(uv, z, SHAPE)
    check_masks(dd)
    assert np.argwhere(dd.measured).tolist() == [[0, 7], [4, 0], [4, 319]]
    assert not dd.known[3].any()
    assert dense_depth(np.zeros((0, 2)), np.zeros(0), SHAPE).known.sum() == 0


@pytest.mark.parametrize("stride", [2, 3])
def test_strided_map_is_the_full_map_at_every_stride_th_pixel(stride):
    # the dashed stripes with drop-outs on the tilted plane: the map of every stride-th row and
    # column equals the full map there (both exact on the plane along the rows; a measured pixel
    # holds its point's depth, up to half a pixel, or half a stride, off), and knows nearly the same pixels
    rng = np.random.default_rng(5)
    uv, sid = stripe_points()
    keep = (rng.random(len(uv)) > 0.2) & ~((sid == 2) & (uv[:, 1] >= 60) & (uv[:, 1] < 90))
    uv = uv[keep]
    z = plane_z(uv)
    full = dense_depth(uv, z, SHAPE)
    sub = dense_depth(uv, z, SHAPE, stride_px=stride)
    check_masks(sub)
    assert sub.depth_mm.shape == (-(-SHAPE[0] // stride), -(-SHAPE[1] // stride))
    ref = full.depth_mm[::stride, ::stride]
    both = np.isfinite(ref) & np.isfinite(sub.depth_mm)
    rel = np.abs(sub.depth_mm[both] - ref[both]) / ref[both]
    # the plane's depth changes by < 0.2 % per pixel: a measured pixel's offset, carried on by the
    # column pass, stays below that per stride pixel
    assert rel.max() < 2e-3 * stride and np.median(rel) < 1e-6, (rel.max(), np.median(rel))
    assert both.sum() >= 0.97 * np.isfinite(ref).sum()
    assert np.isfinite(sub.depth_mm).sum() <= 1.03 * np.isfinite(ref).sum()
    # the same gap in image pixels: the 30 missing rows of stripe 2 are bridged at any stride, a
    # 120 px hole (three stripes gone) is not
    gone = (uv[:, 0] > 95.0) & (uv[:, 0] < 215.0)
    hole = dense_depth(uv[~gone], z[~gone], SHAPE, DenseOptions(max_gap_px=100.0), stride_px=stride)
    assert not hole.known[:, 140 // stride:175 // stride].any()


def test_strided_map_keeps_depth_edges():
    uv, _ = stripe_points()
    z = np.where(uv[:, 0] < 150.0, 30.0, 33.0)  # a 10 % step between two stripes 40 px apart
    for stride in (1, 2, 3):
        dd = dense_depth(uv, z, SHAPE, stride_px=stride)
        assert not dd.known[:, -(-150 // stride):165 // stride].any()


def test_arguments_are_checked():
    for bad in (0, 1.5, True, -2):
        with pytest.raises(ValueError, match="stride_px"):
            dense_depth(np.zeros((3, 2)), np.zeros(3), SHAPE, stride_px=bad)
    with pytest.raises(ValueError, match="uv"):
        dense_depth(np.zeros((3, 3)), np.zeros(3), SHAPE)
    with pytest.raises(ValueError, match="depth_mm"):
        dense_depth(np.zeros((3, 2)), np.zeros(4), SHAPE)
    with pytest.raises(ValueError, match="image_shape"):
        dense_depth(np.zeros((3, 2)), np.zeros(3), (0, 5))
    for field in ("max_gap_px", "max_vertical_gap_px", "max_rel_jump"):
        with pytest.raises(ValueError, match=field):
            DenseOptions(**{field: -1.0})
        with pytest.raises(ValueError, match=field):
            DenseOptions(**{field: float("nan")})


@settings(max_examples=60, deadline=None)
@given(n=st.integers(0, 300), seed=st.integers(0, 2**31 - 1), max_gap=st.floats(0.0, 200.0),
       max_vgap=st.floats(0.0, 60.0), jump=st.floats(0.0, 5.0))
def test_masks_and_bounds_property(n, seed, max_gap, max_vgap, jump):
    rng = np.random.default_rng(seed)
    shape = (30, 50)
    uv = np.column_stack([rng.uniform(-2.0, shape[1] + 1.0, n), rng.uniform(-2.0, shape[0] + 1.0, n)])
    z = rng.uniform(10.0, 100.0, n)
    opt = DenseOptions(max_gap_px=max_gap, max_vertical_gap_px=max_vgap, max_rel_jump=jump)
    dd = dense_depth(uv, z, shape, opt)
    check_masks(dd)
    np.testing.assert_array_equal(dd.measured, rounded_mask(uv, shape))
    inside = rounded_mask(uv[:, :], shape).any()
    if inside:
        # inverse-depth interpolation (and the averaging of shared pixels) stays within the inputs
        known = dd.depth_mm[dd.known]
        assert known.min() >= np.float32(z.min()) * (1 - 1e-6) and known.max() <= np.float32(z.max()) * (1 + 1e-6)
    # the order of the points does not matter
    perm = rng.permutation(n)
    dd2 = dense_depth(uv[perm], z[perm], shape, opt)
    np.testing.assert_array_equal(dd2.measured, dd.measured)
    np.testing.assert_array_equal(dd2.interpolated, dd.interpolated)
    np.testing.assert_allclose(dd2.depth_mm, dd.depth_mm, rtol=1e-6)


# ---------------------------------------------------------------------- points_from_depth
@pytest.mark.parametrize("cam", [
    CAM,
    Camera("radtan", 160, 120, 150.0, 152.0, 81.0, 58.5, (-0.25, 0.08, 0.001, -0.0005, -0.01)),
    Camera("fisheye", 160, 120, 90.0, 90.0, 79.5, 60.2, (-0.04, 0.01, -0.003, 0.0005)),
], ids=["pinhole", "radtan", "fisheye"])
def test_points_from_depth_round_trip(cam):
    rng = np.random.default_rng(2)
    depth = rng.uniform(15.0, 60.0, cam.shape)
    depth[rng.random(cam.shape) < 0.1] = np.nan
    pts = points_from_depth(cam, depth)
    assert pts.shape == cam.shape + (3,) and pts.dtype == np.float64
    ok = np.isfinite(depth)
    np.testing.assert_array_equal(np.all(np.isfinite(pts), axis=2), ok)
    np.testing.assert_allclose(pts[..., 2][ok], depth[ok], rtol=1e-12)
    uv, valid = cam.project(pts[ok])
    assert valid.all()
    np.testing.assert_allclose(uv, pixel_centres(ok), atol=1e-6)
    with pytest.raises(ValueError, match="depth_mm"):
        points_from_depth(cam, depth[:-1])


# ---------------------------------------------------------------------- mesh_from_depth
def test_mesh_of_a_plane():
    v, u = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    depth = plane_z(np.column_stack([u.ravel(), v.ravel()]).astype(float)).reshape(SHAPE)
    tex = np.zeros(SHAPE + (3,), np.uint8)
    tex[..., 0] = u % 256
    tex[..., 1] = v % 256
    tex[..., 2] = 7
    m = mesh_from_depth(CAM, depth, tex, stride_px=4)
    assert isinstance(m, Mesh)
    h, w = len(range(0, SHAPE[0], 4)), len(range(0, SHAPE[1], 4))
    assert m.vertices.shape == (h * w, 3) and m.faces.shape == (2 * (h - 1) * (w - 1), 3)
    assert m.vertices.dtype == np.float64 and m.faces.dtype == np.int32 and m.colors.dtype == np.uint8
    np.testing.assert_allclose(m.vertices @ NORMAL, NORMAL @ POINT, rtol=1e-12)
    assert m.faces.min() == 0 and m.faces.max() == len(m.vertices) - 1
    assert np.unique(m.faces).size == len(m.vertices)  # every vertex is used
    # triangles face the camera: their normal points back towards the origin
    T = m.vertices[m.faces]
    nrm = np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])
    assert np.all(np.einsum("ij,ij->i", nrm, T[:, 0]) < 0)
    # each vertex has the colour of the texture pixel it was sampled at
    uv, _ = CAM.project(m.vertices)
    px = np.round(uv).astype(int)
    assert np.all(px % 4 == 0)
    np.testing.assert_array_equal(m.colors, tex[px[:, 1], px[:, 0]])


def test_mesh_is_cut_at_a_step_and_skips_holes():
    depth = np.full(SHAPE, 30.0)
    depth[:, 160:] = 40.0
    depth[100:130, 40:80] = np.nan
    m = mesh_from_depth(CAM, depth, None, stride_px=4)
    assert m.colors is None
    z = m.vertices[m.faces][:, :, 2]
    assert np.all(z.max(axis=1) - z.min(axis=1) < 1e-9)  # no triangle across the step
    assert np.any(z[:, 0] == 30.0) and np.any(z[:, 0] == 40.0)
    assert np.all(np.isfinite(m.vertices))
    uv, _ = CAM.project(m.vertices)
    inside_hole = (uv[:, 1] > 99.5) & (uv[:, 1] < 129.5) & (uv[:, 0] > 39.5) & (uv[:, 0] < 79.5)
    assert not inside_hole.any()
    # the smaller stride gives more triangles; a grey 16-bit texture is accepted
    tex16 = np.full(SHAPE, 40000, np.uint16)
    m2 = mesh_from_depth(CAM, depth, tex16, stride_px=2)
    assert len(m2.faces) > 3 * len(m.faces)
    assert np.all(m2.colors == 40000 >> 8)


def test_mesh_arguments_are_checked():
    depth = np.full(SHAPE, 30.0)
    with pytest.raises(ValueError, match="stride_px"):
        mesh_from_depth(CAM, depth, stride_px=0)
    with pytest.raises(ValueError, match="max_edge_rel"):
        mesh_from_depth(CAM, depth, max_edge_rel=0.0)
    with pytest.raises(ValueError, match="texture_rgb"):
        mesh_from_depth(CAM, depth, np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(ValueError, match="depth_mm"):
        mesh_from_depth(CAM, depth.T)
    empty = mesh_from_depth(CAM, np.full(SHAPE, np.nan))
    assert empty.vertices.shape == (0, 3) and empty.faces.shape == (0, 3)


def test_dense_map_to_mesh_of_the_plane():
    """The stages chained: stripe points -> dense map -> mesh, all on the plane."""
    uv, _ = stripe_points()
    dd = dense_depth(uv, plane_z(uv), SHAPE)
    m = mesh_from_depth(CAM, dd.depth_mm, stride_px=4)
    assert len(m.faces) > 1000
    np.testing.assert_allclose(m.vertices @ NORMAL, NORMAL @ POINT, rtol=1e-3)


# ---------------------------------------------------------------------- pictures
def test_depth_picture():
    import matplotlib

    depth = np.array([[10.0, 15.0, 20.0, np.nan, 5.0, 25.0]])
    pic = depth_picture(depth, range_mm=(10.0, 20.0))
    lut = np.round(matplotlib.colormaps["turbo"]([0.0, 1.0])[:, :3] * 255).astype(np.uint8)
    assert pic.shape == (1, 6, 3) and pic.dtype == np.uint8
    np.testing.assert_array_equal(pic[0, [0, 2, 3, 4, 5]], [lut[0], lut[1], [0, 0, 0], lut[0], lut[1]])
    marked = depth_picture(depth, range_mm=(10.0, 20.0), measured=np.array([[False, True, False, True, False, False]]))
    np.testing.assert_array_equal(marked[0, 1], (pic[0, 1].astype(int) + 255) // 2)
    np.testing.assert_array_equal(marked[0, 3], [0, 0, 0])  # unknown stays black
    auto = depth_picture(depth)
    assert auto.shape == pic.shape and not auto[0, 3].any()
    assert not depth_picture(np.full((2, 2), np.nan)).any()
    with pytest.raises(ValueError, match="range_mm"):
        depth_picture(depth, range_mm=(20.0, 10.0))


def test_every_depth_picture_written_carries_its_colour_bar_in_mm():
    from endo3d.reconstruct.dense import depth_bar_ticks, depth_picture_with_bar

    depth = np.linspace(18.0, 52.0, 270 * 480).reshape(270, 480)
    depth[:20, :40] = np.nan
    pic = depth_picture_with_bar(depth, (15.0, 60.0))
    assert pic.shape[0] == 270 and 480 + 40 < pic.shape[1] < 480 + 160 and pic.dtype == np.uint8
    np.testing.assert_array_equal(pic[:, :480], depth_picture(depth, (15.0, 60.0)))
    strip = pic[:, 480:]
    # the bar: the colour map from near (top) to far (bottom), and light labels beside it
    lut = depth_picture(np.array([[15.0, 60.0]]), (15.0, 60.0))[0]
    col = strip[:, 4:40].reshape(-1, 3).astype(int)
    assert np.min(np.abs(col - lut[0]).sum(1)) < 12 and np.min(np.abs(col - lut[1]).sum(1)) < 12
    assert (strip.max(axis=2) > 200).sum() > 50  # the labels' pixels
    assert depth_bar_ticks(15.0, 60.0).tolist() == [20.0, 30.0, 40.0, 50.0, 60.0]


def test_depth_figure_writes_a_png(tmp_path):
    uv, _ = stripe_points()
    dd = dense_depth(uv, plane_z(uv), SHAPE)
    out = depth_figure(tmp_path / "figs" / "depth.png", dd.depth_mm, measured=dd.measured, title="plane")
    assert out == tmp_path / "figs" / "depth.png"
    img = read_image(out)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    assert [p.name for p in out.parent.iterdir()] == ["depth.png"]


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), max_vgap=st.floats(0.0, 30.0) | st.just(1e12), jump=st.floats(0.0, 3.0),
       known_share=st.floats(0.05, 0.9), W=st.integers(1, 70))
def test_column_pass_is_the_column_by_column_fill(seed, max_vgap, jump, known_share, W):
    from endo3d.reconstruct._kernels import fill_columns, fill_rows

    rng = np.random.default_rng(seed)
    H = 40
    # runs of known rows across neighbouring columns (a dash gap ends in many columns at once),
    # with gaps of many lengths, and depths that sometimes jump
    known = rng.uniform(size=(H, W)) < known_share
    known |= np.repeat(rng.uniform(size=(H, 1)) < known_share, W, axis=1) & (rng.uniform(size=(H, W)) < 0.9)
    depth = np.where(known, rng.choice([20.0, 21.0, 35.0], size=(H, W)) + rng.uniform(0, 0.5, (H, W)),
                     np.nan).astype(np.float32)
    interp = rng.uniform(size=(H, W)) < 0.1
    ref_d, ref_i, _ = R.fill_columns(depth, interp, max_vgap, jump)
    d, i = depth.copy(), interp.copy()
    fill_columns(d, i, max_vgap, jump)
    np.testing.assert_array_equal(d, ref_d)
    np.testing.assert_array_equal(i, ref_i)
    # the sweep inside the row pass: rows written from the known pixels as points, then the columns
    v, u = np.nonzero(known)
    d2, m2, i2 = np.empty((H, W), np.float32), np.empty((H, W), bool), np.empty((H, W), bool)
    fill_rows(u.astype(float), v.astype(float), depth[v, u].astype(float), 0.0, jump, d2, m2, i2, True, max_vgap)
    d3, m3, i3 = np.empty((H, W), np.float32), np.empty((H, W), bool), np.empty((H, W), bool)
    fill_rows(u.astype(float), v.astype(float), depth[v, u].astype(float), 0.0, jump, d3, m3, i3)
    ref_d3, ref_i3, _ = R.fill_columns(d3, i3, max_vgap, jump)
    np.testing.assert_array_equal(d2, ref_d3)
    np.testing.assert_array_equal(i2, ref_i3)
    np.testing.assert_array_equal(m2, m3)


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), W=st.integers(1, 60), pa=st.floats(0.0, 1.0), pb=st.floats(0.0, 1.0))
def test_runs_minus_is_the_set_difference(seed, W, pa, pb):
    from endo3d.reconstruct._kernels import _runs_minus

    rng = np.random.default_rng(seed)
    a, b = rng.uniform(size=W) < pa, rng.uniform(size=W) < pb
    (a_lo, a_hi), (b_lo, b_hi) = R.runs(a), R.runs(b)
    out_lo, out_hi = np.zeros(2 * W + 2, np.int64), np.zeros(2 * W + 2, np.int64)
    n = _runs_minus(a_lo, a_hi, a_lo.size, b_lo, b_hi, b_lo.size, out_lo, out_hi)
    want_lo, want_hi = R.runs_minus(a_lo, a_hi, b_lo, b_hi, W)
    np.testing.assert_array_equal(out_lo[:n], want_lo)
    np.testing.assert_array_equal(out_hi[:n], want_hi)
