"""The confidence fit (headless/calibrate.py): a logistic model of the evidence whose
probabilities match the observed rate, and the operating point it picks."""

import numpy as np

from addon.core.confidence import FEATURE_NAMES, probability
from headless import calibrate
from headless.benchmark.pooled import PairPieces, figures


def _objects(rng, n, real):
    """Evidence of ``n`` detections: real ones mostly seeded and far from the other scan."""
    out = []
    for _ in range(n):
        seed = rng.beta(5, 3) if real else rng.beta(1, 12)
        out.append(
            {
                "type": "added",
                "score": 0.1,
                "evidence": {
                    "n_vertices": float(rng.integers(40, 800)),
                    "voxels": 5.0,
                    "extent_m": 0.4,
                    "thickness_m": 0.1,
                    "other_distance_m": float(rng.uniform(0.05, 0.3) if real else rng.uniform(0.0, 0.04)),
                    "seed_share": seed,
                    "vote_share": 0.5,
                    "seen_views": 3.0,
                    "border_share": 0.2,
                    "long_edge_share": 0.0,
                    "mask_agreement": -1.0,
                    "rank_score": 0.1,
                },
            }
        )
    return out


def test_fit_is_calibrated_on_data_like_its_own():
    rng = np.random.default_rng(0)
    objs = _objects(rng, 300, True) + _objects(rng, 1200, False)
    y = np.r_[np.ones(300, bool), np.zeros(1200, bool)]
    model = calibrate.fit(objs, y)
    assert len(model["coef"]) == len(FEATURE_NAMES)
    assert model["coef"][FEATURE_NAMES.index("seed_share")] > 0
    assert model["coef"][FEATURE_NAMES.index("log_other_distance")] > 0
    # Fresh detections of the same kinds: the mean confidence tracks the observed share.
    test = _objects(rng, 200, True) + _objects(rng, 800, False)
    yt = np.r_[np.ones(200, bool), np.zeros(800, bool)]
    p = np.array([probability(model, o) for o in test])
    assert abs(p.mean() - yt.mean()) < 0.05
    assert p[yt].mean() > 0.8 and p[~yt].mean() < 0.1


def test_operating_point_is_the_lowest_cut_inside_both_margins():
    # A changed pair: four objects; predictions 0-3 match them, 4-7 are false. Confidence:
    # the true ones 0.9, 0.8, 0.6, 0.12; the false ones 0.5, 0.3, 0.1, 0.05. A no-change pair
    # with one detection at 0.4.
    iou = np.zeros((4, 8))
    iou[np.arange(4), np.arange(4)] = 0.9
    conf = {"r": np.array([0.9, 0.8, 0.6, 0.12, 0.5, 0.3, 0.1, 0.05]), "n": np.array([0.4])}
    one = [("rescan", np.arange(1))]
    changed = PairPieces(
        "r", iou, conf["r"], np.ones(8, bool), iou.max(0) >= 0.25, one * 8, {"reference": 10, "rescan": 10}
    )
    quiet = PairPieces(
        "n", np.zeros((0, 1)), conf["n"], np.ones(1, bool), np.zeros(1, bool), one, {"reference": 10, "rescan": 10}
    )
    # Alone, the changed pair's list reaches 70 % precision at 0.35 (3 of 4 listed are real).
    assert calibrate.operating_point([changed], {"r": conf["r"]})[0] == 0.35
    # The no-change pair's false change stays listed up to 0.40: 0.45 is the first quiet cut.
    t, rows = calibrate.operating_point([changed, quiet], conf)
    assert t == 0.45
    at = dict(rows)[0.45]
    assert at["nochange_false_per_pair"] == 0.0 and at["list_precision"] == 75.0
    assert at["list_recall@0.25"] == 75.0 and figures([changed])["recall@0.25"] == 100.0
    # Nothing meets both: no operating point.
    assert calibrate.operating_point([quiet], {"n": np.array([0.99])})[0] is None


def test_isotonic_map_fixes_an_underconfident_model():
    rng = np.random.default_rng(2)
    p = rng.uniform(0, 1, 4000)
    y = rng.uniform(0, 1, 4000) < np.sqrt(p)  # the real rate is sqrt(p) > p
    iso = calibrate.isotonic_map(p, y)
    mapped = np.interp([0.25, 0.64], iso["x"], iso["y"])
    assert np.allclose(mapped, [0.5, 0.8], atol=0.08)
    assert np.all(np.diff(iso["y"]) >= 0)
