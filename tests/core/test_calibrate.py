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
        out.append({"type": "added", "score": 0.1, "evidence": {
            "n_vertices": float(rng.integers(40, 800)), "voxels": 5.0, "extent_m": 0.4,
            "thickness_m": 0.1, "other_distance_m": float(rng.uniform(0.05, 0.3) if real else rng.uniform(0.0, 0.04)),
            "seed_share": seed, "vote_share": 0.5, "seen_views": 3.0, "border_share": 0.2,
            "long_edge_share": 0.0, "mask_agreement": -1.0, "rank_score": 0.1}})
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


def test_operating_point_keeps_recall_within_the_slack():
    # One pair, four objects; predictions 0-3 match them, 4-7 are false. Confidence: the true
    # ones 0.9, 0.8, 0.6, 0.12; the false ones 0.5, 0.3, 0.1, 0.05.
    iou = np.zeros((4, 8))
    iou[np.arange(4), np.arange(4)] = 0.9
    conf = np.array([0.9, 0.8, 0.6, 0.12, 0.5, 0.3, 0.1, 0.05])
    piece = PairPieces("r", iou, conf, np.ones(8, bool), iou.max(0) >= 0.25,
                       [("rescan", np.arange(1))] * 8, {"reference": 10, "rescan": 10})
    t, rows = calibrate.operating_point([piece], {"r": conf})
    # Any cut above 0.12 loses one of four objects (25 points > the slack): 0.10 is the highest.
    assert t == 0.1
    listed = dict(rows)[0.1]
    assert listed["list_recall@0.25"] == 100.0 and np.isclose(listed["list_precision"], 4 / 7 * 100)
    assert figures([piece])["recall@0.25"] == 100.0
