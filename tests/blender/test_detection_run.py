"""Driving Detect from the UI (issue 26): the Cancel button, no Repeat Last, no wait
cursor while Blender stays usable, framing in the 3D view the user works in, progress
while Render Report blocks, and the ``blender -b`` child that every real Blender starts.

The child path runs for real: a stand-in ``blender`` executable (written by the test)
takes Blender's command line and runs the script it names with the ``bpy`` module of this
Python, as ``blender -b`` would; the add-on is told to use it through
:data:`~addon.ui.detection_run.BLENDER_ENV`.
"""

import json
import os
import sys

import bpy
import numpy as np
import pytest

from tests.blender.test_addon import (  # noqa: F401  (fixtures)
    ROOT,
    R,
    _draw,
    _ModalDriver,
    _raw,
    _worker_stops,
    registered,
    room,
    scene_with_room,
)

# isort: split
# After test_addon: it loads the package as scan_changes.
from scan_changes.addon.ui import detection_run as run_mod, operators, panels

# --------------------------------------------------------------------------- Cancel


def test_cancel_button_stops_a_running_detect(scene_with_room):  # noqa: F811
    ref, res = scene_with_room
    before = {o.name: (_raw(o.data), sorted(a.name for a in o.data.attributes)) for o in (ref, res)}
    ctx = bpy.context
    assert not bpy.ops.scan_changes.cancel.poll()  # nothing runs yet
    op = _ModalDriver(ctx)
    assert op.run(ctx, until=lambda o: o._run.stage not in ("start", "poses")) == {"RUNNING_MODAL"}
    shown = _draw(panels.SCANCHANGES_PT_main, ctx)
    assert ("operator", "scan_changes.cancel") in shown  # next to the progress bar
    assert bpy.ops.scan_changes.cancel() == {"FINISHED"}
    assert op._bg._proc.wait(timeout=5) is not None  # the background process was killed
    assert op.send(ctx, "TIMER") == {"CANCELLED"}
    assert ({"WARNING"}, "Detect changes cancelled; nothing was changed") in op.reports
    assert _worker_stops(op) and not bpy.ops.scan_changes.cancel.poll()
    assert ("operator", "scan_changes.detect") in _draw(panels.SCANCHANGES_PT_main, ctx)
    assert R.results_collection() is None and not R.result_meshes()
    for o in (ref, res):
        assert (_raw(o.data), sorted(a.name for a in o.data.attributes)) == before[o.name]


# --------------------------------------------------------------------------- Edit Mode


def _edit(obj):
    view_layer = bpy.context.view_layer
    for o in view_layer.objects:
        o.select_set(o == obj)
    view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")


def test_a_run_that_ends_in_edit_mode_applies_its_result(scene_with_room):  # noqa: F811
    """The user goes into Edit Mode on the rescan while the run works: at the end the
    result is written and the user is in Edit Mode again (issue 26)."""
    ref, res = scene_with_room
    ctx = bpy.context
    op = _ModalDriver(ctx)
    assert op.run(ctx, until=lambda o: o._run.stage != "start") == {"RUNNING_MODAL"}
    _edit(res)
    assert op.run(ctx) == {"FINISHED"}, op.reports
    assert res.mode == "EDIT" and _worker_stops(op)
    bpy.ops.object.mode_set(mode="OBJECT")
    changes = R.change_objects()
    assert len(changes) == len(ctx.scene.scan_changes.results) >= 1
    for obj in (ref, res):
        ids = np.empty(len(obj.data.vertices), np.int32)
        obj.data.attributes[R.CHANGE_ID].data.foreach_get("value", ids)
        mine = sorted(int(c["change_id"]) for c in changes if c["source"] == obj.name)
        assert sorted(set(ids.tolist()) - {-1}) == mine


