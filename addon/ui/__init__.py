"""Blender UI: scene settings, preferences, operators and the sidebar panel.

``register`` registers the classes in dependency order (property groups before the
pointer that uses them, parent panels before children), the ``scan_changes`` command line
(``blender -c scan_changes detect ...``, :mod:`..cli`) and the file-load handler that
cancels a run in progress; ``unregister`` reverses it.
"""

import bpy

from ..blender import register_renderers
from . import operators, panels, preferences, properties

_classes = (*properties.classes, *preferences.classes, *operators.classes, *panels.classes)


def _import_menu_entry(self, context):
    self.layout.operator("scan_changes.import_pair", text="3RScan pair (Scan Changes)")


@bpy.app.handlers.persistent
def _cancel_on_load(*_args):
    from .detection_run import cancel_active_run

    cancel_active_run("cancelled by loading a file")


# Loading a file cancels a run in progress. Undo and redo need nothing: the run works on
# copies of the scans in its own process (its Cycles scenes live there), and its result
# is applied only if both scan objects still exist with their vertex counts.
_HANDLERS = (("load_pre", _cancel_on_load),)


_cli = []  # the handle of the registered command line


def _run_cli(argv) -> int:
    from ..cli import main

    return main(argv)


def register():
    register_renderers()
    if hasattr(bpy.utils, "register_cli_command"):  # `blender -c scan_changes ...` (4.2+)
        from ..cli import COMMAND

        _cli.append(bpy.utils.register_cli_command(COMMAND, _run_cli))
    for name, fn in _HANDLERS:
        getattr(bpy.app.handlers, name).append(fn)
    for cls in _classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.scan_changes = bpy.props.PointerProperty(type=properties.ScanChangesSettings)
    bpy.types.TOPBAR_MT_file_import.append(_import_menu_entry)


def unregister():
    from .detection_run import cancel_active_run

    cancel_active_run("stopped: the add-on was disabled")
    while _cli:
        bpy.utils.unregister_cli_command(_cli.pop())
    for name, fn in _HANDLERS:
        handlers = getattr(bpy.app.handlers, name)
        if fn in handlers:
            handlers.remove(fn)
    bpy.types.TOPBAR_MT_file_import.remove(_import_menu_entry)
    del bpy.types.Scene.scan_changes
    for cls in reversed(_classes):
        bpy.utils.unregister_class(cls)
