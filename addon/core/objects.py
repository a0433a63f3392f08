"""Changed points -> objects: connected components on a 10 cm voxel grid (paper, supp. §B).

An object split by the masks into several segments (a couch's back, seat and arms) is put
back together because its parts touch on the grid. Two groups of points are joined when
some pair of them is less than one voxel (10 cm) apart along every axis, and kept apart
when every pair is two voxels (20 cm) or more apart along some axis (and no other changed
points bridge them); in between it depends on where the grid lines fall. The grid is
sparse (sorted keys of occupied voxels), so memory grows with the number of points, not
with the room's extent.
"""

from __future__ import annotations

from typing import List, Optional, Tuple

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .params import default

# The run's defaults (DetectParams is their one source; the comments say why each).
#: Grid step of the connected-component analysis (metres), as in the paper (``voxel``).
DEFAULT_VOXEL = default("voxel")
#: The smallest object kept, in vertices, for every method (the c2c baseline too). Chosen
#: on the sensor tier's tuning seed: decimated reconstructions (3-5 cm cells) hold ~30
#: vertices on a 0.05 m^2 object face, and objects of 32-34 vertices were being dropped
#: at 80 (README, "What the method does on reconstructed scans").
MIN_OBJECT_VERTICES = default("min_vertices")
#: Size (occupied voxels) at which the size term of :func:`object_score` is one half.
SCORE_HALF_VOXELS = 8.0
#: Seeded share of an object's points at which the seed term of :func:`object_score` is 1.
SCORE_FULL_SEED_SHARE = 0.5
#: Points at which the point-count term of the score is 0.5.
SCORE_HALF_POINTS = 500.0

_BITS = 21  # bits per axis in a voxel key: 2^21 voxels = 209 km at 10 cm


def _voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """(n,) int64 key of each point's voxel; neighbours differ by fixed key offsets."""
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError("points must be finite")
    if not voxel > 0:
        raise ValueError(f"voxel must be positive, got {voxel}")
    # +1 keeps a free layer at 0 so that the "-1" neighbour of any voxel has a valid key.
    ijk = np.floor((points - points.min(axis=0)) / voxel).astype(np.int64) + 1
    if ijk.max() >= (1 << _BITS) - 1:
        raise ValueError(f"points span more than {(1 << _BITS) - 2} voxels of {voxel} m")
    return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]


