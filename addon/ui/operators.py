"""Operators: import a scan pair, detect changes, export change objects, render the report.

Errors a user can fix arrive as :class:`~..core.errors.InputError` and go to
``self.report({'ERROR'}, ...)`` as one line; anything else is an internal error, reported
the same way with its traceback printed to the console.
"""

import traceback
from pathlib import Path

import bpy
from bpy.props import BoolProperty, EnumProperty, StringProperty

from ..core.errors import InputError


def _report_failure(op, action: str, error: Exception) -> set:
    if isinstance(error, InputError):
        op.report({"ERROR"}, str(error))
    else:
        traceback.print_exc()
        op.report({"ERROR"}, f"{action} failed: {type(error).__name__}: {error}")
    return {"CANCELLED"}


def select_change(context, item) -> None:
    """Select the change object of a results-list ``item`` and frame it in the 3D view the
    user works in (``context.area``, whose sidebar holds the list); the other views stay
    as they are, and nothing is framed when the click did not come from a 3D view."""
    obj = item.object
    view_layer = context.view_layer
    if obj is None or view_layer.objects.get(obj.name) is None:
        return
    for o in context.selected_objects:
        o.select_set(False)
    obj.select_set(True)
    view_layer.objects.active = obj
    area = context.area
    if area is None or area.type != "VIEW_3D":
        return
    region = context.region
    if region is None or region.type != "WINDOW":
        # The click came from the sidebar: the area's view (in quad view the last WINDOW
        # region is the free, unlocked one).
        region = ([r for r in area.regions if r.type == "WINDOW"] or [None])[-1]
    if region is not None:
        with context.temp_override(area=area, region=region):
            bpy.ops.view3d.view_selected()


def _rescan_ids(self, context, edit_text):
    """Search callback of the rescan id field: the ids listed in ROOT/3RScan.json."""
    from ..core.io_3rscan import list_rescans

    if not self.root:
        return []
    try:
        ids = list_rescans(bpy.path.abspath(self.root))
    except InputError:
        return []
    return [i for i in ids if edit_text.lower() in i.lower()]


class SCANCHANGES_OT_import_pair(bpy.types.Operator):
    """Import a reference scan and a rescan as aligned mesh objects (3RScan or two meshes)"""

    bl_idname = "scan_changes.import_pair"
    bl_label = "Import 3RScan pair"
    bl_options = {"REGISTER", "UNDO"}

    source: EnumProperty(
        name="Source",
        items=[
            ("3RSCAN", "3RScan folder", "A 3RScan root (with 3RScan.json) and a rescan id"),
            ("MESHES", "Two meshes", "Two mesh files, an optional transform and frames.json"),
        ],
    )
    root: StringProperty(name="3RScan root", subtype="DIR_PATH")
    rescan_id: StringProperty(name="Rescan id", search=_rescan_ids)
    reference_path: StringProperty(name="Reference mesh", subtype="FILE_PATH")
    rescan_path: StringProperty(name="Rescan mesh", subtype="FILE_PATH")
    transform_path: StringProperty(
        name="Transform", subtype="FILE_PATH", description="Rescan-to-reference 4x4 (text or JSON); empty: identity"
    )
    frames_path: StringProperty(name="Frames", subtype="FILE_PATH", description="frames.json of the rescan (optional)")

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self, width=480)

    def draw(self, context):
        col = self.layout.column()
        col.prop(self, "source", expand=True)
        if self.source == "3RSCAN":
            col.prop(self, "root")
            col.prop(self, "rescan_id")
        else:
            for name in ("reference_path", "rescan_path", "transform_path", "frames_path"):
                col.prop(self, name)

    def _load(self):
        from ..core import io_3rscan

        path = bpy.path.abspath
        if self.source == "3RSCAN":
            if not self.root or not self.rescan_id:
                raise InputError(None, "give the 3RScan root folder and a rescan id")
            return io_3rscan.load_3rscan_pair(path(self.root), self.rescan_id.strip())
        if not self.reference_path or not self.rescan_path:
            raise InputError(None, "give both mesh files")
        return io_3rscan.load_generic_pair(
            path(self.reference_path),
            path(self.rescan_path),
            path(self.transform_path) if self.transform_path else None,
            path(self.frames_path) if self.frames_path else None,
        )

    def execute(self, context):
        from ..blender.mesh import object_from_scan

        try:
            pair = self._load()
        except Exception as e:  # noqa: BLE001 - every failure is reported to the user
            return _report_failure(self, "Import", e)
        coll = bpy.data.collections.new(f"Scans {pair.rescan.id}")
        context.scene.collection.children.link(coll)
        try:
            ref = object_from_scan(pair.reference, f"reference {pair.reference.id}", coll)
            res = object_from_scan(pair.rescan, f"rescan {pair.rescan.id}", coll)
        except Exception as e:  # noqa: BLE001
            for obj in list(coll.objects):  # leave no half-imported pair behind
                mesh = obj.data
                bpy.data.objects.remove(obj)
                bpy.data.meshes.remove(mesh)
            bpy.data.collections.remove(coll)
            return _report_failure(self, "Import", e)
        settings = context.scene.scan_changes
        settings.reference, settings.rescan = ref, res
        n_frames = 0 if pair.rescan.frames is None else len(pair.rescan.frames)
        self.report(
            {"INFO"},
            f"Imported {ref.name} ({pair.reference.n_vertices} vertices) and "
            f"{res.name} ({pair.rescan.n_vertices} vertices, {n_frames} frames)",
        )
        return {"FINISHED"}


