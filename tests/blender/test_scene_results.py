"""The results bridge: attributes, collections, change objects and glTF export.

Hand-made DetectionResults on small synthetic meshes: this tests the bridge on its own,
independent of how well the pipeline detects (tests/blender/test_addon.py runs that).
"""

import dataclasses
import os
import tempfile

os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="scan_changes_bl_"))

import bpy
import numpy as np
import pytest

from addon.blender import export, scene_results
from addon.blender.mesh import object_from_scan
from addon.core.colors import srgb_to_linear
from addon.core.detection_result import ChangeObject, DetectionResult
from addon.core.errors import InputError
from addon.core.gltf import ATTRIBUTES, change_extras, read_glb
from addon.core.output_folder import TYPE_COLORS
from addon.core.scan import Scan
from tests.scenes import two_box_room


def _scans(seed):
    """The two-box room's scans and part labels (``tests/scenes.two_box_room``)."""
    room = two_box_room(np.random.default_rng(seed))
    (rv, rf, rc, ref_part), (sv, sf, sc, res_part) = room["reference"], room["rescan"]
    return Scan("ref", rv, rf, rc), ref_part, Scan("res", sv, sf, sc), res_part


@pytest.fixture()
def pair():
    """Reference: floor + box A (removed, part 1) + box M (moved away, part 2).
    Rescan: floor + box M at its new place (part 1) + box B (added, part 2)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    ref, ref_part, res, res_part = _scans(1)
    ref_obj = object_from_scan(ref, "reference")
    res_obj = object_from_scan(res, "rescan")
    res_obj.location = (0.0, 0.0, 0.01)  # a non-identity placement must carry over

    def change(cid, scan, typ, idx, score, verts, **kw):
        pts = verts[idx]
        return ChangeObject(cid, scan, typ, idx, score, pts.min(0), pts.max(0), pts.mean(0), **kw)

    T = np.eye(4)
    T[1, 3] = 1.5
    objs = [
        change(1, "reference", "removed", np.flatnonzero(ref_part == 1), 0.9, ref.vertices),
        change(2, "reference", "moved", np.flatnonzero(ref_part == 2), 0.8, ref.vertices, match=3, transform=T),
        change(3, "rescan", "moved", np.flatnonzero(res_part == 1), 0.7, res.vertices, match=2, transform=T),
        # With one floor vertex whose triangles all leave the object: a loose vertex.
        change(4, "rescan", "added", np.sort(np.append(np.flatnonzero(res_part == 2), 0)), 0.6, res.vertices),
    ]
    labels = {"reference": np.full(ref.n_vertices, -1, np.int32), "rescan": np.full(res.n_vertices, -1, np.int32)}
    scores = {k: np.zeros(len(v), np.float32) for k, v in labels.items()}
    for o in objs:
        labels[o.scan][o.vertex_indices] = o.id
        scores[o.scan][o.vertex_indices] = o.score
    result = DetectionResult("ref", "res", objs, labels, scores)
    return {"ref": ref_obj, "res": res_obj, "result": result, "scans": {"reference": ref, "rescan": res}}


def _raw(mesh):
    """Bytes of positions, corners and every colour attribute: the scan's own data."""
    co = np.empty(3 * len(mesh.vertices), np.float32)
    mesh.vertices.foreach_get("co", co)
    cv = np.empty(len(mesh.loops), np.int32)
    mesh.loops.foreach_get("vertex_index", cv)
    cols = {}
    for a in mesh.color_attributes:
        if a.name != scene_results.COLOR_ATTRIBUTE:
            c = np.empty(4 * len(a.data), np.float32)
            a.data.foreach_get("color", c)
            cols[a.name] = c.tobytes()
    return co.tobytes(), cv.tobytes(), cols


def _attr(mesh, name, field="value"):
    a = mesh.attributes[name]
    width = 4 if field == "color" else 1
    out = np.empty(width * len(a.data), np.float32 if a.data_type != "INT" else np.int32)
    a.data.foreach_get(field, out)
    return a, out.reshape(len(a.data), -1).squeeze()


