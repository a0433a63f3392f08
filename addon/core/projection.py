"""Pixels to mesh vertices: which vertex of a scan each pixel of a render of it shows.

Both the seeds (depth render-and-compare) and the mask projection need, per rendered
view, a map ``(H, W) int64`` from pixel to the index of the vertex it shows (``-1``: the
pixel shows nothing, or nothing close enough). Two ways to build it:

* :func:`pixel_vertices_from_tri` (what the pipeline uses, with both Embree and Cycles)
  takes the triangle id per pixel the renderer returns and the nearest of that
  triangle's three corners (exact ownership, no search radius, and the vertex is always
  on the visible surface);
* :func:`pixel_vertices` back-projects the rendered depth and takes the nearest vertex
  with a k-d tree, for depth images without triangle ids. It needs a mesh dense enough
  that every visible point has a vertex within ``max_dist``: on a floor of 10 cm
  triangles ~70 % of the pixels find none within 3 cm.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .errors import InputError
from .geometry import backproject
from .scan import Intrinsics


def _check_image(name: str, image: np.ndarray, intr: Intrinsics) -> np.ndarray:
    image = np.asarray(image)
    if image.shape != (intr.height, intr.width):
        raise InputError(
            None, f"{name} is {image.shape}, expected (H, W) = ({intr.height}, {intr.width}) from the intrinsics"
        )
    return image


def pixel_vertices(
    depth: np.ndarray, intr: Intrinsics, pose: np.ndarray, vertex_tree: cKDTree, max_dist: float = 0.03
) -> np.ndarray:
    """Nearest vertex of every back-projected pixel.

    Parameters
    ----------
    depth : (H, W) float
        Rendered camera z in metres, NaN where nothing was hit.
    intr : Intrinsics
        Intrinsics of the render (H = ``intr.height``, W = ``intr.width``).
    pose : (4, 4)
        Camera-to-world (OpenCV axes) of the render, in the frame of the tree's vertices.
    vertex_tree : scipy.spatial.cKDTree
        Tree over the scan's (n, 3) vertex positions in metres.
    max_dist : float
        Largest pixel-to-vertex distance in metres that still counts as "this vertex".

    Returns
    -------
    (H, W) int64
        Vertex index per pixel; -1 where ``depth`` is NaN or the nearest vertex is
        farther than ``max_dist``.
    """
    depth = _check_image("depth", depth, intr)
    out = np.full(depth.shape, -1, dtype=np.int64)
    valid = np.isfinite(depth)
    if not valid.any():
        return out
    points = backproject(np.where(valid, depth, 0.0), intr, pose)[valid]
    dist, idx = vertex_tree.query(points, k=1, distance_upper_bound=max_dist)
    # cKDTree reports "nothing within the bound" as index n (and distance inf).
    out[valid] = np.where(np.isfinite(dist), idx, -1)
    return out


def pixel_vertices_from_tri(
    tri_id: np.ndarray, depth: np.ndarray, intr: Intrinsics, pose: np.ndarray, vertices: np.ndarray, faces: np.ndarray
) -> np.ndarray:
    """Vertex of every pixel from the triangle it hit: the nearest of its 3 corners.

    Parameters
    ----------
    tri_id : (H, W) int
        Index into ``faces`` of the triangle each pixel's ray hit, -1 for a miss.
    depth : (H, W) float
        Rendered camera z in metres (NaN for a miss), used to place the hit point.
    intr : Intrinsics
    pose : (4, 4)
        Camera-to-world (OpenCV axes), in the frame of ``vertices``.
    vertices : (n, 3) float
        Scan vertex positions in metres.
    faces : (m, 3) int
        Triangles as vertex indices.

    Returns
    -------
    (H, W) int64
        Vertex index per pixel; -1 where ``tri_id`` is -1 or ``depth`` is NaN.
    """
    tri_id = _check_image("tri_id", tri_id, intr).astype(np.int64, copy=False)
    depth = _check_image("depth", depth, intr)
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if tri_id.size and (tri_id.max() >= len(faces) or tri_id.min() < -1):
        raise InputError(
            None, f"triangle ids range over [{tri_id.min()}, {tri_id.max()}] but the mesh has {len(faces)} faces"
        )
    out = np.full(tri_id.shape, -1, dtype=np.int64)
    valid = (tri_id >= 0) & np.isfinite(depth)
    if not valid.any():
        return out
    points = backproject(np.where(valid, depth, 0.0), intr, pose)[valid]  # (k, 3)
    corners = faces[tri_id[valid]]  # (k, 3) vertex indices
    d2 = ((vertices[corners] - points[:, None, :]) ** 2).sum(-1)  # (k, 3)
    out[valid] = corners[np.arange(len(corners)), d2.argmin(1)]
    return out
