"""3D reconstruction outputs: dense depth maps from stripe points, 3D points, meshes and depth pictures
(:mod:`endo3d.reconstruct.dense`). Writers of point clouds and meshes are in :mod:`endo3d.io.ply`."""

from endo3d.reconstruct.dense import (
    DenseDepth,
    DenseOptions,
    Mesh,
    dense_depth,
    depth_figure,
    depth_picture,
    depth_picture_with_bar,
    mesh_from_depth,
    points_from_depth,
)

__all__ = ["DenseDepth", "DenseOptions", "Mesh", "dense_depth", "depth_figure", "depth_picture",
           "depth_picture_with_bar", "mesh_from_depth", "points_from_depth"]
