"""What the pipeline knows about each detected object, as numbers (issue 24).

A detection's ``score`` ranks detections but is not a probability. These per-object
measurements are what a calibrated confidence is fitted on (``headless/calibrate.py``,
on tuning seeds only): how much of the object the depth comparison itself saw change, in
how many of the views that could see it, how much of it sits where reconstructions make
false seeds (on the border of a hole, on the long triangles fusion leaves at grazing
views), how well the masks hold it together, its size, and whether it was paired.

Every function takes numpy arrays and returns numpy arrays or plain dicts; nothing here
imports bpy.
"""

from __future__ import annotations

import numpy as np

#: The evidence of one object, in the order ``changes.json`` lists it.
FEATURES = (
    "n_vertices",
    "voxels",
    "extent_m",
    "thickness_m",
    "other_distance_m",
    "seed_share",
    "vote_share",
    "seen_views",
    "border_share",
    "long_edge_share",
    "mask_agreement",
    "rank_score",
)
#: Distances to the other scan are clipped here (metres): beyond it, "far" is all it says.
MAX_OTHER_DISTANCE = 0.5
#: An edge longer than this many times the scan's median edge is a "long triangle" edge
#: (the fans fusion leaves where a surface was seen at a grazing angle).
LONG_EDGE_FACTOR = 4.0


