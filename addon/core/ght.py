"""Histogram thresholding: Generalized Histogram Thresholding (GHT), as the seeds use it.

GHT is from J. T. Barron, "A Generalization of Otsu's Method and Minimum Error
Thresholding", ECCV 2020. It scores every split of a histogram into a lower class 0
(bins ``0..i``) and an upper class 1 (bins ``i+1..B-1``) by the expected complete-data
log-likelihood of a two-Gaussian mixture under priors:

* a scaled inverse chi-squared prior on each class variance, with strength ``nu``
  (in counts) and scale ``tau`` (in the units of ``x``);
* a Beta prior on the mixing weight of class 0, with concentration ``kappa`` (in
  counts) and mode ``omega``.

Special cases (Barron §3 and his reference tests, checked in ``tests/core/test_ght.py``):
``nu -> inf, tau -> 0`` (e.g. ``nu=1e60, tau=1e-15``) is Otsu's method; ``nu = tau =
kappa = 0`` is Minimum Error Thresholding; ``kappa -> inf`` is the ``omega``-th weighted
percentile.

The threshold is reported like Barron's reference code: the bin centre ``x[i]`` of the
last bin of class 0 (the mean of such centres when several splits tie), so class 0 is
``x <= threshold`` on the bin centres.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

_TINY = 1e-30  # floor for counts and variances, keeps logs and divisions finite


def _clip(z: np.ndarray) -> np.ndarray:
    return np.maximum(_TINY, z)


def _csum(z: np.ndarray) -> np.ndarray:
    """Inclusive cumulative sum up to each split: entry i = sum(z[:i+1]), i < B-1."""
    return np.cumsum(z)[:-1]


def _dsum(z: np.ndarray) -> np.ndarray:
    """Sum above each split: entry i = sum(z[i+1:]), i < B-1."""
    return np.cumsum(z[::-1])[-2::-1]


def _argmax_mean(x: np.ndarray, f: np.ndarray) -> float:
    """Bin centre of the best split; the mean of the centres when splits tie."""
    return float(np.mean(x[:-1][f == np.max(f)]))


def _histogram(n, x):
    """Validate a histogram; returns float64 (counts, centres) with x shifted to mean 0.

    Centring x does not change any GHT score (they depend on x only through within-class
    scatter) but avoids the cancellation in ``sum(n x^2) - w mu^2`` for large offsets.
    The returned shift must be added back to thresholds.
    """
    n = np.asarray(n, dtype=np.float64).ravel()
    x = np.arange(len(n), dtype=np.float64) if x is None else np.asarray(x, np.float64).ravel()
    if len(n) != len(x):
        raise InputError(None, f"histogram has {len(n)} counts but {len(x)} bin centres")
    if len(n) < 2:
        raise InputError(None, "a histogram needs at least 2 bins to be thresholded")
    if not (np.isfinite(n).all() and np.isfinite(x).all()):
        raise InputError(None, "histogram counts and bin centres must be finite")
    if (n < 0).any():
        raise InputError(None, "histogram counts must be non-negative")
    if (np.diff(x) < 0).any():
        raise InputError(None, "histogram bin centres must be sorted ascending")
    total = n.sum()
    shift = float((n * x).sum() / total) if total > 0 else float(x.mean())
    return n, x - shift, shift


def _preliminaries(n: np.ndarray, x: np.ndarray):
    """Per-split class statistics.

    Returns (w0, w1, p0, p1, mu0, mu1, d0, d1), each (B-1,): class counts w, class
    fractions p, class means mu, and class scatter d = sum of n (x - mu)^2.
    """
    w0, w1 = _clip(_csum(n)), _clip(_dsum(n))
    p0, p1 = w0 / (w0 + w1), w1 / (w0 + w1)
    mu0, mu1 = _csum(n * x) / w0, _dsum(n * x) / w1
    # Scatter is non-negative; rounding can make the difference slightly negative.
    d0 = np.maximum(0.0, _csum(n * x * x) - w0 * mu0 * mu0)
    d1 = np.maximum(0.0, _dsum(n * x * x) - w1 * mu1 * mu1)
    return w0, w1, p0, p1, mu0, mu1, d0, d1


def ght(n, x=None, nu: float = 0.0, tau: float = 0.0, kappa: float = 0.0, omega: float = 0.5):
    """Generalized Histogram Thresholding.

    Parameters
    ----------
    n : (B,) array_like
        Histogram counts (non-negative).
    x : (B,) array_like or None
        Bin centres, ascending (``None``: 0, 1, ..., B-1).
    nu : float >= 0
        Strength of the variance prior, in counts (``inf``-like values: Otsu).
    tau : float >= 0
        Scale of the variance prior (a standard deviation), in the units of ``x``.
    kappa : float >= 0
        Strength of the Beta prior on the class-0 fraction, in counts.
    omega : float in [0, 1]
        Mode of that Beta prior (the expected class-0 fraction).

    Returns
    -------
    threshold : float
        Centre of the last bin of class 0 at the best split (units of ``x``).
    scores : (B-1,) float64
        The score of splitting after each bin (higher is better); affine in x's units.
    """
    for name, value in (("nu", nu), ("tau", tau), ("kappa", kappa)):
        if not value >= 0:  # also rejects NaN
            raise InputError(None, f"GHT parameter {name} must be >= 0, got {value}")
    if not 0.0 <= omega <= 1.0:
        raise InputError(None, f"GHT parameter omega must be in [0, 1], got {omega}")
    n, xc, shift = _histogram(n, x)
    w0, w1, p0, p1, _, _, d0, d1 = _preliminaries(n, xc)
    # Posterior-mode variances under the scaled inverse chi-squared prior.
    v0 = _clip((p0 * nu * tau**2 + d0) / (p0 * nu + w0))
    v1 = _clip((p1 * nu * tau**2 + d1) / (p1 * nu + w1))
    f0 = -d0 / v0 - w0 * np.log(v0) + 2.0 * (w0 + kappa * omega) * np.log(w0)
    f1 = -d1 / v1 - w1 * np.log(v1) + 2.0 * (w1 + kappa * (1.0 - omega)) * np.log(w1)
    scores = f0 + f1
    return _argmax_mean(xc, scores) + shift, scores
