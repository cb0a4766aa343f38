"""PLY point clouds and meshes (binary little-endian), the layout Open3D, MeshLab and CloudCompare open.

Point cloud: element ``vertex`` with ``x, y, z`` float32 (mm, camera frame: x right, y down,
z forward), then as given ``nx, ny, nz`` float32, ``red, green, blue`` uchar, ``stripe_id`` int32 and
``confidence`` float32. Mesh: ``vertex`` with ``x, y, z`` (and ``red, green, blue``), element
``face`` with ``property list uchar int vertex_indices`` (triangles). See ``docs/formats.md``.

Writers are atomic: the file is written next to its target under a hidden name and renamed into
place, so a reader never sees half a file.
"""

from __future__ import annotations

import io
import struct
from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement, PlyParseError

from endo3d.io.atomic import atomic_file
from endo3d.io.errors import InputError

__all__ = ["read_ply", "write_mesh_ply", "write_point_cloud_ply"]

_FRAME_COMMENT = "endo3d: millimetres, camera frame (x right, y down, z forward)"

# What a damaged file can make plyfile (or numpy under it) raise.
_PARSE_ERRORS = (PlyParseError, ValueError, TypeError, IndexError, KeyError, EOFError, OverflowError,
                 struct.error, UnicodeDecodeError, MemoryError)


def _column(name: str, arr, n: int, width: int | None) -> np.ndarray:
    """``arr`` as (n,) or (n, width), or a ValueError naming the argument."""
    a = np.asarray(arr)
    want = (n,) if width is None else (n, width)
    if a.shape != want:
        shape = "(N,)" if width is None else f"(N, {width})"
        raise ValueError(f"{name}: must be {shape} with N = {n} (one row per vertex), got shape {a.shape}")
    return a


def _write_atomic(path: Path, ply: PlyData) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path) as tmp, open(tmp, "wb") as f:
        ply.write(f)


def _vertex_fields(points: np.ndarray, colors, normals, n: int) -> list[tuple[str, np.dtype, np.ndarray]]:
    fields = [("x", np.dtype("<f4"), points[:, 0]), ("y", np.dtype("<f4"), points[:, 1]),
              ("z", np.dtype("<f4"), points[:, 2])]
    if normals is not None:
        nrm = _column("normals", normals, n, 3).astype(np.float64)
        fields += [("nx", np.dtype("<f4"), nrm[:, 0]), ("ny", np.dtype("<f4"), nrm[:, 1]),
                   ("nz", np.dtype("<f4"), nrm[:, 2])]
    if colors is not None:
        col = _column("colors", colors, n, 3)
        if col.dtype != np.uint8:
            raise ValueError(f"colors: must be uint8 RGB, got {col.dtype}")
        fields += [("red", np.dtype("u1"), col[:, 0]), ("green", np.dtype("u1"), col[:, 1]),
                   ("blue", np.dtype("u1"), col[:, 2])]
    return fields


def _structured(fields: list[tuple[str, np.dtype, np.ndarray]], keep: np.ndarray | slice) -> np.ndarray:
    first = fields[0][2][keep]
    out = np.empty(first.shape[0], dtype=[(name, dt) for name, dt, _ in fields])
    for name, _, values in fields:
        out[name] = values[keep]
    return out