def connected_objects(
    points: np.ndarray, voxel: float = DEFAULT_VOXEL, min_points: int = MIN_OBJECT_VERTICES
) -> List[np.ndarray]:
    """Group points into objects by 26-connectivity of their occupied voxels.

    Parameters
    ----------
    points : (n, 3) float64
        Changed points (metres).
    voxel : float
        Grid step (metres).
    min_points : int
        Objects with fewer points are dropped.

    Returns
    -------
    list of (k,) int64
        Sorted indices into ``points``, one array per object, largest object first (ties:
        the object holding the smaller first index first).
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return []
    keys = _voxel_keys(points, voxel)
    vox, point_voxel = np.unique(keys, return_inverse=True)  # vox is sorted
    point_voxel = point_voxel.ravel()

    # 13 of the 26 neighbour offsets: each undirected voxel pair is found once.
    d = np.array(
        [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if (a, b, c) > (0, 0, 0)], dtype=np.int64
    )
    offsets = (d[:, 0] << (2 * _BITS)) + (d[:, 1] << _BITS) + d[:, 2]
    src, dst = [], []
    for off in offsets:
        target = vox + off
        pos = np.searchsorted(vox, target)
        pos = np.minimum(pos, len(vox) - 1)
        hit = vox[pos] == target
        src.append(np.flatnonzero(hit))
        dst.append(pos[hit])
    src, dst = np.concatenate(src), np.concatenate(dst)
    m = len(vox)
    graph = coo_matrix((np.ones(len(src)), (src, dst)), shape=(m, m))
    _, vox_label = connected_components(graph, directed=False)

    label = vox_label[point_voxel]
    order = np.argsort(label, kind="stable")  # indices sorted per label
    counts = np.bincount(label)
    groups = np.split(order, np.cumsum(counts)[:-1])
    groups = [g.astype(np.int64) for g in groups if len(g) >= min_points]
    groups.sort(key=lambda g: (-len(g), g[0]))
    return groups


def object_score(
    points: np.ndarray, seeded: np.ndarray, voxel: float = DEFAULT_VOXEL, split_factor: float = 1.0
) -> float:
    """Confidence in [0, 1] used to rank detections (AP).

    ``score = size_term * seed_term * point_term * split_factor`` with

    - ``size_term = n / (n + 8)``, n = occupied voxels of the object on the grid: a
      one-voxel blob scores 0.11, a 30 x 30 cm patch (~9 voxels) 0.53, a chair (~60
      voxels) 0.88. Tiny detections are mostly leftover noise.
    - ``seed_term = min(1, f / 0.5)``, f = share of the object's points that are seeds:
      how much of the object the depth comparison itself saw change, as opposed to what
      the mask propagation added. Half seeded or more counts as fully supported.
    - ``point_term = k / (k + 500)``, k = the object's points: at the same extent, a densely
      observed surface is better evidence than a sparse fringe. On the benchmark's tuning
      seed it raised AP@0.25 from 58.6 to 61.9 (sam-depth), 60.9 to 63.7 (sam-color) and
      52.7 to 60.2 (seeds) over ``size_term * seed_term``; a plain ``k / (k + 500)`` gave
      60.4, 61.1 and 59.1.
    - ``split_factor``: 1 for an object the grid found on its own; :data:`SPLIT_SCORE_FACTOR`
      (the caller's choice) for one :func:`split_by_masks` cut out of a larger grid object,
      whose extent is less sure.

    Parameters
    ----------
    points : (k, 3) float64
        The object's points (metres).
    seeded : (k,) bool
        Which of them are seed points.
    voxel : float
        Grid step (metres).
    split_factor : float in (0, 1]
        See above.

    Returns
    -------
    float in [0, 1]
    """
    points = np.asarray(points, dtype=np.float64)
    seeded = np.asarray(seeded, dtype=bool)
    if seeded.shape != (len(points),):
        raise ValueError(f"seeded must be ({len(points)},), got {seeded.shape}")
    if not 0 < split_factor <= 1:
        raise ValueError(f"split_factor must lie in (0, 1], got {split_factor}")
    if len(points) == 0:
        return 0.0
    n_vox = len(np.unique(_voxel_keys(points, voxel)))
    size_term = n_vox / (n_vox + SCORE_HALF_VOXELS)
    seed_term = min(1.0, float(seeded.mean()) / SCORE_FULL_SEED_SHARE)
    point_term = len(points) / (len(points) + SCORE_HALF_POINTS)
    return float(size_term * seed_term * point_term * split_factor)


#: Parts the masks must hold apart before one grid object is split (supervoxels each, about
#: 0.01 m^2 a supervoxel at the 0.1 m VCCS seed resolution: 10 is a 30 x 35 cm face).
#: Chosen on the sensor tier's tuning seeds 0 and 2 (DESIGN.md §8): 4 and 6 cut objects into
#: fragments (R@0.50 -1.8 on seed 0), 12 kept a real object joined (R@0.25 -1.8 on seed 2),
#: 10 ranked best with :data:`SPLIT_SCORE_FACTOR`.
SPLIT_MIN_SUPERVOXELS = default("split_min_supervoxels")
#: Concave creases (degrees between the supervoxel normals) that part a grid object even
#: where the masks hold both sides in one mask (:func:`graph.concave_edges`). On the
#: sensor tier the depth masks often run from a box or books over the crease onto the table
#: they stand on. Chosen on the tuning seeds 0 and 2 (``sam-depth`` R@0.50 83.9 -> 85.7 on
#: both, for every angle from 15 to 30; 10 lost an object at R@0.25 on seed 2, 45 and 60
#: changed nothing): 25, the middle of that range.
SPLIT_CONCAVE_DEG = default("split_concave_deg")
#: Supervoxels enough for a *standing* part: one that rests on the rest of its grid object,
#: every edge leaving it (inside the object) going down to a lower supervoxel (books on a
#: desk, a box on a table), which is rarely a fragment of the object under it. Chosen on
#: the tuning seeds 0, 2 and 3 with the creases at 25 degrees (R@0.25, ``sam-depth`` /
#: ``sam-color``): off 89.3 / 85.7, 89.3 / 87.5, 83.6 / 82.1; 4 and 5 the same, 89.3 / 87.5,
#: 91.1 / 89.3, 89.6 / 89.6; 6 lost objects on seeds 0 and 3. 0: off.
SPLIT_MIN_STANDING = default("split_min_standing")
#: How much lower (metres) the supervoxel across every edge leaving a part must be for the
#: part to stand on the rest. Chosen on the tuning seeds 0, 2 and 3: 0 and 0.01 gave the
#: same, 0.03 lost ``sam-color`` an object on seed 3, 0.05 one to four objects on seeds 2
#: and 3; 1 cm keeps a level seam (two faces of one flat top) from counting as a step.
STANDING_DROP = 0.01
#: Score factor of every object cut out of one grid object by :func:`split_by_masks`. Where
#: changed objects touch, the depth masks part objects from each other but also one object
#: at its creases (a bed's mattress from its frame): on the tuning seeds about half of the
#: splits were fragments of one object, which rank among the best-scored false positives
#: when scored like isolated objects. Ranked lower they cost no recall; AP@0.25 (sam-depth,
#: seeds 0 / 2, flood trim off) 70.2 / 56.9 at 1, 73.9 / 63.9 at 0.5, 75.5 / 67.0 at 0.15,
#: 73.2 / 66.4 at 0.05. Scaling only the smaller parts (the largest kept its score) gave
#: 73.8 / 64.9.
SPLIT_SCORE_FACTOR = default("split_score")


def split_by_masks(
    pieces: List[np.ndarray],
    sv_of_vertex: np.ndarray,
    edges: np.ndarray,
    agreement: np.ndarray,
    vertices: np.ndarray,
    min_supervoxels: int = SPLIT_MIN_SUPERVOXELS,
    apart: Optional[np.ndarray] = None,
    heights: Optional[np.ndarray] = None,
    min_standing: int = SPLIT_MIN_STANDING,
) -> Tuple[List[np.ndarray], np.ndarray]:
    """Split grid objects that the masks see as several objects (touching changed objects).

    The 10 cm grid joins everything that touches: a pillow on a moved bed, a box on a moved
    table, three nightstands side by side are one object to it, and each scores an IoU of a
    third to a half. The masks know better. Inside one grid object, the changed supervoxels
    that most views put in one mask (``agreement >= 0.5``, the majority rule of the
    optimisation's same-mask edges) form parts. When two or more parts hold at least
    ``min_supervoxels`` supervoxels each, each is an object of its own and the rest of the
    piece (small parts, vertices outside any supervoxel) goes to the part of its nearest
    vertex. A small part is taken for a fragment (a face the masks cut off at a crease),
    never an object. Edges in ``apart`` (concave creases, :func:`graph.concave_edges`)
    hold their ends in different parts whatever the masks say: a box on a moved table
    that the depth masks join to the table top is still cut off at the crease where it
    stands. A part that *stands* on the rest of its piece (``heights``: every edge leaving
    it inside the piece goes down, by more than :data:`STANDING_DROP`) is rarely a
    fragment and becomes an object from ``min_standing`` supervoxels; when only standing
    parts were lifted off a piece, the part they stood on is not counted as split (it is
    the object it was, less what stood on it). (Joining two parts back when the edges
    between them are in one mask in 20-40 % of the views, on average, changed nothing on
    the tuning seed: the boundaries of one object cut in two are as clean as those between
    two objects.)

    Parameters
    ----------
    pieces : list of (k,) int
        Vertex indices of each changed piece (from :func:`connected_objects`).
    sv_of_vertex : (n,) int
        Supervoxel of every vertex (-1: none).
    edges : (E, 2) int
        Supervoxel adjacency.
    agreement : (E,) float in [0, 1]
        Per edge, the share of the views seeing both ends that put them in one mask (1
        where no view sees both: nothing says they are apart).
    vertices : (n, 3) float64
        Vertex positions (metres).
    min_supervoxels : int >= 1
        Supervoxels a part needs to become an object of its own.
    apart : (E,) bool, optional
        Edges that never join two supervoxels into one part.
    heights : (S,) float, optional
        Height of each supervoxel's centroid (metres, +z up, as in 3RScan and Blender);
        without it no part is taken for standing.
    min_standing : int >= 0
        Supervoxels a standing part needs (0: no part is taken for standing).

    Returns
    -------
    parts : list of (k,) int64
        Sorted vertex indices, largest first (ties: smaller first index).
    was_split : (len(parts),) bool
        The part is one of several cut out of one piece (a piece left whole, or the part
        that only standing parts were lifted off: False).
    """
    from scipy.spatial import cKDTree

    sv_of_vertex = np.asarray(sv_of_vertex, dtype=np.int64)
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    agreement = np.asarray(agreement, dtype=np.float64)
    if agreement.shape != (len(edges),):
        raise ValueError(f"agreement must be ({len(edges)},), got {agreement.shape}")
    if apart is None:
        apart = np.zeros(len(edges), dtype=bool)
    apart = np.asarray(apart, dtype=bool)
    if apart.shape != (len(edges),):
        raise ValueError(f"apart must be ({len(edges)},), got {apart.shape}")
    if min_supervoxels < 1 or min_standing < 0:
        raise ValueError(
            f"min_supervoxels must be >= 1 and min_standing >= 0, got {min_supervoxels} and {min_standing}"
        )
    n_sv = int(max(sv_of_vertex.max(initial=-1), edges.max(initial=-1))) + 1
    if heights is not None:
        heights = np.asarray(heights, dtype=np.float64)
        if heights.ndim != 1 or len(heights) < n_sv:
            raise ValueError(f"heights must be (S,) with S >= {n_sv}, got {heights.shape}")
    # Only edges between supervoxels of some piece matter: filter once, not per piece.
    in_piece = np.zeros(n_sv + 1, dtype=bool)
    for idx in pieces:
        in_piece[sv_of_vertex[np.asarray(idx, dtype=np.int64)]] = True
    in_piece[-1] = False  # sv -1 (no supervoxel) is no member
    keep = in_piece[edges[:, 0]] & in_piece[edges[:, 1]]
    edges, apart = edges[keep], apart[keep]
    joined = (agreement[keep] >= 0.5) & ~apart
    local = np.full(n_sv + 1, -1, dtype=np.int64)  # supervoxel -> index in the piece
    out, split = [], []
    for idx in pieces:
        idx = np.sort(np.asarray(idx, dtype=np.int64))
        sv = sv_of_vertex[idx]
        members = np.unique(sv[sv >= 0])
        if len(members) < 2 * min_supervoxels:
            out.append(idx)
            split.append(False)
            continue
        local[members] = np.arange(len(members))
        a, b = local[edges[:, 0]], local[edges[:, 1]]
        local[members] = -1
        inside = (a >= 0) & (b >= 0)
        join = inside & joined
        graph = coo_matrix((np.ones(int(join.sum())), (a[join], b[join])), shape=(len(members), len(members)))
        n_parts, part = connected_components(graph, directed=False)
        size = np.bincount(part, minlength=n_parts)
        big = size >= min_supervoxels
        standing = np.zeros(n_parts, dtype=bool)
        if heights is not None and min_standing > 0 and big.any():
            standing = _standing(part, a[inside], b[inside], heights[members]) & (size >= min_standing)
            big |= standing
        if big.sum() < 2:
            out.append(idx)
            split.append(False)
            continue
        rank = np.full(n_parts, -1, dtype=np.int64)
        rank[big] = np.arange(int(big.sum()))
        owner = np.full(len(idx), -1, dtype=np.int64)
        has_sv = sv >= 0
        owner[has_sv] = rank[part[np.searchsorted(members, sv[has_sv])]]
        core = owner >= 0
        if not core.all():  # the rest goes with its nearest core vertex
            _, nearest = cKDTree(vertices[idx[core]]).query(vertices[idx[~core]])
            owner[~core] = owner[core][nearest]
        out.extend(idx[owner == k] for k in range(int(big.sum())))
        lifted = standing[big]
        # Only standing parts lifted off one object: that object is no fragment.
        split.extend(lifted if (~lifted).sum() == 1 else np.ones(len(lifted), dtype=bool))
    order = sorted(range(len(out)), key=lambda k: (-len(out[k]), int(out[k][0]) if len(out[k]) else 0))
    return [out[k] for k in order], np.array([bool(split[k]) for k in order], dtype=bool)


def _standing(part: np.ndarray, a: np.ndarray, b: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Which parts stand on the rest: every edge leaving them goes down by > STANDING_DROP.

    ``part`` (m,) is each supervoxel's part, ``a``, ``b`` (E,) the edges' ends and ``z``
    (m,) the supervoxels' heights (metres), all local to one piece; returns (n_parts,) bool.
    """
    n_parts = int(part.max()) + 1
    pa, pb = part[a], part[b]
    leave = pa != pb
    a, b, pa, pb = a[leave], b[leave], pa[leave], pb[leave]
    ends = np.r_[pa, pb]
    down = np.r_[z[a] > z[b] + STANDING_DROP, z[b] > z[a] + STANDING_DROP]
    n_leave = np.bincount(ends, minlength=n_parts)
    n_down = np.bincount(ends, weights=down, minlength=n_parts)
    return (n_leave > 0) & (n_down == n_leave)


def scan_objects(
    vertices: np.ndarray,
    faces: np.ndarray,
    changed: np.ndarray,
    seed: np.ndarray,
    votes: np.ndarray,
    seen: np.ndarray,
    other: np.ndarray,
    sv,
    agreement: Optional[np.ndarray] = None,
    *,
    voxel: float = DEFAULT_VOXEL,
    min_vertices: int = MIN_OBJECT_VERTICES,
    split: bool = default("split_by_masks"),
    split_concave_deg: float = SPLIT_CONCAVE_DEG,
    split_min_supervoxels: int = SPLIT_MIN_SUPERVOXELS,
    split_min_standing: int = SPLIT_MIN_STANDING,
    split_score: float = SPLIT_SCORE_FACTOR,
) -> List[Tuple[np.ndarray, float, dict]]:
    """The objects stage on one scan: its changed vertices as objects, each scored and
    with its evidence (:func:`~.evidence.object_evidence`).

    The changed vertices' :func:`connected_objects` on the ``voxel`` grid, split where the
    masks hold touching objects apart (:func:`split_by_masks`, when ``split`` and there is
    an ``agreement``; concave creases of at least ``split_concave_deg`` held apart too), and
    kept from ``min_vertices`` vertices. An object cut out of a larger grid object has its
    :func:`object_score` multiplied by ``split_score`` (DESIGN.md §8).

    Parameters
    ----------
    vertices : (n, 3) float64 metres; faces : (F, 3) int, the scan's
    changed, seed : (n,) bool per vertex
    votes, seen : (n,) int, views in which a vertex was a seed / comparable (zeros: unknown)
    other : (m, 3) float64 metres, the other scan's vertices (reference frame; may be empty)
    sv : Supervoxels (:mod:`.supervoxels`) of the scan
    agreement : (E,) float in [0, 1] per supervoxel edge, the share of views holding it in
        one mask (None: the method uses no masks)

    Returns
    -------
    list of ``(vertex indices (k,) int64 sorted, score float, evidence dict)``, in the
    order of the grid's components.
    """
    from .evidence import border_vertices, long_edge_vertices, object_evidence, other_distances

    n = len(vertices)
    border = border_vertices(n, faces)
    long_edge = long_edge_vertices(vertices, faces)
    changed_idx = np.flatnonzero(changed)
    far = other_distances(vertices, changed_idx, other)
    pieces = [changed_idx[c] for c in connected_objects(vertices[changed_idx], voxel=voxel, min_points=1)]
    from_split = np.zeros(n, dtype=bool)  # vertex of a split object
    if split and agreement is not None:
        # Touching objects the masks tell apart are objects of their own.
        apart = None
        if split_concave_deg > 0:
            from .graph import concave_edges

            apart = concave_edges(sv.edges, sv.centroids, sv.normals, split_concave_deg)
        pieces, was_split = split_by_masks(
            pieces,
            sv.labels,
            sv.edges,
            agreement,
            vertices,
            min_supervoxels=split_min_supervoxels,
            apart=apart,
            heights=sv.centroids[:, 2],
            min_standing=split_min_standing,
        )
        for q, was in zip(pieces, was_split):
            from_split[q] = was
    out = []
    for idx in pieces:
        if len(idx) < min_vertices:
            continue
        idx = np.sort(idx)
        score = object_score(
            vertices[idx], seed[idx], voxel=voxel, split_factor=split_score if from_split[idx].any() else 1.0
        )
        evidence = object_evidence(
            idx,
            vertices,
            seed,
            votes,
            seen,
            border,
            long_edge,
            voxel,
            sv.labels,
            sv.edges,
            agreement,
            other_distance=far[idx],
        )
        evidence["rank_score"] = float(score)
        out.append((idx, float(score), evidence))
    return out
