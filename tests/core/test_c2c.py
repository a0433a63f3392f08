"""The cloud-to-cloud baseline on hand-built point sets."""

import json

import numpy as np
import pytest

from addon.core.c2c import TAU, detect_c2c, voxel_components
from addon.core.errors import InputError
from addon.core.scan import Scan
from headless.benchmark.evaluate import PairTruth, Prediction, evaluate, ground_truth


def floor(x0, x1, y0, y1, step=0.02):
    x, y = np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step), indexing="ij")
    return np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])


def box_surface(centre, size=0.4, step=0.02):
    """Points on the sides and top of a cube standing on z = 0."""
    s = np.arange(0, size + 1e-9, step) - size / 2
    a, b = np.meshgrid(s, s, indexing="ij")
    a, b = a.ravel(), b.ravel()
    h = b + size / 2
    faces = [
        np.column_stack([a, b, np.full_like(a, size)]),
        np.column_stack([a, np.full_like(a, -size / 2), h]),
        np.column_stack([a, np.full_like(a, size / 2), h]),
        np.column_stack([np.full_like(a, -size / 2), a, h]),
        np.column_stack([np.full_like(a, size / 2), a, h]),
    ]
    return np.unique(np.round(np.concatenate(faces), 6), axis=0) + [centre[0], centre[1], 0.0]


def scan(name, parts, rng=None, noise=0.0, shift=(0.0, 0.0, 0.0)):
    """A Scan of the concatenated point sets (with noise and a registration-like shift)
    and the (start, stop) vertex range of each part."""
    pts = np.concatenate(parts)
    if rng is not None:
        pts = pts + rng.normal(0, noise, pts.shape)
    ranges = np.cumsum([0] + [len(p) for p in parts])
    return (
        Scan(name, pts + shift, np.zeros((0, 3), int), np.full((len(pts), 3), 0.5)),
        [(int(a), int(b)) for a, b in zip(ranges[:-1], ranges[1:])],
    )


def iou(a, b):
    a, b = set(a.tolist()), set(b.tolist())
    return len(a & b) / len(a | b)


def test_removed_and_added_boxes_are_found_and_nothing_else():
    rng = np.random.default_rng(0)
    ref, r_rng = scan("ref", [floor(0, 3, 0, 3), box_surface((1.0, 1.0))], rng, 0.002)
    # The rescan: the first box is gone, a new one stands elsewhere; 1 cm misalignment.
    resc, s_rng = scan("resc", [floor(0, 3, 0, 3), box_surface((2.2, 2.0))], rng, 0.002, shift=(0.01, 0, 0))
    res = detect_c2c(ref, resc)
    assert TAU == 0.05 and res.params["tau"] == 0.05
    kinds = sorted((o.scan, o.type) for o in res.objects)
    assert kinds == [("reference", "removed"), ("rescan", "added")]
    removed = next(o for o in res.objects if o.type == "removed")
    added = next(o for o in res.objects if o.type == "added")
    # The box's bottom ring lies within tau of the floor: everything else is found.
    assert iou(removed.vertex_indices, np.arange(*r_rng[1])) > 0.85
    assert iou(added.vertex_indices, np.arange(*s_rng[1])) > 0.85
    assert np.allclose(added.centroid[:2], (2.21, 2.0), atol=0.02)
    # Labels and scores agree with the objects; the JSON contract holds.
    assert (np.flatnonzero(res.labels["rescan"] == added.id) == added.vertex_indices).all()
    assert (res.labels["reference"] >= 0).sum() == len(removed.vertex_indices)
    assert 0 < added.score < 1 and np.all(res.scores["rescan"][added.vertex_indices] == np.float32(added.score))
    doc = json.loads(json.dumps(res.to_json()))
    assert [o["type"] for o in doc["objects"]] == [o.type for o in res.objects]

    # Scored by the evaluator against the construction: both objects recalled at 0.50.
    ref_ids = np.zeros(ref.n_vertices, int)
    ref_ids[slice(*r_rng[1])] = 2
    resc_ids = np.zeros(resc.n_vertices, int)
    resc_ids[slice(*s_rng[1])] = 3
    gt = ground_truth({"rigid": [], "removed": [2], "nonrigid": []}, ref_ids, resc_ids, "R")
    pair = PairTruth("R", "ref", {"reference": ref.vertices, "rescan": resc.vertices}, gt)
    preds = [Prediction("R", o.scan, o.id, o.score, o.vertex_indices) for o in res.objects]
    m = evaluate([pair], {"R": preds})
    assert m["recall_vertex@0.50"] == 100.0 and m["ap_vertex@0.25"] == 100.0


