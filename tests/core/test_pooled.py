"""Pooled benchmark figures, bootstrap intervals and the reliability table (issue 24), by hand."""

import numpy as np

from headless.benchmark.pooled import PairPieces, bootstrap, figures, reliability


def _pair(name, iou, scores, listed, vertices=None):
    iou = np.asarray(iou, float).reshape(-1, len(scores)) if len(iou) else np.zeros((0, len(scores)))
    vertices = vertices or [("rescan", np.arange(1))] * len(scores)
    return PairPieces(
        name,
        iou,
        np.asarray(scores, float),
        np.asarray(listed, bool),
        (iou.max(0) >= 0.25) if iou.shape[0] else np.zeros(len(scores), bool),
        vertices,
        {"reference": 1000, "rescan": 1000},
    )


def _pieces():
    # Pair a: two objects; predictions 0 (matches object 0), 1 (false), 2 (matches object 1,
    # unlisted). Pair b: no change, one listed false detection covering 0.4 % of a scan.
    a = _pair("a", [[0.8, 0.0, 0.0], [0.0, 0.1, 0.6]], [0.9, 0.7, 0.2], [True, True, False])
    b = _pair(
        "b", [], [0.6, 0.1], [True, False], [("rescan", np.arange(4)), ("rescan", np.arange(100, 150))]
    )  # 4 of 1000 listed
    return [a, b]


def test_figures_by_hand():
    f = figures(_pieces())
    assert f["pairs"] == 2 and f["n_gt"] == 2 and f["nochange_pairs"] == 1
    assert f["recall@0.25"] == 100.0  # both objects have a prediction > 0.25
    assert f["recall@0.50"] == 100.0 and figures([_pair("x", [[0.4]], [0.5], [True])])["recall@0.50"] == 0.0
    # Ranked 0.9 (TP), 0.7 (FP), 0.6 (FP, pair b), 0.2 (TP), 0.1 (FP): AP = 0.5 * 1 + 0.5 * 2/4.
    assert np.isclose(f["ap@0.25"], 75.0)
    assert f["listed_per_pair"] == 1.5  # 2 + 1 listed
    assert np.isclose(f["list_precision"], 100 / 3)  # one of the three listed is real
    assert f["list_recall@0.25"] == 50.0  # object 1's only match is unlisted
    assert f["nochange_false_per_pair"] == 1.0 and np.isclose(f["nochange_cover"], 0.4)
    import dataclasses

    everything = [dataclasses.replace(p, listed=np.ones_like(p.listed)) for p in _pieces()]
    assert np.isclose(figures(everything)["nochange_cover"], 5.4)  # the unlisted one counts now


def test_bootstrap_brackets_the_pooled_figure_and_keeps_both_kinds_of_pair():
    rng = np.random.default_rng(1)
    pieces = []
    for k in range(20):
        n = int(rng.integers(1, 4))
        iou = rng.uniform(0, 0.4, (n, n + 1))
        pieces.append(_pair(f"c{k}", iou, rng.uniform(0, 1, n + 1), rng.uniform(0, 1, n + 1) > 0.3))
    pieces += [_pair(f"n{k}", [], [0.5] * k, [True] * k) for k in range(3)]
    f, ci = figures(pieces), bootstrap(pieces, resamples=300)
    for key in ("recall@0.25", "ap@0.25", "list_precision", "nochange_false_per_pair"):
        lo, hi = ci[key]
        assert lo <= f[key] <= hi and hi - lo > 0, key
    lo, hi = ci["nochange_false_per_pair"]  # no-change pairs hold 0, 1, 2 detections
    assert 0.0 <= lo and hi <= 2.0
    assert bootstrap(pieces, resamples=50, seed=3) == bootstrap(pieces, resamples=50, seed=3)


def test_reliability_bins_by_hand():
    p = _pair("a", [[0.9, 0.0, 0.0, 0.3]], [0.95, 0.85, 0.1, 0.5], [True] * 4)
    rows = reliability([p], min_count=1)
    assert [(lo, hi, n) for lo, hi, n, _, _ in rows] == [(0.0, 0.2, 1), (0.4, 0.6, 1), (0.8, 1.0, 2)]
    assert np.isclose(rows[-1][3], 0.9) and rows[-1][4] == 0.5  # 0.95 real, 0.85 not
    assert rows[1][4] == 1.0  # IoU 0.3 >= 0.25: real


def test_reliability_merges_sparse_bins():
    scores = np.r_[np.full(30, 0.05), np.full(5, 0.3), np.full(25, 0.5), np.full(3, 0.9)]
    p = _pair("a", np.zeros((0, len(scores))), scores, np.ones(len(scores), bool))
    rows = reliability([p], min_count=20)
    # 0.2-0.4 (5) joins 0.4-0.6 (25); 0.6-0.8 is empty; 0.8-1.0 (3) is short at the end and
    # joins the row before it.
    assert [(lo, hi, n) for lo, hi, n, _, _ in rows] == [(0.0, 0.2, 30), (0.2, 1.0, 33)]
