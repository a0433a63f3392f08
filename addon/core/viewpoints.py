"""Viewpoints that cover both scans, knee height included (the paper's stated limitation).

Hand-held trajectories keep the camera at 1.3-1.7 m, so low parts such as table legs get
no 2D masks and changes do not propagate to them. The paper names the fix -- render extra
viewpoints that cover the whole scene -- and :func:`coverage_poses` builds it as a greedy
set cover:

1. **Surface samples.** Each scan's surface is sampled about every ``sample_spacing``
   metres, keeping one sample per voxel *and* normal direction (six axis bins), so both
   sides of a thin table leg get samples of their own.
2. **Candidate eyes** on a horizontal grid at each eye height above the floor. An eye is
   valid when it lies inside the rooms' footprint, in the room's main free space (a voxel
   flood fill, so no eye sits inside a closed wardrobe) and at least ``clearance`` from
   every vertex. Each eye looks in ``n_yaw`` x ``len(pitches_deg)`` directions.
3. **Visibility.** A sample counts as seen by a candidate when it lies at a good range
   (``view_range``), the view is not grazing (angle to the surface normal at most
   ``max_incidence_deg``), it projects inside the image, and nothing lies between the eye
   and it: an Embree occlusion ray against the scan's own triangles, or, for a scan
   without faces, against one small square splat per point (a point splat z-buffer done by
   ray casting).
4. **Greedy cover.** Repeatedly pick the candidate that sees the most samples no view has
   seen yet (ties: more samples seen only once so far), until ``max_views`` or nothing is
   gained. Gains only shrink as coverage grows (submodular), so the search is lazy.

Everything is deterministic for the same input.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np
from scipy import ndimage, sparse
from scipy.spatial import cKDTree

from .errors import InputError
from .normals import check_faces, check_vertices, vertex_normals
from .params import default
from .scan import Frames, Intrinsics, Scan

# Free-space and footprint grid cell (metres): fine enough to tell a wardrobe's inside from
# the room, coarse enough to bridge the gaps between scan vertices.
FREE_VOXEL = 0.1
# Big triangles are sub-sampled at this spacing (metres) so the free-space grid and the
# clearance test see their interiors, not only their corners.
DENSE_SPACING = 0.05
# A sample still counts as seen when the first hit lies this close in front of it (metres):
# covers float32 error and a neighbouring triangle at a shared edge, while anything thicker
# (a 4 cm table top) still occludes.
HIT_TOLERANCE = 0.02
# Upper bound on surface samples per scan; the spacing grows until it is met (cost is
# eyes x samples rays).
MAX_SAMPLES = 8000
# Candidate eye positions per height aimed for when choosing the grid spacing.
TARGET_GRID_EYES = 100


def default_intrinsics(width: int = 320, height: int = 240, hfov_deg: float = 70.0) -> Intrinsics:
    """A pinhole camera with horizontal field of view ``hfov_deg`` (centred principal point)."""
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    return Intrinsics(f, f, (width - 1) / 2, (height - 1) / 2, width, height)


@dataclass
class _Surface:
    """One scan prepared for coverage.

    dense : (d, 3) points at most ~``DENSE_SPACING`` apart on big faces (plus vertices)
    dense_normals : (d, 3) unit normals of ``dense``
    clear : (c, 3) points every eye keeps ``clearance`` from (all vertices, and the points
        inside big faces so that a wall made of two triangles still keeps eyes away)
    occluder : (v, 3) float64 vertices and (t, 3) int32 triangles rays are cast against
    tolerance : metres a hit may lie in front of a sample and still let it count as seen
    """

    dense: np.ndarray
    dense_normals: np.ndarray
    clear: np.ndarray
    occluder: tuple
    tolerance: float


def render_poses(
    reference: Scan,
    rescan: Scan,
    frames: Frames | None,
    viewpoints: str = default("viewpoints"),
    width: int = default("width"),
    max_views: int = default("max_views"),
):
    """The intrinsics and poses both scans are rendered from (the pipeline's poses stage).

    ``viewpoints``: "frames" takes up to ``max_views`` of the rescan's ``frames``, evenly
    spaced along the sequence, at ``width`` px and the frames' aspect; "auto" takes
    :func:`coverage_poses` of both scans (at ``width`` x ``0.75 width`` px when no frames
    give the intrinsics); "both" the frames then the coverage viewpoints. Without frames
    every mode falls back to the coverage viewpoints.

    Returns ``(intrinsics, poses, frame_index)``: poses ``(V, 4, 4)`` camera-to-world in
    the reference frame (metres); ``frame_index`` ``(F,)`` int, the frame behind each of
    the first ``F`` poses (``F`` = 0 without frames).
    """
    poses, intr = [], None
    if viewpoints in ("frames", "both") and frames is not None and len(frames):
        idx = np.unique(np.linspace(0, len(frames) - 1, min(max_views, len(frames))).round().astype(int))
        src = frames.intrinsics
        intr = src.scaled(width, max(8, int(round(width * src.height / src.width))))
        poses.append(frames.poses[idx])
    else:
        idx = np.zeros(0, dtype=int)
    if viewpoints in ("auto", "both") or not poses:
        if intr is None:
            intr = default_intrinsics(width, int(round(width * 0.75)))
        poses.append(
            coverage_poses(
                reference.vertices,
                reference.faces,
                rescan_vertices=rescan.vertices,
                rescan_faces=rescan.faces,
                intrinsics=intr,
                max_views=max_views,
            )
        )
    return intr, np.concatenate(poses), idx


def coverage_poses(
    vertices,
    faces=None,
    *,
    rescan_vertices=None,
    rescan_faces=None,
    intrinsics: Intrinsics | None = None,
    heights=(0.45, 1.0, 1.6),
    max_views: int = 48,
    clearance: float = 0.3,
    view_range=(0.5, 4.0),
    max_incidence_deg: float = 75.0,
    n_yaw: int = 12,
    pitches_deg=(-60.0, -35.0, -10.0, 15.0),
    sample_spacing: float = 0.1,
    eye_spacing: float | None = None,
) -> np.ndarray:
    """Camera-to-world poses that together see as much of both scans as possible.

    Parameters
    ----------
    vertices : (n, 3) float
        Reference scan vertices, metres, +Z up (the floor is near the lowest points).
    faces : (m, 3) int or None
        Reference triangles; without them visibility uses point splats.
    rescan_vertices, rescan_faces : (n2, 3) float, (m2, 3) int, or None
        The rescan, already in the reference frame; its surfaces are covered too.
    intrinsics : Intrinsics or None
        The camera the poses will be rendered with (``default_intrinsics()`` if None);
        only samples inside its image count as seen.
    heights : eye heights above the floor, metres (knee to head)
    max_views : at most this many poses
    clearance : every eye is at least this far from every vertex, metres
    view_range : (near, far) metres; samples outside this range do not count
    max_incidence_deg : samples seen more obliquely than this to their normal do not count
    n_yaw : view directions around the vertical per eye
    pitches_deg : view elevations per direction, degrees (negative = looking down)
    sample_spacing : surface sample spacing, metres (grows on big scans, see MAX_SAMPLES)
    eye_spacing : horizontal grid spacing of candidate eyes, metres (None: about
        ``TARGET_GRID_EYES`` positions per height, at least 0.5 m apart)

    Returns
    -------
    (k, 4, 4) float64 camera-to-world OpenCV poses, 1 <= k <= max_views, most useful first.

    Raises
    ------
    InputError
        Malformed vertices or faces, bad parameters, or no valid eye position.
    """
    intr = default_intrinsics() if intrinsics is None else intrinsics
    _check_params(
        intr,
        heights,
        max_views,
        clearance,
        view_range,
        max_incidence_deg,
        n_yaw,
        pitches_deg,
        sample_spacing,
        eye_spacing,
    )
    scans = [_checked(vertices, faces, "reference")]
    if rescan_vertices is not None:
        scans.append(_checked(rescan_vertices, rescan_faces, "rescan"))
    surfaces = [_prepare(v, f) for v, f in scans]

    dense = np.concatenate([s.dense for s in surfaces])
    floor_z = float(np.percentile(dense[:, 2], 1.0))
    clear_tree = cKDTree(np.concatenate([s.clear for s in surfaces]))
    eyes = _candidate_eyes(dense, clear_tree, floor_z, heights, clearance, eye_spacing)
    if len(eyes) == 0:
        raise InputError(
            None,
            f"no free space at least {clearance} m from the scans inside their footprint to place coverage viewpoints",
        )

    rotations = _view_rotations(n_yaw, pitches_deg)  # (D, 3, 3)
    rows, cols, n_samples = [], [], 0
    for surf in surfaces:
        samples, normals = _surface_samples(surf, sample_spacing)
        eye_idx, smp_idx = _visible_pairs(surf, eyes, samples, normals, view_range, max_incidence_deg)
        cand, seen = _in_image(eyes, samples, eye_idx, smp_idx, rotations, intr)
        rows.append(cand)
        cols.append(seen + n_samples)
        n_samples += len(samples)
    n_cand = len(eyes) * len(rotations)
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    cover = sparse.csr_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n_cand, n_samples))
    cover.sort_indices()
    picked = _greedy_cover(cover, max_views)
    if not picked:
        raise InputError(None, f"no candidate viewpoint sees any surface between {view_range[0]} and {view_range[1]} m")
    picked = np.asarray(picked)
    poses = np.tile(np.eye(4), (len(picked), 1, 1))
    poses[:, :3, :3] = rotations[picked % len(rotations)]
    poses[:, :3, 3] = eyes[picked // len(rotations)]
    return poses


# -- input checks ---------------------------------------------------------------------


def _checked(vertices, faces, name):
    """(vertices (n, 3) float64, faces (m, 3) int64 or None), or InputError naming the scan."""
    try:
        v = check_vertices(vertices)
        f = None if faces is None else check_faces(faces, len(v))
    except InputError as e:
        raise InputError(None, f"{name} scan: {e.problem}") from None
    if len(v) < 4:
        raise InputError(None, f"{name} scan: coverage viewpoints need at least 4 vertices, got {len(v)}")
    return v, (f if f is not None and len(f) else None)


def _check_params(
    intr, heights, max_views, clearance, view_range, max_incidence_deg, n_yaw, pitches_deg, sample_spacing, eye_spacing
):
    def positive(x):
        return np.isfinite(x) and x > 0

    problems = []
    if not (positive(intr.fx) and positive(intr.fy) and intr.width > 0 and intr.height > 0):
        problems.append(f"intrinsics need fx, fy, width, height > 0, got {intr}")
    h = np.asarray(heights, dtype=float).ravel()
    if h.size == 0 or not all(positive(x) for x in h):
        problems.append(f"eye heights must be positive metres, got {heights}")
    if int(max_views) < 1:
        problems.append(f"max_views must be >= 1, got {max_views}")
    if not (np.isfinite(clearance) and clearance >= 0):
        problems.append(f"clearance must be >= 0 m, got {clearance}")
    near, far = view_range
    if not (np.isfinite(near) and np.isfinite(far) and 0 <= near < far):
        problems.append(f"view_range must be 0 <= near < far, got {view_range}")
    if not 0 < max_incidence_deg <= 90:
        problems.append(f"max_incidence_deg must be in (0, 90], got {max_incidence_deg}")
    if int(n_yaw) < 1 or len(pitches_deg) == 0 or any(abs(p) >= 90 for p in pitches_deg):
        problems.append(
            f"need n_yaw >= 1 and pitches strictly between -90 and 90 degrees, got {n_yaw} and {pitches_deg}"
        )
    if not positive(sample_spacing) or (eye_spacing is not None and not positive(eye_spacing)):
        problems.append(f"sample and eye spacings must be positive metres, got {sample_spacing} and {eye_spacing}")
    if problems:
        raise InputError(None, "coverage viewpoints: " + "; ".join(problems))


# -- surfaces -------------------------------------------------------------------------


def _prepare(v: np.ndarray, f: np.ndarray | None) -> _Surface:
    """Dense points with normals and the occluder geometry of one scan."""
    if f is not None:
        sub, sub_n = _big_face_samples(v, f, DENSE_SPACING)
        dense = np.concatenate([v, sub])
        normals = np.concatenate([vertex_normals(v, f), sub_n])
        return _Surface(dense, normals, dense, (v, f.astype(np.int32)), HIT_TOLERANCE)
    # A point cloud: thin it to one point per cell of about twice its own spacing, estimate
    # normals, and stand a square splat on every kept point. Kept points lie about a cell
    # apart, so squares of half-size `cell` overlap and leave no gaps for rays to slip through.
    cell = float(np.clip(2.0 * _median_spacing(v), 0.02, 0.1))
    keep = _one_per_cell(v, None, cell)
    dense = v[keep]
    normals = vertex_normals(dense, None, radius=max(0.1, 2.5 * cell), max_nn=30)
    return _Surface(dense, normals, v, _splats(dense, normals, cell), HIT_TOLERANCE + cell)


def _median_spacing(v: np.ndarray) -> float:
    """Median nearest-neighbour distance of (n, 3) points, metres (on at most 20k of them)."""
    probe = v[:: max(1, len(v) // 20000)]
    d, _ = cKDTree(v).query(probe, k=2)
    return float(np.median(d[:, 1]))


def _big_face_samples(v: np.ndarray, f: np.ndarray, spacing: float):
    """Points inside triangles with an edge longer than ``spacing``, with face normals.

    Each such triangle is split into ``k*k`` congruent sub-triangles (``k`` = longest edge
    / spacing, at most 200) and contributes their centroids. Returns (q, 3) points and
    (q, 3) unit normals (the triangle's, by winding); degenerate triangles give none.
    """
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    # Squared edges first: on a fine scan mesh almost no triangle is big, so the cross
    # products and square roots below run on few rows.
    edge2 = np.maximum(np.maximum(((b - a) ** 2).sum(1), ((c - b) ** 2).sum(1)), ((a - c) ** 2).sum(1))
    big = np.flatnonzero(edge2 > spacing * spacing)
    a, b, c = a[big], b[big], c[big]
    cross = np.cross(b - a, c - a)
    length = np.linalg.norm(cross, axis=1)
    level = np.minimum(np.ceil(np.sqrt(edge2[big]) / spacing), 200).astype(np.int64)
    keep = length > 1e-12
    a, b, c, cross, length, level = (x[keep] for x in (a, b, c, cross, length, level))
    points, normals = [np.zeros((0, 3))], [np.zeros((0, 3))]
    for k in np.unique(level):
        sel = np.flatnonzero(level == k)
        s, t = _sub_centroids(int(k))
        e1, e2 = (b - a)[sel], (c - a)[sel]
        p = a[sel, None] + s[None, :, None] * e1[:, None] + t[None, :, None] * e2[:, None]
        points.append(p.reshape(-1, 3))
        normals.append(np.repeat(cross[sel] / length[sel, None], len(s), axis=0))
    return np.concatenate(points), np.concatenate(normals)


def _sub_centroids(k: int):
    """Barycentric (s, t), each (k*k,), of the centroids of a triangle's k x k subdivision."""
    i, j = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
    up = (i + j) <= k - 1
    down = (i + j) <= k - 2
    s = np.concatenate([(i[up] + 1 / 3) / k, (i[down] + 2 / 3) / k])
    t = np.concatenate([(j[up] + 1 / 3) / k, (j[down] + 2 / 3) / k])
    return s, t


def _splats(points: np.ndarray, normals: np.ndarray, half: float):
    """Two triangles per point: a square of half-size ``half`` in its tangent plane.

    Returns (4p, 3) float64 vertices and (2p, 3) int32 triangles.
    """
    # Tangents from the coordinate axis least aligned with each normal (never parallel).
    axis = np.eye(3)[np.argmin(np.abs(normals), axis=1)]
    t1 = np.cross(normals, axis)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normals, t1)
    corners = np.stack([points + half * (sa * t1 + sb * t2) for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))], axis=1)
    base = 4 * np.arange(len(points), dtype=np.int32)[:, None]
    tris = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]])
    return corners.reshape(-1, 3), tris.astype(np.int32)


