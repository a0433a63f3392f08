"""Per-vertex unit normals of a scan: from the mesh when it has faces, else by local PCA.

Two estimators, one entry point (:func:`vertex_normals`):

* **Faces given** -- each vertex gets the sum of the normals of the triangles around it,
  weighted by triangle area (the unnormalised cross product already carries 2 x area).
  This is O(m), exact on planes, and follows the mesh winding (counter-clockwise seen
  from the side the normal points to), so normals are oriented consistently wherever
  the winding is.
* **No faces, or a vertex no (non-degenerate) face touches** -- the eigenvector of the
  smallest eigenvalue of the covariance of its neighbours (at most ``max_nn`` of them,
  within ``radius``; Open3D's "hybrid" search, the parameters of DESIGN.md §4).

A PCA normal has no sign of its own. Inside a mesh it takes the sign of the face normals
of its neighbours; in a bare point cloud (no viewpoints known) it is flipped towards the
centre of the cloud's bounding box, which points into the room for floors, walls and
ceilings of an indoor scan. Consumers that only need the normal's line (VCCS uses
``1 - |n1 . n2|``) are unaffected by the sign.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .errors import InputError

# Queries per PCA chunk: bounds the (chunk, max_nn, 3) gather to a few tens of MB.
_PCA_CHUNK = 20000


def check_vertices(vertices) -> np.ndarray:
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError(None, f"vertices must be an (n, 3) array, got shape {v.shape}")
    if not np.isfinite(v).all():
        raise InputError(None, f"{int((~np.isfinite(v).all(1)).sum())} vertices are not finite")
    return v


def check_faces(faces, n: int) -> np.ndarray:
    f = np.asarray(faces)
    if f.size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise InputError(None, f"faces must be an (m, 3) integer array, got {f.dtype} {f.shape}")
    f = f.astype(np.int64, copy=False)
    if f.min() < 0 or f.max() >= n:
        raise InputError(None, f"faces index vertices outside [0, {n}): min {f.min()}, max {f.max()}")
    return f


def face_vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted sums of incident face normals.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64, counter-clockwise winding seen from outside

    Returns
    -------
    (n, 3) float64, **not normalised**: the length is twice the incident area, and zero
    for vertices no non-degenerate face touches.
    """
    n = len(vertices)
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    corners = faces.ravel()
    # bincount per axis is an O(m) scatter-add (np.add.at is several times slower).
    w = np.repeat(fn, 3, axis=0)
    return np.stack([np.bincount(corners, weights=w[:, k], minlength=n) for k in range(3)], 1)


def pca_normals(
    vertices: np.ndarray, query: np.ndarray, radius: float, max_nn: int, tree: cKDTree | None = None
) -> np.ndarray:
    """Unsigned PCA normals of the vertices ``query`` indexes.

    Parameters
    ----------
    vertices : (n, 3) float64, metres
    query : (q,) int64 indices into ``vertices``
    radius : float, metres; neighbours farther away are ignored
    max_nn : int; at most this many nearest neighbours (the vertex itself included)
    tree : optional cKDTree over ``vertices`` (built when omitted)

    Returns
    -------
    (q, 3) float64 unit vectors with an arbitrary sign. A vertex with fewer than three
    neighbours has no defined plane and gets an arbitrary unit vector orthogonal to the
    line through its neighbours.
    """
    n = len(vertices)
    tree = cKDTree(vertices) if tree is None else tree
    k = int(min(max_nn, n))
    out = np.empty((len(query), 3))
    for start in range(0, len(query), _PCA_CHUNK):
        q = query[start : start + _PCA_CHUNK]
        _, idx = tree.query(vertices[q], k=k, distance_upper_bound=radius)
        idx = idx.reshape(len(q), k)
        valid = idx < n  # missing neighbours come back as index n
        w = valid[..., None].astype(np.float64)
        pts = vertices[np.minimum(idx, n - 1)]
        mean = (pts * w).sum(1) / w.sum(1)
        centred = (pts - mean[:, None]) * w
        cov = np.einsum("cki,ckj->cij", centred, centred)
        _, vec = np.linalg.eigh(cov)  # eigenvalues ascending: column 0 is the normal
        out[start : start + len(q)] = vec[:, :, 0]
    return out


def vertex_normals(vertices, faces=None, radius: float = 0.1, max_nn: int = 30) -> np.ndarray:
    """Unit normal per vertex.

    Parameters
    ----------
    vertices : (n, 3) float, metres
    faces : (m, 3) int or None
        Triangles; when given, area-weighted face normals are used (and define the sign).
    radius : float
        PCA neighbourhood radius in metres (used without faces, or for vertices no
        non-degenerate face touches).
    max_nn : int
        At most this many neighbours for PCA.

    Returns
    -------
    (n, 3) float64 unit normals. Sign: from the mesh winding where faces exist; PCA
    normals inside a mesh agree with their neighbours' face normals; in a bare point cloud
    they point towards the centre of the bounding box.

    Raises
    ------
    InputError
        Wrong shapes, non-finite vertices, face indices out of range, radius <= 0.
    """
    v = check_vertices(vertices)
    n = len(v)
    if not (np.isfinite(radius) and radius > 0) or int(max_nn) < 1:
        raise InputError(None, f"normal estimation needs radius > 0 and max_nn >= 1, got {radius} and {max_nn}")
    out = np.zeros((n, 3))
    if n == 0:
        return out
    f = check_faces(faces, n) if faces is not None else np.zeros((0, 3), np.int64)
    if len(f):
        acc = face_vertex_normals(v, f)
        length = np.linalg.norm(acc, axis=1)
        # Relative threshold: a sliver whose area is ~1e-12 of the typical one is noise.
        has_face = length > 1e-12 * max(float(np.median(length)), 1e-300)
        out[has_face] = acc[has_face] / length[has_face, None]
    else:
        has_face = np.zeros(n, bool)
    missing = np.flatnonzero(~has_face)
    if len(missing) == 0:
        return out
    tree = cKDTree(v)
    nrm = pca_normals(v, missing, radius, max_nn, tree)
    if has_face.any():
        # Sign of a PCA normal: that of the summed face normals of its neighbours.
        _, idx = tree.query(v[missing], k=int(min(max_nn, n)), distance_upper_bound=radius)
        idx = idx.reshape(len(missing), -1)
        # Index n (no neighbour) reads the zero row appended to ``out``.
        ref = np.vstack([out, np.zeros((1, 3))])[idx].sum(1)
    else:
        ref = np.zeros_like(nrm)
    # No face-oriented neighbour: point into the bounding box (into the room).
    lonely = ~(np.abs(ref).sum(1) > 0)
    centre = 0.5 * (v.min(0) + v.max(0))
    ref[lonely] = centre - v[missing[lonely]]
    flip = np.einsum("ij,ij->i", nrm, ref) < 0
    nrm[flip] *= -1.0
    out[missing] = nrm
    return out
