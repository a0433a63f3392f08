"""The add-on as Blender sees it: registration, import, Detect changes, results, export.

The repo's root package is loaded under the name ``scan_changes`` (as the installed
extension is, ``bl_ext.user_default.scan_changes``), so the add-on's relative imports run
exactly as in Blender. The operator runs the real pipeline on a small synthetic room
(``tests/scenes.changing_room``: a cabinet moves) with the fast embree renderer.
"""

import dataclasses
import importlib.util
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="scan_changes_bl_"))

import bpy
import numpy as np
import pytest

from addon.core.geometry import transform_points
from addon.core.io_mesh import write_ply
from tests.scenes import changing_room

ROOT = Path(__file__).resolve().parents[2]


def _load_package():
    if "scan_changes" in sys.modules:
        return sys.modules["scan_changes"]
    spec = importlib.util.spec_from_file_location(
        "scan_changes", ROOT / "__init__.py", submodule_search_locations=[str(ROOT)]
    )
    pkg = importlib.util.module_from_spec(spec)
    sys.modules["scan_changes"] = pkg
    spec.loader.exec_module(pkg)
    return pkg


PKG = _load_package()
from scan_changes.addon.blender import scene_results as R  # noqa: E402
from scan_changes.addon.blender.mesh import FRAMES_PROPERTY, object_from_scan  # noqa: E402
from scan_changes.addon.ui.operators import SCANCHANGES_OT_detect as DetectOp  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def registered():
    PKG.register()
    yield
    PKG.unregister()


def test_register_unregister_twice():
    PKG.unregister()  # registered by the module fixture
    for _ in range(2):
        assert not hasattr(bpy.types.Scene, "scan_changes")
        assert "SCANCHANGES_PT_main" not in dir(bpy.types)
        PKG.register()
        assert hasattr(bpy.types.Scene, "scan_changes")
        assert "SCANCHANGES_PT_main" in dir(bpy.types) and "SCANCHANGES_UL_results" in dir(bpy.types)
        assert bpy.ops.scan_changes.detect.get_rna_type().name == "Detect changes"
        assert bpy.ops.scan_changes.detect.poll() is False  # no scans chosen yet
        PKG.unregister()
    PKG.register()


@pytest.fixture(scope="module")
def room():
    return changing_room(spacing=0.05)


def _raw(mesh):
    co = np.empty(3 * len(mesh.vertices), np.float32)
    mesh.vertices.foreach_get("co", co)
    cv = np.empty(len(mesh.loops), np.int32)
    mesh.loops.foreach_get("vertex_index", cv)
    col = np.empty(4 * len(mesh.vertices), np.float32)
    mesh.color_attributes["Col"].data.foreach_get("color", col)
    return co.tobytes() + cv.tobytes() + col.tobytes()


def _positions(obj):
    co = np.empty(3 * len(obj.data.vertices), np.float32)
    obj.data.vertices.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64)


@pytest.fixture()
def scene_with_room(room):
    bpy.ops.wm.read_homefile(use_empty=True)
    ref = object_from_scan(room["reference"], "reference")
    res = object_from_scan(room["rescan"], "rescan")
    s = bpy.context.scene.scan_changes
    s.reference, s.rescan = ref, res
    s.renderer = "embree"
    s.refine_alignment = False
    s.max_views, s.width = 12, 200  # small and fast; the e2e tests run the paper's settings
    return ref, res


# --------------------------------------------------------------------------- import