def _one_per_cell(points: np.ndarray, normals: np.ndarray | None, cell: float) -> np.ndarray:
    """Sorted indices of one point per voxel of size ``cell`` (and normal bin, if given).

    The point nearest its voxel's centre wins. Normals are binned by their dominant signed
    axis (six bins), so opposite sides of a thin part keep separate points.
    """
    lo = points.min(0)
    ijk = np.floor((points - lo) / cell).astype(np.int64)
    dims = ijk.max(0) + 1
    key = np.ravel_multi_index(ijk.T, dims)
    if normals is not None:
        ax = np.argmax(np.abs(normals), axis=1)
        key = key * 6 + 2 * ax + (normals[np.arange(len(ax)), ax] < 0)
    off = np.linalg.norm(points - (lo + (ijk + 0.5) * cell), axis=1)
    order = np.lexsort((off, key))
    ks = key[order]
    first = np.r_[True, ks[1:] != ks[:-1]]
    return np.sort(order[first])


def _surface_samples(surf: _Surface, spacing: float):
    """(s, 3) surface samples and (s, 3) normals, s <= MAX_SAMPLES."""
    while True:
        keep = _one_per_cell(surf.dense, surf.dense_normals, spacing)
        if len(keep) <= MAX_SAMPLES:
            return surf.dense[keep], surf.dense_normals[keep]
        spacing *= 1.25