class SCANCHANGES_OT_detect(bpy.types.Operator):
    """Find added, removed and moved objects between the reference and the rescan"""

    bl_idname = "scan_changes.detect"
    bl_label = "Detect changes"
    # Not REGISTER: Repeat Last, Repeat History and Adjust Last Operation re-run only
    # registered operators, through the blocking execute (as for render.render and
    # object.bake). One undo step all the same.
    bl_options = {"UNDO"}

    _running = False  # one run at a time (class-wide)
    TIMER = 0.1  # seconds between the modal timer's polls

    @classmethod
    def poll(cls, context):
        from .detection_run import BackgroundRun

        s = getattr(context.scene, "scan_changes", None)
        return (
            not cls._running
            and not BackgroundRun.busy()
            and s is not None
            and s.reference is not None
            and s.rescan is not None
        )

    def _start(self, context):
        from .detection_run import DetectionRun

        self._run = DetectionRun(context)

    def _finish(self, context) -> set:
        run = self._run
        try:
            run.finish(context)
        except Exception as e:  # noqa: BLE001
            return _report_failure(self, "Detect changes", e)
        for msg in run.messages:
            self.report({"INFO"}, msg)
        self.report({"INFO"}, f"Scan Changes: {run.summary()}")
        return {"FINISHED"}

    def execute(self, context):
        """Blocking run (background mode, scripts): progress lines go to the console."""
        try:
            self._start(context)
        except Exception as e:  # noqa: BLE001
            return _report_failure(self, "Detect changes", e)
        try:
            last = None
            while self._run.step():
                if self._run.stage != last:
                    last = self._run.stage
                    print(f"Scan Changes: {last} ({self._run.progress:.0%})", flush=True)
        except Exception as e:  # noqa: BLE001
            self._run.cancel()  # let the pipeline's renderers remove their scenes now
            return _report_failure(self, "Detect changes", e)
        return self._finish(context)

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        try:
            self._start(context)
        except Exception as e:  # noqa: BLE001
            return _report_failure(self, "Detect changes", e)
        self._begin_modal(context)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _begin_modal(self, context):
        from .detection_run import BackgroundRun

        self._bg = BackgroundRun(self._run).start()
        # No progress_begin: it turns the cursor into a progress counter, which would say
        # "wait" while Blender stays usable; the panel and the status bar show progress.
        self._timer = context.window_manager.event_timer_add(self.TIMER, window=context.window)
        type(self)._running = True
        self._status(context)

    def _status(self, context):
        run = self._run
        if context.workspace is not None:
            context.workspace.status_text_set(f"Scan Changes: {run.stage} {run.progress:.0%}   (Esc to cancel)")
        _redraw_panels(context)

    def _end_modal(self, context):
        wm = context.window_manager
        if getattr(self, "_timer", None) is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        if context.workspace is not None:
            context.workspace.status_text_set(None)
        type(self)._running = False
        _redraw_panels(context)

    def modal(self, context, event):
        """Only polls: the pipeline runs in a background process (see ui/detection_run.py)."""
        bg = self._bg
        if event.type == "ESC" and event.value == "PRESS":
            bg.cancel("cancelled")
        elif event.type != "TIMER" and not bg.cancelled:
            return {"PASS_THROUGH"}  # the viewport stays usable during a run
        state = bg.tick()
        if state == "running":
            self._status(context)
            return {"RUNNING_MODAL"}
        self._end_modal(context)
        if state == "cancelled":
            self.report({"WARNING"}, f"Detect changes {bg.cancel_reason}; nothing was changed")
            return {"CANCELLED"}
        if state == "failed":
            return _report_failure(self, "Detect changes", bg.error)
        return self._finish(context)

    def cancel(self, context):
        """Blender ends the operator (file closed, add-on disabled): stop the pipeline."""
        self._bg.cancel("stopped")
        self._end_modal(context)


class SCANCHANGES_OT_cancel(bpy.types.Operator):
    """Stop the running detection; the scene stays as it was"""

    bl_idname = "scan_changes.cancel"
    bl_label = "Cancel"
    bl_options = {"INTERNAL"}

    @classmethod
    def poll(cls, context):
        from .detection_run import BackgroundRun

        return BackgroundRun.active is not None

    def execute(self, context):
        from .detection_run import BackgroundRun

        run = BackgroundRun.active
        if run is None:
            return {"CANCELLED"}
        run.cancel("cancelled")  # Detect's modal timer reports it and ends
        return {"FINISHED"}


