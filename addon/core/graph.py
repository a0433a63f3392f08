"""Which supervoxels belong together: the segmentation-mask constraint (paper §3.2, eq. 3-4).

Each posed image carries a 2D mask label per pixel (``label_map``) and the mesh vertex
seen at that pixel (``pixel_vertex``, from the depth render). A supervoxel takes, per
image, the most frequent mask among its pixels; two adjacent supervoxels are joined by a
"same mask" edge when they carry the same mask in at least one image. Those edges get the
Potts weight in :func:`addon.core.optimise.optimise_changes`; all other edges get none.

:func:`photo_weights` is the photoconsistency baseline of Taneja et al. (paper eq. 5).
"""

from __future__ import annotations

from typing import Iterable, Tuple

import numpy as np

from .params import default

#: A supervoxel's winning mask must cover at least this share of its seen pixels in that
#: image. Without it, a floor supervoxel that SAM left unlabelled but that a few pixels of
#: the chair's mask bleed onto (depth edges are never pixel exact) would take the chair's
#: label and bridge the chair to the floor. 0 gives the paper's plain "most frequent mask".
DEFAULT_MIN_SHARE = 0.3


def mask_labels_per_supervoxel(
    sv_of_vertex: np.ndarray,
    pixel_vertex: np.ndarray,
    label_map: np.ndarray,
    n_supervoxels: int,
    min_share: float = DEFAULT_MIN_SHARE,
) -> np.ndarray:
    """Each supervoxel's mask label in one image.

    Parameters
    ----------
    sv_of_vertex : (n,) int64
        Supervoxel of each mesh vertex, -1 for a vertex in no supervoxel.
    pixel_vertex : (H, W) int64
        Vertex seen at each pixel, -1 where the ray hits nothing.
    label_map : (H, W) int32
        Mask label of each pixel (>= 0), -1 where no mask covers it.
    n_supervoxels : int
        S, the number of supervoxels.
    min_share : float in [0, 1]
        The winning label must cover at least this share of the supervoxel's seen pixels
        (labelled or not); else the supervoxel gets -1 (see :data:`DEFAULT_MIN_SHARE`).

    Returns
    -------
    (S,) int64
        The most frequent label among the supervoxel's labelled pixels (ties: the smaller
        label), or -1 when none of its vertices is seen, it is seen only on unlabelled
        pixels, or its winner covers less than ``min_share`` of its seen pixels.
    """
    sv_of_vertex = np.asarray(sv_of_vertex)
    pixel_vertex = np.asarray(pixel_vertex)
    label_map = np.asarray(label_map)
    if pixel_vertex.shape != label_map.shape or pixel_vertex.ndim != 2:
        raise ValueError(
            f"pixel_vertex {pixel_vertex.shape} and label_map {label_map.shape} must be the same (H, W) image"
        )
    if not 0.0 <= min_share <= 1.0:
        raise ValueError(f"min_share must lie in [0, 1], got {min_share}")
    S = int(n_supervoxels)
    out = np.full(S, -1, dtype=np.int64)

    pv = pixel_vertex.ravel()
    seen = pv >= 0
    if seen.any() and pv.max() >= len(sv_of_vertex):
        raise ValueError(f"pixel_vertex holds vertex {pv.max()} but there are only {len(sv_of_vertex)} vertices")
    sv = sv_of_vertex[pv[seen]].astype(np.int64)
    lab = label_map.ravel()[seen].astype(np.int64)
    in_sv = sv >= 0
    sv, lab = sv[in_sv], lab[in_sv]
    if len(sv) and sv.max() >= S:
        raise ValueError(f"sv_of_vertex holds supervoxel {sv.max()} but n_supervoxels={S}")
    seen_count = np.bincount(sv, minlength=S)

    labelled = lab >= 0
    if not labelled.any():
        return out
    # One int64 key per (supervoxel, label) pair: a single np.unique counts every pair.
    key = (sv[labelled] << 32) | lab[labelled]
    keys, counts = np.unique(key, return_counts=True)
    k_sv, k_lab = keys >> 32, keys & 0xFFFFFFFF
    # Sort by supervoxel, then by count descending, then label ascending: the first row of
    # each supervoxel is its winner.
    order = np.lexsort((k_lab, -counts, k_sv))
    k_sv, k_lab, counts = k_sv[order], k_lab[order], counts[order]
    first = np.flatnonzero(np.r_[True, k_sv[1:] != k_sv[:-1]])
    win_sv, win_lab, win_count = k_sv[first], k_lab[first], counts[first]
    ok = win_count >= min_share * seen_count[win_sv]
    out[win_sv[ok]] = win_lab[ok]
    return out