# -- eyes -----------------------------------------------------------------------------


def _candidate_eyes(dense, clear_tree, floor_z, heights, clearance, eye_spacing):
    """(e, 3) valid eye positions, in grid order (height, x, y).

    Valid: inside the footprint, in the main free-space component and >= clearance from
    the points in ``clear_tree``.
    """
    cell = FREE_VOXEL
    pad = 3  # cells around the scans, >= the footprint closing radius
    lo = dense.min(0) - pad * cell
    ijk = np.floor((dense - lo) / cell).astype(np.int64)
    # The grid reaches above the highest eye too: a scan without walls or ceiling still
    # has free air to stand eyes in.
    top = max(float(dense[:, 2].max()), floor_z + max(heights))
    dims = np.maximum(ijk.max(0), [0, 0, int(np.floor((top - lo[2]) / cell))]) + pad + 1
    occ = np.zeros(dims, bool)
    occ[tuple(ijk.T)] = True

    # Footprint: the scans seen from above, small gaps closed and enclosed holes filled.
    disk = np.hypot(*np.mgrid[-pad : pad + 1, -pad : pad + 1]) <= pad
    foot = ndimage.binary_fill_holes(ndimage.binary_closing(occ.any(2), disk))

    # Main free space: the largest 6-connected empty region above the floor inside the
    # footprint's columns. Occupied cells grow by one cell so that gaps between scan
    # points do not connect a closed cabinet's inside to the room.
    solid = ndimage.binary_dilation(occ, np.ones((3, 3, 3), bool))
    free = ~solid & foot[:, :, None]
    free[:, :, : int(np.floor((floor_z - lo[2]) / cell)) + 1] = False
    labels, n = ndimage.label(free)
    if n == 0:
        return np.zeros((0, 3))
    main = np.argmax(np.bincount(labels.ravel())[1:]) + 1

    fx, fy = np.nonzero(foot)
    f_lo = lo[:2] + np.array([fx.min(), fy.min()]) * cell
    f_hi = lo[:2] + (np.array([fx.max(), fy.max()]) + 1) * cell
    if eye_spacing is None:
        eye_spacing = max(0.5, float(np.sqrt(foot.sum() * cell * cell / TARGET_GRID_EYES)))
    axes = []
    for a, b in zip(f_lo, f_hi):
        m = int(np.floor((b - a) / eye_spacing)) + 1
        axes.append(a + 0.5 * ((b - a) - (m - 1) * eye_spacing) + eye_spacing * np.arange(m))
    gx, gy = np.meshgrid(*axes, indexing="ij")
    eyes = np.array([[x, y, floor_z + h] for h in heights for x, y in zip(gx.ravel(), gy.ravel())])
    e = np.floor((eyes - lo) / cell).astype(np.int64)
    inside = np.all((e >= 0) & (e < dims), axis=1)
    e = np.clip(e, 0, dims - 1)
    ok = inside & foot[e[:, 0], e[:, 1]] & (labels[tuple(e.T)] == main)
    d, _ = clear_tree.query(eyes[ok], k=1)
    ok[np.flatnonzero(ok)[d < clearance]] = False
    return eyes[ok]


