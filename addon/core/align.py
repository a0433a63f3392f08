"""Refine the published rescan->reference alignment on the scans themselves.

Published alignments are off by centimetres, and a few centimetres shift every
silhouette in the depth render-and-compare (DESIGN.md §7). This module runs a robust
trimmed point-to-plane ICP of the (already roughly aligned) rescan onto the reference:

* **Robust to changes**: correspondences farther than the current search radius are
  ignored, and of the rest only the ``trim`` fraction with the smallest point-to-plane
  residual is used, so added / removed / moved objects (outliers) do not pull.
* **Robust to partial overlap**: the reference is the full room, the rescan may cover
  only part of it; every rescan point looks for its nearest reference point, never the
  other way round.
* **Coarse to fine**: the search radius shrinks geometrically from ``max_dist`` to
  ``min_dist`` over three stages; a stage ends when the update is below 10 um / 1e-5 rad
  or when it used its third of ``max_iter`` (the last stage may use the rest).
* **Degeneracy aware**: directions the data do not constrain (e.g. sliding along a
  single wall) are left unchanged instead of drifting (eigen-decomposition of the
  normal equations, directions with eigenvalue < ``1e-4 x`` the largest are dropped).
* **Guarded**: the correction is rejected (identity returned, ``stats['accepted'] =
  False`` with a ``reason``) when it is implausibly large, when the fit got worse, or when
  there are too few correspondences.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from .errors import InputError
from .geometry import transform_points

_STAGES = 3  # search radii from max_dist to min_dist
_STEP_TOL = 1e-5  # metres / radians: a stage has converged
_EIG_REL = 1e-4  # relative eigenvalue below which a direction is unconstrained
_MIN_PAIRS = 50  # fewer correspondences than this: do not trust any update


def _points(name: str, a, cols: int = 3) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != cols:
        raise InputError(None, f"{name} must be (n, {cols}), got shape {a.shape}")
    return a


def _pairs(tree: cKDTree, normals: np.ndarray, ref: np.ndarray, pts: np.ndarray, radius: float, trim: float):
    """Trimmed point-to-plane correspondences of ``pts`` (k, 3) within ``radius``.

    Returns (index into pts, signed residuals n.(p - q), normals), for the ``trim``
    fraction of the pairs found with the smallest |residual|.
    """
    dist, idx = tree.query(pts, k=1, distance_upper_bound=radius)
    ok = np.flatnonzero(np.isfinite(dist))
    nq = normals[idx[ok]]
    r = np.einsum("ij,ij->i", pts[ok] - ref[idx[ok]], nq)
    if len(ok):
        keep = np.abs(r) <= np.quantile(np.abs(r), trim)
        ok, r, nq = ok[keep], r[keep], nq[keep]
    return ok, r, nq


def _fit_quality(tree, normals, ref, pts, radius, trim, inlier_radius):
    """(trimmed point-to-plane RMS within ``radius``, share of pts within inlier_radius)."""
    _, r, _ = _pairs(tree, normals, ref, pts, radius, trim)
    dist, _ = tree.query(pts, k=1, distance_upper_bound=inlier_radius)
    rmse = float(np.sqrt(np.mean(r * r))) if len(r) else float("inf")
    return rmse, float(np.isfinite(dist).mean())


def refine_alignment(
    ref_points,
    ref_normals,
    mov_points,
    max_iter: int = 30,
    max_dist: float = 0.10,
    trim: float = 0.7,
    subsample: int = 20000,
    seed: int = 0,
    min_dist: float = 0.03,
    max_translation: float = 0.2,
    max_rotation_deg: float = 5.0,
):
    """Correction that moves ``mov_points`` onto the reference surface.

    Parameters
    ----------
    ref_points : (n, 3) float
        Reference scan points (e.g. mesh vertices), metres.
    ref_normals : (n, 3) float
        Their normals (any length; points with zero or non-finite normals are skipped).
    mov_points : (m, 3) float
        Rescan points already in the reference frame by the published alignment.
    max_iter : int
        ICP iterations at most, over all stages.
    max_dist, min_dist : float
        First and last correspondence search radius, metres.
    trim : float in (0, 1]
        Share of the found correspondences (smallest residuals) used per step.
    subsample : int
        Rescan points used (random, reproducible with ``seed``).
    max_translation, max_rotation_deg : float
        Largest plausible correction: shift of the rescan sample's centroid (metres) and
        rotation angle (degrees). Larger corrections are rejected.

    Returns
    -------
    T : (4, 4) float64
        Rigid correction to apply to the rescan (``T @ p``), identity when rejected.
    stats : dict
        ``rmse_before``, ``rmse_after`` (trimmed point-to-plane RMS within ``max_dist``,
        metres; ``rmse_after`` is that of the returned ``T``), ``inlier_fraction`` (share
        of sampled rescan points within ``min_dist`` of the reference under the returned
        ``T``; ``inlier_fraction_before`` likewise at identity), ``rotation_deg``,
        ``translation_m`` (norm of T's translation), ``centroid_shift_m``, ``iterations``,
        ``n_pairs`` (last step), ``degenerate_dims`` (unconstrained directions at the last
        step), ``accepted`` (bool), ``reason`` (why rejected, '' when accepted). The
        size stats describe the correction ICP found, even when it was rejected.
    """
    ref = _points("reference points", ref_points)
    nrm = _points("reference normals", ref_normals)
    mov = _points("rescan points", mov_points)
    if len(nrm) != len(ref):
        raise InputError(None, f"{len(nrm)} reference normals for {len(ref)} points")
    if not 0.0 < trim <= 1.0:
        raise InputError(None, f"trim must be in (0, 1], got {trim}")
    if not 0.0 < min_dist <= max_dist:
        raise InputError(None, f"need 0 < min_dist <= max_dist, got {min_dist}, {max_dist}")
    length = np.linalg.norm(nrm, axis=1)
    good = np.isfinite(length) & (length > 1e-12) & np.isfinite(ref).all(1)
    ref, nrm = ref[good], nrm[good] / length[good, None]
    mov = mov[np.isfinite(mov).all(1)]

    stats = dict(
        rmse_before=float("inf"),
        rmse_after=float("inf"),
        inlier_fraction=0.0,
        inlier_fraction_before=0.0,
        rotation_deg=0.0,
        translation_m=0.0,
        centroid_shift_m=0.0,
        iterations=0,
        n_pairs=0,
        degenerate_dims=0,
        accepted=False,
        reason="",
    )
    if len(ref) < _MIN_PAIRS or len(mov) < _MIN_PAIRS:
        stats["reason"] = f"too few points ({len(ref)} reference, {len(mov)} rescan)"
        return np.eye(4), stats

    rng = np.random.default_rng(seed)
    sample = mov if len(mov) <= subsample else mov[rng.choice(len(mov), subsample, False)]
    centre = sample.mean(0)
    tree = cKDTree(ref)
    quality = lambda pts: _fit_quality(tree, nrm, ref, pts, max_dist, trim, min_dist)  # noqa: E731
    rmse0, inl0 = quality(sample)
    stats.update(rmse_before=rmse0, inlier_fraction_before=inl0)

    T = np.eye(4)
    radii = np.geomspace(max_dist, min_dist, _STAGES)
    # Each coarse stage gets its share of the iterations; the last one gets the rest.
    share = max(1, max_iter // _STAGES)
    stage, it, in_stage = 0, 0, 0
    while it < max_iter and stage < _STAGES:
        it += 1
        in_stage += 1
        cur = transform_points(T, sample)
        ok, r, nq = _pairs(tree, nrm, ref, cur, radii[stage], trim)
        stats["n_pairs"] = len(ok)
        if len(ok) < _MIN_PAIRS:
            break
        # Linearised point-to-plane step about the sample centre (keeps the rotation and
        # translation columns of comparable size): r + (p x n).w + n.t = 0.
        pc = cur[ok] - centre
        A = np.hstack([np.cross(pc, nq), nq])
        H, g = A.T @ A, -A.T @ r
        evals, evecs = np.linalg.eigh(H)
        use = evals > _EIG_REL * evals[-1]
        stats["degenerate_dims"] = int((~use).sum())
        x = evecs[:, use] @ ((evecs[:, use].T @ g) / evals[use])
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        step = np.eye(4)
        step[:3, :3] = R
        step[:3, 3] = centre + x[3:] - R @ centre
        T = step @ T
        converged = np.linalg.norm(x[:3]) < _STEP_TOL and np.linalg.norm(x[3:]) < _STEP_TOL
        if converged or (stage < _STAGES - 1 and in_stage >= share):
            stage, in_stage = stage + 1, 0
    stats["iterations"] = it

    rot = float(np.degrees(Rotation.from_matrix(T[:3, :3]).magnitude()))
    shift = float(np.linalg.norm(transform_points(T, centre[None])[0] - centre))
    stats.update(rotation_deg=rot, translation_m=float(np.linalg.norm(T[:3, 3])), centroid_shift_m=shift)
    rmse1, inl1 = quality(transform_points(T, sample))
    if stats["n_pairs"] < _MIN_PAIRS:
        reason = f"too few correspondences ({stats['n_pairs']}) within {radii[stage]:.3f} m"
    elif shift > max_translation or rot > max_rotation_deg:
        reason = (
            f"correction too large ({shift:.3f} m, {rot:.2f} deg; limits {max_translation} m, {max_rotation_deg} deg)"
        )
    elif rmse1 > rmse0 or inl1 < inl0:
        reason = f"fit got worse (rmse {rmse0:.4f} -> {rmse1:.4f} m, inliers {inl0:.3f} -> {inl1:.3f})"
    else:
        stats.update(rmse_after=rmse1, inlier_fraction=inl1, accepted=True)
        return T, stats
    stats.update(rmse_after=rmse0, inlier_fraction=inl0, reason=reason)
    return np.eye(4), stats
