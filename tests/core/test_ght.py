"""GHT (Barron, ECCV 2020): its stated reductions and the predecessor's parameters."""

import numpy as np
import pytest
from skimage.filters import threshold_otsu

from addon.core.errors import InputError
from addon.core.ght import _argmax_mean, _histogram, _preliminaries, ght


def otsu(n, x=None):
    """Otsu's method on a histogram, on GHT's own preliminaries: maximise the
    between-class variance w0 * w1 * (mu0 - mu1)^2. Returns ``(threshold, scores)``."""
    n, xc, shift = _histogram(n, x)
    w0, w1, _, _, mu0, mu1, _, _ = _preliminaries(n, xc)
    scores = w0 * w1 * (mu0 - mu1) ** 2
    return _argmax_mean(xc, scores) + shift, scores


def brute_force_otsu(n, x):
    """Bin centre maximising the between-class variance, split by split (no cumsums)."""
    best, best_t = -np.inf, None
    for i in range(len(n) - 1):
        a, b = n[: i + 1], n[i + 1 :]
        if a.sum() == 0 or b.sum() == 0:
            continue
        m0, m1 = (a * x[: i + 1]).sum() / a.sum(), (b * x[i + 1 :]).sum() / b.sum()
        s = a.sum() * b.sum() * (m0 - m1) ** 2
        if s > best:
            best, best_t = s, x[i]
    return best_t


def bimodal_histograms(count=40, seed=0):
    """Random two-Gaussian histograms with every bin occupied.

    With empty bins between the modes, every split inside the gap scores the same; GHT
    then reports the mean of the tied centres (Barron) while skimage reports the first,
    so the comparisons use gap-free histograms, where the best split is unique.
    """
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        a = rng.normal(rng.uniform(0, 40), rng.uniform(4, 10), rng.integers(500, 5000))
        b = rng.normal(rng.uniform(60, 100), rng.uniform(4, 15), rng.integers(200, 5000))
        n, edges = np.histogram(np.concatenate([a, b]), bins=int(rng.integers(32, 200)))
        out.append((n.astype(float) + 1.0, 0.5 * (edges[1:] + edges[:-1])))
    return out


def test_ght_otsu_case_equals_otsu_exactly():
    # Barron: GHT -> Otsu as nu -> inf and tau -> 0 (his Table 1 uses nu=1e60, tau=1e-15).
    for n, x in bimodal_histograms():
        t_ght, _ = ght(n, x, nu=1e60, tau=1e-15, kappa=0, omega=0.5)
        t_otsu, _ = otsu(n, x)
        assert t_ght == t_otsu
        assert t_otsu == brute_force_otsu(n, x)
        assert t_otsu == threshold_otsu(hist=(n.astype(int), x))


def test_ght_otsu_limit_scores_are_within_class_scatter():
    # In that limit the score is -(d0 + d1) / tau^2 up to a constant (Barron's test).
    n, x = bimodal_histograms(1, seed=3)[0]
    tau = 1e-6
    _, scores = ght(n, x, nu=1e30, tau=tau)
    d = []
    for i in range(len(n) - 1):
        parts = [(n[: i + 1], x[: i + 1]), (n[i + 1 :], x[i + 1 :])]
        d.append(sum((w * (v - (w * v).sum() / max(w.sum(), 1e-30)) ** 2).sum() for w, v in parts))
    np.testing.assert_allclose(scores, -np.array(d) / tau**2, rtol=1e-6)


def test_ght_large_kappa_is_weighted_percentile():
    # kappa -> inf: the threshold is the omega-th weighted percentile of the histogram.
    n, x = bimodal_histograms(1, seed=5)[0]
    for omega in (0.1, 0.5, 0.8):
        t, _ = ght(n, x, kappa=1e30, omega=omega)
        p0 = np.cumsum(n)[:-1] / n.sum()
        h = -omega * np.log(np.maximum(p0, 1e-30)) - (1 - omega) * np.log(np.maximum(1 - p0, 1e-30))
        assert t == pytest.approx(x[:-1][np.argmin(h)])
        assert abs(p0[np.searchsorted(x, t)] - omega) < 0.05


def test_ght_shift_and_scale_equivariant():
    n, x = bimodal_histograms(1, seed=7)[0]
    t, _ = ght(n, x, nu=50.0, tau=3.0, kappa=10.0, omega=0.3)
    t2, _ = ght(n, 2.5 * x + 1000.0, nu=50.0, tau=7.5, kappa=10.0, omega=0.3)
    assert t2 == pytest.approx(2.5 * t + 1000.0)


def test_predecessor_parameters_land_between_the_modes():
    # nu=1000, tau=300, kappa=0, omega=0 on a depth-difference-like mixture in millimetres,
    # on 1 mm bins as the seeds build it (core/seeds.py): a large "unchanged" mode near 0
    # and a smaller change mode around 350 mm.
    rng = np.random.default_rng(1)
    values = np.concatenate([np.abs(rng.normal(0, 10, 60000)), rng.normal(350, 40, 3000)])
    counts = np.bincount(np.floor(values).astype(np.int64))
    t, _ = ght(counts, np.arange(len(counts)) + 0.5, nu=1000, tau=300, kappa=0, omega=0)
    t += 0.5  # the upper edge of the last class-0 bin
    assert 40 < t < 250
    assert np.mean(values[:60000] > t) < 0.001  # the unchanged mode stays below
    assert np.mean(values[60000:] > t) > 0.99  # the change mode stays above


def test_bad_histograms_raise_input_error():
    with pytest.raises(InputError, match="non-negative"):
        ght([1, -1, 2])
    with pytest.raises(InputError, match="sorted"):
        ght([1, 1, 2], [0, 2, 1])
    with pytest.raises(InputError, match="nu"):
        ght([1, 2, 3], nu=-1)
    with pytest.raises(InputError, match="omega"):
        ght([1, 2, 3], omega=2)
    with pytest.raises(InputError, match="bin centres"):
        ght([1, 2, 3], [0, 1])
