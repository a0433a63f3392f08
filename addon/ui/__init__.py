"""Blender UI: scene settings, preferences, operators and the sidebar panel.

``register`` registers the classes in dependency order (property groups before the
pointer that uses them, parent panels before children); ``unregister`` reverses it.
"""
import bpy

from ..blender import register_renderers
from . import operators, panels, preferences, properties

_classes = (*properties.classes, *preferences.classes, *operators.classes, *panels.classes)


def _import_menu_entry(self, context):
    self.layout.operator("scan_changes.import_pair", text="3RScan pair (Scan Changes)")


def register():
    register_renderers()
    for cls in _classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.scan_changes = bpy.props.PointerProperty(type=properties.ScanChangesSettings)
    bpy.types.TOPBAR_MT_file_import.append(_import_menu_entry)


def unregister():
    bpy.types.TOPBAR_MT_file_import.remove(_import_menu_entry)
    del bpy.types.Scene.scan_changes
    for cls in reversed(_classes):
        bpy.utils.unregister_class(cls)
