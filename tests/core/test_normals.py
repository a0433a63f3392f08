"""Vertex normals: area-weighted face normals, PCA fallback, orientation, bad input."""

import numpy as np
import pytest
import trimesh

from addon.core.errors import InputError
from addon.core.normals import vertex_normals


def _angle_deg(a, b, unsigned=False):
    dot = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    if unsigned:
        dot = np.abs(dot)
    return np.degrees(np.arccos(np.clip(dot, -1.0, 1.0)))


def _grid(nu, nv, step):
    """A counter-clockwise (normal +Z) triangulated grid in the XY plane."""
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    v = np.c_[i.ravel() * step, j.ravel() * step, np.zeros(nu * nv)]
    idx = i * nv + j
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def _rotation(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_tilted_plane_mesh_normals_are_exact_and_follow_winding():
    v, f = _grid(60, 50, 0.02)
    R = _rotation(1)
    v = v @ R.T + [0.3, -1.0, 2.0]
    n = vertex_normals(v, f)
    assert n.shape == (len(v), 3) and n.dtype == np.float64
    assert _angle_deg(n, np.tile(R[:, 2], (len(v), 1))).max() < 1e-4
    # Reversed winding flips every normal.
    n_rev = vertex_normals(v, f[:, ::-1])
    assert _angle_deg(n_rev, np.tile(-R[:, 2], (len(v), 1))).max() < 1e-4


def test_sphere_mesh_normals_within_2_degrees_and_outward():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.7)
    v = np.asarray(sphere.vertices) + [1.0, 2.0, 0.5]
    n = vertex_normals(v, np.asarray(sphere.faces))
    err = _angle_deg(n, v - [1.0, 2.0, 0.5])  # signed: outward
    assert err.max() < 2.0
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)


def test_plane_point_cloud_pca_within_2_degrees():
    rng = np.random.default_rng(2)
    R = _rotation(3)
    local = np.c_[rng.uniform(-1, 1, (8000, 2)), np.zeros(8000)]
    v = local @ R.T
    n = vertex_normals(v, None, radius=0.1, max_nn=30)
    assert _angle_deg(n, np.tile(R[:, 2], (len(v), 1)), unsigned=True).max() < 2.0


def test_sphere_point_cloud_pca_within_2_degrees_and_points_to_centre():
    # Fibonacci sphere, radius 1 m, ~1.8 cm spacing.
    k = 40000
    i = np.arange(k) + 0.5
    phi, theta = np.arccos(1 - 2 * i / k), np.pi * (1 + 5**0.5) * i
    u = np.c_[np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)]
    n = vertex_normals(u, None, radius=0.1, max_nn=30)
    assert _angle_deg(n, -u).max() < 2.0  # bare cloud: towards the bounding-box centre


def test_vertices_without_faces_get_pca_normals_signed_like_their_neighbours():
    v, f = _grid(40, 40, 0.02)
    v = v @ _rotation(4).T
    up = np.cross(v[f[0, 1]] - v[f[0, 0]], v[f[0, 2]] - v[f[0, 0]])
    up /= np.linalg.norm(up)
    # Drop the faces of a 6 x 6 patch in the middle: its inner vertices lose every face.
    centre = v[40 * 20 + 20]
    keep = np.linalg.norm(v[f].mean(1) - centre, axis=1) > 0.07
    n = vertex_normals(v, f[keep])
    orphan = np.setdiff1d(np.arange(len(v)), f[keep].ravel())
    assert len(orphan) >= 16
    # Signed comparison: the orphans agree with the face normals around them.
    assert _angle_deg(n[orphan], np.tile(up, (len(orphan), 1))).max() < 2.0


def test_degenerate_faces_fall_back_to_pca():
    v, f = _grid(20, 20, 0.02)
    f = np.vstack([f, [[0, 0, 1]]])  # a zero-area triangle must not produce NaN
    n = vertex_normals(v, f)
    assert np.isfinite(n).all() and np.allclose(np.abs(n[:, 2]), 1.0)


@pytest.mark.parametrize(
    "vertices, faces, fragment",
    [
        (np.zeros((4, 2)), None, "(n, 3)"),
        (np.array([[0, 0, 0], [1, 0, np.nan], [0, 1, 0]], float), None, "not finite"),
        (np.eye(3), np.array([[0, 1, 3]]), "outside [0, 3)"),
        (np.eye(3), np.array([[0.0, 1.0, 2.0]]), "integer"),
    ],
)
def test_bad_input_raises_input_error(vertices, faces, fragment):
    with pytest.raises(InputError, match=fragment.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")):
        vertex_normals(vertices, faces)


def test_bad_radius_raises_input_error():
    with pytest.raises(InputError, match="radius > 0"):
        vertex_normals(np.eye(3), None, radius=0.0)