def test_import_two_meshes_aligned_with_frames(tmp_path, room):
    bpy.ops.wm.read_homefile(use_empty=True)
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # rescan -> reference: 90 deg about z
    T[:3, 3] = [0.5, -0.2, 0.0]
    to_own = np.linalg.inv(T)
    ref, res = room["reference"], room["rescan"]
    write_ply(tmp_path / "ref.ply", ref.vertices, ref.faces, ref.colors)
    write_ply(tmp_path / "res.ply", transform_points(to_own, res.vertices), res.faces, res.colors)
    (tmp_path / "T.txt").write_text("\n".join(" ".join(map(str, r)) for r in T))
    intr = res.frames.intrinsics
    own_poses = np.einsum("ij,njk->nik", to_own, res.frames.poses)
    (tmp_path / "frames.json").write_text(
        json.dumps(
            {
                "intrinsics": dataclasses.asdict(intr),
                "frames": [{"pose": p.reshape(-1).tolist()} for p in own_poses],
            }
        )
    )
    out = bpy.ops.scan_changes.import_pair(
        source="MESHES",
        reference_path=str(tmp_path / "ref.ply"),
        rescan_path=str(tmp_path / "res.ply"),
        transform_path=str(tmp_path / "T.txt"),
        frames_path=str(tmp_path / "frames.json"),
    )
    assert out == {"FINISHED"}
    s = bpy.context.scene.scan_changes
    assert s.reference.name == "reference ref" and s.rescan.name == "rescan res"  # file stems
    # Aligned into the reference frame, in the file's vertex order.
    np.testing.assert_allclose(_positions(s.reference), ref.vertices, atol=1e-6)
    np.testing.assert_allclose(_positions(s.rescan), res.vertices, atol=1e-5)
    frames = json.loads(s.rescan[FRAMES_PROPERTY])
    poses = np.array([f["pose"] for f in frames["frames"]]).reshape(-1, 4, 4)
    np.testing.assert_allclose(poses, res.frames.poses, atol=1e-9)
    assert FRAMES_PROPERTY not in s.reference.keys()


def test_import_3rscan_pair(tmp_path):
    from tests.core.fixtures_3rscan import make_tiny_3rscan

    bpy.ops.wm.read_homefile(use_empty=True)
    info = make_tiny_3rscan(tmp_path / "3rscan", n_frames=3)
    out = bpy.ops.scan_changes.import_pair(source="3RSCAN", root=str(info["root"]), rescan_id=info["rescan_id"])
    assert out == {"FINISHED"}
    s = bpy.context.scene.scan_changes
    np.testing.assert_allclose(_positions(s.reference), info["reference_vertices"], atol=1e-5)
    np.testing.assert_allclose(_positions(s.rescan), info["rescan_vertices_reference"], atol=1e-5)
    frames = json.loads(s.rescan[FRAMES_PROPERTY])
    poses = np.array([f["pose"] for f in frames["frames"]]).reshape(-1, 4, 4)
    np.testing.assert_allclose(poses, info["rescan_poses_reference"], atol=1e-6)


def test_import_errors_are_reported(tmp_path):
    from tests.core.fixtures_3rscan import make_tiny_3rscan

    bpy.ops.wm.read_homefile(use_empty=True)
    info = make_tiny_3rscan(tmp_path / "3rscan", n_frames=2)
    with pytest.raises(RuntimeError, match="rescan id 'nope' is not listed"):
        bpy.ops.scan_changes.import_pair(source="3RSCAN", root=str(info["root"]), rescan_id="nope")
    with pytest.raises(RuntimeError, match="missing.ply"):
        bpy.ops.scan_changes.import_pair(
            source="MESHES", reference_path=str(tmp_path / "missing.ply"), rescan_path=str(tmp_path / "missing.ply")
        )
    assert len(bpy.data.objects) == 0


# --------------------------------------------------------------------------- detect


def _iou(a, b):
    a, b = set(map(int, a)), set(map(int, b))
    return len(a & b) / max(len(a | b), 1)