def test_attributes_on_scans_and_originals_untouched(pair):
    before = {k: _raw(pair[k].data) for k in ("ref", "res")}
    scene_results.apply_result(pair["result"], pair["ref"], pair["res"])
    for key, scan in (("ref", "reference"), ("res", "rescan")):
        mesh = pair[key].data
        assert _raw(mesh) == before[key]  # positions, faces, colours bit-identical
        a, ids = _attr(mesh, scene_results.CHANGE_ID)
        assert (a.data_type, a.domain) == ("INT", "POINT")
        np.testing.assert_array_equal(ids, pair["result"].labels[scan])
        a, sc = _attr(mesh, scene_results.CHANGE_SCORE)
        assert (a.data_type, a.domain) == ("FLOAT", "POINT")
        np.testing.assert_allclose(sc, pair["result"].scores[scan])
        assert mesh.color_attributes.active_color_name == scene_results.COLOR_ATTRIBUTE
        assert mesh[scene_results.PREVIOUS_COLOR] == "Col"
        c = np.empty(4 * len(mesh.vertices), np.float32)
        mesh.color_attributes[scene_results.COLOR_ATTRIBUTE].data.foreach_get("color_srgb", c)
        c = c.reshape(-1, 4)[:, :3]
        for o in pair["result"].objects:
            if o.scan == scan:
                np.testing.assert_allclose(
                    c[o.vertex_indices], np.broadcast_to(TYPE_COLORS[o.type], (len(o.vertex_indices), 3)), atol=1e-4
                )
        unchanged = pair["result"].labels[scan] < 0
        assert np.ptp(c[unchanged], axis=1).max() < 1e-4  # grey where nothing changed


def test_one_object_per_change_in_its_type_collection(pair):
    made = scene_results.apply_result(pair["result"], pair["ref"], pair["res"])
    root = scene_results.results_collection()
    assert root is not None and root.name == "Changes"
    assert sorted(c.name for c in root.children) == ["Added", "Moved", "Removed"]
    by_type = {c.name: sorted(o.name for o in c.objects) for c in root.children}
    assert by_type == {"Removed": ["001_removed"], "Moved": ["002_moved", "003_moved"], "Added": ["004_added"]}
    for o in pair["result"].objects:
        obj = made[o.id]
        src = pair["ref"] if o.scan == "reference" else pair["res"]
        n = len(o.vertex_indices)
        assert len(obj.data.vertices) == n
        co = np.empty(3 * n, np.float32)
        obj.data.vertices.foreach_get("co", co)
        src_co = np.empty(3 * len(src.data.vertices), np.float32)
        src.data.vertices.foreach_get("co", src_co)
        assert co.tobytes() == src_co.reshape(-1, 3)[o.vertex_indices].tobytes()
        # Faces: exactly the scan's triangles whose three corners are in the object.
        faces = pair["scans"][o.scan].faces
        inside = np.isin(faces, o.vertex_indices).all(axis=1)
        assert len(obj.data.polygons) == inside.sum() > 0
        assert np.array_equal(np.array(obj.matrix_world), np.array(src.matrix_world))
        assert obj["change_id"] == o.id and obj["type"] == o.type and obj["scan"] == o.scan
        assert obj["n_vertices"] == n and abs(obj["score"] - o.score) < 1e-6
        np.testing.assert_allclose(list(obj["centroid"]), o.centroid)
        _, ids = _attr(obj.data, scene_results.CHANGE_ID)
        assert (ids == o.id).all()
        _, sidx = _attr(obj.data, scene_results.SCAN_INDEX)
        np.testing.assert_array_equal(sidx, o.vertex_indices)
        assert obj.data.color_attributes.active_color_name == "Col"
    assert made[2]["match"] == 3 and list(made[2]["transform"])[7] == 1.5


def test_second_run_replaces_and_clear_restores(pair):
    scene_results.apply_result(pair["result"], pair["ref"], pair["res"])
    n_objects, n_meshes = len(bpy.data.objects), len(bpy.data.meshes)
    scene_results.apply_result(pair["result"], pair["ref"], pair["res"])
    assert len(bpy.data.objects) == n_objects and len(bpy.data.meshes) == n_meshes
    assert sorted(c.name for c in bpy.data.collections) == ["Added", "Changes", "Moved", "Removed"]
    assert [o.name for o in scene_results.change_objects()] == ["001_removed", "002_moved", "003_moved", "004_added"]
    names = [a.name for a in pair["ref"].data.attributes]
    assert names.count(scene_results.CHANGE_ID) == 1 and names.count(scene_results.COLOR_ATTRIBUTE) == 1

    scene_results.clear_results()
    assert len(bpy.data.objects) == 2 and len(bpy.data.meshes) == 2
    assert len(bpy.data.collections) == 0
    for key in ("ref", "res"):
        mesh = pair[key].data
        assert mesh.color_attributes.active_color_name == "Col"
        assert scene_results.CHANGE_ID not in mesh.attributes and scene_results.PREVIOUS_COLOR not in mesh