def test_a_run_started_in_edit_mode_sees_the_edits(scene_with_room):  # noqa: F811
    """Edits not yet stored in the mesh (still in Edit Mode) are what the run reads."""
    import bmesh

    from scan_changes.addon.ui.detection_run import DetectionRun

    ref, res = scene_with_room
    n = len(res.data.vertices)
    _edit(res)
    bm = bmesh.from_edit_mesh(res.data)
    bm.verts.ensure_lookup_table()
    for v in bm.verts[:10]:
        bm.verts.remove(v)
    bmesh.update_edit_mesh(res.data)
    run = DetectionRun(bpy.context)
    assert run.vertex_counts["rescan"] == len(run._raw["rescan"]["positions"]) == n - 10
    assert res.mode == "EDIT"
    run.cancel()
    bpy.ops.object.mode_set(mode="OBJECT")


# --------------------------------------------------------------------------- Repeat Last


def test_detect_is_not_offered_for_repeat_or_redo():
    """Repeat Last (Shift+R), Repeat History and Adjust Last Operation (F9) re-run only
    operators registered with REGISTER, and they call the blocking ``execute`` on the UI
    thread; like Blender's own long jobs (render.render, object.bake) Detect is not one.
    It still makes one undo step."""
    assert bpy.ops.scan_changes.detect.bl_options == {"UNDO"}
    assert "REGISTER" not in bpy.ops.render.render.bl_options  # the precedent


# --------------------------------------------------------------------------- cursor


class _RecordingWM:
    """The window manager, recording the calls that change the mouse cursor as
    ``(name, args)``."""

    def __init__(self, wm, calls):
        self._wm, self._calls = wm, calls

    def __getattr__(self, name):
        attr = getattr(self._wm, name)
        if name.startswith("progress_"):

            def record(*args):
                self._calls.append((name, args))
                return attr(*args)

            return record
        return attr


class _Context:
    """bpy.context with the window manager replaced by a :class:`_RecordingWM`."""

    def __init__(self, calls):
        self.window_manager = _RecordingWM(bpy.context.window_manager, calls)

    def __getattr__(self, name):
        return getattr(bpy.context, name)


def test_no_wait_cursor_while_blender_stays_usable(scene_with_room):  # noqa: F811
    """The run is in another process and the viewport stays usable, so the cursor stays
    the normal one (window_manager.progress_begin turns it into a progress counter); the
    panel's bar and the status bar show the progress."""
    calls = []
    ctx = _Context(calls)
    op = _ModalDriver(ctx)
    assert op.run(ctx) == {"FINISHED"} and len(R.change_objects()) >= 1
    assert calls == []
    assert _worker_stops(op)


# --------------------------------------------------------------------------- framing


def _view3d_areas(screen):
    return [a for a in screen.areas if a.type == "VIEW_3D"]


def _window_region(area):
    return next(r for r in area.regions if r.type == "WINDOW")


def test_clicking_a_change_frames_it_in_the_users_3d_view_only(scene_with_room):  # noqa: F811
    """The Animation workspace has two 3D views; the click comes from the sidebar of one
    of them, and only that one moves to the change."""
    s = bpy.context.scene.scan_changes
    bpy.ops.mesh.primitive_cube_add(size=0.4, location=(5.0, 3.0, 1.0))
    cube = bpy.context.object
    item = s.results.add()
    item.change_id, item.change_type, item.object = 1, "added", cube
    screen = bpy.data.screens["Animation"]
    views = _view3d_areas(screen)
    assert len(views) == 2
    for area in views:
        area.spaces.active.region_3d.view_location = (0.0, 0.0, 0.0)
    used, other = views
    window = bpy.context.window_manager.windows[0]
    sidebar = next(r for r in used.regions if r.type == "UI")
    with bpy.context.temp_override(window=window, screen=screen, area=used, region=sidebar):
        s.results_index = 0  # what clicking the row does
    assert bpy.context.view_layer.objects.active == cube and cube.select_get()
    np.testing.assert_allclose(used.spaces.active.region_3d.view_location, (5.0, 3.0, 1.0), atol=1e-5)
    np.testing.assert_allclose(other.spaces.active.region_3d.view_location, (0.0, 0.0, 0.0))

    # From anywhere but a 3D view (the outliner, a script) nothing is framed.
    used.spaces.active.region_3d.view_location = (0.0, 0.0, 0.0)
    s.results_index = -1
    outliner = next(a for a in screen.areas if a.type == "OUTLINER")
    with bpy.context.temp_override(window=window, screen=screen, area=outliner, region=_window_region(outliner)):
        s.results_index = 0
    assert cube.select_get()
    for area in views:
        np.testing.assert_allclose(area.spaces.active.region_3d.view_location, (0.0, 0.0, 0.0))