def test_detect_writes_results_and_keeps_scans(scene_with_room, room):
    ref, res = scene_with_room
    before = {o.name: _raw(o.data) for o in (ref, res)}
    assert bpy.ops.scan_changes.detect() == {"FINISHED"}
    s = bpy.context.scene.scan_changes
    for o in (ref, res):
        assert _raw(o.data) == before[o.name]  # positions, faces, colours bit-identical
        ids = o.data.attributes[R.CHANGE_ID]
        assert (ids.data_type, ids.domain) == ("INT", "POINT")
        score = o.data.attributes[R.CHANGE_SCORE]
        assert (score.data_type, score.domain) == ("FLOAT", "POINT")
        assert o.data.color_attributes.active_color_name == "Changes"
        assert o.data[R.PREVIOUS_COLOR] == "Col"

    changes = R.change_objects()
    assert len(changes) == len(s.results) >= 1
    root = R.results_collection()
    kids = {c.name: c for c in root.children}
    assert sorted(kids) == ["Added", "Moved", "Removed"]
    for obj in changes:
        assert obj.name in kids[obj["type"].capitalize()].objects
        src = ref if obj["scan"] == "reference" else res
        labels = np.empty(len(src.data.vertices), np.int32)
        src.data.attributes[R.CHANGE_ID].data.foreach_get("value", labels)
        assert len(obj.data.vertices) == obj["n_vertices"] == (labels == obj["change_id"]).sum()
    # Exactly what the pipeline finds when called directly on the same scans and settings.
    from scan_changes.addon.blender.mesh import scan_from_object
    from scan_changes.addon.core.pipeline import Detection
    from scan_changes.addon.ui.detection_run import params_from_settings

    with R.original_colors_active(ref), R.original_colors_active(res):
        direct = Detection(scan_from_object(ref), scan_from_object(res), params_from_settings(s)).run()
    assert len(direct.objects) == len(changes)
    for want, obj in zip(direct.objects, changes):
        assert (obj["change_id"], obj["type"], obj["scan"]) == (want.id, want.type, want.scan)
        idx = np.empty(len(obj.data.vertices), np.int32)
        obj.data.attributes[R.SCAN_INDEX].data.foreach_get("value", idx)
        np.testing.assert_array_equal(idx, want.vertex_indices)
        np.testing.assert_array_equal(
            _labels(ref if want.scan == "reference" else res) == want.id, direct.labels[want.scan] == want.id
        )
    # The moved cabinet's old place is found (on the reference).
    best = max(
        _iou(np.flatnonzero(_labels(ref) == o["change_id"]), room["gt"]["reference"])
        for o in changes
        if o["scan"] == "reference"
    )
    assert best > 0.5, best
    # Every detection is in the scene (the confidence slider filters them, issue 24).
    n_shown = sum(bool(o["listed"]) for o in changes)
    assert s.summary.startswith(f"{n_shown} of {len(changes)} changes shown")
    assert [bool(o["listed"]) for o in changes] == [o.listed for o in direct.objects]

    # Clicking a row selects (and would frame) its object.
    s.results_index = 0
    assert bpy.context.view_layer.objects.active == s.results[0].object
    assert s.results[0].object.select_get()

    # A second run replaces the first: same objects, no duplicates.
    n_obj, n_mesh, n_coll = len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.collections)
    assert bpy.ops.scan_changes.detect() == {"FINISHED"}
    assert (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.collections)) == (n_obj, n_mesh, n_coll)
    assert len(R.change_objects()) == len(changes) and len(s.results) == len(changes)
    assert [a.name for a in ref.data.attributes].count(R.CHANGE_ID) == 1
    for o in (ref, res):
        assert _raw(o.data) == before[o.name]


def _labels(obj):
    out = np.empty(len(obj.data.vertices), np.int32)
    obj.data.attributes[R.CHANGE_ID].data.foreach_get("value", out)
    return out


def test_cancelled_run_leaves_scene_unchanged(scene_with_room):
    """What the modal operator does on Esc: advance a few timer ticks, then cancel."""
    from scan_changes.addon.ui.detection_run import DetectionRun

    ref, res = scene_with_room
    before = {o.name: (_raw(o.data), sorted(a.name for a in o.data.attributes)) for o in (ref, res)}
    counts = (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.scenes))
    run = DetectionRun(bpy.context)
    stages = []
    while run.step() and run.stage != "seeds":
        stages.append(run.stage)
    assert "render" in stages and 0 < run.progress < 1
    run.cancel()
    assert not run.step()
    assert R.results_collection() is None and not R.result_meshes()
    for o in (ref, res):
        assert (_raw(o.data), sorted(a.name for a in o.data.attributes)) == before[o.name]
    assert (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.scenes)) == counts
    assert len(bpy.context.scene.scan_changes.results) == 0