def test_scan_colours_read_back_while_results_are_shown(pair):
    from addon.blender.mesh import scan_from_object

    scene_results.apply_result(pair["result"], pair["ref"], pair["res"])
    with scene_results.original_colors_active(pair["ref"]):
        colors = scan_from_object(pair["ref"], world=False).colors
    np.testing.assert_allclose(colors, pair["scans"]["reference"].colors, atol=5e-4)
    assert pair["ref"].data.color_attributes.active_color_name == scene_results.COLOR_ATTRIBUTE


def test_bad_results_raise_input_error(pair):
    r = pair["result"]
    r.labels["rescan"] = r.labels["rescan"][:-1]
    with pytest.raises(InputError, match="vertices but the rescan result labels"):
        scene_results.apply_result(r, pair["ref"], pair["res"])
    assert scene_results.results_collection() is None  # nothing was written


def test_cut_mesh_keeps_quads_and_corner_colours():
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=4, y_subdivisions=4, size=2.0)
    mesh = bpy.context.object.data  # 5 x 5 vertices, 4 x 4 quads, x in {-1, -0.5, 0, 0.5, 1}
    col = mesh.color_attributes.new("C", "BYTE_COLOR", "CORNER")
    vals = np.random.default_rng(0).uniform(0, 1, (len(mesh.loops), 4)).astype(np.float32)
    col.data.foreach_set("color", vals.ravel())
    co = np.empty(3 * len(mesh.vertices), np.float32)
    mesh.vertices.foreach_get("co", co)
    idx = np.flatnonzero(co.reshape(-1, 3)[:, 0] < 0.1)  # three vertex columns: two quad columns
    cut = scene_results.cut_mesh(mesh, idx, "cut")
    assert len(cut.vertices) == len(idx) == 15
    assert len(cut.polygons) == 8 and all(p.loop_total == 4 for p in cut.polygons)
    got = np.empty(4 * len(cut.loops), np.float32)
    cut.color_attributes["C"].data.foreach_get("color", got)
    src = np.empty(4 * len(mesh.loops), np.float32)
    col.data.foreach_get("color", src)
    keep = [li for p in mesh.polygons if all(v in set(idx) for v in p.vertices) for li in p.loop_indices]
    np.testing.assert_array_equal(got.reshape(-1, 4), src.reshape(-1, 4)[keep])


def _yup(v):
    """Blender (x, y, z) -> glTF (x, z, -y)."""
    return np.stack([v[:, 0], v[:, 2], -v[:, 1]], axis=1)


def _sorted_rows(a):
    a = np.round(np.asarray(a, np.float64), 5)
    return a[np.lexsort(a.T[::-1])]


def _world(obj, local):
    m = np.array(obj.matrix_world)
    return local @ m[:3, :3].T + m[:3, 3]


