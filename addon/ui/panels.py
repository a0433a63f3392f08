"""The "Scan Changes" tab of the 3D View sidebar: inputs, parameters, Detect, results."""

import bpy

from ..blender.mesh import FRAMES_PROPERTY
from ..blender.scene_results import change_objects
from .preferences import get_preferences
from .properties import PARAMETERS_PANEL_FIELDS

_TYPE_ICONS = {"added": "ADD", "removed": "REMOVE", "moved": "ARROW_LEFTRIGHT"}


class SCANCHANGES_UL_results(bpy.types.UIList):
    """Changed objects: id and type, size, score. Clicking one selects and frames it.
    Rows below the confidence slider are not shown (:meth:`filter_items`)."""

    def filter_items(self, context, data, propname):
        """Only the rows the confidence threshold lists (``item.listed``), and of those the
        ones the list's own name filter keeps (it matches the type)."""
        items = getattr(data, propname)
        flags = [self.bitflag_filter_item if item.listed else 0 for item in items]
        if self.filter_name:
            by_name = bpy.types.UI_UL_list.filter_items_by_name(
                self.filter_name, self.bitflag_filter_item, items, "change_type"
            )
            flags = [a & b for a, b in zip(flags, by_name)]
        return flags, []

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0):
        row = layout.row(align=True)
        row.label(text=f"{item.change_id}  {item.change_type}", icon=_TYPE_ICONS.get(item.change_type, "DOT"))
        sx, sy, sz = item.size
        row.label(text=f"{sx:.2f} x {sy:.2f} x {sz:.2f} m")
        row.label(text=f"{item.score:.2f}")


class _Panel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Scan Changes"


class SCANCHANGES_PT_main(_Panel, bpy.types.Panel):
    bl_label = "Scan Changes"

    def draw(self, context):
        s = context.scene.scan_changes
        layout = self.layout
        layout.operator("scan_changes.import_pair", icon="IMPORT")

        col = layout.column()
        col.prop(s, "reference")
        col.prop(s, "rescan")
        col.prop(s, "pose_source")
        if s.pose_source == "FILE":
            col.prop(s, "frames_path")
        elif s.pose_source in ("SCAN", "BOTH") and s.rescan is not None and FRAMES_PROPERTY not in s.rescan.keys():
            col.label(text="The rescan has no frames: automatic viewpoints", icon="INFO")
        col.prop(s, "method")
        if s.method != "c2c":
            col.prop(s, "segmenter")
            if s.segmenter == "sam":
                col.prop(s, "sam_mode")
                prefs = get_preferences(context)
                if prefs is None or not (prefs.sam_encoder and prefs.sam_decoder):
                    col.label(text="Set the SAM model files in the add-on preferences", icon="ERROR")
            col.prop(s, "renderer")

        layout.separator()
        from .detection_run import BackgroundRun

        active = BackgroundRun.active
        if active is not None:  # a run in progress: its stage, overall progress, Cancel
            text = f"{active.run.stage} {active.run.progress:.0%}  (Esc cancels)"
            row = layout.row(align=True)
            if hasattr(row, "progress"):  # Blender 4.0+
                row.progress(factor=active.run.progress, type="BAR", text=text)
            else:
                row.label(text=text, icon="TIME")
            row.operator("scan_changes.cancel", text="Cancel", icon="CANCEL")
        else:
            layout.operator("scan_changes.detect", icon="VIEWZOOM")
        if s.summary:
            layout.label(text=s.summary)


class SCANCHANGES_PT_parameters(_Panel, bpy.types.Panel):
    bl_label = "Parameters"
    bl_parent_id = "SCANCHANGES_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        s = context.scene.scan_changes
        col = self.layout.column()
        col.use_property_split = True
        for name in PARAMETERS_PANEL_FIELDS:
            col.prop(s, name)


class SCANCHANGES_PT_results(_Panel, bpy.types.Panel):
    bl_label = "Changed objects"
    bl_parent_id = "SCANCHANGES_PT_main"

    def draw(self, context):
        s = context.scene.scan_changes
        layout = self.layout
        layout.prop(s, "min_confidence", slider=True)
        if not s.results and change_objects(context.scene):  # a file saved by the CLI
            layout.operator("scan_changes.list_results", icon="FILE_REFRESH")
        layout.template_list("SCANCHANGES_UL_results", "", s, "results", s, "results_index", rows=4)
        layout.prop(s, "export_mode", text="")
        layout.prop(s, "export_replace")
        layout.operator("scan_changes.export", icon="EXPORT")
        row = layout.row(align=True)
        row.operator("scan_changes.report", icon="RENDER_STILL")
        row.operator("scan_changes.clear", icon="TRASH")


classes = (SCANCHANGES_UL_results, SCANCHANGES_PT_main, SCANCHANGES_PT_parameters, SCANCHANGES_PT_results)