class _ModalDriver:
    """Drives the operator's own modal code the way Blender's event loop would (a window
    event loop cannot run in background mode): timer events every TIMER seconds, then
    Esc or the end. Records how long each event kept the main thread."""

    TIMER = DetectOp.TIMER
    _running = False
    _start, _begin_modal, modal = DetectOp._start, DetectOp._begin_modal, DetectOp.modal
    _status, _end_modal, _finish = DetectOp._status, DetectOp._end_modal, DetectOp._finish

    def __init__(self, context):
        self.reports, self.blocks = [], []
        self._start(context)
        self._begin_modal(context)

    def report(self, kind, message):
        self.reports.append((set(kind), message))

    def send(self, context, event_type):
        t0 = time.perf_counter()
        out = self.modal(context, type("Event", (), {"type": event_type, "value": "PRESS"})())
        self.blocks.append(time.perf_counter() - t0)
        return out

    def run(self, context, until=lambda op: False, timeout=300.0):
        """Timer events until the operator ends or ``until(self)``; returns the last state."""
        t_end = time.perf_counter() + timeout
        while time.perf_counter() < t_end:
            state = self.send(context, "TIMER")
            if state != {"RUNNING_MODAL"} or until(self):
                return state
            time.sleep(self.TIMER)
        raise AssertionError(f"still running after {timeout} s (stage {self._run.stage})")


def _worker_stops(op, timeout=60.0):
    op._bg.thread.join(timeout)
    return not op._bg.thread.is_alive()


def _counts():
    return len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.scenes), len(bpy.data.materials)


def test_modal_run_esc_cancels_cleanly(scene_with_room):
    ref, res = scene_with_room
    before = {o.name: (_raw(o.data), sorted(a.name for a in o.data.attributes)) for o in (ref, res)}
    counts = _counts()
    ctx = bpy.context
    op = _ModalDriver(ctx)
    assert op._running and op.send(ctx, "MOUSEMOVE") == {"PASS_THROUGH"}
    assert op.run(ctx, until=lambda o: o._run.stage in ("render", "seeds", "masks")) == {"RUNNING_MODAL"}
    assert 0 < op._run.progress < 1 and op._bg._proc.poll() is None  # in its own process
    from scan_changes.addon.ui import panels

    shown = _draw(panels.SCANCHANGES_PT_main, ctx)  # the panel shows the run's progress
    assert [k for k, _ in shown].count("progress") == 1 and "Esc cancels" in dict(shown)["progress"]
    assert ("operator", "scan_changes.detect") not in shown
    assert op.send(ctx, "ESC") == {"CANCELLED"}
    assert op._bg._proc.wait(timeout=5) is not None  # the background process was killed
    assert not op._running and ({"WARNING"}, "Detect changes cancelled; nothing was changed") in op.reports
    assert _worker_stops(op) and not DetectOp.__dict__["_running"]
    assert R.results_collection() is None and not R.result_meshes()
    for o in (ref, res):
        assert (_raw(o.data), sorted(a.name for a in o.data.attributes)) == before[o.name]
    assert _counts() == counts


def test_modal_run_to_the_end_writes_results(scene_with_room):
    ctx = bpy.context
    op = _ModalDriver(ctx)
    assert op.run(ctx) == {"FINISHED"} and len(op.blocks) > 3 and not op._running
    assert len(R.change_objects()) == len(ctx.scene.scan_changes.results) >= 1
    assert any(m.startswith("Scan Changes: ") for _, m in op.reports)
    assert _worker_stops(op) and bpy.ops.scan_changes.detect.poll()


def test_modal_cycles_run_renders_in_the_background_process(scene_with_room):
    """With Cycles the render scenes live in the background process: none appears in
    this file, and the run ends with results."""
    s = bpy.context.scene.scan_changes
    s.renderer, s.max_views, s.width = "cycles", 4, 96
    counts = _counts()
    ctx = bpy.context
    op = _ModalDriver(ctx)
    assert op.run(ctx, until=lambda o: len(bpy.data.scenes) > counts[2]) == {"FINISHED"}, op.reports
    assert len(R.change_objects()) >= 1 and _worker_stops(op)
    made = len(R.change_objects())
    assert _counts()[2:] == counts[2:] and _counts()[0] == counts[0] + made  # scenes, materials