def test_export_one_glb_per_object_reads_back(pair, tmp_path):
    import trimesh

    scene_results.apply_result(pair["result"], pair["ref"], pair["res"])
    pair["ref"].select_set(True)
    objs = scene_results.change_objects()
    paths = export.export_changes(objs, tmp_path / "glb")
    assert [p.name for p in paths] == ["1_removed.glb", "2_moved.glb", "3_moved.glb", "4_added.glb"]
    assert pair["ref"].select_get() and not objs[0].select_get()  # selection untouched
    by_id = {o.id: o for o in pair["result"].objects}
    for obj, path in zip(objs, paths):
        (node,) = read_glb(path)
        change = by_id[obj["change_id"]]
        n = len(change.vertex_indices)
        a = node["attributes"]
        assert sorted(a) == ["COLOR_0", "POSITION", *sorted(ATTRIBUTES)]
        assert all(len(v) == n for v in a.values())  # every vertex, in vertex_indices order
        sidx = a["_SCAN_INDEX"].astype(np.int64)
        np.testing.assert_array_equal(sidx, change.vertex_indices)
        scan, src = pair["scans"][change.scan], pair[change.scan[:3]]
        # World coordinates (the rescan object sits 1 cm up), read back in Z-up.
        np.testing.assert_allclose(a["POSITION"], _world(src, scan.vertices[sidx]), atol=1e-6)
        assert (a["_CHANGE_ID"] == change.id).all()
        np.testing.assert_allclose(a["_CHANGE_SCORE"], change.score)
        np.testing.assert_allclose(a["COLOR_0"][:, :3], srgb_to_linear(scan.colors[sidx]), atol=1e-5)
        assert len(node["triangles"]) == len(obj.data.polygons) > 0
        assert len(node["points"]) == (1 if change.id == 4 else 0)  # the loose floor vertex
        assert node["extras"] == change_extras(change.to_json())
        # Other readers agree: trimesh sees the triangles with Y-up positions.
        geoms = list(trimesh.load(path).geometry.values())
        tri = [g for g in geoms if isinstance(g, trimesh.Trimesh)]
        assert len(tri) == 1 and len(tri[0].faces) == len(node["triangles"])
        assert tri[0].vertices[:, 1].max() == pytest.approx(a["POSITION"][:, 2].max(), abs=1e-6)


def test_export_combined_and_errors(pair, tmp_path):
    scene_results.apply_result(pair["result"], pair["ref"], pair["res"])
    (path,) = export.export_changes(scene_results.change_objects(), tmp_path, combined=True)
    assert path.name == "changes.glb"
    nodes = read_glb(path)
    assert [n["extras"]["change_id"] for n in nodes] == [1, 2, 3, 4]
    total = sum(len(o.vertex_indices) for o in pair["result"].objects)  # loose ones included
    assert sum(len(n["attributes"]["POSITION"]) for n in nodes) == total
    with pytest.raises(InputError, match="no change objects"):
        export.export_changes([], tmp_path)
    with pytest.raises(InputError, match="not change objects: reference"):
        export.export_changes([pair["ref"]], tmp_path)


def test_export_with_hidden_and_excluded_collections(pair, tmp_path):
    """Unticked (excluded) collections, hidden and unselectable objects export the same
    bytes; the scene, the selection and the preferences are left alone."""
    scene_results.apply_result(pair["result"], pair["ref"], pair["res"])
    objs = scene_results.change_objects()
    before = {p.name: p.read_bytes() for p in export.export_changes(objs, tmp_path / "a")}
    root = bpy.context.view_layer.layer_collection.children[scene_results.COLLECTION]
    root.children["Added"].exclude = True  # the user unticked a result collection
    root.children["Removed"].hide_viewport = True
    objs[1].hide_set(True)
    objs[2].hide_select = True
    assert objs[3].name not in bpy.context.view_layer.objects  # really out of the view layer
    addons = sorted(bpy.context.preferences.addons.keys())
    after = {p.name: p.read_bytes() for p in export.export_changes(objs, tmp_path / "b")}
    assert after == before and len(after) == 4
    assert sorted(bpy.context.preferences.addons.keys()) == addons
    assert root.children["Added"].exclude and objs[1].hide_get()


def test_cli_and_addon_write_the_same_glb(pair, tmp_path):
    """The CLI's objects/<id>_<type>.glb and the add-on's export: one format, one content."""
    from addon.core.output_folder import write_object_glb

    scene_results.apply_result(pair["result"], pair["ref"], pair["res"])
    paths = export.export_changes(scene_results.change_objects(), tmp_path / "addon")
    (tmp_path / "cli").mkdir()
    for change, path in zip(sorted(pair["result"].objects, key=lambda o: o.id), paths):
        scan = pair["scans"][change.scan]
        src = pair[change.scan[:3]]
        world = Scan(scan.id, _world(src, scan.vertices), scan.faces, scan.colors)
        cli = tmp_path / "cli" / path.name
        write_object_glb(cli, world, change, pair["result"].scores[change.scan])
        (a,), (b,) = read_glb(path), read_glb(cli)
        assert a["name"] == b["name"] == f"{change.id:03d}_{change.type}"
        assert a["extras"] == b["extras"]
        np.testing.assert_array_equal(a["triangles"], b["triangles"])
        np.testing.assert_array_equal(a["points"], b["points"])
        assert a["attributes"].keys() == b["attributes"].keys()
        for k in a["attributes"]:
            np.testing.assert_allclose(a["attributes"][k], b["attributes"][k], atol=2e-6, err_msg=k)


