"""The evaluator on hand-made cases: every number below is computed by hand."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from addon.core.detection_result import ChangeObject, DetectionResult
from addon.core.errors import InputError
from addon.core.io_mesh import write_ply
from headless.benchmark.evaluate import (
    PairTruth,
    Prediction,
    average_precision,
    evaluate,
    evaluate_root,
    format_report,
    greedy_match,
    ground_truth,
    voxel_keys,
)

REPO = Path(__file__).resolve().parents[2]


def grid_points(nx, ny, origin=(0.0, 0.0, 0.0)):
    """One point at the centre of each 10 cm voxel of an nx x ny patch (z fixed)."""
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    p = np.stack([i.ravel() * 0.1 + 0.05, j.ravel() * 0.1 + 0.05, np.full(i.size, 0.05)], 1)
    return p + np.asarray(origin)


def make_pair():
    """A reference of 400 points and a rescan of 400 points (both on 10 cm voxel centres).

    Reference ids: 0 background, 5 = removed (vertices 0..99), 7 = moved (100..199),
    9 = static (200..399). Rescan ids: 7 = moved (0..99), 11 = added (100..199),
    12 = nonrigid door (200..249), 0 background.
    """
    ref = grid_points(20, 20)
    resc = grid_points(20, 20, origin=(1.0, 0.0, 0.0))
    ref_ids = np.zeros(400, int)
    ref_ids[:100], ref_ids[100:200], ref_ids[200:] = 5, 7, 9
    resc_ids = np.zeros(400, int)
    resc_ids[:100], resc_ids[100:200], resc_ids[200:250] = 7, 11, 12
    entry = {
        "reference": "R1",
        "rigid": [
            {"instance_reference": 7, "instance_rescan": 7, "symmetry": 0, "transform": np.eye(4).reshape(-1).tolist()}
        ],
        "removed": [5],
        "nonrigid": [12],
    }
    gt = ground_truth(entry, ref_ids, resc_ids, "R1")
    return PairTruth("R1", "REF", {"reference": ref, "rescan": resc}, gt), ref_ids, resc_ids


def perfect(pair, score=0.9):
    return [Prediction(pair.rescan, g.scan, k + 1, score, g.vertices) for k, g in enumerate(pair.gt)]


def test_ground_truth_types_and_exclusions():
    pair, _, _ = make_pair()
    got = {(g.scan, g.instance): g.type for g in pair.gt}
    # The door (nonrigid) and background (0) are not ground truth; the static 9 neither.
    assert got == {
        ("rescan", 11): "added",
        ("rescan", 7): "moved_new",
        ("reference", 5): "removed",
        ("reference", 7): "moved_old",
    }
    sizes = {(g.scan, g.instance): len(g.vertices) for g in pair.gt}
    assert sizes == {("rescan", 11): 100, ("rescan", 7): 100, ("reference", 5): 100, ("reference", 7): 100}
    # Records may also be dicts (removed / nonrigid) in real files.
    e2 = {
        "rigid": [],
        "removed": [{"instance_reference": 5}],
        "nonrigid": [{"instance_reference": 12, "instance_rescan": 12}],
    }
    _, ref_ids, resc_ids = make_pair()
    got2 = {(g.scan, g.instance): g.type for g in ground_truth(e2, ref_ids, resc_ids, "R1")}
    # Without its rigid record, 7 is in both scans: unchanged, not added.
    assert got2 == {("rescan", 11): "added", ("reference", 5): "removed"}


def test_perfect_prediction_scores_100_everywhere():
    pair, _, _ = make_pair()
    m = evaluate([pair], {"R1": perfect(pair)})
    for mode in ("vertex", "voxel"):
        for k in ("0.20", "0.25", "0.50"):
            assert m[f"recall_{mode}@{k}"] == 100.0
            assert m[f"scanmean_recall_{mode}@{k}"] == 100.0
            for t in ("added", "removed", "moved_old", "moved_new"):
                assert m[f"recall_{mode}@{k}/{t}"] == 100.0
        assert m[f"ap_{mode}@0.25"] == 100.0
        assert m[f"ap_{mode}@0.25/reference"] == 100.0 and m[f"ap_{mode}@0.25/rescan"] == 100.0
    assert m["n_gt"] == 4 and m["n_pred"] == 4
    assert all(o["iou_vertex"] == 1.0 and o["iou_voxel"] == 1.0 for o in m["objects"])


def test_no_prediction_scores_0():
    pair, _, _ = make_pair()
    m = evaluate([pair], {})
    for key in (
        "recall_vertex@0.20",
        "recall_vertex@0.50",
        "recall_voxel@0.25",
        "ap_vertex@0.25",
        "ap_voxel@0.25",
        "recall_vertex@0.25/added",
    ):
        assert m[key] == 0.0, key
    # The predecessor's per-scan mean says 100 here: the GT objects have only 100
    # points, so they are dropped and this scan "has no GT", scoring 1.0.
    assert m["scanmean_recall_voxel@0.25"] == 100.0 and m["scanmean_empty_rescans"] == 1


def test_half_an_object_gives_iou_one_half():
    pair, _, _ = make_pair()
    g = next(g for g in pair.gt if g.type == "added")
    # Half the vertices of a patch with one vertex per voxel: half the voxels too.
    pred = Prediction("R1", "rescan", 1, 0.5, g.vertices[:50])
    m = evaluate([pair], {"R1": [pred]})
    obj = next(o for o in m["objects"] if o["type"] == "added")
    assert obj["iou_vertex"] == 0.5 and obj["iou_voxel"] == 0.5
    # Recall counts IoU strictly above k: 0.5 passes 0.25 but not 0.50.
    assert m["recall_vertex@0.25/added"] == 100.0 and m["recall_vertex@0.50/added"] == 0.0
    assert m["recall_vertex@0.25"] == 25.0  # one of four GT objects


def test_voxel_iou_differs_from_vertex_iou_on_dense_sets():
    # Four points per voxel: a prediction holding one point of each voxel has vertex IoU
    # 0.25 and voxel IoU 1.
    base = grid_points(5, 5)
    pts = np.concatenate([base + d for d in ([0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0.01, 0.01, 0])])
    ids = np.full(100, 3)
    gt = ground_truth({"rigid": [], "removed": [], "nonrigid": []}, np.zeros(100, int), ids, "R1")
    pair = PairTruth("R1", "REF", {"reference": pts, "rescan": pts}, gt)
    m = evaluate([pair], {"R1": [Prediction("R1", "rescan", 1, 1.0, np.arange(25))]})
    assert m["objects"][0]["iou_vertex"] == 0.25 and m["objects"][0]["iou_voxel"] == 1.0
    assert len(voxel_keys(pts)) == 25


def test_average_precision_on_a_hand_computed_ranking():
    # 3 GT; ranked TP, FP, TP, FP -> precision 1, 1/2, 2/3, 1/2 at recall 1/3, 1/3, 2/3, 2/3.
    # All-point interpolation: 1/3 * 1 + 1/3 * 2/3 = 5/9.
    assert average_precision(np.array([1, 0, 1, 0], bool), 3) == pytest.approx(5 / 9)
    assert average_precision(np.array([0, 1], bool), 1) == pytest.approx(0.5)
    assert average_precision(np.zeros(0, bool), 2) == 0.0
    assert np.isnan(average_precision(np.array([1], bool), 0))


def test_ap_ranking_with_duplicates_and_misses():
    pair, _, _ = make_pair()
    by = {g.type: g for g in pair.gt}
    preds = [
        Prediction("R1", "rescan", 1, 0.9, by["added"].vertices),  # TP
        Prediction("R1", "rescan", 2, 0.8, np.arange(300, 400)),  # FP: background
        Prediction("R1", "reference", 3, 0.7, by["removed"].vertices),  # TP
        Prediction("R1", "rescan", 4, 0.6, by["added"].vertices[:60]),
    ]  # FP: duplicate
    m = evaluate([pair], {"R1": preds})
    # 4 GT; ranked TP FP TP FP: 1/4 * 1 + 1/4 * 2/3 = 5/12.
    assert m["ap_vertex@0.25"] == pytest.approx(100 * 5 / 12, abs=1e-3)
    assert m["recall_vertex@0.25"] == 50.0
    # The duplicate ranked above the original takes the match instead (greedy by score).
    flags = greedy_match([np.array([[1.0, 0.6]])], [np.array([0.1, 0.9])])
    assert flags.tolist() == [True, False]


def test_a_prediction_in_the_wrong_scan_does_not_count():
    pair, _, _ = make_pair()
    # The same positions in both scans, so only the scan name tells them apart.
    pair.points["rescan"] = pair.points["reference"].copy()
    g = next(g for g in pair.gt if g.type == "added")
    wrong = Prediction("R1", "reference", 1, 1.0, g.vertices)
    m = evaluate([pair], {"R1": [wrong]})
    obj = next(o for o in m["objects"] if o["type"] == "added")
    assert obj["iou_vertex"] == 0.0 and obj["iou_voxel"] == 0.0
    assert m["recall_voxel@0.25/added"] == 0.0
    # It does match the reference's moved_old object (same vertex ids 100..199).
    assert m["recall_vertex@0.25/moved_old"] == 100.0


def test_per_scan_mean_drops_small_objects_and_scores_empty_scans_one():
    # Rescan A: one big added object (1200 points) found. Rescan B: one small added
    # object (50 points) missed. Pooled recall 50 %; the predecessor's mean says
    # (1 + 1.0) / 2 = 100 % because B has no GT left after the 1000-point cut.
    pairs, preds = [], {}
    for name, n, found in (("A", 1200, True), ("B", 50, False)):
        pts = grid_points(40, 40)[: n + 100]
        ids = np.zeros(n + 100, int)
        ids[:n] = 4
        gt = ground_truth({"rigid": [], "removed": [], "nonrigid": []}, np.zeros(10, int), ids, name)
        pairs.append(PairTruth(name, "REF", {"reference": pts[:10], "rescan": pts}, gt))
        preds[name] = [Prediction(name, "rescan", 1, 1.0, np.arange(n))] if found else []
    m = evaluate(pairs, preds)
    assert m["recall_vertex@0.25"] == 50.0
    assert m["scanmean_recall_voxel@0.25"] == 100.0 and m["scanmean_empty_rescans"] == 1
    assert "1000 points dropped" in format_report(m) and "1 of 2 rescans" in format_report(m)


# --------------------------------------------------------------------------- files


def _write_root(tmp_path: Path, rescan_translation=(0.5, 0.2, 0.0)):
    """A two-scan 3RScan root; the rescan stored in its own frame (a yaw and a shift)."""
    root = tmp_path / "root"
    pair, ref_ids, resc_ids = make_pair()
    yaw = 0.3
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:3, 3] = rescan_translation
    stored = (pair.points["rescan"] - T[:3, 3]) @ T[:3, :3]  # = T^-1 p
    for sid, pts, ids in (("REF", pair.points["reference"], ref_ids), ("R1", stored, resc_ids)):
        (root / sid).mkdir(parents=True)
        write_ply(
            root / sid / "labels.instances.annotated.v2.ply", pts, None, None, {"objectId": ids.astype(np.uint16)}
        )
    index = [
        {
            "reference": "REF",
            "type": "validation",
            "scans": [
                {
                    "reference": "R1",
                    "transform": T.T.reshape(-1).tolist(),
                    "rigid": [
                        {
                            "instance_reference": 7,
                            "instance_rescan": 7,
                            "symmetry": 0,
                            "transform": np.eye(4).reshape(-1).tolist(),
                        }
                    ],
                    "removed": [5],
                    "nonrigid": [12],
                }
            ],
        },
        {
            "reference": "TEST",
            "type": "test",
            "scans": [{"reference": "T1", "transform": np.eye(4).reshape(-1).tolist()}],
        },
    ]
    (root / "3RScan.json").write_text(json.dumps(index))
    return root, pair


def _write_changes(pred: Path, pair, objects):
    res = DetectionResult("REF", "R1", objects, {}, {})
    (pred / "R1").mkdir(parents=True, exist_ok=True)
    with open(pred / "R1" / "changes.json", "w") as fh:
        json.dump(res.to_json(), fh)


def _objects(pair):
    out = []
    for k, g in enumerate(pair.gt):
        p = pair.points[g.scan][g.vertices]
        out.append(ChangeObject(k + 1, g.scan, g.type.split("_")[0], g.vertices, 0.8, p.min(0), p.max(0), p.mean(0)))
    return out


def test_evaluate_root_reads_files_and_maps_the_rescan(tmp_path):
    root, pair = _write_root(tmp_path)
    pred = tmp_path / "pred"
    _write_changes(pred, pair, _objects(pair))
    m = evaluate_root(root, pred)
    assert m["n_rescans"] == 1 and m["n_gt"] == 4  # the test split is left out
    assert m["recall_vertex@0.50"] == 100.0 and m["recall_voxel@0.50"] == 100.0 and m["ap_voxel@0.25"] == 100.0
    assert m["missing_predictions"] == [] and m["skipped"] == []
    # A half prediction of the added object: voxel IoU 0.5 only if the rescan points were
    # mapped back onto the 10 cm voxel centres by the transform (stored, they are not).
    g = next(g for g in pair.gt if g.type == "added")
    half = ChangeObject(1, "rescan", "added", g.vertices[:50], 0.5, np.zeros(3), np.zeros(3), np.zeros(3))
    _write_changes(pred, pair, [half])
    m = evaluate_root(root, pred)
    obj = next(o for o in m["objects"] if o["type"] == "added")
    assert obj["iou_vertex"] == 0.5 and obj["iou_voxel"] == pytest.approx(0.5)


def test_translation_in_millimetres_is_detected(tmp_path):
    root, pair = _write_root(tmp_path, rescan_translation=(30.0, 0.0, 0.0))
    # Rewrite the index with the translation in mm: the stored points fit only so.
    index = json.loads((root / "3RScan.json").read_text())
    T = np.asarray(index[0]["scans"][0]["transform"]).reshape(4, 4).T
    T[:3, 3] *= 1000.0
    index[0]["scans"][0]["transform"] = T.T.reshape(-1).tolist()
    (root / "3RScan.json").write_text(json.dumps(index))
    g = next(g for g in pair.gt if g.type == "added")
    half = ChangeObject(1, "rescan", "added", g.vertices[:50], 0.5, np.zeros(3), np.zeros(3), np.zeros(3))
    pred = tmp_path / "pred"
    _write_changes(pred, pair, [half])
    obj = next(o for o in evaluate_root(root, pred)["objects"] if o["type"] == "added")
    assert obj["iou_voxel"] == pytest.approx(0.5)


def test_missing_and_bad_predictions(tmp_path):
    root, pair = _write_root(tmp_path)
    pred = tmp_path / "pred"
    pred.mkdir()
    m = evaluate_root(root, pred)
    assert m["missing_predictions"] == ["R1"] and m["recall_vertex@0.20"] == 0.0
    bad = ChangeObject(1, "rescan", "added", np.array([0, 400]), 0.5, np.zeros(3), np.zeros(3), np.zeros(3))
    _write_changes(pred, pair, [bad])
    with pytest.raises(InputError, match=r"changes\.json: object 1: vertex index 400 outside the rescan's 400"):
        evaluate_root(root, pred)
    (pred / "R1" / "changes.json").write_text('{"objects": [{"scan": "rescan", "vertex_indices": [1]}]}')
    with pytest.raises(InputError, match="'score' must be a number"):
        evaluate_root(root, pred)
    with pytest.raises(InputError, match="prediction folder not found"):
        evaluate_root(root, tmp_path / "nowhere")
    with pytest.raises(InputError, match="3RScan.json"):
        evaluate_root(tmp_path, pred)


def test_cli_prints_the_report_and_json(tmp_path):
    root, pair = _write_root(tmp_path)
    pred = tmp_path / "pred"
    _write_changes(pred, pair, _objects(pair)[:2])  # the two rescan-side objects
    cli = [sys.executable, str(REPO / "headless" / "score.py"), "--root", str(root), "--pred", str(pred)]
    out = subprocess.run(cli, capture_output=True, text=True, check=True).stdout
    assert "R@0.25  50.00" in out and "pooled over objects" in out and "per-scan mean" in out
    m = json.loads(subprocess.run(cli + ["--json"], capture_output=True, text=True, check=True).stdout)
    assert m["recall_vertex@0.25"] == 50.0 and m["recall_vertex@0.25/added"] == 100.0
    assert m["recall_vertex@0.25/removed"] == 0.0 and m["ap_vertex@0.25/rescan"] == 100.0
    bad = subprocess.run(cli[:2] + ["--root", str(tmp_path / "x"), "--pred", str(pred)], capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "score.py:" in bad.stderr


def test_list_metrics_by_hand():
    """The listed predictions alone: precision, recall, and false changes on a no-change pair."""
    pair, _, _ = make_pair()
    good = perfect(pair)[:2]  # 2 real changes listed
    noise = Prediction("R1", "rescan", 9, 0.8, np.arange(300, 330))  # a false one, listed
    hidden = Prediction("R1", "reference", 10, 0.05, pair.gt[2].vertices, listed=False)
    quiet = PairTruth("Q", "REF", {"reference": grid_points(10, 10), "rescan": grid_points(10, 10)}, [])
    false_q = [
        Prediction("Q", "rescan", 1, 0.3, np.arange(0, 20)),  # 20 of 100
        Prediction("Q", "reference", 2, 0.2, np.arange(0, 5), listed=False),
    ]
    m = evaluate([pair, quiet], {"R1": good + [noise, hidden], "Q": false_q})
    assert m["listed_per_pair"] == 2.0  # (3 + 1) listed over 2 pairs
    assert m["list_precision@0.25"] == 50.0  # 2 of the 4 listed are real
    assert m["list_recall_vertex@0.25"] == 50.0  # the hidden one does not count
    assert m["recall_vertex@0.25"] == 75.0  # ... but does unthresholded
    assert m["nochange_pairs"] == 1 and m["nochange_false_per_pair"] == 1.0
    assert m["nochange_false_per_pair_all"] == 2.0 and m["nochange_vertex_share"] == 20.0
