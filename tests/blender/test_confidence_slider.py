"""The confidence slider (issue 24): after a run the scene holds every detection, and the
"Changed objects" panel's slider filters the list, the scans' colours and labels and the
change objects live, without running again.

A hand-made result on two small synthetic scans, scores 0.9 (removed box), 0.9 / 0.3 (a
moved box: old place / new place) and 0.6 (added box). At 0.5 the new place of the move
goes, so its old place shows as removed, unpaired: exactly ``listed_at(0.5)``.
"""

import dataclasses

import bpy
import numpy as np
import pytest

from tests.blender.test_addon import PKG, registered  # noqa: F401  (fixture)
from tests.scenes import two_box_room

# isort: split
# After test_addon: it loads the package as scan_changes.
from scan_changes.addon.blender import scene_results as R
from scan_changes.addon.blender.mesh import object_from_scan
from scan_changes.addon.core.colors import srgb_to_linear
from scan_changes.addon.core.detection_result import ChangeObject, DetectionResult
from scan_changes.addon.core.gltf import read_glb
from scan_changes.addon.core.output_folder import TYPE_COLORS, change_colors
from scan_changes.addon.core.pipeline import DetectParams
from scan_changes.addon.core.scan import Scan
from scan_changes.addon.ui import panels
from scan_changes.addon.ui.detection_run import fill_results_list, params_from_settings

SCORES = {1: 0.9, 2: 0.9, 3: 0.3, 4: 0.6}
BITFLAG = 1 << 30  # UIList.bitflag_filter_item


def _scans(seed):
    """The two-box room's scans and part labels (``tests/scenes.two_box_room``)."""
    room = two_box_room(np.random.default_rng(seed))
    (rv, rf, rc, ref_part), (sv, sf, sc, res_part) = room["reference"], room["rescan"]
    return Scan("ref", rv, rf, rc), ref_part, Scan("res", sv, sf, sc), res_part


def _result(ref, ref_part, res, res_part):
    def change(cid, scan, typ, idx, verts, **kw):
        pts = verts[idx]
        return ChangeObject(cid, scan, typ, idx, SCORES[cid], pts.min(0), pts.max(0), pts.mean(0), **kw)

    T = np.eye(4)
    T[1, 3] = 1.5
    objs = [
        change(1, "reference", "removed", np.flatnonzero(ref_part == 1), ref.vertices),
        change(2, "reference", "moved", np.flatnonzero(ref_part == 2), ref.vertices, match=3, transform=T),
        change(3, "rescan", "moved", np.flatnonzero(res_part == 1), res.vertices, match=2, transform=T),
        change(4, "rescan", "added", np.flatnonzero(res_part == 2), res.vertices),
    ]
    labels = {"reference": np.full(ref.n_vertices, -1, np.int32), "rescan": np.full(res.n_vertices, -1, np.int32)}
    scores = {k: np.zeros(len(v), np.float32) for k, v in labels.items()}
    for o in objs:
        labels[o.scan][o.vertex_indices] = o.id
        scores[o.scan][o.vertex_indices] = o.score
    return DetectionResult("ref", "res", objs, labels, scores, params={"min_confidence": 0.0})