def test_two_scenes_keep_their_own_results(pair):
    scene_a = bpy.context.scene
    scene_results.apply_result(pair["result"], pair["ref"], pair["res"], scene_a)
    scene_b = bpy.data.scenes.new("Second")
    coll = bpy.data.collections.new("Scans B")
    scene_b.collection.children.link(coll)
    scans = pair["scans"]
    ref_b = object_from_scan(scans["reference"], "reference B", coll)
    res_b = object_from_scan(scans["rescan"], "rescan B", coll)
    scene_results.apply_result(pair["result"], ref_b, res_b, scene_b)
    assert len(scene_results.change_objects(scene_a)) == len(scene_results.change_objects(scene_b)) == 4
    assert not set(scene_results.change_objects(scene_a)) & set(scene_results.change_objects(scene_b))
    scene_results.apply_result(pair["result"], pair["ref"], pair["res"], scene_a)  # a re-run in A
    assert len(scene_results.change_objects(scene_b)) == 4
    scene_results.clear_results(scene_a)
    assert scene_results.change_objects(scene_a) == [] and scene_results.results_collection(scene_a) is None
    assert len(scene_results.change_objects(scene_b)) == 4
    assert (
        scene_results.CHANGE_ID in ref_b.data.attributes and scene_results.CHANGE_ID not in pair["ref"].data.attributes
    )
    assert scene_results.result_meshes(scene_b) and not scene_results.result_meshes(scene_a)
    scene_results.clear_results(scene_b)
    assert not scene_results.result_meshes()
    bpy.data.scenes.remove(scene_b)


def test_save_results_blend(pair, tmp_path):
    scans = pair["scans"]
    bpy.ops.wm.read_homefile(use_empty=True)
    path = tmp_path / "out" / "result.blend"
    scene_results.save_results_blend(path, scans["reference"], scans["rescan"], pair["result"])
    assert len(bpy.data.objects) == 0 and len(bpy.data.collections) == 0  # cleaned up
    with bpy.data.libraries.load(str(path)) as (src, _):
        names = sorted(src.objects)
    assert names == ["001_removed", "002_moved", "003_moved", "004_added", "reference ref", "rescan res"]


def test_result_read_back_from_scene(pair):
    scene_results.apply_result(pair["result"], pair["ref"], pair["res"])
    back = scene_results.result_from_scene(pair["ref"], pair["res"])
    want = pair["result"].to_json()
    got = back.to_json()
    assert (got["reference"], got["rescan"]) == ("reference", "rescan")  # the objects' names
    for a, b in zip(got["objects"], want["objects"], strict=True):
        assert a.keys() == b.keys()
        for key in a:
            if key in ("scan", "type"):
                assert a[key] == b[key]
            else:
                np.testing.assert_allclose(a[key], b[key])
    for scan in ("reference", "rescan"):
        np.testing.assert_array_equal(back.labels[scan], pair["result"].labels[scan])
        np.testing.assert_allclose(back.scores[scan], pair["result"].scores[scan])
    scene_results.clear_results()
    with pytest.raises(InputError, match="no _change_id attribute"):
        scene_results.result_from_scene(pair["ref"], pair["res"])


def _snapshot(pair):
    out = {}
    for key in ("ref", "res"):
        mesh = pair[key].data
        out[key] = {
            a.name: _attr(mesh, a.name)[1].tobytes()
            for a in mesh.attributes
            if a.name in (scene_results.CHANGE_ID, scene_results.CHANGE_SCORE)
        }
        c = np.empty(4 * len(mesh.vertices), np.float32)
        mesh.color_attributes[scene_results.COLOR_ATTRIBUTE].data.foreach_get("color", c)
        out[key]["colors"] = c.tobytes()
    for o in scene_results.change_objects():
        out[o.name] = (_raw(o.data), len(o.data.polygons), dict(o.items()).keys())
    return out