def write_point_cloud_ply(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None,
                          stripe_id: np.ndarray | None = None, confidence: np.ndarray | None = None,
                          normals: np.ndarray | None = None) -> int:
    """Write a point cloud as a binary little-endian PLY file.

    Parameters
    ----------
    path : path
        The file; its folder is created if needed, an existing file is replaced (atomically).
    points : (N, 3) float, mm
        Points in the camera frame. Rows with a non-finite coordinate (or one beyond float32's
        range) are dropped, with their colour, stripe id, confidence and normal.
    colors : (N, 3) uint8, optional
        RGB per point, as ``red, green, blue`` uchar.
    stripe_id : (N,) int, optional
        The stripe each point lies on, as ``stripe_id`` int32.
    confidence : (N,) float, optional
        As ``confidence`` float32.
    normals : (N, 3) float, optional
        As ``nx, ny, nz`` float32.

    Returns
    -------
    int
        The number of points written.

    Examples
    --------
    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     n = write_point_cloud_ply(Path(tmp) / "cloud.ply", np.array([[0.0, 1.0, 30.0], [np.nan, 0.0, 0.0]]),
    ...                               stripe_id=np.array([3, 4]))
    ...     back = read_ply(Path(tmp) / "cloud.ply")
    >>> n, back["points"].tolist(), back["stripe_id"].tolist()
    (1, [[0.0, 1.0, 30.0]], [3])
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points: must be (N, 3) in mm, got shape {pts.shape}")
    n = pts.shape[0]
    fields = _vertex_fields(pts, colors, normals, n)
    if stripe_id is not None:
        sid = _column("stripe_id", stripe_id, n, None)
        if not np.issubdtype(sid.dtype, np.integer):
            raise ValueError(f"stripe_id: must be integers, got {sid.dtype}")
        i32 = np.iinfo(np.int32)
        if sid.size and (sid.min() < i32.min or sid.max() > i32.max):
            raise ValueError("stripe_id: must fit in int32")
        fields.append(("stripe_id", np.dtype("<i4"), sid))
    if confidence is not None:
        fields.append(("confidence", np.dtype("<f4"), _column("confidence", confidence, n, None).astype(np.float64)))
    # NaN fails the comparison; a coordinate beyond float32's range would be written as inf
    keep = np.all(np.abs(pts) <= np.finfo(np.float32).max, axis=1)
    vertex = PlyElement.describe(_structured(fields, keep), "vertex")
    _write_atomic(Path(path), PlyData([vertex], text=False, byte_order="<",
                                      comments=[f"{_FRAME_COMMENT}; point cloud"]))
    return int(keep.sum())


def write_mesh_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Write a triangle mesh as a binary little-endian PLY file.

    Parameters
    ----------
    path : path
        The file; its folder is created if needed, an existing file is replaced (atomically).
    vertices : (V, 3) float, mm
        Finite vertex positions, written as ``x, y, z`` float32.
    faces : (F, 3) int
        Vertex indices in [0, V) of each triangle, as ``vertex_indices`` (``list uchar int``).
    colors : (V, 3) uint8, optional
        RGB per vertex, as ``red, green, blue`` uchar.

    Examples
    --------
    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     write_mesh_ply(Path(tmp) / "mesh.ply", np.array([[0.0, 0, 30], [1, 0, 30], [0, 1, 30]]),
    ...                    np.array([[0, 2, 1]]))
    ...     back = read_ply(Path(tmp) / "mesh.ply")
    >>> back["faces"].tolist(), back["points"].shape
    ([[0, 2, 1]], (3, 3))
    """
    vtx = np.asarray(vertices, dtype=np.float64)
    if vtx.ndim != 2 or vtx.shape[1] != 3:
        raise ValueError(f"vertices: must be (V, 3) in mm, got shape {vtx.shape}")
    if not np.all(np.isfinite(vtx)):
        raise ValueError("vertices: must be finite (drop the missing points before meshing)")
    tri = np.asarray(faces)
    if tri.ndim != 2 or tri.shape[1] != 3 or not (np.issubdtype(tri.dtype, np.integer) or tri.size == 0):
        raise ValueError(f"faces: must be (F, 3) integer vertex indices, got shape {tri.shape} {tri.dtype}")
    if tri.size and (tri.min() < 0 or tri.max() >= vtx.shape[0]):
        raise ValueError(f"faces: vertex indices must lie in [0, {vtx.shape[0]}), got {tri.min()}..{tri.max()}")
    fields = _vertex_fields(vtx, colors, None, vtx.shape[0])
    vertex = PlyElement.describe(_structured(fields, slice(None)), "vertex")
    face_arr = np.empty(tri.shape[0], dtype=[("vertex_indices", "<i4", (3,))])
    face_arr["vertex_indices"] = tri
    face = PlyElement.describe(face_arr, "face")
    _write_atomic(Path(path), PlyData([vertex, face], text=False, byte_order="<",
                                      comments=[f"{_FRAME_COMMENT}; triangle mesh"]))


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """Read a PLY point cloud or triangle mesh (binary or ASCII).

    Parameters
    ----------
    path : path

    Returns
    -------
    dict of str to ndarray
        ``points`` (N, 3) float64; ``colors`` (N, 3) when the vertices have ``red, green, blue``;
        ``normals`` (N, 3) float64 when they have ``nx, ny, nz``; every other vertex property by
        its name, (N,) as stored (e.g. ``stripe_id`` int32, ``confidence`` float32); ``faces``
        (F, 3) int32 when the file has a ``face`` element.

    Raises
    ------
    InputError
        The file is missing, is not a readable PLY file, has no ``x, y, z`` vertices, has faces
        that are not triangles or that index missing vertices; the message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file" if not path.exists() else f"{path}: is a folder, not a PLY file")
    try:
        # read into memory: no memory map left open on the file
        ply = PlyData.read(io.BytesIO(path.read_bytes()))
        elements = {el.name: el.data for el in ply.elements}
    except _PARSE_ERRORS as err:
        raise InputError(f"{path}: not a readable PLY file ({err})") from None
    v = elements.get("vertex")
    names = v.dtype.names if v is not None else None
    if not names or not {"x", "y", "z"} <= set(names):
        raise InputError(f"{path}: not a point cloud or mesh (no vertex element with x, y, z)")
    # a damaged body can hold signalling NaNs, whose cast would warn: they read as NaN
    with np.errstate(invalid="ignore"):
        out: dict[str, np.ndarray] = {"points": np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64)}
        taken = {"x", "y", "z"}
        for key, trio, dtype in (("colors", ("red", "green", "blue"), None),
                                 ("normals", ("nx", "ny", "nz"), np.float64)):
            if set(trio) <= set(names):
                arr = np.column_stack([v[t] for t in trio])
                out[key] = arr.astype(dtype) if dtype is not None else arr
                taken |= set(trio)
    for name in names:
        if name not in taken:
            out[name] = np.array(v[name])
    if "face" in elements:
        out["faces"] = _faces(path, elements["face"], out["points"].shape[0])
    return out


def _faces(path: Path, f: np.ndarray, n_vertices: int) -> np.ndarray:
    names = f.dtype.names or ()
    key = next((k for k in ("vertex_indices", "vertex_index") if k in names), None)
    if key is None:
        raise InputError(f"{path}: the face element has no vertex_indices")
    lists = f[key]
    if lists.dtype == object:
        if any(len(t) != 3 for t in lists):
            raise InputError(f"{path}: only triangle faces are supported")
        tri = np.array([np.asarray(t) for t in lists], dtype=np.int64).reshape(-1, 3)
    else:
        tri = np.asarray(lists, dtype=np.int64).reshape(len(f), -1)
        if tri.shape[1] != 3:
            raise InputError(f"{path}: only triangle faces are supported")
    if tri.size and (tri.min() < 0 or tri.max() >= n_vertices):
        raise InputError(f"{path}: faces index vertices outside [0, {n_vertices})")
    return tri.astype(np.int32)
