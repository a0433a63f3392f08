"""Checks a scan pair before a run, for the ways people really get their input wrong.

:func:`check_pair` runs after loading (the rescan already mapped into the reference frame)
and before anything big is allocated. It raises :class:`~.errors.InputError` naming the
scan's file and the problem, with the numbers measured and a fix, for:

* a mesh over the vertex limit (checked first, touching nothing but the array's length);
* NaN or infinite vertices, colours or camera poses (a ``Scan`` built by hand, e.g. from
  Blender, has not been through the readers' checks), faces naming missing vertices;
* units other than metres: a mesh far too big (> 200 m across: millimetres, centimetres)
  or too small (< 0.3 m) for a room, or two scans whose sizes differ by 50x or more;
* a pair that does not overlap once aligned (wrong or missing ``--transform``);
* rescan frames whose camera centres all lie outside the room.

It repairs, and reports, what a run can survive: degenerate faces (a repeated vertex
index, zero area) and exact duplicate faces are dropped from *copies* of the face arrays;
vertex arrays and their order are never touched (vertex indices are the output contract).
A rescan without frames is not an error: coverage viewpoints will be used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from .errors import InputError
from .params import default
from .scan import Scan

# A room-sized scan is between these bounding-box diagonals (metres).
ROOM_MIN_M = 0.3
ROOM_MAX_M = 200.0
# Two scans of one room whose diagonals differ by this factor use different units.
UNIT_RATIO = 50.0
# Scale factors that turn a too-big mesh into metres, by the unit it was probably saved in.
UNITS = {0.001: "millimetres", 0.01: "centimetres"}
# Overlap: share of (sampled) rescan vertices within OVERLAP_RADIUS of the reference surface.
OVERLAP_RADIUS = 0.10
MIN_OVERLAP = 0.10
OVERLAP_QUERIES = 20_000
# The reference surface is represented by vertices plus area-weighted samples, so that big
# triangles (a floor of two faces) count as surface, not just as three corner points.
SURFACE_SPACING = 0.05
SURFACE_SAMPLES = 100_000
SURFACE_VERTICES = 100_000
# A triangle less high than this (metres, over its longest edge) has zero area.
THIN_M = 1e-6
# Dropping more than this share of faces earns a warning: the export is probably broken.
WARN_DROPPED = 0.01
# Faces are measured in chunks: bounded temporaries that stay in cache (measured fastest).
CHUNK = 1 << 16
#: Vertices a scan may hold at the most (the run's ``max_vertices``).
MAX_VERTICES = default("max_vertices")


@dataclass
class PairReport:
    """What :func:`check_pair` found and did.

    Attributes
    ----------
    notes : list of str
        Everything found and done, in order (also passed to ``log``).
    warnings : list of str
        The notes a user should look at (a run still makes sense); a subset of ``notes``.
    faces_reference, faces_rescan : (m', 3) int64
        The scans' faces without degenerate and duplicate faces, remaining faces in file
        order; the scan's own array (not a copy) when nothing was dropped.
    dropped_reference, dropped_rescan : dict
        Faces dropped per reason: ``repeated_index``, ``zero_area`` (thinner than 1 um),
        ``duplicate`` (the same three vertices as an earlier face, in any order: a copy
        with flipped winding is the same surface to a ray).
    overlap : float
        Share in [0, 1] of sampled rescan vertices within 10 cm of the reference surface.
    scale_ratio : float
        Rescan bounding-box diagonal / reference bounding-box diagonal.
    diagonal_reference, diagonal_rescan : float
        Bounding-box diagonals in metres.
    coverage_viewpoints : bool
        True when the rescan has no frames (the run will generate viewpoints).
    cameras_outside : int
        Rescan camera centres outside the rescan's bounding box plus margin.
    """

    notes: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    faces_reference: np.ndarray = None
    faces_rescan: np.ndarray = None
    dropped_reference: dict = field(default_factory=dict)
    dropped_rescan: dict = field(default_factory=dict)
    overlap: float = 0.0
    scale_ratio: float = 1.0
    diagonal_reference: float = 0.0
    diagonal_rescan: float = 0.0
    coverage_viewpoints: bool = False
    cameras_outside: int = 0

    def cleaned(self, reference: Scan, rescan: Scan) -> "tuple[Scan, Scan]":
        """The two scans with the cleaned faces (vertices, colours, frames shared, not copied)."""
        return replace(reference, faces=self.faces_reference), replace(rescan, faces=self.faces_rescan)


def check_pair(
    reference: Scan, rescan: Scan, *, max_vertices: int = MAX_VERTICES, log: Callable[[str], None] = print
) -> PairReport:
    """Check a scan pair (rescan already in the reference frame) before a run.

    Parameters
    ----------
    reference, rescan : Scan
        Vertices (n, 3) in metres, faces (m, 3); neither scan is modified.
    max_vertices : int
        Largest mesh accepted; bigger meshes are refused before anything is allocated.
    log : callable(str)
        Receives each note as it is found (warnings prefixed ``warning:``).

    Returns
    -------
    PairReport

    Raises
    ------
    InputError
        Naming the scan's file (its ``path``, else its id) and the problem.
    """
    report = PairReport()

    def note(msg: str, warn: bool = False) -> None:
        report.notes.append(msg)
        if warn:
            report.warnings.append(msg)
        log(("warning: " if warn else "") + msg)

    roles = (("reference", reference), ("rescan", rescan))
    for role, scan in roles:  # first: only lengths are read
        _check_size(scan, role, max_vertices)
    for role, scan in roles:
        _check_values(scan, role)
    boxes = {role: _bbox(scan.vertices) for role, scan in roles}
    report.diagonal_reference, report.diagonal_rescan = _check_units(reference, rescan, boxes)
    report.scale_ratio = report.diagonal_rescan / report.diagonal_reference
    note(
        f"reference: {reference.n_vertices:,} vertices, {len(reference.faces):,} faces, "
        f"{report.diagonal_reference:.3g} m across; rescan: {rescan.n_vertices:,} vertices, "
        f"{len(rescan.faces):,} faces, {report.diagonal_rescan:.3g} m across"
    )
    if not 1 / 3 <= report.scale_ratio <= 3:
        note(
            f"the rescan is {report.scale_ratio:.3g}x the size of the reference "
            "(bounding-box diagonals): a partial scan?",
            warn=True,
        )

    areas = {}
    for role, scan in roles:
        faces, dropped, areas[role] = _clean_faces(scan, role)
        setattr(report, f"faces_{role}", faces)
        setattr(report, f"dropped_{role}", dropped)
        total = sum(dropped.values())
        if total:
            share = total / len(scan.faces)
            warn = share > WARN_DROPPED
            note(
                f"{role}: dropped {total:,} of {len(scan.faces):,} faces ({100 * share:.2f} %): "
                f"{dropped['repeated_index']:,} with a repeated vertex index, "
                f"{dropped['zero_area']:,} of zero area, {dropped['duplicate']:,} exact duplicates "
                "(the same three vertices); vertices and their order are unchanged"
                + (" (more than 1 % of the mesh: check how it was exported)" if warn else ""),
                warn=warn,
            )

    report.overlap = _check_overlap(reference, rescan, report.faces_reference, areas["reference"], boxes)
    note(
        f"overlap: {100 * report.overlap:.1f} % of the rescan's vertices (sampled) lie within "
        f"{100 * OVERLAP_RADIUS:.0f} cm of the reference"
    )

    frames = rescan.frames
    if frames is None or len(frames) == 0:
        report.coverage_viewpoints = True
        note("the rescan has no frames: coverage viewpoints will be used")
    else:
        report.cameras_outside = _check_cameras(rescan, boxes["rescan"])
        if report.cameras_outside:
            note(
                f"{report.cameras_outside} of {len(frames)} rescan camera centres lie outside the "
                "room (its bounding box plus margin): those views may show little of it",
                warn=True,
            )
    return report


# --------------------------------------------------------------------------- checks


def _where(scan: Scan, role: str) -> str:
    """What an error names: the scan's file, else (a scan built in Blender) its id."""
    return scan.path or f"{role} scan '{scan.id}'"


def _check_size(scan: Scan, role: str, max_vertices: int) -> None:
    n = len(scan.vertices)
    if n > max_vertices:
        ratio = max_vertices / n
        how = (
            f"e.g. Blender's Decimate modifier, ratio {math.floor(100 * ratio) / 100:.2f}"
            if ratio >= 0.01
            else f"or raise --max-vertices: {max_vertices:,} is below any scan of a room"
        )
        raise InputError(
            _where(scan, role),
            f"the mesh has {n:,} vertices, more than the limit of "
            f"{max_vertices:,}: decimate it to at most {max_vertices:,} "
            f"vertices ({how})",
        )
    if n == 0:
        raise InputError(_where(scan, role), "the mesh is empty (no vertices)")
    if len(scan.faces) == 0:
        raise InputError(
            _where(scan, role), "the mesh has no faces (a point cloud?): changes are found by rendering triangle meshes"
        )


def _check_values(scan: Scan, role: str) -> None:
    """NaN/inf in vertices, colours and poses; faces naming missing vertices."""
    where, n = _where(scan, role), len(scan.vertices)
    if not np.isfinite(scan.vertices).all():  # flat test first: the per-row one is slower
        bad = ~np.isfinite(scan.vertices).all(axis=1)
        raise InputError(
            where,
            f"{int(bad.sum()):,} of {n:,} vertices have NaN or infinite "
            f"coordinates (first: vertex {int(np.argmax(bad))})",
        )
    if len(scan.colors) != n:
        raise InputError(where, f"the mesh has {n:,} vertices but {len(scan.colors):,} vertex colours")
    if not np.isfinite(scan.colors).all():
        bad = ~np.isfinite(scan.colors).all(axis=1)
        raise InputError(
            where, f"{int(bad.sum()):,} vertex colours are NaN or infinite (first: vertex {int(np.argmax(bad))})"
        )
    lo, hi = int(scan.faces.min()), int(scan.faces.max())
    if lo < 0 or hi >= n:
        worst = lo if lo < 0 else hi
        raise InputError(where, f"a face refers to vertex {worst} but the mesh has {n:,} vertices (valid: 0..{n - 1})")
    if scan.frames is not None and len(scan.frames):
        poses = scan.frames.poses
        bad = ~np.isfinite(poses).all(axis=(1, 2))
        if bad.any():
            raise InputError(
                where,
                f"{int(bad.sum())} of {len(poses)} frame poses have NaN or infinite "
                f"values (first: {scan.frames.names[int(np.argmax(bad))]})",
            )
        R = poses[:, :3, :3]
        err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
        err = np.maximum(err, np.abs(np.linalg.det(R) - 1.0))
        err = np.maximum(err, np.abs(poses[:, 3] - [0, 0, 0, 1]).max(axis=1))
        if (err > 1e-3).any():
            k = int(np.argmax(err))
            raise InputError(
                where,
                f"the pose of {scan.frames.names[k]} is not a rigid camera-to-world "
                f"transform (rotation error {err[k]:.3g})",
            )


def _bbox(vertices: np.ndarray) -> "tuple[np.ndarray, np.ndarray]":
    """(3,) min and (3,) max corner in metres."""
    # Per column: reducing an (n, 3) array along axis 0 is several times slower.
    cols = [vertices[:, d] for d in range(3)]
    return np.array([c.min() for c in cols]), np.array([c.max() for c in cols])


def _check_units(reference: Scan, rescan: Scan, boxes: dict) -> "tuple[float, float]":
    """Bounding-box diagonals (metres) of both scans; InputError when they are not metres."""
    diag = {role: float(np.linalg.norm(hi - lo)) for role, (lo, hi) in boxes.items()}
    scans = {"reference": reference, "rescan": rescan}
    for role, other in (("reference", "rescan"), ("rescan", "reference")):
        d, where = diag[role], _where(scans[role], role)
        if d == 0.0:
            raise InputError(where, f"all {scans[role].n_vertices:,} vertices lie at one point")
        if ROOM_MIN_M <= d <= ROOM_MAX_M:
            continue
        # Aim at the other scan's size when that one is plausible, else at a typical room.
        target = diag[other] if ROOM_MIN_M <= diag[other] <= ROOM_MAX_M else 6.0
        vs = (
            f", {_times(d / diag[other])} the {other} ({diag[other]:.3g} m)"
            if ROOM_MIN_M <= diag[other] <= ROOM_MAX_M
            else ""
        )
        if d > ROOM_MAX_M:
            factor = _nearest_factor(d, target, UNITS)
            raise InputError(
                where,
                f"the mesh is {d:.4g} m across (bounding-box diagonal){vs}: "
                f"far too big for a room, it looks like {UNITS[factor]}; scale it by {factor:g} "
                f"(it would then be {d * factor:.3g} m across)",
            )
        factor = _nearest_factor(d, target, (10, 100, 1000))
        raise InputError(
            where,
            f"the mesh is only {d:.3g} m across (bounding-box diagonal){vs}: "
            f"far too small for a room, its units are not metres (was it scaled "
            f"by {1 / factor:g}?); scale it by {factor:g} (it would then be {d * factor:.3g} m across)",
        )
    big, small = ("rescan", "reference") if diag["rescan"] > diag["reference"] else ("reference", "rescan")
    ratio = diag[big] / diag[small]
    if ratio >= UNIT_RATIO:
        factor = _nearest_factor(diag[big], diag[small], UNITS)
        raise InputError(
            _where(scans[big], big),
            f"the mesh is {_times(ratio)} the size of the {small} ({diag[big]:.3g} m vs "
            f"{diag[small]:.3g} m across): the two scans use different units; if this one "
            f"is in {UNITS[factor]}, scale it by {factor:g}",
        )
    return diag["reference"], diag["rescan"]


def _times(r: float) -> str:
    """A size ratio in words: ``1,000x`` or ``1/100 of``."""
    return f"{r:,.0f}x" if r >= 1 else f"1/{1 / r:,.0f} of"


def _nearest_factor(d: float, target: float, factors) -> float:
    """The one of ``factors`` that brings size ``d`` closest to ``target`` on a log scale."""
    return min(factors, key=lambda f: abs(math.log(d * f / target)))


def _clean_faces(scan: Scan, role: str) -> "tuple[np.ndarray, dict, np.ndarray]":
    """Faces without repeated-index, zero-area and duplicate triangles.

    Returns
    -------
    faces : (m', 3) int64, the kept faces in file order (``scan.faces`` itself if all kept)
    dropped : dict, counts per reason (each face counted once, in the order listed)
    areas : (m',) float64, triangle areas in m^2 of the kept faces
    """
    faces = scan.faces
    m = len(faces)
    lo, mid, hi = _sorted_columns(faces)
    repeated = (lo == mid) | (mid == hi)
    areas, thin = _face_areas(scan.vertices, faces)
    thin &= ~repeated
    # Most meshes have no bad face at all: skip the gathers then (they dominate the time).
    valid = np.flatnonzero(~(repeated | thin)) if (repeated.any() or thin.any()) else None
    if valid is not None and len(valid) == 0:
        raise InputError(
            _where(scan, role),
            f"all {m:,} faces are degenerate (a repeated vertex index or zero area): the mesh has no surface",
        )
    if valid is not None:
        lo, mid, hi = lo[valid], mid[valid], hi[valid]
    duplicate = _duplicates(lo, mid, hi, len(scan.vertices))
    dropped = {"repeated_index": int(repeated.sum()), "zero_area": int(thin.sum()), "duplicate": int(duplicate.sum())}
    if valid is None and not dropped["duplicate"]:
        return faces, dropped, areas
    keep = np.flatnonzero(~duplicate) if valid is None else valid[~duplicate]
    return faces[keep], dropped, areas[keep]


def _sorted_columns(faces: np.ndarray) -> "tuple[np.ndarray, np.ndarray, np.ndarray]":
    """The smallest, middle and largest vertex index of each face, three (m,) int64.

    Min/max arithmetic on the three columns: np.sort along a length-3 axis is slower.
    """
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    lo = np.minimum(a, b)
    np.minimum(lo, c, out=lo)
    hi = np.maximum(a, b)
    np.maximum(hi, c, out=hi)
    mid = a + b
    mid += c
    mid -= lo
    mid -= hi
    return lo, mid, hi


def _face_areas(vertices: np.ndarray, faces: np.ndarray) -> "tuple[np.ndarray, np.ndarray]":
    """(m,) float64 triangle areas in m^2 and (m,) bool "thinner than ``THIN_M``".

    A face is thin when |cross|^2 <= THIN_M^2 (|e1|^2 + |e2|^2) for its two edges from the
    first vertex: its height is below THIN_M to within a factor sqrt(2), and three
    coincident vertices (0 <= 0) count as thin.
    """
    # Gathering from three contiguous coordinate columns, in cache-sized chunks with
    # in-place arithmetic, is several times faster than (m, 3) rows and np.cross.
    x, y, z = np.ascontiguousarray(vertices.T)
    areas = np.empty(len(faces))
    thin = np.empty(len(faces), dtype=bool)
    for s in range(0, len(faces), CHUNK):
        i, j, k = np.ascontiguousarray(faces[s : s + CHUNK].T)
        ax, ux, wx = x[i], x[j], x[k]
        ux -= ax
        wx -= ax
        ay, uy, wy = y[i], y[j], y[k]
        uy -= ay
        wy -= ay
        az, uz, wz = z[i], z[j], z[k]
        uz -= az
        wz -= az
        cross2 = (uy * wz - uz * wy) ** 2
        cross2 += (uz * wx - ux * wz) ** 2
        cross2 += (ux * wy - uy * wx) ** 2
        edges2 = ux * ux + uy * uy + uz * uz + wx * wx + wy * wy + wz * wz
        np.sqrt(cross2, out=areas[s : s + CHUNK])
        np.less_equal(cross2, THIN_M**2 * edges2, out=thin[s : s + CHUNK])
    areas *= 0.5
    return areas, thin


def _duplicates(lo: np.ndarray, mid: np.ndarray, hi: np.ndarray, n_vertices: int) -> np.ndarray:
    """(k,) bool: True for a face whose sorted indices (lo, mid, hi) equal an earlier face's."""
    if n_vertices**3 < 2**63:
        # One int64 key per triangle: a plain sort answers "any duplicates?" (usually not)
        # much faster than the argsort that finds them.
        key = (lo * n_vertices + mid) * n_vertices + hi
        ordered = np.sort(key)
        if not (ordered[1:] == ordered[:-1]).any():
            return np.zeros(len(key), dtype=bool)
        order = np.argsort(key)
        key = key[order]
        starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    else:
        order = np.lexsort((hi, mid, lo))
        s_lo, s_mid, s_hi = lo[order], mid[order], hi[order]
        starts = np.flatnonzero(
            np.r_[True, (s_lo[1:] != s_lo[:-1]) | (s_mid[1:] != s_mid[:-1]) | (s_hi[1:] != s_hi[:-1])]
        )
    # The sort need not be stable: within each group of equal faces keep the earliest.
    duplicate = np.ones(len(lo), dtype=bool)
    duplicate[np.minimum.reduceat(order, starts)] = False
    return duplicate


def _check_overlap(reference: Scan, rescan: Scan, ref_faces: np.ndarray, ref_areas: np.ndarray, boxes: dict) -> float:
    """Share of sampled rescan vertices within ``OVERLAP_RADIUS`` of the reference surface."""
    (rlo, rhi), (slo, shi) = boxes["reference"], boxes["rescan"]
    hint = (
        "the alignment is wrong or missing; give the rescan->reference transform "
        "with --transform FILE (or check the pair's transform in 3RScan.json)"
    )
    if ((slo > rhi + OVERLAP_RADIUS) | (shi < rlo - OVERLAP_RADIUS)).any():
        raise InputError(
            _where(rescan, "rescan"),
            f"once aligned, the rescan's bounding box {_box(slo, shi)} does not meet the "
            f"reference's {_box(rlo, rhi)} (overlap 0 %): {hint}",
        )
    rng = np.random.default_rng(0)  # fixed: the same pair always gives the same number
    cdf = np.cumsum(ref_areas)
    count = int(min(SURFACE_SAMPLES, math.ceil(cdf[-1] / SURFACE_SPACING**2)))
    tri = ref_faces[np.minimum(np.searchsorted(cdf, rng.random(count) * cdf[-1]), len(cdf) - 1)]
    # Uniform points in each triangle: fold the unit square onto the lower-left half.
    u, v = rng.random(count), rng.random(count)
    fold = u + v > 1
    u[fold], v[fold] = 1 - u[fold], 1 - v[fold]
    V = reference.vertices
    a = V[tri[:, 0]]
    samples = a + u[:, None] * (V[tri[:, 1]] - a) + v[:, None] * (V[tri[:, 2]] - a)
    surface = np.concatenate([V[_spread(len(V), SURFACE_VERTICES)], samples])
    queries = rescan.vertices[_spread(rescan.n_vertices, OVERLAP_QUERIES)]
    tree = cKDTree(surface, balanced_tree=False, compact_nodes=False)
    dist, _ = tree.query(queries, distance_upper_bound=OVERLAP_RADIUS)
    overlap = float(np.mean(dist <= OVERLAP_RADIUS))
    if overlap < MIN_OVERLAP:
        raise InputError(
            _where(rescan, "rescan"),
            f"once aligned, only {100 * overlap:.1f} % of the rescan's vertices "
            f"({len(queries):,} sampled) lie within {100 * OVERLAP_RADIUS:.0f} cm of the reference (at least "
            f"{100 * MIN_OVERLAP:.0f} % expected for two scans of one room): {hint}",
        )
    return overlap


def _spread(n: int, k: int) -> np.ndarray:
    """At most ``k`` indices spread evenly over ``range(n)`` (all of them when n <= k)."""
    return np.arange(n) if n <= k else np.linspace(0, n - 1, k).astype(np.int64)


def _box(lo: np.ndarray, hi: np.ndarray) -> str:
    return f"{np.round(lo, 2).tolist()}..{np.round(hi, 2).tolist()}"


def _check_cameras(rescan: Scan, box) -> int:
    """How many camera centres lie outside the room; InputError when all of them do."""
    lo, hi = box
    # As the 3RScan reader: a camera may stand in a doorway or behind a partial scan.
    margin = 0.5 + 0.25 * float((hi - lo).max())
    centres = rescan.frames.poses[:, :3, 3]
    outside = ~np.all((centres >= lo - margin) & (centres <= hi + margin), axis=1)
    if outside.all():
        med = np.median(centres, axis=0)
        raise InputError(
            _where(rescan, "rescan"),
            f"all {len(centres)} camera centres of the rescan's frames (median "
            f"{np.round(med, 2).tolist()}) lie outside the room's bounding box {_box(lo, hi)} "
            f"(margin {margin:.2f} m): the frames belong to another scan, another "
            "coordinate frame or other units",
        )
    return int(outside.sum())