def _redraw_panels(context):
    screen = context.screen
    for area in screen.areas if screen is not None else ():
        if area.type == "VIEW_3D":
            area.tag_redraw()


class SCANCHANGES_OT_clear(bpy.types.Operator):
    """Remove the change objects and the result attributes (the scans stay as imported)"""

    bl_idname = "scan_changes.clear"
    bl_label = "Clear results"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from ..blender.scene_results import clear_results

        s = context.scene.scan_changes
        s.min_confidence_value = s.min_confidence  # the slider keeps its place
        clear_results(context.scene)  # this scene's result only
        s.results.clear()
        s.results_index = -1
        s.summary = ""
        return {"FINISHED"}


class SCANCHANGES_OT_list_results(bpy.types.Operator):
    """List the changes this scene holds (a file saved by the command line's --save-blend)"""

    bl_idname = "scan_changes.list_results"
    bl_label = "List changes"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        from ..blender.scene_results import change_objects

        return bool(change_objects(context.scene))

    def execute(self, context):
        from .detection_run import fill_results_list

        fill_results_list(context.scene)
        return {"FINISHED"}


class SCANCHANGES_OT_export(bpy.types.Operator):
    """Export the changed objects the confidence slider shows as glTF (one GLB each, or one file)"""

    bl_idname = "scan_changes.export"
    bl_label = "Export changed objects (glTF)"

    directory: StringProperty(name="Folder", subtype="DIR_PATH")
    combined: BoolProperty(
        name="One combined file", default=False, description="changes.glb with every object instead of one file each"
    )
    replace: BoolProperty(
        name="Replace existing files",
        default=False,
        description="Overwrite files of the same names in the folder (other files there are never touched)",
    )
    filter_folder: BoolProperty(default=True, options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        from ..blender.scene_results import change_objects

        return bool(change_objects(context.scene))

    def invoke(self, context, event):
        settings = context.scene.scan_changes
        self.combined = settings.export_mode == "COMBINED"
        self.replace = settings.export_replace
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        from ..blender.export import export_changes
        from ..blender.scene_results import shown_change_objects

        try:
            if not self.directory:
                raise InputError(None, "choose a folder to export to")
            shown = shown_change_objects(context.scene)  # what the slider shows
            if not shown:
                raise InputError(
                    None,
                    f"no change reaches the confidence "
                    f"{context.scene.scan_changes.min_confidence:.2f}; lower "
                    "the Confidence slider to export some",
                )
            paths = export_changes(shown, self.directory, combined=self.combined, replace=self.replace)
        except Exception as e:  # noqa: BLE001
            return _report_failure(self, "Export", e)
        self.report({"INFO"}, f"Wrote {len(paths)} glTF file(s) to {Path(paths[0]).parent}")
        return {"FINISHED"}


class SCANCHANGES_OT_report(bpy.types.Operator):
    """Render report.png: both scans from above, the changes shown coloured by type"""

    bl_idname = "scan_changes.report"
    bl_label = "Render report picture"

    filepath: StringProperty(name="File", subtype="FILE_PATH", default="report.png")
    width: bpy.props.IntProperty(name="Width", default=1600, min=64, soft_max=4096, subtype="PIXEL")
    filter_glob: StringProperty(default="*.png", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        from ..blender.scene_results import change_objects

        return bool(change_objects(context.scene))

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def check(self, context):
        """The file browser shows the name with ``.png``, as Blender's exporters do."""
        fixed = bpy.path.ensure_ext(self.filepath, ".png") if self.filepath else ""
        if fixed != self.filepath:
            self.filepath = fixed
            return True
        return False

    def execute(self, context):
        """Renders on the UI thread (seconds): the cursor counts the progress meanwhile."""
        from ..blender.report_cycles import render_report, report_path
        from ..blender.scene_results import result_from_scene

        s = context.scene.scan_changes
        wm = context.window_manager
        wm.progress_begin(0, 100)
        try:
            # What the slider shows (the scans' colours are those already).
            result = result_from_scene(s.reference, s.rescan, context.scene).listed_only()
            path = report_path(self.filepath)
            render_report(
                path,
                s.reference,
                s.rescan,
                result,
                width=self.width,
                progress=lambda f: wm.progress_update(int(round(100 * f))),
            )
        except Exception as e:  # noqa: BLE001
            return _report_failure(self, "Report", e)
        finally:
            wm.progress_end()
        self.report({"INFO"}, f"Wrote {path}")
        return {"FINISHED"}


classes = (
    SCANCHANGES_OT_import_pair,
    SCANCHANGES_OT_detect,
    SCANCHANGES_OT_cancel,
    SCANCHANGES_OT_clear,
    SCANCHANGES_OT_list_results,
    SCANCHANGES_OT_export,
    SCANCHANGES_OT_report,
)