def test_loading_a_file_during_a_run_cancels_it(scene_with_room):
    s = bpy.context.scene.scan_changes
    s.renderer, s.max_views, s.width = "cycles", 4, 96
    counts = _counts()
    ctx = bpy.context
    op = _ModalDriver(ctx)
    assert op.run(ctx, until=lambda o: o._run.stage != "start") == {"RUNNING_MODAL"}
    ours = [f for f in bpy.app.handlers.load_pre if f.__module__.startswith("scan_changes")]
    assert len(ours) == 1
    ours[0](ctx.scene)  # what Blender calls before it loads another file
    assert op.send(ctx, "TIMER") == {"CANCELLED"}
    assert any("loading a file" in m and "nothing was changed" in m for _, m in op.reports)
    assert _worker_stops(op) and _counts() == counts and R.results_collection() is None


def test_scan_deleted_during_a_run_is_reported_not_applied(scene_with_room):
    """Undo (or a deletion) during a run: the run goes on in its own process; at the end
    the result is not applied to objects that are gone."""
    ctx = bpy.context
    op = _ModalDriver(ctx)
    assert op.run(ctx, until=lambda o: o._run.stage != "start") == {"RUNNING_MODAL"}
    res = scene_with_room[1]
    bpy.data.objects.remove(res)
    assert op.run(ctx) == {"CANCELLED"}
    assert any("was deleted or edited during the run" in m for _, m in op.reports)
    assert R.results_collection() is None and _worker_stops(op)


def test_cancel_keeps_previous_results(scene_with_room):
    from scan_changes.addon.ui.detection_run import DetectionRun

    assert bpy.ops.scan_changes.detect() == {"FINISHED"}
    names = [o.name for o in R.change_objects()]
    run = DetectionRun(bpy.context)
    run.step()
    run.step()
    run.cancel()
    assert [o.name for o in R.change_objects()] == names
    assert scene_with_room[0].data.color_attributes.active_color_name == "Changes"


def test_detect_reports_bad_input(scene_with_room):
    s = bpy.context.scene.scan_changes
    s.segmenter, s.method = "sam", "sam-color"
    with pytest.raises(RuntimeError, match="SAM segmenter needs its encoder and decoder"):
        bpy.ops.scan_changes.detect()
    s.segmenter = "default"
    s.pose_source = "FILE"
    with pytest.raises(RuntimeError, match="choose a frames.json file"):
        bpy.ops.scan_changes.detect()
    s.pose_source = "SCAN"
    s.rescan = None
    with pytest.raises(RuntimeError, match="poll"):
        bpy.ops.scan_changes.detect()
    assert R.results_collection() is None


# --------------------------------------------------------------------------- after a run


