"""Pair removed and added objects that are one object moved ("this chair moved 1.2 m, 40 deg").

A moved object leaves two detections: its old place on the reference (typed ``removed``)
and its new place on the rescan (typed ``added``), both in the reference frame. This
module decides which of them are the same object and how it moved:

1. **Descriptors, cheap gates.** Each object is thinned to one vertex per ``voxel`` cell
   (the scans sample surfaces at different densities; shares and centroids should
   measure area). Per object: robust extents (height, and the two horizontal extents
   along its principal axes in the xy plane, 2nd to 98th percentile), its brightness
   (mean of r, g, b over its points) and a 4 x 4 x 4 histogram of its *normalised*
   colours (scaled to brightness 0.5: the two scans were captured at different exposures,
   and an object moved into the shade looks darker). A candidate pair must have every
   extent ratio ``>= min_size_ratio`` (a tall thin lamp is not a wide low box), a
   brightness ratio ``<= max_brightness_ratio`` (a white box is not a black one) and
   histograms with a Bhattacharyya coefficient ``>= min_color_similarity`` (a red box is
   not a blue one), and centroids at most ``max_move`` apart. Of the pairs that pass, only
   those among the ``max_candidates`` most similar partners (``size_ratio * colour
   similarity``) of either object are fitted: a fit costs about 0.3 s, and a room of
   look-alikes would otherwise cost one fit per pair. The search and ICP below use the
   normalised colours.
2. **Rotation search about +Z.** Objects in rooms mostly turn about the vertical axis:
   ``n_yaw`` yaw hypotheses turn the smaller object (less surface: the likely partial
   view) about its centroid and put that centroid over the other's, at three heights
   (centroids, bottoms or tops level). Each is scored by a truncated colour-aware
   chamfer distance (nearest neighbour in (x, y, z, ``color_weight`` * rgb)), so the
   colours pick the right turn of a symmetric shape (a box looks the same after 180 deg,
   its texture does not).
3. **Refinement.** The ``n_refine`` best local minima of that score are refined by a
   coarse-to-fine point-to-point ICP (full 6 degrees of freedom, steps solved by
   :func:`trimesh.registration.procrustes`) whose pairs are nearest neighbours in the
   same colour-aware space and must have compatible normals, moving the smaller object
   onto the larger one: every point of a partial view has a partner, and points farther
   than the shrinking search radius are left out.
4. **Fit quality, both ways.** Under the fitted transform, a point is an *inlier* when its
   nearest neighbour on the other object is within ``inlier_dist`` **and** their colours
   differ by at most ``max_color_diff`` (Euclidean RGB, after one brightness gain fitted
   on the overlap and clipped to ``max_brightness_ratio``). ``overlap`` is the larger of the
   two directions' inlier shares (one-sided, so a side not seen in one scan still
   pairs); ``rmse`` is the RMS point-to-plane residual of that direction's inliers. A fit
   is accepted when ``overlap >= min_overlap`` and ``rmse <= max_rmse``; its quality is
   ``q = overlap * (1 - 0.5 * rmse / max_rmse)`` in [0, 1].
5. **Global assignment.** :func:`scipy.optimize.linear_sum_assignment` on the cost
   ``1 - q`` (rejected pairs cost more than any accepted one and are dropped afterwards),
   so each object is in at most one pair.

Scores: pairing leaves every object's detection score as it is. Raising the score of
paired objects (the noisy-or ``1 - (1 - score) * (1 - q)``, tried first) assumed that a
false detection rarely has a shape-and-colour twin elsewhere in the room; on fused
reconstructions, where each place is seen in part, wrong pairs are common, and the raised
scores of falsely paired detections cost 3 to 10 points of AP@0.25 on the sensor tier of
the benchmark (every method; DESIGN.md §8). The fit quality stays available in
``fits``.

Limitations: only turns about +Z are searched (ICP then corrects a few degrees of tilt);
an object knocked over is not paired. Only a common change of brightness is compensated,
not a change of white balance; two objects of one shape and one texture are told apart
only by how well they fit.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from trimesh.registration import procrustes

from .detection_result import ChangeObject
from .errors import InputError
from .geometry import transform_points
from .normals import vertex_normals
from .objects import MIN_OBJECT_VERTICES
from .scan import Scan

_HIST_BINS = 4  # per RGB channel: coarse, so small shading changes stay in a bin
_REJECTED_COST = 1e3  # cost of a rejected pair in the assignment (accepted ones are <= 1)
_ICP_STAGES = 3  # ICP search radii, coarse to fine
_NORMAL_COS = 0.5  # ICP pairs need normals within 60 deg
_MIN_PAIRS = 20  # fewer ICP pairs than this: stop refining
_COARSE_POINTS = 500  # points of the moving object that score the yaw hypotheses
_DARK = 0.02  # brightness floor: a black object's colours are not blown up
_STEP_TOL = 1e-6  # ICP step (rotation entries + metres) that counts as converged


@dataclass
class PairFit:
    """How well a reference-side object fits a rescan-side object.

    Attributes
    ----------
    accepted : bool
        True when the pair passed every gate and the fit is good enough.
    reason : str
        Why it was rejected ('' when accepted).
    transform : (4, 4) float64 or None
        Old -> new (maps the reference-side points onto the rescan-side points); None when
        a gate rejected the pair before any fit.
    quality : float
        ``overlap * (1 - 0.5 * rmse / max_rmse)`` when accepted, else 0.
    overlap : float
        max(overlap_reference, overlap_rescan).
    overlap_reference, overlap_rescan : float
        Share of that side's (sampled) points with a colour-consistent partner within
        ``inlier_dist`` on the other side.
    rmse : float
        RMS point-to-plane residual (metres) of the inliers of the better direction.
    size_ratio : float
        Smallest of the three extent ratios (height, major, minor horizontal).
    color_similarity : float
        Bhattacharyya coefficient of the two normalised-colour histograms, in [0, 1].
    brightness_ratio : float
        Brighter object's brightness over the darker one's (>= 1).
    """

    accepted: bool
    reason: str
    transform: Optional[np.ndarray] = None
    quality: float = 0.0
    overlap: float = 0.0
    overlap_reference: float = 0.0
    overlap_rescan: float = 0.0
    rmse: float = float("inf")
    size_ratio: float = 0.0
    color_similarity: float = 0.0
    brightness_ratio: float = 1.0


@dataclass(frozen=True)
class PairingParams:
    """Every knob of the pairing (distances in metres, colours in [0, 1]).

    Attributes
    ----------
    max_rmse : float
        Largest accepted RMS point-to-plane residual of the fit.
    min_overlap : float in (0, 1]
        Smallest accepted one-sided inlier share.
    inlier_dist : float
        A point is an inlier when its nearest neighbour on the other object is this close
    max_color_diff : float
        ... and their RGB colours differ by at most this much (Euclidean, after a
        brightness gain fitted on the overlap).
    max_brightness_ratio : float
        Largest accepted ratio of the objects' mean brightness, and the clip of the
        fitted gain (a moved object may be lit or exposed differently, but a white box is
        not a black one).
    min_size_ratio : float
        Smallest accepted ratio of each robust extent (height, major, minor horizontal).
    min_color_similarity : float
        Smallest accepted Bhattacharyya coefficient of the 64-bin normalised-colour
        histograms.
    color_weight : float
        Metres per unit of RGB distance in the colour-aware distance of the yaw search and
        of the ICP pairs.
    n_yaw, n_refine : int
        Yaw hypotheses about +Z (per height anchor); how many of the best are refined.
    voxel : float
        Objects are thinned to one vertex per voxel of this size before fitting.
    max_points : int
        At most this many of those per object (random, reproducible with ``seed``).
    min_vertices : int
        Objects with fewer vertices are never paired.
    max_move : float
        Objects whose centroids are farther apart than this (metres) are not one object
        moved (a room is smaller; on a building-sized scan this bounds the search).
    max_candidates : int
        Only the pairs among the ``max_candidates`` most similar partners of either of
        their two objects (by the cheap descriptors, see :func:`_candidates`) are fitted;
        0 fits every pair that passes the gates.
    seed : int
    """

    max_rmse: float = 0.02
    min_overlap: float = 0.6
    inlier_dist: float = 0.04
    max_color_diff: float = 0.2
    max_brightness_ratio: float = 1.6
    min_size_ratio: float = 0.5
    min_color_similarity: float = 0.5
    color_weight: float = 0.2
    n_yaw: int = 36
    n_refine: int = 4
    voxel: float = 0.02
    max_points: int = 2000
    min_vertices: int = MIN_OBJECT_VERTICES
    max_move: float = 10.0
    max_candidates: int = 2
    seed: int = 0

    def __post_init__(self):
        if not (
            0.0 < self.min_overlap <= 1.0
            and min(self.max_rmse, self.inlier_dist, self.voxel, self.max_color_diff) > 0
            and self.color_weight >= 0
            and self.max_brightness_ratio >= 1
            and self.n_yaw >= 1
            and self.n_refine >= 1
            and self.max_points >= _MIN_PAIRS
            and self.min_vertices >= 3
            and self.max_move > 0
            and self.max_candidates >= 0
        ):
            raise InputError(
                None,
                f"pairing needs 0 < min_overlap <= 1; max_rmse, "
                f"inlier_dist, voxel and max_color_diff > 0; "
                f"color_weight >= 0; max_brightness_ratio >= 1; n_yaw and "
                f"n_refine >= 1; max_points >= {_MIN_PAIRS}; "
                f"min_vertices >= 3; max_move > 0; max_candidates >= 0",
            )


@dataclass
class _Cloud:
    """One object's points, thinned to an even density, with what the fit needs.

    points, colors, normals : (k, 3) float64 -- one vertex per ``voxel`` cell (at most
        ``max_points``), colours scaled to a mean of 0.5 over points and channels, unit
        normals (from the object's own faces, else local PCA).
    raw : (k, 3) their input colours in [0, 1].
    brightness : mean of ``raw`` over points and channels.
    centroid : (3,) of those points.  zrange : (2,) 2nd and 98th percentile of z.
    extents : (3,) height, major, minor horizontal extent (metres).
    hist : (64,) histogram of ``colors`` (sums to 1).  tree : cKDTree over ``points``.
    tree6 : cKDTree over (points, color_weight * colors), for colour-aware neighbours.
    """

    points: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    raw: np.ndarray
    brightness: float
    centroid: np.ndarray
    zrange: np.ndarray
    extents: np.ndarray
    hist: np.ndarray
    tree: cKDTree
    tree6: cKDTree
    color_weight: float


def _vertex_faces(scan: Scan):
    """The faces around each vertex of ``scan`` as CSR: ((n + 1,) offsets, (3m,) face ids)."""
    flat = np.asarray(scan.faces, dtype=np.int64).reshape(-1)
    order = np.argsort(flat, kind="stable")
    return np.searchsorted(flat[order], np.arange(scan.n_vertices + 1)), order // 3


def _faces_inside(scan: Scan, idx: np.ndarray, incidence) -> np.ndarray:
    """(f, 3) faces of ``scan`` whose three corners are all in ``idx``, re-indexed into it.

    Only the faces around the object's own vertices are looked at (not the whole scan:
    hundreds of objects on a million-face scan would be quadratic); in scan order.
    """
    offsets, face_of = incidence
    start, count = offsets[idx], offsets[idx + 1] - offsets[idx]
    gather = np.repeat(start - np.r_[0, np.cumsum(count)[:-1]], count) + np.arange(count.sum())
    cand = np.unique(face_of[gather])
    order = np.argsort(idx, kind="stable")
    sorted_idx = idx[order]
    corners = scan.faces[cand]
    pos = np.minimum(np.searchsorted(sorted_idx, corners), len(idx) - 1)
    keep = (sorted_idx[pos] == corners).all(1)
    return order[pos[keep]]


def _cloud(scan: Scan, obj: ChangeObject, p: PairingParams, rng, incidence=None) -> _Cloud:
    """``incidence``: :func:`_vertex_faces` of ``scan`` (computed here when None)."""
    idx = np.asarray(obj.vertex_indices, dtype=np.int64)
    pts = scan.vertices[idx]
    # Normals from the faces lying wholly inside the object (exact on its planes and
    # oriented by the winding); vertices no such face touches get local PCA normals.
    faces = None
    if len(scan.faces):
        faces = _faces_inside(scan, idx, incidence or _vertex_faces(scan))
    nrm = vertex_normals(pts, faces)
    cols = np.clip(scan.colors[idx].astype(np.float64), 0.0, 1.0)

    # One vertex per voxel: the two scans sample surfaces at different densities, and
    # centroids, inlier shares and histograms should measure area, not vertex counts.
    _, first = np.unique(np.floor(pts / p.voxel).astype(np.int64), axis=0, return_index=True)
    if len(first) > p.max_points:
        first = rng.choice(first, p.max_points, replace=False)
    first = np.sort(first)
    pts, cols, nrm = pts[first], cols[first], nrm[first]

    # Extents: robust to a few stray points; horizontal ones along the xy principal axes,
    # which turn with the object about +Z.
    lo, hi = np.percentile(pts, [2, 98], axis=0)
    xy = pts[:, :2] - pts[:, :2].mean(0)
    _, axes = np.linalg.eigh(xy.T @ xy)
    plo, phi = np.percentile(xy @ axes, [2, 98], axis=0)
    horiz = np.sort(phi - plo)[::-1]
    extents = np.array([hi[2] - lo[2], horiz[0], horiz[1]])

    raw, brightness = cols, float(cols.mean())
    cols = raw * (0.5 / max(brightness, _DARK))
    # Normalised colours above 1 (bright channels of a dark object) share the top bin.
    bins = np.minimum((cols * _HIST_BINS).astype(np.int64), _HIST_BINS - 1)
    code = (bins[:, 0] * _HIST_BINS + bins[:, 1]) * _HIST_BINS + bins[:, 2]
    hist = np.bincount(code, minlength=_HIST_BINS**3) / len(code)
    return _Cloud(
        pts,
        cols,
        nrm,
        raw,
        brightness,
        pts.mean(0),
        np.array([lo[2], hi[2]]),
        extents,
        hist,
        cKDTree(pts),
        cKDTree(np.hstack([pts, p.color_weight * cols])),
        p.color_weight,
    )


def _hypotheses(mov: _Cloud, fix: _Cloud, n_yaw: int, n_refine: int, radius: float) -> list:
    """The ``n_refine`` best starting transforms mapping ``mov`` onto ``fix``.

    Each turns mov by one of ``n_yaw`` yaws about its centroid's vertical and puts that
    centroid over fix's; its height comes from one of three anchors -- centroids, bottoms
    or tops level -- since a partial view shifts a centroid, but rarely both the bottom
    (on the floor) and the top. Score: mean over mov's points of the
    (x, y, z, color_weight * rgb) distance to the nearest point of fix, truncated at
    ``radius`` so points without a partner (partial views) cost the same everywhere.
    Candidates are the local minima over yaw (each with its best anchor), best first.

    Returns a list of (4, 4) float64.
    """
    # A spread-out subset scores the turns as well as all points do, at a fraction of the cost.
    pick = np.linspace(0, len(mov.points) - 1, min(len(mov.points), _COARSE_POINTS)).astype(int)
    pts, cols = mov.points[pick], mov.colors[pick]
    yaws = np.arange(n_yaw) * (2 * np.pi / n_yaw)
    c, s = np.cos(yaws), np.sin(yaws)
    Rz = np.zeros((n_yaw, 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
    t = fix.centroid - np.einsum("yij,j->yi", Rz, mov.centroid)  # (n_yaw, 3)
    lifts = np.array([fix.centroid[2] - mov.centroid[2], *(fix.zrange - mov.zrange)])
    turned = np.einsum("yij,kj->yki", Rz, pts)  # (n_yaw, k, 3)
    colour = np.broadcast_to(fix.color_weight * cols, turned.shape)
    score = np.empty((len(lifts), n_yaw))
    for h, dz in enumerate(lifts):
        moved = turned + np.column_stack([t[:, :2], np.full(n_yaw, dz)])[:, None]
        d, _ = fix.tree6.query(np.concatenate([moved, colour], 2).reshape(-1, 6), distance_upper_bound=radius)
        score[h] = np.minimum(d, radius).reshape(n_yaw, -1).mean(1)
    lift, best = np.argmin(score, 0), score.min(0)
    # Local minima on the circle; strict on one side so a plateau counts once.
    is_min = (best <= np.roll(best, 1)) & (best < np.roll(best, -1))
    is_min[np.argmin(best)] = True  # a flat score (or a single yaw) has no strict minimum
    out = []
    for i in [i for i in np.argsort(best, kind="stable") if is_min[i]][:n_refine]:
        T = np.eye(4)
        T[:3, :3] = Rz[i]
        T[:3, 3] = [t[i, 0], t[i, 1], lifts[lift[i]]]
        out.append(T)
    return out


def _icp(mov: _Cloud, fix: _Cloud, T: np.ndarray, radius: float, min_radius: float, max_iter: int = 30) -> np.ndarray:
    """Refine ``T`` (4, 4, mov -> fix) by colour-aware, normal-compatible ICP.

    Each step pairs every moved point with its nearest point of ``fix`` in
    (x, y, z, color_weight * rgb) within the current search radius (shrinking from
    ``radius`` to ``min_radius`` over three stages): the colours pin slides the shape
    leaves free (a seat and a back slide along their width; only the legs and the texture
    say where). Pairs whose normals differ by more than 60 deg are dropped (the top of a
    thin seat must not pull on its underside), and so are points with no partner within
    the radius (what a partial view lacks). The step is solved in closed form on the
    geometry alone (:func:`trimesh.registration.procrustes`, rotation + translation).
    """
    per_stage = max(1, max_iter // _ICP_STAGES)
    colour = fix.color_weight * mov.colors
    for r in np.geomspace(radius, min_radius, _ICP_STAGES):
        for _ in range(per_stage):
            x = transform_points(T, mov.points)
            d, j = fix.tree6.query(np.hstack([x, colour]), distance_upper_bound=r)
            ok = np.flatnonzero(np.isfinite(d))
            n = mov.normals[ok] @ T[:3, :3].T
            ok = ok[np.einsum("ij,ij->i", n, fix.normals[j[ok]]) > _NORMAL_COS]
            if len(ok) < _MIN_PAIRS:
                return T
            step = procrustes(x[ok], fix.points[j[ok]], reflection=False, scale=False, return_cost=False)
            T = step @ T
            if np.abs(step[:3, :3] - np.eye(3)).max() + np.abs(step[:3, 3]).max() < _STEP_TOL:
                break
    return T


def _direction(src: _Cloud, dst: _Cloud, T: np.ndarray, p: PairingParams):
    """Fit of ``src`` mapped by ``T`` onto ``dst``, seen from src.

    Colours are compared after one brightness gain, the least-squares ``g`` of
    ``g * src = dst`` over the geometric pairs (clipped to ``max_brightness_ratio``): it is
    measured where the two surfaces overlap, so a partial view's missing colours do not
    bias it.

    Returns (share of src's points with a colour-consistent partner within
    ``inlier_dist``, (i,) point-to-plane residuals of those inliers in metres).
    """
    x = transform_points(T, src.points)
    dist, j = dst.tree.query(x, distance_upper_bound=p.inlier_dist)
    near = np.isfinite(dist)
    cs, cd = src.raw[near], dst.raw[j[near]]
    gain = float(np.einsum("ij,ij->", cs, cd) / max(np.einsum("ij,ij->", cs, cs), 1e-12))
    gain = float(np.clip(gain, 1.0 / p.max_brightness_ratio, p.max_brightness_ratio))
    same_colour = np.linalg.norm(gain * cs - cd, axis=1) <= p.max_color_diff
    r = np.einsum("ij,ij->i", x[near] - dst.points[j[near]], dst.normals[j[near]])
    return float(same_colour.sum() / len(x)), r[same_colour]


def fit_pair(
    reference: Scan, rescan: Scan, old: ChangeObject, new: ChangeObject, params: PairingParams = PairingParams()
) -> PairFit:
    """Fit the reference-side object ``old`` onto the rescan-side object ``new``.

    Returns
    -------
    PairFit
        ``transform`` maps old's points onto new's (old -> new, reference frame).

    Raises
    ------
    InputError
        ``old`` is not on the reference or ``new`` not on the rescan, or their vertex
        indices are empty or out of range.
    """
    if old.scan != "reference" or new.scan != "rescan":
        raise InputError(
            None, f"fit_pair needs a reference-side and a rescan-side object, got {old.scan!r} and {new.scan!r}"
        )
    _check_objects(reference, rescan, [old, new])
    if min(len(old.vertex_indices), len(new.vertex_indices)) < params.min_vertices:
        return PairFit(False, f"fewer than {params.min_vertices} vertices")
    rng = np.random.default_rng(params.seed)
    return _fit(_cloud(reference, old, params, rng), _cloud(rescan, new, params, rng), params)


def _gates(a: _Cloud, b: _Cloud, p: PairingParams):
    """The cheap gates of :func:`_fit`: (descriptor fields of a PairFit, rejection reason or '')."""
    # Ratios of extents padded by inlier_dist: flat objects' tiny heights stay comparable.
    ea, eb = a.extents + p.inlier_dist, b.extents + p.inlier_dist
    size_ratio = float((np.minimum(ea, eb) / np.maximum(ea, eb)).min())
    colour_sim = float(np.sqrt(a.hist * b.hist).sum())
    bright = max(a.brightness, b.brightness) / max(min(a.brightness, b.brightness), _DARK)
    base = dict(size_ratio=size_ratio, color_similarity=colour_sim, brightness_ratio=bright)
    moved = float(np.linalg.norm(a.centroid - b.centroid))
    if size_ratio < p.min_size_ratio:
        return base, f"sizes differ (extent ratio {size_ratio:.2f})"
    if bright > p.max_brightness_ratio:
        return base, f"brightness differs (ratio {bright:.2f})"
    if colour_sim < p.min_color_similarity:
        return base, f"colours differ (histogram similarity {colour_sim:.2f})"
    if moved > p.max_move:
        return base, f"too far apart ({moved:.1f} m > {p.max_move} m)"
    if min(len(a.points), len(b.points)) < _MIN_PAIRS:
        return base, f"fewer than {_MIN_PAIRS} points after thinning"
    return base, ""


def _fit(a: _Cloud, b: _Cloud, p: PairingParams) -> PairFit:
    """:func:`fit_pair` on the clouds of the reference-side ``a`` and rescan-side ``b``."""
    base, reason = _gates(a, b, p)
    if reason:
        return PairFit(False, reason, **base)

    # Move the object with less surface (the likely partial view) onto the other one.
    a_moves = len(a.points) <= len(b.points)
    mov, fix = (a, b) if a_moves else (b, a)
    # Search radius: large enough for the centroid bias of a partial view and half a yaw
    # step at the object's rim, small enough not to snap onto unrelated surfaces.
    radius = float(np.clip(0.25 * fix.extents[1:].max(), 0.05, 0.3))
    best = None
    for T0 in _hypotheses(mov, fix, p.n_yaw, p.n_refine, radius):
        T = _icp(mov, fix, T0, radius, min(p.voxel, radius))
        T_ab = T if a_moves else np.linalg.inv(T)
        ov_a, r_a = _direction(a, b, T_ab, p)
        ov_b, r_b = _direction(b, a, np.linalg.inv(T_ab), p)
        r = r_a if ov_a >= ov_b else r_b
        rmse = float(np.sqrt(np.mean(r * r))) if len(r) else float("inf")
        overlap = max(ov_a, ov_b)
        q = overlap * (1.0 - 0.5 * min(rmse / p.max_rmse, 1.0))
        if best is None or q > best[0]:
            best = (q, T_ab, overlap, ov_a, ov_b, rmse)
    q, T_ab, overlap, ov_a, ov_b, rmse = best
    fit = PairFit(
        False, "", transform=T_ab, overlap=overlap, overlap_reference=ov_a, overlap_rescan=ov_b, rmse=rmse, **base
    )
    if overlap < p.min_overlap:
        fit.reason = f"overlap {overlap:.2f} < {p.min_overlap}"
    elif rmse > p.max_rmse:
        fit.reason = f"rmse {rmse:.4f} m > {p.max_rmse} m"
    else:
        fit.accepted, fit.quality = True, float(q)
    return fit


def _check_objects(reference: Scan, rescan: Scan, objects) -> None:
    for o in objects:
        if o.scan not in ("reference", "rescan"):
            raise InputError(None, f"object {o.id}: scan must be 'reference' or 'rescan', got {o.scan!r}")
        scan = reference if o.scan == "reference" else rescan
        idx = np.asarray(o.vertex_indices)
        if idx.ndim != 1 or len(idx) == 0 or not np.issubdtype(idx.dtype, np.integer):
            raise InputError(
                scan.path,
                f"object {o.id}: vertex_indices must be a non-empty 1-D integer array, got {idx.dtype} {idx.shape}",
            )
        if idx.min() < 0 or idx.max() >= scan.n_vertices:
            raise InputError(
                scan.path, f"object {o.id}: vertex indices outside [0, {scan.n_vertices}) of the {o.scan} scan"
            )


def _candidates(A: list, B: list, p: PairingParams) -> np.ndarray:
    """Which (reference, rescan) object pairs are worth a fit: (len(A), len(B)) bool.

    The gates of :func:`_gates` for every pair at once (extent ratios, brightness ratio,
    histogram similarity, distance, points), then, unless ``max_candidates`` is 0, only
    the pairs among the ``max_candidates`` best partners of their reference object or of
    their rescan object, ranked by ``size_ratio * color_similarity`` (nearer first on
    ties). A fit costs about 0.3 s; gating alone leaves a room of look-alike objects
    (same size class, same palette) quadratic, the candidate lists bound it by
    ``max_candidates * (len(A) + len(B))`` fits.
    """
    ea = np.array([a.extents for a in A]) + p.inlier_dist  # (n, 3)
    eb = np.array([b.extents for b in B]) + p.inlier_dist  # (m, 3)
    size = (np.minimum(ea[:, None], eb[None]) / np.maximum(ea[:, None], eb[None])).min(2)
    colour = np.sqrt(np.array([a.hist for a in A])) @ np.sqrt(np.array([b.hist for b in B])).T
    ba, bb = np.array([a.brightness for a in A]), np.array([b.brightness for b in B])
    bright = np.maximum(ba[:, None], bb[None]) / np.maximum(np.minimum(ba[:, None], bb[None]), _DARK)
    dist = np.linalg.norm(np.array([a.centroid for a in A])[:, None] - np.array([b.centroid for b in B])[None], axis=2)
    na, nb = np.array([len(a.points) for a in A]), np.array([len(b.points) for b in B])
    ok = (
        (size >= p.min_size_ratio)
        & (bright <= p.max_brightness_ratio)
        & (colour >= p.min_color_similarity)
        & (dist <= p.max_move)
        & (np.minimum(na[:, None], nb[None]) >= _MIN_PAIRS)
    )
    if p.max_candidates == 0:
        return ok
    # Similarity in [0, 1]; the distance (well under 1e-3 per metre) only breaks ties.
    score = np.where(ok, size * colour - 1e-4 * dist / p.max_move, -np.inf)
    k = p.max_candidates
    chosen = np.zeros_like(ok)
    for axis in (0, 1):
        n = score.shape[axis]
        if n == 0:
            continue
        top = np.argsort(-score, axis=axis, kind="stable").take(np.arange(min(k, n)), axis=axis)
        if axis == 1:
            rows = np.repeat(np.arange(score.shape[0])[:, None], top.shape[1], 1)
            chosen[rows, top] = True
        else:
            cols = np.repeat(np.arange(score.shape[1])[None], top.shape[0], 0)
            chosen[top, cols] = True
    return chosen & ok


def pair_objects(reference: Scan, rescan: Scan, objects: list, *, fits: Optional[dict] = None, **params) -> list:
    """Pair reference-side and rescan-side objects that are one object moved.

    Parameters
    ----------
    reference, rescan : Scan
        Both in the reference frame (the rescan already aligned).
    objects : list of ChangeObject
        Detections on both scans; an object's side is its ``scan`` field (its incoming
        ``type`` is not used).
    fits : dict or None
        When given, filled with ``(old_id, new_id) -> PairFit`` for every pair of a
        reference-side and a rescan-side object (pairs that were not fitted carry the
        gate, or "not among the ... most similar partners", as their reason).
    **params
        Any field of :class:`PairingParams` (``max_rmse=0.02``, ``min_overlap=0.6``,
        ``inlier_dist=0.04``, ...).

    Returns
    -------
    list of ChangeObject
        Copies, in the input order. Paired objects are typed ``moved``, ``match`` is the
        other side's id and ``transform`` the (4, 4) old -> new matrix (the same on both);
        scores are unchanged. The others are typed ``removed``
        (reference side) or ``added`` (rescan side) with no match or transform.

    Raises
    ------
    InputError
        An object names another scan, has no vertices, or indexes past its scan's
        vertices; or a parameter is out of range.
    """
    p = PairingParams(**params)
    _check_objects(reference, rescan, objects)
    out = [
        replace(o, type="removed" if o.scan == "reference" else "added", match=None, transform=None) for o in objects
    ]
    old = [i for i, o in enumerate(out) if o.scan == "reference" and len(o.vertex_indices) >= p.min_vertices]
    new = [i for i, o in enumerate(out) if o.scan == "rescan" and len(o.vertex_indices) >= p.min_vertices]
    if not old or not new:
        return out
    rng = np.random.default_rng(p.seed)
    incidence = {
        "reference": _vertex_faces(reference) if len(reference.faces) else None,
        "rescan": _vertex_faces(rescan) if len(rescan.faces) else None,
    }
    clouds = {
        i: _cloud(reference if out[i].scan == "reference" else rescan, out[i], p, rng, incidence[out[i].scan])
        for i in old + new
    }
    A, B = [clouds[i] for i in old], [clouds[j] for j in new]
    chosen = _candidates(A, B, p)
    cost = np.full((len(old), len(new)), _REJECTED_COST)
    results = {}
    for r, c in zip(*np.nonzero(chosen)):
        fit = _fit(A[r], B[c], p)
        results[r, c] = fit
        if fit.accepted:
            cost[r, c] = 1.0 - fit.quality
    if fits is not None:
        for r, i in enumerate(old):
            for c, j in enumerate(new):
                fit = results.get((r, c))
                if fit is None:
                    base, reason = _gates(A[r], B[c], p)
                    fit = PairFit(
                        False,
                        reason or f"not among the {p.max_candidates} most similar partners of either object",
                        **base,
                    )
                fits[out[i].id, out[j].id] = fit
    for r, c in zip(*linear_sum_assignment(cost)):
        fit = results.get((r, c))
        if fit is None or not fit.accepted:
            continue
        a, b = out[old[r]], out[new[c]]
        for o, other in ((a, b), (b, a)):
            o.type, o.match, o.transform = "moved", int(other.id), fit.transform.copy()
    return out
