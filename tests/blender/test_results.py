"""The results bridge: attributes, collections, change objects and glTF export.

Hand-made DetectionResults on small synthetic meshes: this tests the bridge on its own,
independent of how well the pipeline detects (tests/blender/test_addon.py runs that).
"""
import os
import tempfile

os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="scan_changes_bl_"))

import bpy  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from addon.blender import export, results  # noqa: E402
from addon.blender.mesh import object_from_scan  # noqa: E402
from addon.core.errors import InputError  # noqa: E402
from addon.core.outputs import TYPE_COLORS  # noqa: E402
from addon.core.result import ChangeObject, DetectionResult  # noqa: E402
from addon.core.scan import Scan  # noqa: E402
from tests.scenes import box, merge, quad  # noqa: E402


def _scan(name, parts, rng):
    v, f, part = merge(parts)
    return Scan(name, v, f, rng.uniform(0.2, 0.9, (len(v), 3))), part


@pytest.fixture()
def pair():
    """Reference: floor + box A (removed, part 1) + box M (moved away, part 2).
    Rescan: floor + box M at its new place (part 1) + box B (added, part 2)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    rng = np.random.default_rng(1)
    floor = quad((0, 0, 0), (3, 0, 0), (0, 3, 0), 0.1)
    a = box((0.5, 0.5, 0.2), (0.4, 0.4, 0.4), 0.1)[:2]
    m_old = box((2.0, 0.6, 0.25), (0.3, 0.5, 0.5), 0.1)[:2]
    m_new = (m_old[0] + [0.0, 1.5, 0.0], m_old[1])
    b = box((0.7, 2.3, 0.3), (0.5, 0.3, 0.6), 0.1)[:2]
    ref, ref_part = _scan("ref", [floor, a, m_old], rng)
    res, res_part = _scan("res", [floor, m_new, b], rng)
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
        change(2, "reference", "moved", np.flatnonzero(ref_part == 2), 0.8, ref.vertices,
               match=3, transform=T),
        change(3, "rescan", "moved", np.flatnonzero(res_part == 1), 0.7, res.vertices,
               match=2, transform=T),
        # With one floor vertex whose triangles all leave the object: a loose vertex.
        change(4, "rescan", "added", np.sort(np.append(np.flatnonzero(res_part == 2), 0)), 0.6,
               res.vertices),
    ]
    labels = {"reference": np.full(ref.n_vertices, -1, np.int32),
              "rescan": np.full(res.n_vertices, -1, np.int32)}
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
        if a.name != results.COLOR_ATTRIBUTE:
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
    results.apply_result(pair["result"], pair["ref"], pair["res"])
    for key, scan in (("ref", "reference"), ("res", "rescan")):
        mesh = pair[key].data
        assert _raw(mesh) == before[key]  # positions, faces, colours bit-identical
        a, ids = _attr(mesh, results.CHANGE_ID)
        assert (a.data_type, a.domain) == ("INT", "POINT")
        np.testing.assert_array_equal(ids, pair["result"].labels[scan])
        a, sc = _attr(mesh, results.CHANGE_SCORE)
        assert (a.data_type, a.domain) == ("FLOAT", "POINT")
        np.testing.assert_allclose(sc, pair["result"].scores[scan])
        assert mesh.color_attributes.active_color_name == results.COLOR_ATTRIBUTE
        assert mesh[results.PREVIOUS_COLOR] == "Col"
        c = np.empty(4 * len(mesh.vertices), np.float32)
        mesh.color_attributes[results.COLOR_ATTRIBUTE].data.foreach_get("color_srgb", c)
        c = c.reshape(-1, 4)[:, :3]
        for o in pair["result"].objects:
            if o.scan == scan:
                np.testing.assert_allclose(c[o.vertex_indices], np.broadcast_to(
                    TYPE_COLORS[o.type], (len(o.vertex_indices), 3)), atol=1e-4)
        unchanged = pair["result"].labels[scan] < 0
        assert np.ptp(c[unchanged], axis=1).max() < 1e-4  # grey where nothing changed


def test_one_object_per_change_in_its_type_collection(pair):
    made = results.apply_result(pair["result"], pair["ref"], pair["res"])
    root = results.results_collection()
    assert root is not None and root.name == "Changes"
    assert sorted(c.name for c in root.children) == ["Added", "Moved", "Removed"]
    by_type = {c.name: sorted(o.name for o in c.objects) for c in root.children}
    assert by_type == {"Removed": ["001_removed"], "Moved": ["002_moved", "003_moved"],
                       "Added": ["004_added"]}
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
        _, ids = _attr(obj.data, results.CHANGE_ID)
        assert (ids == o.id).all()
        _, sidx = _attr(obj.data, results.SCAN_INDEX)
        np.testing.assert_array_equal(sidx, o.vertex_indices)
        assert obj.data.color_attributes.active_color_name == "Col"
    assert made[2]["match"] == 3 and list(made[2]["transform"])[7] == 1.5


def test_second_run_replaces_and_clear_restores(pair):
    results.apply_result(pair["result"], pair["ref"], pair["res"])
    n_objects, n_meshes = len(bpy.data.objects), len(bpy.data.meshes)
    results.apply_result(pair["result"], pair["ref"], pair["res"])
    assert len(bpy.data.objects) == n_objects and len(bpy.data.meshes) == n_meshes
    assert sorted(c.name for c in bpy.data.collections) == ["Added", "Changes", "Moved", "Removed"]
    assert [o.name for o in results.change_objects()] == ["001_removed", "002_moved",
                                                          "003_moved", "004_added"]
    names = [a.name for a in pair["ref"].data.attributes]
    assert names.count(results.CHANGE_ID) == 1 and names.count(results.COLOR_ATTRIBUTE) == 1

    results.clear_results()
    assert len(bpy.data.objects) == 2 and len(bpy.data.meshes) == 2
    assert len(bpy.data.collections) == 0
    for key in ("ref", "res"):
        mesh = pair[key].data
        assert mesh.color_attributes.active_color_name == "Col"
        assert results.CHANGE_ID not in mesh.attributes and results.PREVIOUS_COLOR not in mesh


def test_scan_colours_read_back_while_results_are_shown(pair):
    from addon.blender.mesh import scan_from_object

    results.apply_result(pair["result"], pair["ref"], pair["res"])
    with results.original_colors_active(pair["ref"]):
        colors = scan_from_object(pair["ref"], world=False).colors
    np.testing.assert_allclose(colors, pair["scans"]["reference"].colors, atol=5e-4)
    assert pair["ref"].data.color_attributes.active_color_name == results.COLOR_ATTRIBUTE


def test_bad_results_raise_input_error(pair):
    r = pair["result"]
    r.labels["rescan"] = r.labels["rescan"][:-1]
    with pytest.raises(InputError, match="vertices but the rescan result labels"):
        results.apply_result(r, pair["ref"], pair["res"])
    assert results.results_collection() is None  # nothing was written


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
    cut = results.cut_mesh(mesh, idx, "cut")
    assert len(cut.vertices) == len(idx) == 15
    assert len(cut.polygons) == 8 and all(p.loop_total == 4 for p in cut.polygons)
    got = np.empty(4 * len(cut.loops), np.float32)
    cut.color_attributes["C"].data.foreach_get("color", got)
    src = np.empty(4 * len(mesh.loops), np.float32)
    col.data.foreach_get("color", src)
    keep = [li for p in mesh.polygons if all(v in set(idx) for v in p.vertices)
            for li in p.loop_indices]
    np.testing.assert_array_equal(got.reshape(-1, 4), src.reshape(-1, 4)[keep])


def _yup(v):
    """Blender (x, y, z) -> glTF (x, z, -y)."""
    return np.stack([v[:, 0], v[:, 2], -v[:, 1]], axis=1)


def _sorted_rows(a):
    a = np.round(np.asarray(a, np.float64), 5)
    return a[np.lexsort(a.T[::-1])]


def test_export_one_glb_per_object_reads_back_in_trimesh(pair, tmp_path):
    import trimesh

    results.apply_result(pair["result"], pair["ref"], pair["res"])
    pair["ref"].select_set(True)
    objs = results.change_objects()
    paths = export.export_changes(objs, tmp_path / "glb")
    assert [p.name for p in paths] == ["1_removed.glb", "2_moved.glb", "3_moved.glb", "4_added.glb"]
    assert pair["ref"].select_get() and not objs[0].select_get()  # selection restored
    for obj, path in zip(objs, paths):
        scene = trimesh.load(path)
        n = len(obj.data.vertices)
        co = np.empty(3 * n, np.float32)
        obj.data.vertices.foreach_get("co", co)
        # Triangles as one primitive, loose vertices (no face inside the object) as points.
        meshes = [g for g in scene.geometry.values() if isinstance(g, trimesh.Trimesh)]
        points = [g for g in scene.geometry.values() if isinstance(g, trimesh.PointCloud)]
        assert len(meshes) == 1 and len(points) == (1 if obj["change_id"] == 4 else 0)
        everything = np.concatenate([g.vertices for g in meshes + points])
        # The node carries the object's placement; the mesh holds its local vertices.
        np.testing.assert_array_equal(_sorted_rows(everything), _sorted_rows(_yup(co.reshape(-1, 3))))
        (geom,) = meshes
        ids = np.asarray(geom.vertex_attributes["_CHANGE_ID"]).ravel()
        assert len(ids) == len(geom.vertices) > 0 and (ids == obj["change_id"]).all()
        # _SCAN_INDEX maps each glTF vertex back to its scan vertex.
        sidx = np.asarray(geom.vertex_attributes["_SCAN_INDEX"]).ravel().astype(np.int64)
        scan = pair["scans"][obj["scan"]]
        np.testing.assert_allclose(geom.vertices, _yup(scan.vertices[sidx]), atol=1e-6)
        assert geom.visual.kind == "vertex"  # COLOR_0 came along


def test_export_combined_and_errors(pair, tmp_path):
    import trimesh

    results.apply_result(pair["result"], pair["ref"], pair["res"])
    (path,) = export.export_changes(results.change_objects(), tmp_path, combined=True)
    assert path.name == "changes.glb"
    scene = trimesh.load(path)
    total = sum(len(o.vertex_indices) for o in pair["result"].objects)  # loose ones included
    assert sum(len(g.vertices) for g in scene.geometry.values()) == total
    with pytest.raises(InputError, match="no change objects"):
        export.export_changes([], tmp_path)
    with pytest.raises(InputError, match="not change objects: reference"):
        export.export_changes([pair["ref"]], tmp_path)


def test_save_results_blend(pair, tmp_path):
    scans = pair["scans"]
    bpy.ops.wm.read_homefile(use_empty=True)
    path = tmp_path / "out" / "result.blend"
    results.save_results_blend(path, scans["reference"], scans["rescan"], pair["result"])
    assert len(bpy.data.objects) == 0 and len(bpy.data.collections) == 0  # cleaned up
    with bpy.data.libraries.load(str(path)) as (src, _):
        names = sorted(src.objects)
    assert names == ["001_removed", "002_moved", "003_moved", "004_added",
                     "reference ref", "rescan res"]


def test_result_read_back_from_scene(pair):
    results.apply_result(pair["result"], pair["ref"], pair["res"])
    back = results.result_from_scene(pair["ref"], pair["res"])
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
    results.clear_results()
    with pytest.raises(InputError, match="no _change_id attribute"):
        results.result_from_scene(pair["ref"], pair["res"])


def test_export_enables_the_gltf_addon_when_off(pair, tmp_path):
    import addon_utils

    results.apply_result(pair["result"], pair["ref"], pair["res"])
    addon_utils.disable("io_scene_gltf2")
    assert "gltf" not in dir(bpy.ops.export_scene)
    (path,) = export.export_changes(results.change_objects()[:1], tmp_path)
    assert path.is_file() and "gltf" in dir(bpy.ops.export_scene)
