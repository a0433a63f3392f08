"""The cloud-to-cloud baseline: what a CloudCompare user would do.

A vertex is *changed* when the other scan has no vertex within ``tau`` (C2C distance,
both directions, scipy ``cKDTree``). Changed vertices are grouped into objects by
connected components of their occupied cells on a ``voxel`` grid (26-connectivity), and
components with fewer than ``min_vertices`` vertices are dropped. Rescan-side objects are
``added``, reference-side ones ``removed`` (pairing them into ``moved`` is not done here).

Only the overlap is compared, as a user crops both clouds to the common area first
(``crop=True``): a vertex counts only inside the other scan's plan-view footprint, the
``voxel``-sized (x, y) cells holding any of its vertices, with one-cell holes closed and
shrunk by one cell so that the border of a partial scan is not a band of "change".
Without it, everything a partial rescan did not cover would come out as removed. A
removed object still counts: the floor under it is in the rescan. What the footprint
cannot tell apart stays a false positive, as for a CloudCompare user: parts of a wall
that only one scan saw (the upper walls a sensor held at chest height misses).

The score of an object is size-based, ``1 - exp(-n / 500)`` for ``n`` vertices: a large
cluster of unexplained vertices is more likely a real object than a few stray ones.
"""

from __future__ import annotations

import time

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .detection_result import ChangeObject, DetectionResult
from .errors import InputError
from .objects import DEFAULT_VOXEL, MIN_OBJECT_VERTICES
from .params import default
from .scan import Scan

#: Default C2C distance threshold, metres: above vertex noise plus a small registration
#: error (~1-2 cm), below the thickness of most objects that could be added (the run's
#: ``c2c_tau``).
TAU = default("c2c_tau")
SCORE_SCALE = 500.0


def _check(scan: Scan, name: str) -> np.ndarray:
    v = np.asarray(scan.vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or not len(v):
        raise InputError(scan.path, f"the {name} has no vertices")
    if not np.isfinite(v).all():
        raise InputError(scan.path, f"the {name} has non-finite vertex positions")
    return v


def footprint(points: np.ndarray, other: np.ndarray, cell: float) -> np.ndarray:
    """(n,) bool: ``points`` inside the plan-view footprint of ``other`` (see the module
    docstring): occupied (x, y) cells of ``cell`` metres, closed, then eroded by one."""
    lo = np.minimum(points[:, :2].min(0), other[:, :2].min(0))
    ij_p = np.floor((points[:, :2] - lo) / cell).astype(np.int64) + 2  # 2 cells of padding
    ij_o = np.floor((other[:, :2] - lo) / cell).astype(np.int64) + 2
    grid = np.zeros(tuple(np.maximum(ij_p.max(0), ij_o.max(0)) + 3), bool)
    grid[tuple(ij_o.T)] = True
    grid = ndimage.binary_erosion(ndimage.binary_closing(grid, np.ones((3, 3), bool)), np.ones((3, 3), bool))
    return grid[tuple(ij_p.T)]


def unexplained(points: np.ndarray, other: np.ndarray, tau: float, crop_cell: float = 0.0) -> np.ndarray:
    """(n,) bool: ``points`` with no ``other`` point within ``tau`` m (and, when
    ``crop_cell`` > 0, inside ``other``'s plan-view footprint on cells of that size)."""
    d, _ = cKDTree(other).query(points, k=1, distance_upper_bound=tau)
    far = ~np.isfinite(d)
    if crop_cell > 0 and far.any():
        far &= footprint(points, other, crop_cell)
    return far


def voxel_components(points: np.ndarray, voxel: float) -> np.ndarray:
    """(n,) int component label (0-based) of each point: connected components of the
    occupied ``voxel`` cells under 26-connectivity."""
    if not len(points):
        return np.zeros(0, np.int64)
    ijk = np.floor(points / voxel).astype(np.int64)
    ijk -= ijk.min(0)
    grid = np.zeros(tuple(ijk.max(0) + 1), bool)
    grid[tuple(ijk.T)] = True
    lab, _ = ndimage.label(grid, structure=np.ones((3, 3, 3), bool))
    return lab[tuple(ijk.T)].astype(np.int64) - 1


def detect_c2c(
    reference: Scan,
    rescan: Scan,
    tau: float = TAU,
    voxel: float = DEFAULT_VOXEL,
    min_vertices: int = MIN_OBJECT_VERTICES,
    crop: bool = True,
) -> DetectionResult:
    """Cloud-to-cloud change detection (see the module docstring).

    Parameters
    ----------
    reference, rescan : Scan
        Both **in the reference frame** (map the rescan by its alignment first).
    tau : float
        C2C distance threshold in metres (default: the run's ``c2c_tau``).
    voxel : float
        Grid cell in metres for grouping changed vertices (default: the run's ``voxel``).
    min_vertices : int
        Smallest object kept.
    crop : bool
        Compare only inside the other scan's plan-view footprint (cells of ``voxel``).

    Returns
    -------
    DetectionResult with ``added`` objects on the rescan and ``removed`` ones on the
    reference; labels (n,) int32 per scan (-1 unchanged) and scores (n,) float32 (the
    object's score on its vertices).
    """
    if not tau > 0 or not voxel > 0 or min_vertices < 1:
        raise InputError(None, "c2c needs tau > 0, voxel > 0 and min_vertices >= 1")
    t0 = time.perf_counter()
    ref_v, resc_v = _check(reference, "reference"), _check(rescan, "rescan")
    sides = {"reference": (ref_v, resc_v, "removed"), "rescan": (resc_v, ref_v, "added")}
    labels = {s: np.full(len(sides[s][0]), -1, np.int32) for s in sides}
    scores = {s: np.zeros(len(sides[s][0]), np.float32) for s in sides}
    objects = []
    timings = {}
    for scan in ("rescan", "reference"):
        pts, other, typ = sides[scan]
        t = time.perf_counter()
        changed = np.flatnonzero(unexplained(pts, other, tau, voxel if crop else 0.0))
        comp = voxel_components(pts[changed], voxel)
        if len(comp):
            sizes = np.bincount(comp)
            order = np.argsort(comp, kind="stable")
            starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
            for c in np.argsort(-sizes, kind="stable"):  # big first: ids follow confidence
                if sizes[c] < min_vertices:
                    break
                idx = np.sort(changed[order[starts[c] : starts[c] + sizes[c]]])
                score = float(1.0 - np.exp(-sizes[c] / SCORE_SCALE))
                p = pts[idx]
                obj = ChangeObject(
                    id=len(objects) + 1,
                    scan=scan,
                    type=typ,
                    vertex_indices=idx,
                    score=score,
                    bbox_min=p.min(0),
                    bbox_max=p.max(0),
                    centroid=p.mean(0),
                )
                objects.append(obj)
                labels[scan][idx] = obj.id
                scores[scan][idx] = score
        timings[f"c2c_{scan}"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    return DetectionResult(
        reference.id,
        rescan.id,
        objects,
        labels,
        scores,
        params={"method": "c2c", "tau": tau, "voxel": voxel, "min_vertices": min_vertices, "crop": bool(crop)},
        timings=timings,
    )