def _check_edges(edges: np.ndarray, n_nodes: int) -> np.ndarray:
    edges = np.asarray(edges)
    if edges.ndim != 2 or edges.shape[1] != 2:
        raise ValueError(f"edges must be (E, 2), got {edges.shape}")
    edges = edges.astype(np.int64, copy=False)
    if len(edges) and (edges.min() < 0 or edges.max() >= n_nodes):
        raise ValueError(f"edges index nodes outside [0, {n_nodes})")
    return edges


def mask_agreement(edges: np.ndarray, per_image_labels: Iterable[np.ndarray]) -> Tuple[np.ndarray, np.ndarray]:
    """In how many images each edge's ends share a mask, and in how many both are labelled.

    Parameters
    ----------
    edges : (E, 2) int
        Supervoxel adjacency, indices into [0, S).
    per_image_labels : iterable of (S,) int64
        :func:`mask_labels_per_supervoxel` of each image (-1 = no mask). A generator is
        fine: one image is held at a time.

    Returns
    -------
    same : (E,) int32
        Images where both ends carry the same (non -1) label.
    both : (E,) int32
        Images where both ends carry some label (``same <= both``).
    """
    edges = np.asarray(edges)
    same = np.zeros(len(edges), dtype=np.int32)
    both = np.zeros(len(edges), dtype=np.int32)
    n_sv = None
    for labels in per_image_labels:
        labels = np.asarray(labels)
        if n_sv is None:
            n_sv = len(labels)
            edges = _check_edges(edges, n_sv)
            i, j = edges[:, 0], edges[:, 1]
        elif len(labels) != n_sv:
            raise ValueError(f"per-image labels must all be ({n_sv},), got {labels.shape}")
        a, b = labels[i], labels[j]
        labelled = (a >= 0) & (b >= 0)
        both += labelled
        same += labelled & (a == b)
    return same, both


def mask_edge_weights(
    edges: np.ndarray, per_image_labels: Iterable[np.ndarray], mask_weight: str = default("mask_weight")
) -> Tuple[np.ndarray, np.ndarray]:
    """The optimisation's Potts weight per supervoxel edge from the masks, and the masks'
    agreement on it (:func:`mask_agreement` of ``per_image_labels``, (S,) per image).

    ``mask_weight``: "any" (the paper: 1 where a shared mask in one image suffices),
    "majority" (1 where most images seeing both ends put them in one mask), else the share
    of the images seeing both ends that put them in one mask.

    Returns ``weights`` (E,) float and ``agreement`` (E,) float in [0, 1]: the share of
    the views holding each edge in one mask, 1 where no view sees both ends (nothing says
    they are apart), for the enclave fill and the objects stage.
    """
    same, both = mask_agreement(edges, per_image_labels)
    agreement = np.where(both > 0, same / np.maximum(both, 1), 1.0)
    if mask_weight == "any":
        weights = (same > 0).astype(float)
    elif mask_weight == "majority":
        weights = ((same > 0) & (2 * same >= both)).astype(float)
    else:
        weights = same / np.maximum(both, 1)
    return weights, agreement


def same_mask_edges(edges: np.ndarray, per_image_labels: Iterable[np.ndarray]) -> np.ndarray:
    """Which edges join supervoxels that share a mask in at least one image (paper eq. 4).

    Parameters
    ----------
    edges : (E, 2) int
    per_image_labels : iterable of (S,) int64
        One array per image, see :func:`mask_agreement`.

    Returns
    -------
    (E,) bool
        One vectorised gather per image: 100 images x 100k edges take ~0.05 s.
    """
    same, _ = mask_agreement(edges, per_image_labels)
    return same > 0


