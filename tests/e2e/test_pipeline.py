"""End to end on a small synthetic room: the method finds a moved cabinet's both places."""

import numpy as np
import pytest

from addon.core.pipeline import Detection, DetectParams
from scenes import changing_room


def vertex_iou(a, b):
    a, b = set(map(int, a)), set(map(int, b))
    return len(a & b) / max(len(a | b), 1)


def best_iou(result, scan, gt):
    return max([vertex_iou(o.vertex_indices, gt) for o in result.objects if o.scan == scan] or [0.0])


@pytest.fixture(scope="module")
def room():
    return changing_room()


@pytest.fixture(scope="module")
def results(room):
    params = DetectParams(renderer="embree", refine_alignment=False)
    run = Detection(
        room["reference"], room["rescan"], params, methods=["sam-depth", "sam-color", "seeds", "photo", "c2c"]
    )
    stages = [s for s, _ in run.steps()]
    assert stages[-1] == "done"
    return run.results


@pytest.mark.parametrize("method", ["sam-depth", "sam-color"])
def test_moved_cabinet_both_places_found(room, results, method):
    res = results[method]
    iou_old = best_iou(res, "reference", room["gt"]["reference"])
    iou_new = best_iou(res, "rescan", room["gt"]["rescan"])
    print(method, "IoU old place", round(iou_old, 3), "new place", round(iou_new, 3))
    assert iou_old > 0.5 and iou_new > 0.5


def test_result_contract(room, results):
    res = results["sam-depth"]
    d = res.to_json()
    assert d["version"] == 1 and d["params"]["method"] == "sam-depth"
    for o in res.objects:
        scan = room[o.scan]
        assert np.all(np.diff(o.vertex_indices) > 0)  # sorted, unique
        assert 0 <= o.score <= 1
        assert np.all(res.labels[o.scan][o.vertex_indices] == o.id)
        pts = scan.vertices[o.vertex_indices]
        assert np.allclose(o.bbox_min, pts.min(0)) and np.allclose(o.bbox_max, pts.max(0))
    # Labels name only vertices of existing objects.
    ids = {o.id for o in res.objects}
    for scan in ("reference", "rescan"):
        assert set(np.unique(res.labels[scan])) <= ids | {-1}


def test_no_change_no_objects():
    room = changing_room(move=(0.0, 0.0, 0.0))
    run = Detection(room["reference"], room["rescan"], DetectParams(renderer="embree", refine_alignment=False))
    res = run.run()
    changed = sum(len(o.vertex_indices) for o in res.objects)
    print("changed vertices on an unchanged pair:", changed)
    assert changed < 0.01 * room["reference"].n_vertices
