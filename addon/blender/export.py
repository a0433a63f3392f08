"""glTF export of change objects with Blender's own exporter (io_scene_gltf2).

Each GLB keeps what a downstream tool needs to map the object back to its scan: the
vertex colours (``COLOR_0``), the custom attributes ``_CHANGE_ID``, ``_CHANGE_SCORE`` and
``_SCAN_INDEX`` (the exporter keeps attributes whose name starts with ``_`` and writes them
upper-case) and the change's fields as node extras. Normals are not written, so the
exporter keeps one glTF vertex per Blender vertex (flat normals would split them), and
vertices that no triangle of the object uses go into a second, POINTS primitive, so every
vertex of the change is in the file. glTF is +Y up: a vertex (x, y, z) is stored as
(x, z, -y).
"""
from __future__ import annotations

from pathlib import Path

import bpy

from ..core.errors import InputError
from ..core.outputs import atomic_dir
from .results import CHANGE_ID_PROP

GLTF_OPTIONS = dict(
    export_format="GLB", use_selection=True, export_vertex_color="ACTIVE",
    export_attributes=True, export_extras=True, export_normals=False,
    export_texcoords=False, export_materials="NONE", export_animations=False,
    export_apply=False, export_yup=True, use_mesh_vertices=True,
)
COMBINED_NAME = "changes.glb"


def object_file_name(obj) -> str:
    """``<id>_<type>.glb`` as in the output contract (DESIGN.md §3)."""
    return f"{int(obj[CHANGE_ID_PROP])}_{obj['type']}.glb"


def _ensure_exporter():
    """Enable Blender's bundled glTF add-on if a user switched it off."""
    if "gltf" not in dir(bpy.ops.export_scene):  # hasattr() is always true on bpy.ops
        import addon_utils

        addon_utils.enable("io_scene_gltf2", default_set=True)
        if "gltf" not in dir(bpy.ops.export_scene):
            raise InputError(None, "the glTF exporter (io_scene_gltf2) cannot be enabled")


def _export_selected(context, objects, filepath: Path) -> None:
    view_layer = context.view_layer
    for o in view_layer.objects:
        o.select_set(False)
    for o in objects:
        o.select_set(True)
    view_layer.objects.active = objects[0]
    result = bpy.ops.export_scene.gltf(filepath=str(filepath), **GLTF_OPTIONS)
    if "FINISHED" not in result or not filepath.is_file():
        raise RuntimeError(f"the glTF exporter did not write {filepath}")


def export_changes(objects, directory, combined: bool = False, context=None,
                   force: bool = False) -> list:
    """Write change objects as GLB files.

    Parameters
    ----------
    objects : list of bpy.types.Object
        Change objects (from :func:`~.results.change_objects`).
    directory : path
        Missing, empty or a previous export (replaced atomically); a folder holding other
        files is refused unless ``force`` (the rules of ``addon.core.outputs.atomic_dir``).
    combined : bool
        One file ``changes.glb`` holding every object, instead of one ``<id>_<type>.glb``
        per object.

    Returns
    -------
    list of Path, the files written (in ``objects`` order).

    The selection and the active object are restored afterwards.
    """
    context = context or bpy.context
    objects = [o for o in objects if o is not None]
    if not objects:
        raise InputError(None, "there are no change objects to export; run Detect changes first")
    not_changes = [o.name for o in objects if CHANGE_ID_PROP not in o.keys()]
    if not_changes:
        raise InputError(None, f"not change objects: {', '.join(not_changes)}")
    directory = Path(bpy.path.abspath(str(directory))).resolve()
    _ensure_exporter()

    view_layer = context.view_layer
    selected = {o.name for o in view_layer.objects if o.select_get()}
    active = view_layer.objects.active
    names = [COMBINED_NAME] if combined else [object_file_name(o) for o in objects]
    try:
        # Written into a temporary folder that then becomes ``directory`` (same rules as
        # the CLI's output folders: nothing the tool did not write is deleted).
        with atomic_dir(directory, "export", force) as tmp:
            for name, group in zip(names, [objects] if combined else [[o] for o in objects]):
                _export_selected(context, group, tmp / name)
    finally:
        for o in view_layer.objects:
            o.select_set(o.name in selected)
        view_layer.objects.active = active
    return [directory / name for name in names]
