"""Seeds of change by depth render-and-compare, in both directions (paper §3.1).

Both scans are rendered from the same poses (in the reference frame). Per pixel,
``d = depth_ref - depth_rescan``:

* ``d > thr``: the rescan shows a surface in front of where the reference had one, so the
  rescan pixel's vertex is a seed of something **added** (or moved in);
* ``d < -thr``: the reference shows a surface in front of the rescan's, so the reference
  pixel's vertex is a seed of something **removed** (or moved out).

Only pixels *comparable* in a view count: both renders hit something (a pixel valid in
one render only, e.g. outside the rescan's partial coverage, says nothing), and neither
render has a depth discontinuity within ``edge_px`` pixels (silhouettes shift with any
residual misalignment and are mostly noise there, DESIGN.md §7).

The threshold rule (one global threshold, both directions)::

    thr = max(min_diff, GHT(histogram of |d| over all comparable pixels of all views))

The histogram uses 1 mm bins and the predecessor's parameters (``nu=1000, tau=300,
kappa=0, omega=0``) read in millimetres: with ``tau`` in millimetres the prior describes
a change mode of ~30 cm spread, and GHT then splits the "unchanged" mode near 0 from the
changes. (In metres those parameters make GHT degenerate toward the histogram's top end;
applied to the |d| values above ``min_diff`` only, it splits the changes themselves, e.g.
a unimodal 0.25-0.45 m change at ~0.6 m or mid-mode, losing seeds.) ``min_diff`` is the
floor the predecessor used: a spread-out unchanged mode (misalignment, scan noise) can
raise the threshold, nothing can lower it below 10 cm.

Pixels become votes on vertices through per-view pixel->vertex maps
(:mod:`addon.core.projection`). A vertex is *seen* in a view when a comparable pixel
maps to it, *voted* when a seed pixel does, and is a seed when
``votes >= max(min_votes, min_view_share * seen)``: one noisy view cannot seed a vertex
that other views see unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy.ndimage import binary_dilation

from .errors import InputError
from .ght import ght
from .params import default

#: Depth differences below this many metres are never seeds (the predecessor's floor under
#: the GHT threshold; the run's ``seed_threshold``).
SEED_MIN_DIFF = default("seed_threshold")
#: Share of its views that must seed a vertex (the run's ``seed_view_share``).
SEED_VIEW_SHARE = default("seed_view_share")

#: GHT histogram units per metre; the predecessor's tau=300 is read in these units.
GHT_UNITS_PER_M = 1000.0
#: The predecessor's GHT parameters (Objects Can Move, public code).
PREDECESSOR_GHT = dict(nu=1000.0, tau=300.0, kappa=0.0, omega=0.0)
_MAX_BIN = 100_000  # last histogram bin, in GHT units (100 m)


@dataclass
class SeedResult:
    """Seed vertices of both scans and how they were found.

    Attributes
    ----------
    ref_seed : (n_ref,) bool
        Reference vertices seeded as removed / moved out.
    rescan_seed : (n_rescan,) bool
        Rescan vertices seeded as added / moved in.
    ref_votes, ref_seen : (n_ref,) int32
        Views in which the vertex was a seed / was comparable.
    rescan_votes, rescan_seen : (n_rescan,) int32
        The same for the rescan.
    threshold : float
        The depth-difference threshold used, metres (global, both directions).
    diagnostics : dict
        ``ght_threshold_m`` (GHT's split in metres, NaN when the histogram could not be
        split), ``n_compared_pixels``, ``n_edge_pixels`` (valid in both but dropped as
        edges), and per view lists ``view_added_pixels``, ``view_removed_pixels``,
        ``view_seed_fraction`` (seed pixels / comparable pixels: a view with a large
        fraction points at misalignment).
    """

    ref_seed: np.ndarray
    rescan_seed: np.ndarray
    ref_votes: np.ndarray
    ref_seen: np.ndarray
    rescan_votes: np.ndarray
    rescan_seen: np.ndarray
    threshold: float
    diagnostics: dict = field(default_factory=dict)


def depth_edges(depth: np.ndarray, edge_jump: float = 0.05, edge_px: int = 2) -> np.ndarray:
    """Pixels within ``edge_px`` of a depth discontinuity.

    Parameters
    ----------
    depth : (H, W) float
        Camera z in metres, NaN where nothing was hit.
    edge_jump : float
        A jump between 4-neighbours counts as a discontinuity when
        ``|z_a - z_b| > edge_jump * min(z_a, z_b)`` (relative, so far surfaces are not
        all edges), or when one of them is NaN (the border of what was hit).
    edge_px : int
        Width of the band dropped on each side of a discontinuity (0: none).

    Returns
    -------
    (H, W) bool
    """
    depth = np.asarray(depth, dtype=np.float64)
    edges = np.zeros(depth.shape, dtype=bool)
    if edge_px <= 0:
        return edges
    valid = np.isfinite(depth)
    # (earlier pixels, later pixels) of each vertical and horizontal neighbour pair
    pairs = ((np.s_[:-1, :], np.s_[1:, :]), (np.s_[:, :-1], np.s_[:, 1:]))
    for lo, hi in pairs:
        a, b = depth[lo], depth[hi]
        with np.errstate(invalid="ignore"):
            jump = np.abs(a - b) > edge_jump * np.minimum(a, b)
        # A valid pixel next to a miss is a border; two misses are not an edge.
        cut = np.where(valid[lo] & valid[hi], jump, valid[lo] != valid[hi])
        edges[lo] |= cut
        edges[hi] |= cut
    if edge_px > 1:
        # Both pixels touching the jump are marked; grow the band to edge_px each side.
        size = 2 * (edge_px - 1) + 1
        edges = binary_dilation(edges, structure=np.ones((size, size), dtype=bool))
    return edges


def _check_views(name: str, images, n_views: int, shape=None) -> list:
    if len(images) != n_views:
        raise InputError(None, f"{name} has {len(images)} views, expected {n_views}")
    out = [np.asarray(im) for im in images]
    for k, im in enumerate(out):
        if im.ndim != 2 or (shape is not None and im.shape != shape):
            raise InputError(
                None, f"{name}[{k}] has shape {im.shape}, expected {shape if shape is not None else '(H, W)'}"
            )
    return out


def _check_map(name: str, pix: np.ndarray, k: int, n: int) -> np.ndarray:
    if not np.issubdtype(pix.dtype, np.integer):
        raise InputError(None, f"{name}[{k}] must hold integer vertex indices, got {pix.dtype}")
    if pix.size and (pix.min() < -1 or pix.max() >= n):
        raise InputError(None, f"{name}[{k}] indexes vertices in [{pix.min()}, {pix.max()}] but the scan has {n}")
    return pix.astype(np.int64, copy=False)


def _mark(pix: np.ndarray, mask: np.ndarray, n: int) -> np.ndarray:
    """(n,) bool: vertices named by ``pix`` at ``mask`` pixels (each counted once)."""
    hit = np.zeros(n, dtype=bool)
    ids = pix[mask]
    hit[ids[ids >= 0]] = True
    return hit


def compute_seeds(
    depth_ref: Sequence[np.ndarray],
    depth_rescan: Sequence[np.ndarray],
    pix_ref: Sequence[np.ndarray],
    pix_rescan: Sequence[np.ndarray],
    n_ref: int,
    n_rescan: int,
    min_diff: float = SEED_MIN_DIFF,
    ght_params: dict | None = None,
    edge_px: int = 2,
    edge_jump: float = 0.05,
    min_view_share: float = SEED_VIEW_SHARE,
    min_votes: int = 1,
) -> SeedResult:
    """Seed vertices of both scans from renders of both at the same poses.

    Parameters
    ----------
    depth_ref, depth_rescan : (N, H, W) float, or N arrays (H, W)
        Rendered camera z in metres (NaN: nothing hit) of the reference and of the
        rescan (already in the reference frame), view k from the same pose.
    pix_ref, pix_rescan : (N, H, W) int, or N arrays (H, W)
        Per view, pixel -> vertex maps of the reference / rescan render (-1: none), from
        :func:`addon.core.projection.pixel_vertices` or ``pixel_vertices_from_tri``.
    n_ref, n_rescan : int
        Vertex counts of the two scans.
    min_diff : float
        Floor of the depth-difference threshold, metres.
    ght_params : dict or None
        GHT parameters (``nu, tau, kappa, omega``; ``tau`` in millimetres, see the
        module docstring); ``None``: the predecessor's.
    edge_px, edge_jump : int, float
        Drop pixels within ``edge_px`` of a depth discontinuity in either render
        (see :func:`depth_edges`).
    min_view_share : float in [0, 1]
        Share of the views that see a vertex in which it must be seeded.
    min_votes : int >= 1
        Views in which a vertex must be seeded at the least.

    Returns
    -------
    SeedResult
    """
    n_views = len(depth_ref)
    depth_ref = _check_views("depth_ref", depth_ref, n_views)
    shape = depth_ref[0].shape if n_views else None
    depth_rescan = _check_views("depth_rescan", depth_rescan, n_views, shape)
    pix_ref = _check_views("pix_ref", pix_ref, n_views, shape)
    pix_rescan = _check_views("pix_rescan", pix_rescan, n_views, shape)
    if not 0.0 <= min_view_share <= 1.0:
        raise InputError(None, f"min_view_share must be in [0, 1], got {min_view_share}")
    if min_votes < 1:
        raise InputError(None, f"min_votes must be >= 1, got {min_votes}")
    params = dict(PREDECESSOR_GHT if ght_params is None else ght_params)

    # Pass 1: comparable differences per view, and their |d| histogram in 1 mm bins
    # accumulated across views (streams; no need to hold every value at once).
    diffs, counts, n_edge = [], np.zeros(0, dtype=np.int64), 0
    for k in range(n_views):
        zr = depth_ref[k].astype(np.float64)
        zs = depth_rescan[k].astype(np.float64)
        # Misses are NaN by contract; a depth <= 0 cannot be a hit either.
        with np.errstate(invalid="ignore"):
            zr[~(zr > 0)] = np.nan
            zs[~(zs > 0)] = np.nan
        both = np.isfinite(zr) & np.isfinite(zs)
        edge = depth_edges(zr, edge_jump, edge_px) | depth_edges(zs, edge_jump, edge_px)
        comparable = both & ~edge
        n_edge += int((both & edge).sum())
        d = np.where(comparable, zr - zs, np.nan)
        diffs.append(d)
        # Differences beyond _MAX_BIN mm share the last bin: keeps the histogram small
        # even if a renderer's "miss" value (Cycles: 1e10) slipped through as a depth.
        bins = np.minimum(np.floor(np.abs(d[comparable]) * GHT_UNITS_PER_M), _MAX_BIN).astype(np.int64)
        h = np.bincount(bins)
        if len(h) > len(counts):
            counts = np.pad(counts, (0, len(h) - len(counts)))
        counts[: len(h)] += h

    ght_thr = float("nan")
    if np.count_nonzero(counts) >= 2:
        centres = np.arange(len(counts)) + 0.5
        t, _ = ght(counts, centres, **params)
        ght_thr = (t + 0.5) / GHT_UNITS_PER_M  # upper edge of the last class-0 bin
    thr = float(max(min_diff, ght_thr)) if np.isfinite(ght_thr) else float(min_diff)

    # Pass 2: votes.
    ref_votes = np.zeros(n_ref, dtype=np.int32)
    ref_seen = np.zeros(n_ref, dtype=np.int32)
    res_votes = np.zeros(n_rescan, dtype=np.int32)
    res_seen = np.zeros(n_rescan, dtype=np.int32)
    view_added, view_removed, view_frac = [], [], []
    for k, d in enumerate(diffs):
        pr = _check_map("pix_ref", pix_ref[k], k, n_ref)
        ps = _check_map("pix_rescan", pix_rescan[k], k, n_rescan)
        comparable = np.isfinite(d)
        with np.errstate(invalid="ignore"):
            added, removed = d > thr, d < -thr
        ref_seen += _mark(pr, comparable, n_ref)
        res_seen += _mark(ps, comparable, n_rescan)
        ref_votes += _mark(pr, removed, n_ref)
        res_votes += _mark(ps, added, n_rescan)
        n_cmp = int(comparable.sum())
        view_added.append(int(added.sum()))
        view_removed.append(int(removed.sum()))
        view_frac.append((view_added[-1] + view_removed[-1]) / n_cmp if n_cmp else 0.0)

    def decide(votes, seen):
        return (votes >= min_votes) & (votes >= min_view_share * seen)

    return SeedResult(
        ref_seed=decide(ref_votes, ref_seen),
        rescan_seed=decide(res_votes, res_seen),
        ref_votes=ref_votes,
        ref_seen=ref_seen,
        rescan_votes=res_votes,
        rescan_seen=res_seen,
        threshold=thr,
        diagnostics=dict(
            ght_threshold_m=ght_thr,
            n_compared_pixels=int(counts.sum()),
            n_edge_pixels=n_edge,
            view_added_pixels=view_added,
            view_removed_pixels=view_removed,
            view_seed_fraction=view_frac,
        ),
    )


def supervoxel_seeds(sv_labels: np.ndarray, seed: np.ndarray, n_supervoxels: int) -> np.ndarray:
    """(S,) bool: the supervoxels holding at least one seed vertex (``sv_labels`` (n,) int
    supervoxel per vertex, ``seed`` (n,) bool)."""
    return np.bincount(sv_labels, weights=seed, minlength=n_supervoxels) > 0