def _view_rotations(n_yaw: int, pitches_deg) -> np.ndarray:
    """(n_yaw * len(pitches), 3, 3) camera-to-world rotations (OpenCV axes, image up = +Z).

    Order: pitch-major, then yaw.
    """
    out = []
    for p in np.radians(np.asarray(pitches_deg, dtype=float)):
        for y in 2 * np.pi * np.arange(n_yaw) / n_yaw:
            z = np.array([np.cos(p) * np.cos(y), np.cos(p) * np.sin(y), np.sin(p)])
            x = np.array([np.sin(y), -np.cos(y), 0.0])  # z x up, normalised
            out.append(np.stack([x, np.cross(z, x), z], axis=1))
    return np.array(out)


# -- visibility -----------------------------------------------------------------------


def _visible_pairs(surf: _Surface, eyes, samples, normals, view_range, max_incidence_deg):
    """(eye index, sample index) pairs with the sample in range, not grazing, unoccluded.

    Returns two (p,) int64 arrays, sorted by eye then sample.
    """
    near, far = view_range
    balls = cKDTree(samples).query_ball_point(eyes, far)
    counts = np.array([len(b) for b in balls], dtype=np.int64)
    eye_idx = np.repeat(np.arange(len(eyes)), counts)
    smp_idx = (
        np.concatenate([np.sort(np.asarray(b, dtype=np.int64)) for b in balls])
        if counts.sum()
        else np.zeros(0, np.int64)
    )
    ray = samples[smp_idx] - eyes[eye_idx]
    dist = np.linalg.norm(ray, axis=1)
    cos_inc = np.abs(np.einsum("ij,ij->i", ray, normals[smp_idx])) / np.maximum(dist, 1e-12)
    ok = (dist >= near) & (cos_inc >= np.cos(np.radians(max_incidence_deg)))
    eye_idx, smp_idx, ray, dist = eye_idx[ok], smp_idx[ok], ray[ok], dist[ok]

    try:  # imported here: only automatic viewpoints need it, the scans' own frames do not
        from embreex import mesh_construction, rtcore_scene
    except ImportError as e:
        raise InputError(
            None,
            "automatic viewpoints need the 'embreex' package (bundled "
            "with the extension; pip install --no-deps embreex)",
        ) from e
    verts, tris = surf.occluder
    offset = 0.5 * (verts.min(0) + verts.max(0))  # float32 precision where the scan is
    scene = rtcore_scene.EmbreeScene(robust=True)
    mesh_construction.TriangleMesh(
        scene, np.ascontiguousarray(verts - offset, np.float32), np.ascontiguousarray(tris, np.int32)
    )
    # Directions reach the sample at t = 1: occluded if anything is hit before
    # 1 - tolerance / dist (Embree's OCCLUDED query answers 0 for "hit", -1 for "clear").
    tfar = np.maximum(1.0 - surf.tolerance / dist, 0.0)
    hit = scene.run(
        np.ascontiguousarray(eyes[eye_idx] - offset, np.float32),
        np.ascontiguousarray(ray, np.float32),
        dists=np.ascontiguousarray(tfar, np.float32),
        query="OCCLUDED",
    )
    clear = hit != 0
    return eye_idx[clear], smp_idx[clear]