def border_vertices(n_vertices: int, faces: np.ndarray) -> np.ndarray:
    """(n,) bool: vertices on an edge that only one face uses (the rim of a hole or of the
    scanned surface).

    Parameters
    ----------
    n_vertices : int
    faces : (m, 3) int64 vertex indices
    """
    out = np.zeros(n_vertices, bool)
    if len(faces) == 0:
        return out
    f = np.asarray(faces, np.int64)
    a = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    b = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    key = np.sort(np.minimum(a, b) * n_vertices + np.maximum(a, b))  # one int per edge
    differs = np.flatnonzero(key[1:] != key[:-1])
    starts = np.concatenate([[0], differs + 1])
    runs = np.diff(np.concatenate([starts, [len(key)]]))
    once = key[starts[runs == 1]]
    out[once // n_vertices] = True
    out[once % n_vertices] = True
    return out


def long_edge_vertices(vertices: np.ndarray, faces: np.ndarray, factor: float = LONG_EDGE_FACTOR) -> np.ndarray:
    """(n,) bool: vertices of a face with an edge over ``factor`` times the median edge.

    Parameters
    ----------
    vertices : (n, 3) float64 metres
    faces : (m, 3) int64
    """
    out = np.zeros(len(vertices), bool)
    if len(faces) == 0:
        return out
    v = np.asarray(vertices, np.float32)  # lengths to well under a micrometre: plenty
    sq = np.empty((len(faces), 3), np.float32)
    for k, (a, b) in enumerate(((0, 1), (1, 2), (2, 0))):
        d = v[faces[:, a]] - v[faces[:, b]]
        sq[:, k] = np.einsum("ij,ij->i", d, d)
    median_sq = float(np.median(sq))
    if median_sq <= 0:
        return out
    out[faces[(sq > factor * factor * median_sq).any(axis=1)].reshape(-1)] = True
    return out


def other_distances(vertices: np.ndarray, idx: np.ndarray, other: np.ndarray) -> np.ndarray:
    """(n,) float metres: for the vertices ``idx`` of ``vertices`` (n, 3), the distance to
    the nearest of the other scan's vertices ``other`` (m, 3), clipped at
    :data:`MAX_OTHER_DISTANCE` (only "near" or "far" matters); that bound elsewhere."""
    far = np.full(len(vertices), MAX_OTHER_DISTANCE)
    if len(other) and len(idx):
        from scipy.spatial import cKDTree

        far[idx] = cKDTree(other).query(vertices[idx], distance_upper_bound=MAX_OTHER_DISTANCE)[0]
        far = np.minimum(far, MAX_OTHER_DISTANCE)
    return far


def thickness(points: np.ndarray) -> float:
    """Extent (metres) of ``points`` (k, 3) along their thinnest principal axis: four
    standard deviations. A patch of a wall or floor that noise made "change" is a thin sheet
    (millimetres); an object standing on a surface shows its height or depth too."""
    if len(points) < 4:
        return 0.0
    ev = np.linalg.eigvalsh(np.cov(np.asarray(points, np.float64).T))
    return float(4.0 * np.sqrt(max(float(ev[0]), 0.0)))


def object_evidence(
    idx: np.ndarray,
    vertices: np.ndarray,
    seed: np.ndarray,
    votes: np.ndarray,
    seen: np.ndarray,
    border: np.ndarray,
    long_edge: np.ndarray,
    voxel: float,
    sv_labels: "np.ndarray | None" = None,
    edges: "np.ndarray | None" = None,
    agreement: "np.ndarray | None" = None,
    other_distance: "np.ndarray | None" = None,
) -> dict:
    """The evidence of one object (see :data:`FEATURES`).

    Parameters
    ----------
    idx : (k,) int64, the object's vertices
    vertices : (n, 3) float64 metres, the scan's
    seed : (n,) bool; votes, seen : (n,) int, views in which a vertex was a seed / comparable
    border, long_edge : (n,) bool, from :func:`border_vertices` / :func:`long_edge_vertices`
    voxel : float, the object grid (metres)
    sv_labels : (n,) int supervoxel per vertex; edges : (E, 2) supervoxel pairs;
    agreement : (E,) float in [0, 1], how often the masks hold each edge's two supervoxels
        together (None for methods without masks)
    other_distance : (k,) float metres, each of the object's vertices' distance to the
        nearest vertex of the other scan (reference frame); None: not measured (0)

    Returns
    -------
    dict of floats: ``n_vertices``; ``voxels`` (occupied ``voxel`` cells); ``extent_m``
    (box diagonal); ``thickness_m`` (:func:`thickness`); ``other_distance_m`` (median of
    ``other_distance``, clipped at :data:`MAX_OTHER_DISTANCE`: how far the other scan's
    surface is, the depth difference in 3D); ``seed_share``; ``vote_share`` (mean votes / seen over its vertices
    seen at least once); ``seen_views`` (median views comparing them); ``border_share``;
    ``long_edge_share``; ``mask_agreement`` (mean agreement of the edges inside it; -1
    without masks or inner edges). The pipeline adds ``rank_score``, the object's ranking
    score (``objects.object_score``), which its ``score`` no longer is once calibrated.
    """
    idx = np.asarray(idx, np.int64)
    pts = vertices[idx]
    cells = np.unique(np.floor(pts / voxel).astype(np.int64), axis=0)
    s = seen[idx].astype(np.float64)
    looked = s > 0
    inner = -1.0
    if agreement is not None and sv_labels is not None and edges is not None and len(edges):
        mine = np.zeros(max(int(sv_labels.max()), int(edges.max())) + 1, bool)
        mine[np.unique(sv_labels[idx])] = True
        both = mine[edges[:, 0]] & mine[edges[:, 1]]
        if both.any():
            inner = float(np.mean(agreement[both]))
    far = 0.0
    if other_distance is not None and len(other_distance):
        far = float(min(np.median(other_distance), MAX_OTHER_DISTANCE))
    return {
        "n_vertices": float(len(idx)),
        "voxels": float(len(cells)),
        "extent_m": float(np.linalg.norm(pts.max(0) - pts.min(0))) if len(idx) else 0.0,
        "thickness_m": thickness(pts),
        "other_distance_m": far,
        "seed_share": float(seed[idx].mean()) if len(idx) else 0.0,
        "vote_share": float(np.mean(votes[idx][looked] / s[looked])) if looked.any() else 0.0,
        "seen_views": float(np.median(s)) if len(idx) else 0.0,
        "border_share": float(border[idx].mean()) if len(idx) else 0.0,
        "long_edge_share": float(long_edge[idx].mean()) if len(idx) else 0.0,
        "mask_agreement": inner,
    }