@pytest.fixture()
def scene():
    """Both scans in an empty scene with the add-on's settings pointing at them, and the
    full result (every object listed, as a run at min_confidence 0 gives it)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    ref, ref_part, res, res_part = _scans(3)
    ref_obj, res_obj = object_from_scan(ref, "reference"), object_from_scan(res, "rescan")
    s = bpy.context.scene.scan_changes
    s.reference, s.rescan = ref_obj, res_obj
    return {
        "ref": ref_obj,
        "res": res_obj,
        "scans": {"reference": ref, "rescan": res},
        "result": _result(ref, ref_part, res, res_part),
        "s": s,
    }


def _apply(sc, result=None, threshold=0.0):
    R.apply_result(result or sc["result"], sc["ref"], sc["res"], threshold=threshold)
    fill_results_list(bpy.context.scene)


def _point(mesh, name, dtype):
    out = np.empty(len(mesh.vertices), dtype)
    mesh.attributes[name].data.foreach_get("value", out)
    return out


def _colors(mesh):
    c = np.empty(4 * len(mesh.vertices), np.float32)
    mesh.color_attributes[R.COLOR_ATTRIBUTE].data.foreach_get("color", c)
    return c.reshape(-1, 4)


def _scan_state(sc):
    return {
        scan: (
            _point(sc[scan[:3]].data, R.CHANGE_ID, np.int32),
            _point(sc[scan[:3]].data, R.CHANGE_SCORE, np.float32),
            _colors(sc[scan[:3]].data),
        )
        for scan in ("reference", "rescan")
    }


def _object_state():
    """Per change object: name, shown props, visibility, type collection, colour."""
    out = {}
    for o in R.change_objects():
        colls = sorted(c.name for c in o.users_collection)
        props = {
            k: (v.to_list() if hasattr(v, "to_list") else v.to_dict() if hasattr(v, "to_dict") else v)
            for k, v in o.items()
        }
        out[int(o["change_id"])] = (
            o.name,
            props,
            o.hide_viewport,
            o.hide_render,
            colls,
            tuple(round(x, 6) for x in o.color),
        )
    return out


def _visible_rows(s):
    flags, order = panels.SCANCHANGES_UL_results.filter_items(
        type("L", (), {"bitflag_filter_item": BITFLAG, "filter_name": ""})(), bpy.context, s, "results"
    )
    assert order == [] and len(flags) == len(s.results)
    return [(item.change_id, item.change_type) for item, f in zip(s.results, flags) if f & BITFLAG]


def test_slider_default_is_the_runs_and_the_run_uses_it(scene):
    s = scene["s"]
    assert s.min_confidence == pytest.approx(DetectParams().min_confidence)
    prop = s.bl_rna.properties["min_confidence"]
    assert (prop.subtype, prop.hard_min, prop.hard_max) == ("FACTOR", 0.0, 1.0)
    s.min_confidence = 0.42  # no result yet: only remembered
    assert s.min_confidence == pytest.approx(0.42) and R.results_collection() is None
    assert params_from_settings(s).min_confidence == pytest.approx(0.42)
    res = [n for k, n in _draw_results_panel() if k == "prop"]
    assert res.index("min_confidence") == 0  # above the list


def _draw_results_panel():
    from tests.blender.test_addon import _draw

    shown = _draw(panels.SCANCHANGES_PT_results, bpy.context)
    assert shown.index(("prop", "min_confidence")) < shown.index(("list", "results"))
    return shown


def test_slider_filters_attributes_objects_and_list_live(scene):
    s, full = scene["s"], scene["result"]
    _apply(scene)
    n_objects, n_meshes = len(bpy.data.objects), len(bpy.data.meshes)
    all_scan, all_objects = _scan_state(scene), _object_state()
    assert s.min_confidence == 0.0 and len(all_objects) == 4
    assert _visible_rows(s) == [(1, "removed"), (2, "moved"), (3, "moved"), (4, "added")]
    assert s.summary == "4 of 4 changes shown (1 added, 1 removed, 2 moved)"

    s.min_confidence = 0.5
    want = full.listed_at(0.5)
    # The change objects: 3 (score 0.3) hidden in viewport and render, still in the file.
    assert (len(bpy.data.objects), len(bpy.data.meshes)) == (n_objects, n_meshes)
    objs = {int(o["change_id"]): o for o in R.change_objects()}
    assert [(cid, o.hide_viewport, o.hide_render, o["listed"]) for cid, o in objs.items()] == [
        (1, False, False, True),
        (2, False, False, True),
        (3, True, True, False),
        (4, False, False, True),
    ]
    # The move's old place (0.9) shows unpaired: a removal, in Removed, no match.
    two = objs[2]
    assert (two.name, two["type"], two[R.DETECTED_TYPE], two[R.DETECTED_MATCH]) == (
        "002_removed",
        "removed",
        "moved",
        3,
    )
    assert "match" not in two.keys() and "transform" not in two.keys()
    assert [c.name for c in two.users_collection] == ["Removed"]
    assert tuple(two.color)[:3] == pytest.approx(TYPE_COLORS["removed"])
    assert [c.name for c in objs[3].users_collection] == ["Moved"]  # hidden where it was
    # The scans' attributes: exactly listed_at(0.5).
    got = _scan_state(scene)
    for scan, obj in (("reference", scene["ref"]), ("rescan", scene["res"])):
        ids, scores, rgba = got[scan]
        np.testing.assert_array_equal(ids, want.labels[scan])
        np.testing.assert_array_equal(scores, want.scores[scan])
        base = scene["scans"][scan].colors
        expect = srgb_to_linear(change_colors(base, want.labels[scan], {o.id: o.type for o in want.objects}))
        np.testing.assert_allclose(rgba[:, :3], expect, atol=1e-5)
    hidden = full.objects[2].vertex_indices  # object 3, on the rescan
    ids, scores, rgba = got["rescan"]
    assert (ids[hidden] == -1).all() and (scores[hidden] == 0).all()
    grey = base[hidden].mean(1, keepdims=True) * 0.6 + 0.2  # the base colour, dimmed
    np.testing.assert_allclose(rgba[hidden, :3], srgb_to_linear(np.repeat(grey, 3, 1)), atol=1e-5)
    assert (ids[full.objects[3].vertex_indices] == 4).all()
    old_place = full.objects[1].vertex_indices  # object 2: now coloured as removed
    np.testing.assert_allclose(
        got["reference"][2][old_place, :3],
        np.broadcast_to(srgb_to_linear(np.array([TYPE_COLORS["removed"]])), (len(old_place), 3)),
        atol=1e-5,
    )
    # The list: rows below the threshold not shown; the summary counts shown of all.
    assert _visible_rows(s) == [(1, "removed"), (2, "removed"), (4, "added")]
    assert s.summary == "3 of 4 changes shown (1 added, 2 removed, 0 moved)"
    # Read back: every detection, as detected, listed per the slider.
    back = R.result_from_scene(scene["ref"], scene["res"])
    assert [(o.id, o.type, o.match, o.listed) for o in back.objects] == [
        (1, "removed", None, True),
        (2, "moved", 3, True),
        (3, "moved", 2, False),
        (4, "added", None, True),
    ]
    for scan in ("reference", "rescan"):
        np.testing.assert_array_equal(back.labels[scan], full.labels[scan])
        np.testing.assert_array_equal(back.listed_only().labels[scan], want.labels[scan])
    assert params_from_settings(s).min_confidence == pytest.approx(0.5)

    s.min_confidence = 0.95  # above every score: nothing shows
    assert _visible_rows(s) == [] and all(o.hide_viewport for o in R.change_objects())
    assert (_scan_state(scene)["reference"][0] == -1).all()
    assert s.summary == "0 of 4 changes shown (0 added, 0 removed, 0 moved)"

    s.min_confidence = 0.0  # all back, exactly as applied
    after = _scan_state(scene)
    for scan in ("reference", "rescan"):
        for a, b in zip(after[scan], all_scan[scan]):
            np.testing.assert_array_equal(a, b)
    assert _object_state() == all_objects
    assert _visible_rows(s) == [(1, "removed"), (2, "moved"), (3, "moved"), (4, "added")]


def test_applying_at_a_threshold_equals_filtering_to_it(scene):
    """A run at min_confidence 0.5 (its unlisted objects flagged) shows what the slider
    moved to 0.5 after a run at 0 shows: the same attributes, objects and list."""
    s, full = scene["s"], scene["result"]
    _apply(scene)
    s.min_confidence = 0.5
    filtered = (_scan_state(scene), _object_state(), _visible_rows(s), s.summary)
    R.clear_results()
    run_at = dataclasses.replace(full.with_threshold(0.5), params={"min_confidence": 0.5})
    assert [o.listed for o in run_at.objects] == [True, True, False, True]
    R.apply_result(run_at, scene["ref"], scene["res"])  # threshold from its params
    fill_results_list(bpy.context.scene)
    assert s.min_confidence == pytest.approx(0.5)
    applied = (_scan_state(scene), _object_state(), _visible_rows(s), s.summary)
    for scan in ("reference", "rescan"):
        for a, b in zip(applied[0][scan], filtered[0][scan]):
            np.testing.assert_array_equal(a, b)
    assert applied[1:] == filtered[1:]


def test_export_and_report_take_what_the_slider_shows(scene, tmp_path, monkeypatch):
    s = scene["s"]
    _apply(scene)
    s.min_confidence = 0.5
    assert bpy.ops.scan_changes.export(directory=str(tmp_path / "per")) == {"FINISHED"}
    assert sorted(p.name for p in (tmp_path / "per").iterdir()) == ["1_removed.glb", "2_removed.glb", "4_added.glb"]
    (node,) = read_glb(tmp_path / "per" / "2_removed.glb")
    assert node["name"] == "002_removed" and node["extras"]["type"] == "removed"
    assert "match" not in node["extras"] and "transform" not in node["extras"]
    assert bpy.ops.scan_changes.export(directory=str(tmp_path / "one"), combined=True) == {"FINISHED"}
    assert [n["extras"]["change_id"] for n in read_glb(tmp_path / "one" / "changes.glb")] == [1, 2, 4]

    from scan_changes.addon.blender import report_cycles

    seen = []
    monkeypatch.setattr(report_cycles, "render_report", lambda path, ref, res, result, **kw: seen.append(result))
    assert bpy.ops.scan_changes.report(filepath=str(tmp_path / "r.png")) == {"FINISHED"}
    (result,) = seen
    assert [(o.id, o.type, o.match) for o in result.objects] == [
        (1, "removed", None),
        (2, "removed", None),
        (4, "added", None),
    ]

    s.min_confidence = 0.95
    with pytest.raises(RuntimeError, match="no change reaches the confidence 0.95"):
        bpy.ops.scan_changes.export(directory=str(tmp_path / "none"))
    assert not (tmp_path / "none").exists()


def test_clear_removes_hidden_objects_too_and_the_slider_stays(scene):
    s = scene["s"]
    _apply(scene)
    s.min_confidence = 0.5
    assert bpy.ops.scan_changes.clear() == {"FINISHED"}
    assert len(bpy.data.objects) == 2 and len(bpy.data.meshes) == 2
    assert len(bpy.data.collections) == 0 and len(s.results) == 0
    assert s.min_confidence == pytest.approx(0.5)
    for key in ("ref", "res"):
        mesh = scene[key].data
        assert R.CHANGE_ID not in mesh.attributes and R.PREVIOUS_COLOR not in mesh
        assert mesh.color_attributes.active_color_name == "Col"


def test_saved_blend_opens_at_the_runs_threshold_and_filters(scene, tmp_path):
    """headless --save-blend: every detection, the unlisted hidden, the slider at the
    run's min_confidence; moving it after opening shows the rest."""
    scans, full = scene["scans"], scene["result"]
    run_at = dataclasses.replace(full.with_threshold(0.5), params={"min_confidence": 0.5})
    bpy.ops.wm.read_homefile(use_empty=True)
    path = tmp_path / "saved.blend"
    R.save_results_blend(path, scans["reference"], scans["rescan"], run_at)
    assert len(bpy.data.objects) == 0
    bpy.ops.wm.open_mainfile(filepath=str(path))
    s = bpy.context.scene.scan_changes
    assert s.min_confidence == pytest.approx(0.5)
    objs = {int(o["change_id"]): o for o in R.change_objects()}
    assert sorted(objs) == [1, 2, 3, 4]
    assert [cid for cid, o in objs.items() if o.hide_viewport] == [3]
    assert objs[2].name == "002_removed"
    assert len(s.results) == 0 and ("operator", "scan_changes.list_results") in _draw_results_panel()
    assert bpy.ops.scan_changes.list_results() == {"FINISHED"}
    assert _visible_rows(s) == [(1, "removed"), (2, "removed"), (4, "added")]
    assert ("operator", "scan_changes.list_results") not in _draw_results_panel()
    s.min_confidence = 0.0
    assert not any(o.hide_viewport for o in R.change_objects())
    assert objs[2].name == "002_moved" and objs[2]["match"] == 3
    assert _visible_rows(s) == [(1, "removed"), (2, "moved"), (3, "moved"), (4, "added")]
    ref = bpy.data.objects["reference ref"]
    np.testing.assert_array_equal(_point(ref.data, R.CHANGE_ID, np.int32), full.labels["reference"])
    bpy.ops.wm.read_homefile(use_empty=True)