def test_prepared_apply_writes_the_same(pair):
    """The UI computes the numpy half off the main thread (prepare_result): same scene."""
    scene_results.apply_result(pair["result"], pair["ref"], pair["res"])
    direct = _snapshot(pair)
    scene_results.clear_results()
    arrays = {
        "reference": scene_results.source_arrays(pair["ref"].data),
        "rescan": scene_results.source_arrays(pair["res"].data),
    }
    colors = {k: s.colors for k, s in pair["scans"].items()}
    prepared = scene_results.prepare_result(pair["result"], arrays, colors)
    scene_results.apply_result(pair["result"], pair["ref"], pair["res"], prepared=prepared)
    assert _snapshot(pair) == direct


# --------------------------------------------------------------------------- Edit Mode


def _fewer_changes(result):
    """Another result on the same scans: only the removed box and the added one, rescored."""
    objs = [dataclasses.replace(o, score=0.5) for o in result.objects if o.type != "moved"]
    labels = {k: np.full(len(v), -1, np.int32) for k, v in result.labels.items()}
    scores = {k: np.zeros(len(v), np.float32) for k, v in result.labels.items()}
    for o in objs:
        labels[o.scan][o.vertex_indices] = o.id
        scores[o.scan][o.vertex_indices] = 0.5
    return DetectionResult(result.reference_id, result.rescan_id, objs, labels, scores)


def _enter_edit_mode(obj):
    view_layer = bpy.context.view_layer
    for o in view_layer.objects:
        o.select_set(o == obj)
    view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    assert obj.mode == "EDIT"


def _scan_labels(obj):
    return _attr(obj.data, scene_results.CHANGE_ID)[1], _attr(obj.data, scene_results.CHANGE_SCORE)[1]


def test_result_applied_while_a_scan_is_in_edit_mode(pair):
    """A run that ends while the user edits a scan: the result is written, the user is
    back in Edit Mode, and leaving it keeps the result (issue 26)."""
    scene_results.apply_result(pair["result"], pair["ref"], pair["res"])
    _enter_edit_mode(pair["res"])
    new = _fewer_changes(pair["result"])
    made = scene_results.apply_result(new, pair["ref"], pair["res"])
    assert sorted(made) == [1, 4]
    assert pair["res"].mode == "EDIT" and bpy.context.view_layer.objects.active == pair["res"]
    bpy.ops.object.mode_set(mode="OBJECT")
    for key, scan in (("ref", "reference"), ("res", "rescan")):
        mesh = pair[key].data
        ids, scores = _scan_labels(pair[key])
        np.testing.assert_array_equal(ids, new.labels[scan])
        np.testing.assert_allclose(scores, new.scores[scan])
        assert [a.name for a in mesh.attributes].count(scene_results.CHANGE_ID) == 1
        assert mesh.color_attributes.active_color_name == scene_results.COLOR_ATTRIBUTE
        assert mesh[scene_results.PREVIOUS_COLOR] == "Col"
    assert [o.name for o in scene_results.change_objects()] == ["001_removed", "004_added"]


def test_edit_mode_edit_that_breaks_the_result_keeps_the_previous_one(pair):
    """Vertices deleted in Edit Mode: the new result no longer fits, so it is refused with
    a clear message before anything is removed; the previous result stays whole."""
    import bmesh

    scene_results.apply_result(pair["result"], pair["ref"], pair["res"])
    before = _snapshot(pair)
    labels_before = _scan_labels(pair["res"])[0]
    _enter_edit_mode(pair["res"])
    bm = bmesh.from_edit_mesh(pair["res"].data)
    bm.verts.ensure_lookup_table()
    bm.verts.remove(bm.verts[0])
    bmesh.update_edit_mesh(pair["res"].data)
    with pytest.raises(InputError, match="'rescan' has 1[0-9]+ vertices but the rescan result"):
        scene_results.apply_result(_fewer_changes(pair["result"]), pair["ref"], pair["res"])
    assert pair["res"].mode == "EDIT"  # still where the user left it
    bpy.ops.object.mode_set(mode="OBJECT")
    assert len(pair["res"].data.vertices) == len(labels_before) - 1
    after = _snapshot(pair)
    assert after["ref"] == before["ref"]
    assert {k: after[k] for k in after if k not in ("ref", "res")} == {
        k: before[k] for k in before if k not in ("ref", "res")
    }  # every change object
    np.testing.assert_array_equal(_scan_labels(pair["res"])[0], labels_before[1:])