# --------------------------------------------------------------------------- report


def test_render_report_shows_progress_while_it_blocks(scene_with_room, tmp_path):  # noqa: F811
    """Cycles renders the report on the UI thread, so the progress counter shows, from 0
    to 100 through the stages and samples, and goes away at the end."""
    assert bpy.ops.scan_changes.detect() == {"FINISHED"}
    calls = []
    op = type("Op", (), {"filepath": str(tmp_path / "r.png"), "width": 160, "report": lambda self, kind, msg: None})()
    assert operators.SCANCHANGES_OT_report.execute(op, _Context(calls)) == {"FINISHED"}
    assert (tmp_path / "r.png").stat().st_size > 1000
    assert calls[0] == ("progress_begin", (0, 100)) and calls[-1] == ("progress_end", ())
    values = [args[0] for name, args in calls if name == "progress_update"]
    assert values == sorted(values) and values[0] == 0 and values[-1] == 100
    assert len(set(values)) >= 4  # stages and samples, not just the start and the end


# --------------------------------------------------------------------------- the child

_STANDIN = '''#!{python}
"""A stand-in ``blender``: Blender's command line, the script run with the bpy module."""
import json, os, runpy, sys

args = sys.argv[1:]
rest = args[args.index("--") + 1:] if "--" in args else []
flags = args[:len(args) - len(rest) - (1 if "--" in args else 0)]
script, exit_code, i = None, 0, 0
while i < len(flags):
    a = flags[i]
    if a in ("-b", "--background", "--factory-startup"):
        i += 1
    elif a == "--python-exit-code":
        exit_code, i = int(flags[i + 1]), i + 2
    elif a in ("-P", "--python"):
        script, i = flags[i + 1], i + 2
    else:
        sys.exit("stand-in blender: unknown argument " + a)
with open(os.environ["STANDIN_LOG"], "a") as f:
    f.write(json.dumps({{"argv": args, "pid": os.getpid(), "sid": os.getsid(0),
                        "pgid": os.getpgid(0)}}) + "\\n")
if "-b" not in flags or script is None:
    sys.exit("stand-in blender: expected -b and -P SCRIPT")
sys.argv = [sys.argv[0]] + args  # Blender's Python sees its whole command line
try:
    runpy.run_path(script, run_name="__main__")
except SystemExit:
    raise
except BaseException:
    import traceback
    traceback.print_exc()
    sys.exit(exit_code)
'''


def _standin(tmp_path):
    exe = tmp_path / "bin" / "blender"
    exe.parent.mkdir()
    exe.write_text(_STANDIN.format(python=sys.executable))
    exe.chmod(0o755)
    return exe