def concave_edges(edges: np.ndarray, centroids: np.ndarray, normals: np.ndarray, min_angle_deg: float) -> np.ndarray:
    """Which supervoxel edges cross a concave crease sharper than ``min_angle_deg``.

    The local-convexity test of Stein et al. (LCCP, CVPR 2014) on the supervoxel graph:
    with centroids ``x`` and outward normals ``n``, the surface between supervoxels i and j
    folds inwards (a concave crease) when ``(n_i - n_j) . (x_i - x_j) < 0``. Objects meet
    the floor, walls and the furniture they stand on in concave creases, while an object's
    own edges are mostly convex (a box's top meets its sides convexly). The 2D default
    segmenter applies the same test per pixel; here it acts on 10 cm supervoxels, whose
    mean normals survive the few centimetres a fused reconstruction rounds a crease over.

    Parameters
    ----------
    edges : (E, 2) int
        Supervoxel adjacency, indices into [0, S).
    centroids : (S, 3) float64
        Supervoxel centroids (metres).
    normals : (S, 3) float64
        Unit supervoxel normals, pointing out of the surface (the mesh's winding; the
        sign of a flipped mesh turns every concave crease convex and vice versa).
    min_angle_deg : float
        Creases whose normals differ by at most this angle are not cut.

    Returns
    -------
    (E,) bool
    """
    centroids = np.asarray(centroids, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    if centroids.shape != normals.shape or centroids.ndim != 2 or centroids.shape[1] != 3:
        raise ValueError(f"centroids and normals must both be (S, 3), got {centroids.shape} and {normals.shape}")
    edges = _check_edges(edges, len(centroids))
    i, j = edges[:, 0], edges[:, 1]
    cos = np.einsum("ij,ij->i", normals[i], normals[j])
    fold = np.einsum("ij,ij->i", normals[i] - normals[j], centroids[i] - centroids[j])
    return (fold < 0) & (cos < np.cos(np.radians(min_angle_deg)))


def photo_weights(edges: np.ndarray, sv_colors: np.ndarray, gamma: float) -> np.ndarray:
    """Taneja's photoconsistency pairwise weight gamma / (||c_i - c_j||^2 + 1).

    Colours are compared on the 0..255 scale (the inputs are in [0, 1] and multiplied by
    255 here). On the 0..1 scale the "+1" swamps every colour difference: two supervoxels
    as different as black and white (||dc||^2 = 3) would still keep a quarter of the
    weight, and a typical object/background difference of 0.2 per channel keeps 89 %. On
    0..255 one grey level of difference already halves the weight and 20 levels per
    channel cut it 1200-fold, so the term follows colour edges as Taneja intended.

    Parameters
    ----------
    edges : (E, 2) int
    sv_colors : (S, 3) float
        Mean RGB of each supervoxel, in [0, 1].
    gamma : float
        Weight of an edge between identical colours (> 0).

    Returns
    -------
    (E,) float64 in (0, gamma]
    """
    sv_colors = np.asarray(sv_colors, dtype=np.float64)
    if sv_colors.ndim != 2 or sv_colors.shape[1] != 3:
        raise ValueError(f"sv_colors must be (S, 3), got {sv_colors.shape}")
    if not np.all(np.isfinite(sv_colors)) or sv_colors.min() < 0.0 or sv_colors.max() > 1.0:
        raise ValueError("sv_colors must be finite and in [0, 1] (not 0..255)")
    if not gamma > 0:
        raise ValueError(f"gamma must be positive, got {gamma}")
    edges = _check_edges(edges, len(sv_colors))
    diff = (sv_colors[edges[:, 0]] - sv_colors[edges[:, 1]]) * 255.0
    return gamma / (np.einsum("ij,ij->i", diff, diff) + 1.0)
