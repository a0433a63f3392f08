"""Pixel -> vertex maps, by nearest-vertex search and by the hit triangle."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from addon.core.errors import InputError
from addon.core.geometry import backproject, look_at, pixel_rays
from addon.core.projection import pixel_vertices, pixel_vertices_from_tri
from addon.core.scan import Intrinsics

INTR = Intrinsics(fx=60.0, fy=62.0, cx=41.0, cy=28.5, width=80, height=60)
POSE = look_at((0.1, 0.0, 1.0), (0.4, 2.0, 0.8))
X0, Z0, STEP, NX, NZ = -1.5, 0.0, 0.05, 61, 41  # wall y = 2: x in [-1.5, 1.5], z in [0, 2]


def wall_mesh():
    """Grid mesh of the wall; quad (i, j) holds faces 2q (below its diagonal), 2q+1."""
    gi, gj = np.meshgrid(np.arange(NX), np.arange(NZ))
    verts = np.stack([X0 + STEP * gi.ravel(), np.full(gi.size, 2.0), Z0 + STEP * gj.ravel()], 1)
    v = lambda i, j: j * NX + i  # noqa: E731
    faces = []
    for j in range(NZ - 1):
        for i in range(NX - 1):
            faces += [[v(i, j), v(i + 1, j), v(i + 1, j + 1)], [v(i, j), v(i + 1, j + 1), v(i, j + 1)]]
    return verts, np.array(faces)


def render_wall():
    """Analytic (depth, tri_id) of the wall seen from POSE."""
    d = pixel_rays(INTR) @ POSE[:3, :3].T  # world ray per pixel, camera z = 1
    o = POSE[:3, 3]
    t = (2.0 - o[1]) / d[..., 1]  # camera z of the hit (ray has z = 1)
    p = o + t[..., None] * d
    fx, fz = (p[..., 0] - X0) / STEP, (p[..., 2] - Z0) / STEP
    inside = (t > 0) & (fx >= 0) & (fx < NX - 1) & (fz >= 0) & (fz < NZ - 1)
    i, j = np.floor(fx).astype(int), np.floor(fz).astype(int)
    upper = (fz - j) > (fx - i)
    tri = np.where(inside, 2 * (j * (NX - 1) + i) + upper, -1)
    return np.where(inside, t, np.nan), tri


def test_nearest_vertex_matches_brute_force_and_respects_max_dist():
    verts, _ = wall_mesh()
    depth, _ = render_wall()
    valid = np.isfinite(depth)
    assert 0.3 < valid.mean() < 0.98  # some pixels miss the wall
    pix = pixel_vertices(depth, INTR, POSE, cKDTree(verts), max_dist=0.05)
    assert pix.dtype == np.int64 and pix.shape == (60, 80)
    assert (pix[~valid] == -1).all()
    pts = backproject(depth, INTR, POSE)[valid]
    brute = np.argmin(((pts[:, None] - verts[None]) ** 2).sum(-1), 1)
    assert (pix[valid] == brute).all()  # grid spacing 5 cm: all within 3.6 cm
    # A tighter radius than the half-diagonal drops the pixels between vertices.
    tight = pixel_vertices(depth, INTR, POSE, cKDTree(verts), max_dist=0.01)
    kept = tight[valid] >= 0
    dist = np.linalg.norm(pts - verts[brute], axis=1)
    assert (kept == (dist <= 0.01)).all()
    assert 0.02 < kept.mean() < 0.5


def test_triangle_path_picks_nearest_corner_of_hit_triangle():
    verts, faces = wall_mesh()
    depth, tri = render_wall()
    pix = pixel_vertices_from_tri(tri, depth, INTR, POSE, verts, faces)
    valid = tri >= 0
    assert (pix[~valid] == -1).all()
    # The chosen vertex is a corner of the hit triangle, and the nearest one.
    pts = backproject(depth, INTR, POSE)[valid]
    corners = faces[tri[valid]]
    assert (corners == pix[valid][:, None]).any(1).all()
    d_pick = np.linalg.norm(verts[pix[valid]] - pts, axis=1)
    d_all = np.linalg.norm(verts[corners] - pts[:, None], axis=2).min(1)
    np.testing.assert_allclose(d_pick, d_all)
    # On this grid the nearest corner of the hit triangle is the nearest vertex overall.
    nearest = pixel_vertices(depth, INTR, POSE, cKDTree(verts), max_dist=1.0)
    assert (nearest[valid] == pix[valid]).mean() > 0.999
    # A NaN depth with a triangle id (inconsistent renderer output) gives -1, not garbage.
    depth2 = depth.copy()
    r, c = np.argwhere(valid)[0]
    depth2[r, c] = np.nan
    assert pixel_vertices_from_tri(tri, depth2, INTR, POSE, verts, faces)[r, c] == -1


def test_bad_inputs_raise_input_error():
    verts, faces = wall_mesh()
    depth, tri = render_wall()
    with pytest.raises(InputError, match="expected"):
        pixel_vertices(depth[:, :10], INTR, POSE, cKDTree(verts))
    with pytest.raises(InputError, match="faces"):
        pixel_vertices_from_tri(np.full_like(tri, len(faces)), depth, INTR, POSE, verts, faces)
    empty = pixel_vertices(np.full((60, 80), np.nan), INTR, POSE, cKDTree(verts))
    assert (empty == -1).all()