# --------------------------------------------------------------------------- shared scans


def _share_scans(pair, name="Second"):
    """A second scene showing the same two scan objects (their meshes are shared)."""
    scene_b = bpy.data.scenes.new(name)
    for obj in (pair["ref"], pair["res"]):
        scene_b.collection.objects.link(obj)
    return scene_b


def test_clear_keeps_the_other_scenes_result_on_shared_scans(pair):
    scene_a = bpy.context.scene
    scene_b = _share_scans(pair)
    other = _fewer_changes(pair["result"])
    scene_results.apply_result(pair["result"], pair["ref"], pair["res"], scene_a)
    scene_results.apply_result(other, pair["ref"], pair["res"], scene_b)  # B's own run, same meshes
    assert len(scene_results.change_objects(scene_a)) == 4 and len(scene_results.change_objects(scene_b)) == 2

    scene_results.clear_results(scene_a)
    assert scene_results.change_objects(scene_a) == [] and scene_results.results_collection(scene_a) is None
    # B's result is whole: its objects and the scan attributes it was computed with.
    assert [(o["change_id"], o["type"]) for o in scene_results.change_objects(scene_b)] == [
        (1, "removed"),
        (4, "added"),
    ]
    back = scene_results.result_from_scene(pair["ref"], pair["res"], scene_b)
    for scan in ("reference", "rescan"):
        np.testing.assert_array_equal(back.labels[scan], other.labels[scan])
    for key in ("ref", "res"):
        mesh = pair[key].data
        assert mesh.color_attributes.active_color_name == scene_results.COLOR_ATTRIBUTE
        assert mesh[scene_results.PREVIOUS_COLOR] == "Col"

    # A runs again on the shared scans: one set of attributes, the scans' own colour
    # remembered (not "Changes").
    scene_results.apply_result(pair["result"], pair["ref"], pair["res"], scene_a)
    for key in ("ref", "res"):
        mesh = pair[key].data
        names = [a.name for a in mesh.attributes]
        assert names.count(scene_results.CHANGE_ID) == names.count(scene_results.COLOR_ATTRIBUTE) == 1
        assert mesh[scene_results.PREVIOUS_COLOR] == "Col"
    scene_results.clear_results(scene_b)
    assert len(scene_results.change_objects(scene_a)) == 4
    np.testing.assert_array_equal(_scan_labels(pair["ref"])[0], pair["result"].labels["reference"])

    scene_results.clear_results(scene_a)  # the last result on these scans: they are as imported
    for key in ("ref", "res"):
        mesh = pair[key].data
        assert scene_results.CHANGE_ID not in mesh.attributes and scene_results.PREVIOUS_COLOR not in mesh
        assert scene_results.COLOR_ATTRIBUTE not in mesh.color_attributes
        assert mesh.color_attributes.active_color_name == "Col"
    assert not scene_results.result_meshes() and len(bpy.data.collections) == 0
    bpy.data.scenes.remove(scene_b)


def test_clear_in_a_linked_copy_leaves_the_original_scene_alone(pair):
    """Scene > New > Linked Copy after a run: both scenes show one Changes collection;
    Clear in the copy takes it out of the copy only."""
    scene_a = bpy.context.scene
    scene_results.apply_result(pair["result"], pair["ref"], pair["res"], scene_a)
    assert bpy.ops.scene.new(type="LINK_COPY") == {"FINISHED"}
    scene_b = bpy.context.scene
    assert scene_b != scene_a and scene_results.change_objects(scene_b) == scene_results.change_objects(scene_a)

    scene_results.clear_results(scene_b)
    assert scene_results.change_objects(scene_b) == [] and scene_results.results_collection(scene_b) is None
    assert [o.name for o in scene_results.change_objects(scene_a)] == [
        "001_removed",
        "002_moved",
        "003_moved",
        "004_added",
    ]
    back = scene_results.result_from_scene(pair["ref"], pair["res"], scene_a)
    for scan in ("reference", "rescan"):
        np.testing.assert_array_equal(back.labels[scan], pair["result"].labels[scan])
    bpy.context.window.scene = scene_a
    bpy.data.scenes.remove(scene_b)