def test_slider_while_a_scan_is_in_edit_mode(scene):
    """Written in Object Mode and the user put back in Edit Mode (as a run's result is)."""
    s = scene["s"]
    _apply(scene)
    view_layer = bpy.context.view_layer
    for o in view_layer.objects:
        o.select_set(o == scene["res"])
    view_layer.objects.active = scene["res"]
    bpy.ops.object.mode_set(mode="EDIT")
    s.min_confidence = 0.5
    assert scene["res"].mode == "EDIT"
    bpy.ops.object.mode_set(mode="OBJECT")
    np.testing.assert_array_equal(
        _point(scene["res"].data, R.CHANGE_ID, np.int32), scene["result"].listed_at(0.5).labels["rescan"]
    )


def test_slider_on_an_edited_scan_changes_nothing(scene, capsys):
    """Vertices deleted after the run: the result no longer fits, the slider says so on
    the console and leaves the scene as it was."""
    import bmesh

    s = scene["s"]
    _apply(scene)
    before = _object_state()
    mesh = scene["res"].data
    bm = bmesh.new()
    bm.from_mesh(mesh)
    bm.verts.ensure_lookup_table()
    bm.verts.remove(bm.verts[len(bm.verts) - 1])
    bm.to_mesh(mesh)
    bm.free()
    s.min_confidence = 0.5
    assert "the results cannot be filtered" in capsys.readouterr().out
    assert _object_state() == before and _visible_rows(s) == [(1, "removed"), (2, "moved"), (3, "moved"), (4, "added")]


def test_in_place_rewrite_equals_the_full_one(scene, monkeypatch):
    """The slider rewrites only the vertices whose object changed (fast on big scans):
    the same attribute bytes as writing the scans' attributes anew."""
    s = scene["s"]
    taken = []
    fast = R._update_scan_attributes
    monkeypatch.setattr(R, "_update_scan_attributes", lambda *a: taken.append(fast(*a)) or taken[-1])
    _apply(scene)
    states = []
    for value in (0.5, 0.7, 0.95, 0.2, 0.0):
        s.min_confidence = value
        states.append(_scan_state(scene))
    assert taken and all(taken)  # every step took the in-place path
    monkeypatch.setattr(R, "_update_scan_attributes", lambda *a: False)
    R.clear_results()
    _apply(scene)
    for value, want in zip((0.5, 0.7, 0.95, 0.2, 0.0), states):
        s.min_confidence = value
        got = _scan_state(scene)
        for scan in ("reference", "rescan"):
            for a, b in zip(got[scan], want[scan]):
                assert a.tobytes() == b.tobytes(), (value, scan)
