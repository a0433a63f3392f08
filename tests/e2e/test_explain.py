"""Explanations of a run (run.py detect --debug): why an object was flagged, why seeds were lost."""

import json

import pytest

from addon.core.explain import explain_region, explain_run
from addon.core.pipeline import Detection, DetectParams
from scenes import changing_room


@pytest.fixture(scope="module")
def room():
    return changing_room()


def _run(room, **kw):
    params = DetectParams(renderer="embree", refine_alignment=False, **kw)
    det = Detection(room["reference"], room["rescan"], params, methods=["sam-depth", "seeds"])
    det.run()
    return det


def test_changed_objects_are_explained(room):
    det = _run(room)
    report = explain_run(det, "sam-depth")
    json.dumps(report)  # JSON-ready
    changed = [r for r in report["regions"] if r["kind"] == "changed"]
    assert len(changed) == len(det.results["sam-depth"].objects) >= 2
    for r in changed:
        assert r["seeded_vertices"] > 0
        assert sum(v["seed_pixels"] for v in r["seed_pixels_per_view"]) > 0
        # Flagged because a component's seed share reached the threshold, or because its
        # seeds are kept (keep_seeds) although their component's share did not.
        assert r["changed_supervoxels_by_share"] + r["changed_supervoxels_kept_seeds"] > 0
        for c in r["components"]:
            assert c["changed"] == (c["seed_share"] >= r["min_seed_share"])
    # Some flagged object was completed through its component's share.
    assert any(r["changed_supervoxels_by_share"] > 0 for r in changed)
    # Supervoxels filled because changed ones enclose them are counted apart, never more
    # than the run filled; with the fill off there are none.
    enclosed = sum(det.optimisations["sam-depth"][s].enclosed.sum() for s in ("reference", "rescan"))
    assert 0 <= sum(r["changed_supervoxels_enclosed"] for r in changed) <= enclosed
    off = explain_run(_run(room, enclave_max_supervoxels=0), "sam-depth")
    assert all(r.get("changed_supervoxels_enclosed", 0) == 0 for r in off["regions"])


def test_lost_seeds_name_the_component_and_the_joining_masks(room):
    # A decision threshold no component reaches: every seed cluster is "lost", and the
    # explanation must say so with the component's share under the threshold.
    det = _run(room, min_seed_share=0.99, keep_seeds=False)
    report = explain_run(det, "sam-depth")
    lost = [r for r in report["regions"] if r["kind"] == "lost"]
    assert lost and not [r for r in report["regions"] if r["kind"] == "changed"]
    for r in lost:
        main = r["components"][0]
        assert not main["changed"] and main["seed_share"] < 0.99
    # The cabinet's new place, as a ground-truth region: its seeds and its component.
    gt = explain_region(det, "sam-depth", "rescan", room["gt"]["rescan"])
    assert gt["vertices"] == len(room["gt"]["rescan"]) and gt["seeded_vertices"] > 0
    assert gt["components"] and "joining_masks" in gt
    for j in gt["joining_masks"]:
        assert j["boundary_edges"] > 0 and j["mask_supervoxels"] >= j["mask_supervoxels_in_region"]
    # Seeds only: no optimiser, so no components.
    assert "components" not in explain_region(det, "seeds", "rescan", room["gt"]["rescan"])
