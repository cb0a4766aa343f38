"""PLY writers and reader: round trips read back with plyfile itself, the header layout other tools
expect, dropped non-finite rows, atomic writes, and clear errors on missing or damaged files."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from plyfile import PlyData

from endo3d.io.errors import InputError
from endo3d.io.ply import read_ply, write_mesh_ply, write_point_cloud_ply


def _cloud(n: int = 40, seed: int = 5):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-20.0, 20.0, (n, 3)) + [0.0, 0.0, 40.0]
    col = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    sid = rng.integers(-1, 60, n)
    conf = rng.uniform(0.0, 1.0, n)
    nrm = rng.normal(size=(n, 3))
    return pts, col, sid, conf, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def _header(path) -> str:
    raw = path.read_bytes()
    return raw[:raw.index(b"end_header")].decode("ascii")


def test_point_cloud_round_trip_with_plyfile(tmp_path):
    pts, col, sid, conf, nrm = _cloud()
    path = tmp_path / "cloud.ply"
    assert write_point_cloud_ply(path, pts, colors=col, stripe_id=sid, confidence=conf, normals=nrm) == len(pts)
    ply = PlyData.read(str(path))
    assert ply.byte_order == "<" and not ply.text
    v = ply["vertex"].data
    assert [(name, v.dtype[name].str) for name in v.dtype.names] == [
        ("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
        ("red", "|u1"), ("green", "|u1"), ("blue", "|u1"), ("stripe_id", "<i4"), ("confidence", "<f4")]
    np.testing.assert_array_equal(np.column_stack([v["x"], v["y"], v["z"]]), pts.astype(np.float32))
    np.testing.assert_array_equal(np.column_stack([v["red"], v["green"], v["blue"]]), col)
    np.testing.assert_array_equal(v["stripe_id"], sid)
    np.testing.assert_array_equal(v["confidence"], conf.astype(np.float32))
    assert "format binary_little_endian 1.0" in _header(path)
    assert "camera frame" in _header(path)

    back = read_ply(path)
    assert set(back) == {"points", "colors", "normals", "stripe_id", "confidence"}
    assert back["points"].dtype == np.float64 and back["colors"].dtype == np.uint8
    np.testing.assert_array_equal(back["points"], pts.astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(back["colors"], col)
    np.testing.assert_allclose(back["normals"], nrm, atol=1e-6)
    np.testing.assert_array_equal(back["stripe_id"], sid)
    np.testing.assert_allclose(back["confidence"], conf, rtol=1e-6)


def test_points_only_has_just_xyz(tmp_path):
    pts = _cloud()[0]
    path = tmp_path / "xyz.ply"
    write_point_cloud_ply(path, pts)
    assert PlyData.read(str(path))["vertex"].data.dtype.names == ("x", "y", "z")
    assert set(read_ply(path)) == {"points"}


def test_non_finite_rows_are_dropped_with_their_attributes(tmp_path):
    pts, col, sid, conf, _ = _cloud(10)
    pts[2, 0] = np.nan
    pts[5, 2] = np.inf
    pts[7, 1] = -np.inf
    pts[8, 1] = 1e300  # finite, but not a float32
    keep = np.ones(10, bool)
    keep[[2, 5, 7, 8]] = False
    path = tmp_path / "cloud.ply"
    assert write_point_cloud_ply(path, pts, colors=col, stripe_id=sid, confidence=conf) == 6
    back = read_ply(path)
    np.testing.assert_allclose(back["points"], pts[keep], rtol=1e-6)
    np.testing.assert_array_equal(back["colors"], col[keep])
    np.testing.assert_array_equal(back["stripe_id"], sid[keep])
    np.testing.assert_allclose(back["confidence"], conf[keep], rtol=1e-6)


def test_empty_cloud_is_a_valid_file(tmp_path):
    path = tmp_path / "empty.ply"
    assert write_point_cloud_ply(path, np.full((3, 3), np.nan), stripe_id=np.zeros(3, int)) == 0
    back = read_ply(path)
    assert back["points"].shape == (0, 3) and back["stripe_id"].shape == (0,)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(0, 30), nan_share=st.floats(0.0, 1.0), seed=st.integers(0, 2**31 - 1))
def test_point_cloud_round_trip_property(tmp_path_factory, n, nan_share, seed):
    rng = np.random.default_rng(seed)
    pts = rng.normal(0.0, 50.0, (n, 3))
    pts[rng.random((n, 3)) < nan_share / 3] = np.nan
    sid = rng.integers(-(2**31), 2**31 - 1, n)
    path = tmp_path_factory.mktemp("prop") / "c.ply"
    keep = np.all(np.isfinite(pts), axis=1)
    assert write_point_cloud_ply(path, pts, stripe_id=sid) == keep.sum()
    back = read_ply(path)
    np.testing.assert_array_equal(back["points"], pts[keep].astype(np.float32))
    np.testing.assert_array_equal(back["stripe_id"], sid[keep])


def test_mesh_round_trip_with_plyfile(tmp_path):
    rng = np.random.default_rng(3)
    vtx = rng.uniform(-5.0, 5.0, (12, 3)) + [0.0, 0.0, 30.0]
    faces = rng.integers(0, 12, (20, 3)).astype(np.int32)
    col = rng.integers(0, 256, (12, 3), dtype=np.uint8)
    path = tmp_path / "sub" / "dir" / "mesh.ply"  # the folder is created
    write_mesh_ply(path, vtx, faces, col)
    header = _header(path)
    assert "element vertex 12" in header and "element face 20" in header
    assert "property list uchar int vertex_indices" in header
    assert "property uchar red" in header
    ply = PlyData.read(str(path))
    np.testing.assert_array_equal(np.vstack(ply["face"].data["vertex_indices"]), faces)
    back = read_ply(path)
    assert back["faces"].dtype == np.int32
    np.testing.assert_array_equal(back["faces"], faces)
    np.testing.assert_array_equal(back["colors"], col)
    np.testing.assert_allclose(back["points"], vtx, rtol=1e-6)


def test_mesh_without_colours_and_without_faces(tmp_path):
    path = tmp_path / "m.ply"
    write_mesh_ply(path, np.zeros((3, 3)), np.zeros((0, 3), np.int64))
    back = read_ply(path)
    assert set(back) == {"points", "faces"} and back["faces"].shape == (0, 3)


def test_mesh_arguments_are_checked(tmp_path):
    v = np.zeros((3, 3))
    with pytest.raises(ValueError, match="faces"):
        write_mesh_ply(tmp_path / "m.ply", v, np.array([[0, 1, 3]]))
    with pytest.raises(ValueError, match="vertices"):
        write_mesh_ply(tmp_path / "m.ply", np.full((3, 3), np.nan), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="colors"):
        write_mesh_ply(tmp_path / "m.ply", v, np.array([[0, 1, 2]]), colors=np.zeros((3, 3)))
    assert not list(tmp_path.iterdir())  # nothing written, no temporary file left


def test_point_cloud_arguments_are_checked(tmp_path):
    pts = np.zeros((4, 3))
    for kwargs, field in (({"colors": np.zeros((3, 3), np.uint8)}, "colors"),
                          ({"stripe_id": np.zeros(4)}, "stripe_id"),
                          ({"confidence": np.zeros(5)}, "confidence"),
                          ({"normals": np.zeros((4, 2))}, "normals")):
        with pytest.raises(ValueError, match=field):
            write_point_cloud_ply(tmp_path / "c.ply", pts, **kwargs)
    with pytest.raises(ValueError, match="points"):
        write_point_cloud_ply(tmp_path / "c.ply", np.zeros((4, 2)))
    assert not list(tmp_path.iterdir())


def test_write_replaces_atomically(tmp_path):
    path = tmp_path / "c.ply"
    write_point_cloud_ply(path, np.ones((5, 3)))
    write_point_cloud_ply(path, np.ones((2, 3)))
    assert read_ply(path)["points"].shape == (2, 3)
    assert [p.name for p in tmp_path.iterdir()] == ["c.ply"]


def test_missing_file_names_it(tmp_path):
    with pytest.raises(InputError, match="nope.ply: no such file"):
        read_ply(tmp_path / "nope.ply")
    with pytest.raises(InputError, match="is a folder"):
        read_ply(tmp_path)


@pytest.mark.parametrize("content", [b"", b"not a ply file at all\n", b"ply\nformat binary_little_endian 1.0\n",
                                     b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n1\n"])
def test_corrupt_file_names_it(tmp_path, content):
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    with pytest.raises(InputError, match="bad.ply"):
        read_ply(path)


def test_truncated_body_names_the_file(tmp_path):
    path = tmp_path / "cut.ply"
    write_point_cloud_ply(path, np.ones((50, 3)), stripe_id=np.arange(50))
    path.write_bytes(path.read_bytes()[:-7])
    with pytest.raises(InputError, match="cut.ply: not a readable PLY file"):
        read_ply(path)


def test_non_triangle_faces_and_bad_indices_are_refused(tmp_path):
    quad = tmp_path / "quad.ply"
    quad.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
                    "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
                    "0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n")
    with pytest.raises(InputError, match="quad.ply: only triangle"):
        read_ply(quad)
    bad = tmp_path / "bad_index.ply"
    bad.write_text(quad.read_text().replace("4 0 1 2 3", "3 0 1 9"))
    with pytest.raises(InputError, match="bad_index.ply: faces index"):
        read_ply(bad)
    ok = tmp_path / "tri.ply"
    ok.write_text(quad.read_text().replace("4 0 1 2 3", "3 0 1 2"))
    assert read_ply(ok)["faces"].tolist() == [[0, 1, 2]]


@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_damaged_files_read_or_raise_input_error(tmp_path_factory, data):
    """Any truncation or byte damage gives a result or an InputError, never another exception."""
    folder = tmp_path_factory.mktemp("damage")
    path = folder / "m.ply"
    rng = np.random.default_rng(0)
    write_mesh_ply(path, rng.normal(size=(6, 3)), rng.integers(0, 6, (4, 3)), rng.integers(0, 256, (6, 3), np.uint8))
    raw = bytearray(path.read_bytes())
    cut = data.draw(st.integers(0, len(raw)))
    raw = raw[:cut]
    for _ in range(data.draw(st.integers(0, 3))):
        if raw:
            raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    path.write_bytes(bytes(raw))
    try:
        out = read_ply(path)
    except InputError as err:
        assert "m.ply" in str(err)
    else:
        assert out["points"].shape[1] == 3