def test_tau_decides_what_counts_as_changed():
    # A 3 cm high slab laid on the floor: unexplained at tau 2 cm, explained at 5 cm.
    slab = floor(1.0, 1.6, 1.0, 1.6) + [0, 0, 0.03]
    ref, _ = scan("ref", [floor(0, 3, 0, 3)])
    resc, rng_ = scan("resc", [floor(0, 3, 0, 3), slab])
    assert detect_c2c(ref, resc, tau=0.05).objects == []
    objs = detect_c2c(ref, resc, tau=0.02).objects
    assert len(objs) == 1 and iou(objs[0].vertex_indices, np.arange(*rng_[1])) == 1.0


def test_only_the_overlap_is_compared():
    # The reference also covers x in [3, 5], which the partial rescan never saw.
    ref, _ = scan("ref", [floor(0, 5, 0, 3)])
    resc, _ = scan("resc", [floor(0, 3, 0, 3)])
    assert detect_c2c(ref, resc).objects == []
    full = detect_c2c(ref, resc, crop=False).objects
    assert len(full) == 1 and full[0].type == "removed" and full[0].bbox_min[0] > 3.0


def test_grouping_on_the_grid_and_minimum_size():
    # Two boxes 30 cm apart stay two objects; 4 cm apart they merge (26-connectivity).
    ref, _ = scan("ref", [floor(0, 3, 0, 3)])
    for gap, n in ((0.30, 2), (0.04, 1)):
        resc, _ = scan(
            "resc", [floor(0, 3, 0, 3), box_surface((1.0, 1.0), 0.3), box_surface((1.0 + 0.3 + gap, 1.0), 0.3)]
        )
        assert len(detect_c2c(ref, resc).objects) == n, gap
    # A tiny cluster (a 4 cm cube at 1 cm spacing: 97 points) is dropped under min_vertices.
    resc, rng_ = scan("resc", [floor(0, 3, 0, 3), box_surface((1.0, 1.0), 0.04, 0.01) + [0, 0, 0.1]])
    n_small = rng_[1][1] - rng_[1][0]
    assert 50 < n_small < 100
    assert detect_c2c(ref, resc, min_vertices=100).objects == []
    assert len(detect_c2c(ref, resc, min_vertices=50).objects) == 1
    # Components: diagonal neighbours connect, a one-cell gap separates.
    lab = voxel_components(np.array([[0.05, 0.05, 0.05], [0.15, 0.15, 0.15], [0.45, 0.05, 0.05]]), 0.1)
    assert lab[0] == lab[1] != lab[2]


def test_bigger_objects_rank_higher():
    ref, _ = scan("ref", [floor(0, 4, 0, 3)])
    resc, _ = scan("resc", [floor(0, 4, 0, 3), box_surface((1.0, 1.0), 0.2), box_surface((3.0, 1.5), 0.6)])
    objs = detect_c2c(ref, resc).objects
    assert len(objs) == 2 and objs[0].score > objs[1].score
    assert len(objs[0].vertex_indices) > len(objs[1].vertex_indices) and objs[0].id == 1


def test_bad_input():
    ref, _ = scan("ref", [floor(0, 1, 0, 1)])
    with pytest.raises(InputError, match="tau > 0"):
        detect_c2c(ref, ref, tau=0)
    empty = Scan("e", np.zeros((0, 3)), np.zeros((0, 3), int), np.zeros((0, 3)), path="e.ply")
    with pytest.raises(InputError, match="e.ply: the rescan has no vertices"):
        detect_c2c(ref, empty)
    bad = Scan("b", np.array([[0.0, np.nan, 0.0]]), np.zeros((0, 3), int), np.zeros((1, 3)))
    with pytest.raises(InputError, match="non-finite"):
        detect_c2c(bad, ref)