@pytest.mark.skipif(os.name == "nt", reason="the stand-in is a POSIX script")
def test_detect_through_the_blender_child(scene_with_room, tmp_path, monkeypatch):  # noqa: F811
    """A real Detect through ``blender -b ... -P script -- ...``: the command line Blender
    gets, the child in its own session, and the result equal to the pipeline's."""
    from scan_changes.addon.blender.mesh import scan_from_object
    from scan_changes.addon.core.pipeline import Detection
    from scan_changes.addon.ui.detection_run import params_from_settings

    exe, log = _standin(tmp_path), tmp_path / "calls.jsonl"
    monkeypatch.setenv("SCAN_CHANGES_BLENDER", str(exe))
    monkeypatch.setenv("STANDIN_LOG", str(log))
    ref, res = scene_with_room
    ctx = bpy.context
    op = _ModalDriver(ctx)
    assert op.run(ctx) == {"FINISHED"}, op.reports
    assert _worker_stops(op)
    (call,) = [json.loads(line) for line in log.read_text().splitlines()]
    argv = call["argv"]
    assert argv[:5] == ["-b", "--factory-startup", "--python-exit-code", "1", "-P"]
    script = argv[5]
    assert os.path.basename(script) == "child.py" and not os.path.exists(script)  # cleaned up
    root, package, folder = argv[argv.index("--") + 1 :]
    assert (root, package) == (str(ROOT), "scan_changes")
    assert os.path.dirname(script) == folder
    # Its own session and process group (start_new_session): Ctrl-C in the terminal that
    # started Blender does not reach it; Blender kills it on cancel.
    assert call["sid"] == call["pid"] == call["pgid"] != os.getsid(0)

    s = ctx.scene.scan_changes
    with R.original_colors_active(ref), R.original_colors_active(res):
        direct = Detection(scan_from_object(ref), scan_from_object(res), params_from_settings(s)).run()
    changes = R.change_objects()
    assert len(changes) == len(direct.objects) >= 1
    for want, obj in zip(direct.objects, changes):
        assert (obj["change_id"], obj["type"], obj["scan"]) == (want.id, want.type, want.scan)
        idx = np.empty(len(obj.data.vertices), np.int32)
        obj.data.attributes[R.SCAN_INDEX].data.foreach_get("value", idx)
        np.testing.assert_array_equal(idx, want.vertex_indices)


def test_a_blender_override_that_is_not_a_file_is_reported(
    scene_with_room,  # noqa: F811
    tmp_path,
    monkeypatch,
):
    missing = tmp_path / "no-blender"
    monkeypatch.setenv("SCAN_CHANGES_BLENDER", str(missing))
    ctx = bpy.context
    op = _ModalDriver(ctx)
    assert op.run(ctx) == {"CANCELLED"}
    (msg,) = [m for kind, m in op.reports if kind == {"ERROR"}]
    assert str(missing) in msg and "SCAN_CHANGES_BLENDER" in msg
    assert _worker_stops(op) and R.results_collection() is None


def test_child_process_group_per_platform():
    """Like Blender's own extension jobs: a new process group on Windows, a new session
    on POSIX (Popen's ``creationflags`` is Windows-only, ``start_new_session`` POSIX-only)."""
    assert run_mod.popen_kwargs(windows=True) == {"creationflags": 0x00000200}
    assert run_mod.popen_kwargs(windows=False) == {"start_new_session": True}
    assert run_mod.popen_kwargs() == run_mod.popen_kwargs(windows=os.name == "nt")


def test_child_command_uses_the_named_blender(tmp_path, monkeypatch):
    exe = tmp_path / "blender"
    exe.write_text("")
    monkeypatch.setenv("SCAN_CHANGES_BLENDER", str(exe))
    cmd = run_mod.child_command(str(tmp_path))
    assert cmd[:6] == [str(exe), "-b", "--factory-startup", "--python-exit-code", "1", "-P"]
    assert open(cmd[6]).read() == run_mod._CHILD
    monkeypatch.delenv("SCAN_CHANGES_BLENDER")
    cmd = run_mod.child_command(str(tmp_path))  # the bpy module: no Blender binary
    assert cmd[:2] == [sys.executable, os.path.join(str(tmp_path), "child.py")]
    assert cmd[2:] == ["--", str(ROOT), "scan_changes", str(tmp_path)]