def test_export_and_report_operators(scene_with_room, tmp_path):
    from scan_changes.addon.core.gltf import read_glb
    from scan_changes.addon.ui import panels

    assert bpy.ops.scan_changes.export.poll() is False  # nothing to export yet
    assert bpy.ops.scan_changes.detect() == {"FINISHED"}
    changes = R.shown_change_objects()  # what the confidence slider shows (issue 24)
    assert bpy.ops.scan_changes.export(directory=str(tmp_path / "per")) == {"FINISHED"}
    files = sorted((tmp_path / "per").glob("*.glb"))
    assert [f.name for f in files] == sorted(f"{o['change_id']}_{o['type']}.glb" for o in changes)
    for obj in changes:
        (node,) = read_glb(tmp_path / "per" / f"{obj['change_id']}_{obj['type']}.glb")
        # Every vertex of the object (the loose ones in a POINTS primitive).
        assert len(node["attributes"]["POSITION"]) == len(obj.data.vertices)
        assert (node["attributes"]["_CHANGE_ID"] == obj["change_id"]).all()
        assert len(node["triangles"]) == len(obj.data.polygons)
    assert bpy.ops.scan_changes.export(directory=str(tmp_path / "one"), combined=True) == {"FINISHED"}
    assert sorted(f.name for f in (tmp_path / "one").iterdir()) == ["changes.glb"]  # only it
    # A second export there: the taken name is refused, naming the panel's option ...
    with pytest.raises(RuntimeError, match='changes.glb: already exists; tick "Replace existing files"'):
        bpy.ops.scan_changes.export(directory=str(tmp_path / "one"), combined=True)
    # ... which the panel offers, and with it the file is replaced.
    assert ("prop", "export_replace") in _draw(panels.SCANCHANGES_PT_results, bpy.context)
    assert bpy.ops.scan_changes.export(directory=str(tmp_path / "one"), combined=True, replace=True) == {"FINISHED"}
    assert [n["extras"]["change_id"] for n in read_glb(tmp_path / "one" / "changes.glb")] == [
        o["change_id"] for o in changes
    ]

    png = tmp_path / "report.png"
    assert bpy.ops.scan_changes.report(filepath=str(png), width=240) == {"FINISHED"}
    assert png.stat().st_size > 1000
    # A name typed without ".png" is written as <name>.png and reported as done (issue 26).
    assert bpy.ops.scan_changes.report(filepath=str(tmp_path / "top view"), width=240) == {"FINISHED"}
    assert (tmp_path / "top view.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (tmp_path / "top view").exists()
    assert bpy.ops.scan_changes.clear() == {"FINISHED"}
    assert R.results_collection() is None and len(bpy.context.scene.scan_changes.results) == 0


# --------------------------------------------------------------------------- panel drawing


class _Layout:
    """Stands in for bpy's UILayout (which only exists while Blender draws a region):
    records what a draw function shows and checks that every name it uses exists."""

    def __init__(self, shown):
        self.shown = shown
        self.use_property_split = False

    def _child(self, *args, **kw):
        return self

    column = row = box = _child

    def separator(self, **kw):
        pass

    def label(self, text="", icon="NONE", **kw):
        assert icon in bpy.types.UILayout.bl_rna.functions["label"].parameters["icon"].enum_items
        self.shown.append(("label", text))

    def prop(self, data, name, **kw):
        assert name in data.bl_rna.properties, name
        self.shown.append(("prop", name))

    def operator(self, idname, icon="NONE", **kw):
        module, name = idname.split(".")
        assert hasattr(getattr(bpy.ops, module), name), idname
        assert icon in bpy.types.UILayout.bl_rna.functions["label"].parameters["icon"].enum_items
        self.shown.append(("operator", idname))

    def progress(self, factor=0.0, type="BAR", text=""):
        params = bpy.types.UILayout.bl_rna.functions["progress"].parameters
        assert type in params["type"].enum_items and 0.0 <= factor <= 1.0
        self.shown.append(("progress", text))

    def template_list(self, list_type, list_id, data, prop, active_data, active_prop, **kw):
        assert list_type in dir(bpy.types) and prop in data.bl_rna.properties
        assert active_prop in active_data.bl_rna.properties
        self.shown.append(("list", prop))


def _draw(panel_cls, context):
    shown = []
    panel_cls.draw(type("P", (), {"layout": _Layout(shown)})(), context)
    return shown


def test_panels_draw_what_the_issue_asks(scene_with_room):
    from scan_changes.addon.ui import panels

    ctx = bpy.context
    s = ctx.scene.scan_changes
    main = _draw(panels.SCANCHANGES_PT_main, ctx)
    for want in (
        ("operator", "scan_changes.import_pair"),
        ("prop", "reference"),
        ("prop", "rescan"),
        ("prop", "pose_source"),
        ("prop", "method"),
        ("prop", "segmenter"),
        ("operator", "scan_changes.detect"),
    ):
        assert want in main, want
    s.pose_source, s.segmenter = "FILE", "sam"
    main = _draw(panels.SCANCHANGES_PT_main, ctx)
    assert ("prop", "frames_path") in main
    assert ("label", "Set the SAM model files in the add-on preferences") in main
    assert ("prop", "sam_mode") in main  # the seed-prompted mode is offered with SAM
    from scan_changes.addon.ui.detection_run import params_from_settings

    s.sam_mode = "seeds"
    models = Path(tempfile.mkdtemp(prefix="scan_changes_models_"))
    for name in ("e.onnx", "d.onnx"):  # the files are checked (an ONNX header) before a run
        (models / name).write_bytes(b"\x08\x07")
    prefs = type(
        "Prefs", (), {"cache_dir": "", "sam_encoder": str(models / "e.onnx"), "sam_decoder": str(models / "d.onnx")}
    )
    assert params_from_settings(s, prefs).sam_mode == "seeds"
    s.segmenter, s.sam_mode = "default", "amg"
    params = _draw(panels.SCANCHANGES_PT_parameters, ctx)
    assert {n for k, n in params} >= {"seed_threshold", "lam", "unary_seed", "voxel", "min_vertices"}
    res = _draw(panels.SCANCHANGES_PT_results, ctx)
    assert ("list", "results") in res and ("operator", "scan_changes.export") in res

    item = s.results.add()
    item.change_id, item.change_type, item.size, item.score = 3, "moved", (0.5, 0.4, 0.7), 0.875
    shown = []
    panels.SCANCHANGES_UL_results.draw_item(None, ctx, _Layout(shown), s, item, 0, s, "results_index")
    assert shown == [("label", "3  moved"), ("label", "0.50 x 0.40 x 0.70 m"), ("label", "0.88")]


def test_detect_with_cycles_agrees_with_embree(scene_with_room):
    """The default renderer inside Blender: Cycles gives the same changes as ray casting."""
    ref, res = scene_with_room
    s = bpy.context.scene.scan_changes
    found = {}
    for renderer in ("embree", "cycles"):
        s.renderer = renderer
        assert bpy.ops.scan_changes.detect() == {"FINISHED"}
        found[renderer] = {
            (o["scan"], o["type"]): np.flatnonzero(_labels(ref if o["scan"] == "reference" else res) == o["change_id"])
            for o in R.change_objects()
        }
    assert found["cycles"].keys() == found["embree"].keys() and found["cycles"]
    for key, idx in found["embree"].items():
        assert _iou(idx, found["cycles"][key]) > 0.9, key
    assert len(bpy.data.scenes) == 1  # the renderer's own scene is gone


# --------------------------------------------------------------------------- command line


def test_cli_command_detects_like_the_headless_cli(tmp_path, room):
    """`blender -c scan_changes detect ...`: the registered command's entry point."""
    from scan_changes.addon import cli
    from scan_changes.addon.core.gltf import read_glb
    from scan_changes.addon.ui import _cli

    assert len(_cli) == 1  # registered with bpy.utils.register_cli_command
    for name in ("reference", "rescan"):
        s = room[name]
        write_ply(tmp_path / f"{name}.ply", s.vertices, s.faces, s.colors)
    out = tmp_path / "out"
    args = [
        "detect",
        "--reference",
        str(tmp_path / "reference.ply"),
        "--rescan-mesh",
        str(tmp_path / "rescan.ply"),
        "--out",
        str(out),
        "--renderer",
        "embree",
        "--viewpoints",
        "auto",
        "--max-views",
        "12",
        "--width",
        "200",
        "--no-refine-alignment",
    ]
    assert cli.main(args) == 0
    changes = json.loads((out / "changes.json").read_text())
    assert len(changes["objects"]) >= 1 and (out / "report.png").stat().st_size > 1000
    for o in (o for o in changes["objects"] if o["listed"]):
        (node,) = read_glb(out / "objects" / f"{o['id']}_{o['type']}.glb")
        assert node["extras"]["change_id"] == o["id"] and node["extras"]["type"] == o["type"]
        np.testing.assert_array_equal(node["attributes"]["_SCAN_INDEX"], o["vertex_indices"])
    assert cli.main(["detect", "--out", str(tmp_path / "x")]) == 2  # no pair named
    assert (
        cli.main(["detect", "--reference", "nope.ply", "--rescan-mesh", "nope.ply", "--out", str(tmp_path / "y")]) == 2
    )
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
