"""glTF export of change objects with the project's one GLB writer (:mod:`..core.gltf`).

The CLI writes ``objects/<id>_<type>.glb`` with the same writer, so both give the same
file: Y-up, ``COLOR_0``, the per-vertex ``_CHANGE_ID``, ``_CHANGE_SCORE`` and
``_SCAN_INDEX``, the change's fields as node extras, every vertex of the change (loose
ones in a POINTS primitive). Positions are world space (the object's placement applied).

The data is read straight from each object's mesh, so what is hidden, excluded from the
view layer or unselectable does not matter, the selection is never touched, and Blender's
glTF add-on (and so the user's add-on preferences) is not involved.
"""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np

from ..core.errors import InputError
from ..core.gltf import GlbObject, change_extras, write_glb
from .mesh import corner_vertices, positions
from .scene_results import CHANGE_ID_PROP, CHANGE_SCORE, COLOR_ATTRIBUTE, SCAN_INDEX

COMBINED_NAME = "changes.glb"


def object_file_name(obj) -> str:
    """``<id>_<type>.glb`` as in the output contract (DESIGN.md §3)."""
    return f"{int(obj[CHANGE_ID_PROP])}_{obj['type']}.glb"


def _point_values(mesh, name: str, dtype) -> np.ndarray:
    attr = mesh.attributes.get(name)
    if attr is None or attr.domain != "POINT" or len(attr.data) != len(mesh.vertices):
        raise InputError(None, f"{mesh.name!r} has no {name} vertex attribute; run Detect changes again")
    out = np.empty(len(mesh.vertices), dtype=dtype)
    attr.data.foreach_get("value", out)
    return out


def glb_object(obj) -> GlbObject:
    """A change object's mesh as a :class:`~..core.gltf.GlbObject` (world coordinates).

    The colours are the mesh's colour attribute that is not ``Changes`` (linear).
    """
    mesh = obj.data
    n = len(mesh.vertices)
    m = np.array(obj.matrix_world, dtype=np.float64)
    world = positions(mesh).astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    sizes = np.empty(len(mesh.polygons), np.int32)
    mesh.polygons.foreach_get("loop_total", sizes)
    loops = corner_vertices(mesh)
    # Polygons as triangle fans (scans are triangles already; a quad gives two).
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    n_tri = np.maximum(sizes - 2, 0)
    first = np.repeat(starts, n_tri)
    k = np.arange(int(n_tri.sum())) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri) + 1
    faces = loops[np.stack([first, first + k, first + k + 1], axis=1)].reshape(-1, 3)
    colors = np.ones((n, 3), np.float32)
    color = mesh.color_attributes.active_color
    if color is None or color.name == COLOR_ATTRIBUTE:
        color = next((a for a in mesh.color_attributes if a.name != COLOR_ATTRIBUTE), None)
    if color is not None:
        rgba = np.empty(4 * len(color.data), np.float32)
        color.data.foreach_get("color", rgba)
        rgba = rgba.reshape(-1, 4)[:, :3]
        if color.domain == "POINT":
            colors = rgba
        else:  # corner colours: each vertex takes the colour of one of its corners
            colors[loops] = rgba
    fields = {k: (v.to_list() if hasattr(v, "to_list") else v) for k, v in obj.items()}
    return GlbObject(
        name=f"{int(obj[CHANGE_ID_PROP]):03d}_{obj['type']}",
        vertices=world,
        faces=faces,
        colors=colors,
        change_id=int(obj[CHANGE_ID_PROP]),
        scores=_point_values(mesh, CHANGE_SCORE, np.float32),
        scan_index=_point_values(mesh, SCAN_INDEX, np.int32),
        extras=change_extras(fields),
    )


def export_changes(objects, directory, combined: bool = False, replace: bool = False) -> list:
    """Write change objects as GLB files into ``directory``, as Blender's glTF exporter
    writes into the folder it is given.

    Parameters
    ----------
    objects : list of bpy.types.Object
        Change objects (from :func:`~.scene_results.change_objects`).
    directory : path
        The folder to write into; made (with its parents) when missing. Only the files
        named below are written there, each one atomically (a temporary file beside it,
        flushed, then renamed onto the name: :func:`~..core.output_folder.atomic_file`); nothing
        else in the folder is read, changed or removed, and no list of files is left.
    combined : bool
        One file ``changes.glb`` holding every object, instead of one ``<id>_<type>.glb``
        per object.
    replace : bool
        Overwrite files of those names ("Replace existing files" in the panel). Without
        it a name that is taken is refused before anything is written.

    Returns
    -------
    list of Path, the files written (in ``objects`` order).

    Raises
    ------
    InputError
        No change objects; ``directory`` is a file or cannot be made; a name is taken by
        a folder, or by a file and ``replace`` is off; a file cannot be written (the ones
        before it are complete, it keeps its old content).

    Hidden or excluded objects are written like the others; the scene is not changed.
    """
    objects = [o for o in objects if o is not None]
    if not objects:
        raise InputError(None, "there are no change objects to export; run Detect changes first")
    not_changes = [o.name for o in objects if CHANGE_ID_PROP not in o.keys()]
    if not_changes:
        raise InputError(None, f"not change objects: {', '.join(not_changes)}")
    directory = Path(bpy.path.abspath(str(directory))).resolve()
    if directory.exists() and not directory.is_dir():
        raise InputError(directory, "is not a folder; choose a folder to export to")
    names = [COMBINED_NAME] if combined else [object_file_name(o) for o in objects]
    for name in names:  # every name is checked before anything is written
        target = directory / name
        if target.is_dir():
            raise InputError(
                target, "is a folder, so no file of that name can be written; move it away or choose another folder"
            )
        if (target.exists() or target.is_symlink()) and not replace:
            raise InputError(
                target, 'already exists; tick "Replace existing files" to overwrite it, or choose another folder'
            )
    items = [glb_object(o) for o in objects]  # read everything before writing anything
    groups = [items] if combined else [[item] for item in items]
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(directory, f"cannot create the folder ({e.strerror or e})") from None
    written = []
    for name, group in zip(names, groups):
        try:
            write_glb(directory / name, group)
        except OSError as e:
            raise InputError(
                directory / name,
                f"cannot be written ({e.strerror or e}); {len(written)} of {len(names)} files were written before it",
            ) from None
        written.append(directory / name)
    return written