def _in_image(eyes, samples, eye_idx, smp_idx, rotations, intr: Intrinsics, chunk=50000):
    """Which candidates (eye, direction) have each visible pair inside their image.

    Returns (candidate index = eye * D + direction, sample index), two (q,) int64 arrays.
    A sample is inside when it projects within the pixel centres [0, W-1] x [0, H-1].
    """
    n_dir = len(rotations)
    u0, u1 = (0 - intr.cx) / intr.fx, (intr.width - 1 - intr.cx) / intr.fx
    v0, v1 = (0 - intr.cy) / intr.fy, (intr.height - 1 - intr.cy) / intr.fy
    # Camera coordinates of a world vector r for every direction d: r @ R_d = R_d^T r.
    # One contiguous (3, D) matrix per camera axis keeps the products and comparisons on
    # contiguous (chunk, D) blocks that stay in cache.
    ax, ay, az = (np.ascontiguousarray(rotations[:, :, k].T, dtype=np.float32) for k in range(3))
    cands, seen = [], []
    for start in range(0, len(eye_idx), chunk):
        e, s = eye_idx[start : start + chunk], smp_idx[start : start + chunk]
        ray = (samples[s] - eyes[e]).astype(np.float32)  # (p, 3)
        x, y, z = ray @ ax, ray @ ay, ray @ az
        inside = (z > 0) & (x >= u0 * z) & (x <= u1 * z) & (y >= v0 * z) & (y <= v1 * z)
        pair, d = np.nonzero(inside)
        cands.append(e[pair] * n_dir + d)
        seen.append(s[pair])
    if not cands:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(cands), np.concatenate(seen)


