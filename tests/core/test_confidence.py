"""The calibrated confidence and the list it makes (issue 24): by hand."""

import json
import math

import numpy as np

from addon.core.confidence import FEATURE_NAMES, features, probability
from addon.core.detection_result import ChangeObject, DetectionResult
from addon.core.output_folder import write_outputs
from addon.core.scan import Scan

EVIDENCE = {
    "n_vertices": 99.0,
    "voxels": 4.0,
    "extent_m": 0.3,
    "thickness_m": 0.095,
    "other_distance_m": 0.0,
    "seed_share": 0.5,
    "vote_share": 0.8,
    "seen_views": 5.0,
    "border_share": 0.1,
    "long_edge_share": 0.0,
    "mask_agreement": -1.0,
    "rank_score": 0.4,
}


def test_features_and_probability_by_hand():
    f = features({"evidence": EVIDENCE, "type": "moved"})
    assert len(f) == len(FEATURE_NAMES)
    named = dict(zip(FEATURE_NAMES, f))
    assert named["log_vertices"] == math.log(100) and named["has_masks"] == 0.0
    assert named["mask_agreement"] == 0.0 and named["rank_score"] == 0.4
    assert np.isclose(named["log_thickness"], math.log(0.1)) and np.isclose(
        named["log_other_distance"], math.log(0.005)
    )
    assert "paired" not in FEATURE_NAMES  # only places confident on their own are paired
    n = len(FEATURE_NAMES)
    coef = [0.0] * n
    coef[FEATURE_NAMES.index("seed_share")] = 2.0
    model = {"mean": [0.0] * n, "scale": [1.0] * n, "coef": coef, "intercept": -1.0}
    # z = 2 * 0.5 - 1 = 0: a coin toss.
    assert probability(model, {"evidence": EVIDENCE, "type": "added"}) == 0.5
    model["scale"] = [0.5] * n  # standardised: z = 2 * 1.0 - 1 = 1
    assert np.isclose(probability(model, {"evidence": EVIDENCE}), 1 / (1 + math.exp(-1)))


def _room():
    """Two 4-vertex squares (reference, rescan) and a 3-object result: a moved pair whose
    new place is unlisted, and a listed added object."""
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    c = np.full((4, 3), 0.5, np.float32)
    ref, res = Scan("R", v, f, c), Scan("S", v + [0, 0, 1], f, c)
    box = dict(bbox_min=np.zeros(3), bbox_max=np.ones(3), centroid=np.full(3, 0.5))
    old = ChangeObject(1, "reference", "moved", np.array([0, 1]), 0.9, match=2, transform=np.eye(4), **box)
    new = ChangeObject(2, "rescan", "moved", np.array([0, 1]), 0.1, match=1, transform=np.eye(4), listed=False, **box)
    add = ChangeObject(3, "rescan", "added", np.array([2, 3]), 0.7, **box)
    labels = {"reference": np.array([1, 1, -1, -1], np.int32), "rescan": np.array([2, 2, 3, 3], np.int32)}
    scores = {"reference": np.array([0.9, 0.9, 0, 0], np.float32), "rescan": np.array([0.1, 0.1, 0.7, 0.7], np.float32)}
    return ref, res, DetectionResult("R", "S", [old, new, add], labels, scores)


def test_listed_only_hides_unlisted_and_unpairs_their_partners():
    _, _, result = _room()
    shown = result.listed_only()
    assert [(o.id, o.type, o.match) for o in shown.objects] == [(1, "removed", None), (3, "added", None)]
    assert shown.labels["rescan"].tolist() == [-1, -1, 3, 3]
    assert shown.scores["rescan"].tolist() == [0.0, 0.0, np.float32(0.7), np.float32(0.7)]
    assert [o.type for o in result.objects] == ["moved", "moved", "added"]  # a copy


def test_outputs_keep_every_object_in_changes_json_and_show_the_listed(tmp_path):
    ref, res, result = _room()
    write_outputs(tmp_path / "out", ref, res, result)
    data = json.loads((tmp_path / "out" / "changes.json").read_text())
    assert [(o["id"], o["listed"]) for o in data["objects"]] == [(1, True), (2, False), (3, True)]
    assert sorted(p.name for p in (tmp_path / "out" / "objects").iterdir()) == ["1_removed.glb", "3_added.glb"]
    from addon.core.io_mesh import read_ply_properties

    assert read_ply_properties(tmp_path / "out" / "rescan_labels.ply")["change_id"].tolist() == [-1, -1, 3, 3]