# -- selection ------------------------------------------------------------------------


def _greedy_cover(cover: sparse.csr_matrix, max_views: int) -> list:
    """Candidate rows picked greedily, most new coverage first.

    The gain of a row is (samples it sees that no pick has seen) * (S + 1) + (samples seen
    exactly once): first coverage always wins, and spare views go to a second look.
    Lazy evaluation: a stale gain is an upper bound, so a row whose fresh gain still tops
    the heap is the true best. Ties go to the lower row index.
    """
    n_samples = cover.shape[1]
    big = n_samples + 1
    count = np.zeros(n_samples, np.int64)
    indptr, indices = cover.indptr, cover.indices
    lengths = np.diff(indptr)
    heap = [(-int(g) * big, int(c)) for c, g in enumerate(lengths) if g > 0]
    heapq.heapify(heap)
    picked = []
    while heap and len(picked) < max_views:
        _, c = heapq.heappop(heap)
        seen = count[indices[indptr[c] : indptr[c + 1]]]
        gain = int(np.count_nonzero(seen == 0)) * big + int(np.count_nonzero(seen == 1))
        if gain == 0:
            continue
        if heap and (-gain, c) > heap[0]:
            heapq.heappush(heap, (-gain, c))
            continue
        picked.append(c)
        count[indices[indptr[c] : indptr[c + 1]]] += 1
    return picked
