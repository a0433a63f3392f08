"""A detection result inside Blender (DESIGN.md §3, "In Blender").

* On each scan mesh: the POINT attributes ``_change_id`` (INT, -1 = unchanged) and
  ``_change_score`` (FLOAT), and a FLOAT_COLOR POINT attribute ``Changes`` (the type colour
  on changed vertices, a dimmed grey elsewhere) made the active colour attribute. The name
  of the colour attribute that was active before is kept in the mesh's custom property
  :data:`PREVIOUS_COLOR`, which also marks the mesh as holding results. Positions, faces
  and every existing attribute stay bit-identical.
* A collection ``Changes`` with the children ``Added``, ``Removed`` and ``Moved``, holding
  one object per change: its own mesh cut from the scan (the faces whose corners are all in
  the change, positions copied exactly, the scan's colours), with the POINT attributes
  ``_change_id``, ``_change_score`` and ``_scan_index`` (the vertex's index in its scan) and
  the change's fields (``changes.json``) as custom properties.

Every detection of a run is kept, listed or not (issue 24), so the confidence threshold
can change afterwards without running again (:func:`filter_results`, the panel's slider).
What shows is what :meth:`DetectionResult.listed_at` gives at the threshold: the scan
attributes colour and label only the listed objects; an unlisted change object is hidden
(viewport and render, custom property ``listed`` False); a moved place whose other place
is unlisted shows unpaired (its ``type``, ``match``, ``transform``, name and collection
are those shown, the detection's own are kept in ``detected_type``, ``detected_match``,
``detected_transform``). The threshold is stored on the ``Changes`` collection
(:data:`THRESHOLD_PROP`), so a saved file opens as it was shown.

:func:`apply_result` replaces any earlier result of the scene (no duplicates);
:func:`clear_results` removes one and restores the previous active colour attribute.

Each scene keeps its own result (its ``Changes`` collection, which records the two scan
meshes it was computed on). Scenes that share the scan objects share their meshes, and a
mesh holds one set of result attributes: those of the last result applied to it. They
stay while any scene's result still uses the mesh (see :func:`clear_results`).
"""

from __future__ import annotations

import contextlib
import dataclasses

import bpy
import numpy as np

from ..core.colors import linear_to_srgb, srgb_to_linear
from ..core.detection_result import SCANS, TYPES, ChangeObject, DetectionResult
from ..core.errors import InputError
from ..core.output_folder import TYPE_COLORS, change_colors
from .mesh import corner_vertices, positions

CHANGE_ID = "_change_id"
CHANGE_SCORE = "_change_score"
SCAN_INDEX = "_scan_index"
COLOR_ATTRIBUTE = "Changes"
COLLECTION = "Changes"
TYPE_COLLECTIONS = {"added": "Added", "removed": "Removed", "moved": "Moved"}
# Mesh custom property: the colour attribute that was active before results were written.
PREVIOUS_COLOR = "scan_changes_previous_color"
# Collection custom property marking the collections this module made.
OWNED = "scan_changes_owned"
# Object custom property holding a change object's id (marks change objects).
CHANGE_ID_PROP = "change_id"
# Root collection custom properties: the scan meshes its result was computed on.
SCAN_MESH_PROPS = {"reference": "scan_changes_reference_mesh", "rescan": "scan_changes_rescan_mesh"}
# Root collection custom property: the confidence threshold the result is shown at.
THRESHOLD_PROP = "scan_changes_min_confidence"
# Change object custom properties: shown or not, and the detection's own type and pair
# (``type``, ``match``, ``transform`` are what shows: unpaired when the other place is not).
LISTED_PROP = "listed"
DETECTED_TYPE = "detected_type"
DETECTED_MATCH = "detected_match"
DETECTED_TRANSFORM = "detected_transform"


def _owned_collections():
    return [c for c in bpy.data.collections if c.get(OWNED)]


def results_collection(scene=None):
    """The ``Changes`` collection linked in ``scene`` (context scene), or None."""
    scene = scene or bpy.context.scene
    for coll in _owned_collections():
        if coll.get(OWNED) == "root" and coll in scene.collection.children_recursive:
            return coll
    return None


def change_objects(scene=None) -> list:
    """The change objects of ``scene``'s result, sorted by change id."""
    coll = results_collection(scene)
    if coll is None:
        return []
    objs = [o for o in coll.all_objects if CHANGE_ID_PROP in o.keys()]
    return sorted(objs, key=lambda o: int(o[CHANGE_ID_PROP]))


def _scene_roots(scene) -> list:
    """The root ``Changes`` collections linked (at any depth) in ``scene``."""
    return [c for c in _owned_collections() if c.get(OWNED) == "root" and c in scene.collection.children_recursive]


def _root_meshes(root) -> set:
    """The scan meshes the result under ``root`` was computed on."""
    meshes = {root.get(prop) for prop in SCAN_MESH_PROPS.values()}
    if not meshes - {None}:  # a result saved before the meshes were recorded
        sources = {o.get("source") for o in root.all_objects if CHANGE_ID_PROP in o.keys()}
        meshes = {getattr(bpy.data.objects.get(str(name)), "data", None) for name in sources}
    return {m for m in meshes if isinstance(m, bpy.types.Mesh)}


def result_meshes(scene=None) -> list:
    """Meshes that hold result attributes (marked by :data:`PREVIOUS_COLOR`): every such
    mesh of the file, or those of ``scene``'s objects."""
    if scene is None:
        return [m for m in bpy.data.meshes if PREVIOUS_COLOR in m.keys()]
    meshes = {o.data for o in scene.objects if o.type == "MESH"}
    return [m for m in meshes if PREVIOUS_COLOR in m.keys()]


def _remove_result_attributes(mesh) -> None:
    """Remove :data:`CHANGE_ID`, :data:`CHANGE_SCORE` and :data:`COLOR_ATTRIBUTE` from a
    scan mesh (its own data stays)."""
    for name in (CHANGE_ID, CHANGE_SCORE, COLOR_ATTRIBUTE):
        attr = mesh.attributes.get(name)
        if attr is not None:
            mesh.attributes.remove(attr)


def _remove_root(root) -> None:
    """Delete a result: its change objects (and their meshes) and its collections."""
    colls = [c for c in (root, *root.children_recursive) if c.get(OWNED)]
    for coll in colls:
        for obj in list(coll.objects):
            if CHANGE_ID_PROP in obj.keys():
                mesh = obj.data
                bpy.data.objects.remove(obj, do_unlink=True)
                if mesh is not None and mesh.users == 0:
                    bpy.data.meshes.remove(mesh)
    for coll in colls:
        bpy.data.collections.remove(coll)


def clear_results(scene=None) -> None:
    """Remove ``scene``'s result (context scene); other scenes' results stay whole.

    * Its ``Changes`` collection with its change objects and their meshes. A ``Changes``
      collection that other scenes show too (Scene > New > Linked Copy after a run) is
      only unlinked from ``scene``; it stays the other scenes' result. (One that ``scene``
      reaches only through a collection it shares with another scene cannot be taken out
      of ``scene`` alone and is kept.)
    * The result attributes of its scan meshes, restoring their active colour, unless a
      result that remains (of another scene sharing the scan objects) was computed on the
      same mesh: then the mesh keeps the attributes, which belong to whichever of those
      results was applied last, until no result uses it any more. Meshes of ``scene``'s
      objects that hold result attributes no remaining result uses are cleaned too.
    """
    scene = scene or bpy.context.scene
    mine = _scene_roots(scene)
    meshes = set(result_meshes(scene)).union(*(_root_meshes(r) for r in mine))
    for root in mine:
        elsewhere = any(root in s.collection.children_recursive for s in bpy.data.scenes if s != scene)
        if not elsewhere:
            _remove_root(root)
        elif root.name in scene.collection.children:
            scene.collection.children.unlink(root)
    shown = [r for s in bpy.data.scenes for r in _scene_roots(s)]
    used = set().union(*(_root_meshes(r) for r in shown))
    for mesh in meshes - used:
        if mesh.name not in bpy.data.meshes or mesh.get(PREVIOUS_COLOR) is None:
            continue
        _remove_result_attributes(mesh)
        previous = str(mesh[PREVIOUS_COLOR])
        if previous and mesh.color_attributes.get(previous) is not None:
            mesh.color_attributes.active_color_name = previous
        del mesh[PREVIOUS_COLOR]


@contextlib.contextmanager
def original_colors_active(obj):
    """Within the block, ``obj``'s active colour attribute is the scan's own one again
    (not ``Changes``), so readers such as ``scan_from_object`` see the scan's colours."""
    mesh = obj.data
    previous = str(mesh.get(PREVIOUS_COLOR, ""))
    active = mesh.color_attributes.active_color_name
    swap = bool(previous) and mesh.color_attributes.get(previous) is not None
    if swap:
        mesh.color_attributes.active_color_name = previous
    try:
        yield obj
    finally:
        if swap:
            mesh.color_attributes.active_color_name = active


def _check_vertex_count(obj, name: str, n_labels: int):
    n = len(obj.data.vertices)
    if n != n_labels:
        raise InputError(
            None,
            f"{obj.name!r} has {n} vertices but the {name} result labels "
            f"{n_labels}; was the mesh edited after detection?",
        )


def _select_only(view_layer, objects, active) -> None:
    keep = set(objects)
    for o in view_layer.objects:
        if o is not None:  # (objects linked since the view layer last synced read as None)
            o.select_set(o in keep)
    view_layer.objects.active = active


@contextlib.contextmanager
def out_of_edit_mode(objects):
    """Within the block none of ``objects`` is in Edit Mode; afterwards the objects that
    were are in Edit Mode again, with the same active object and selection.

    In Edit Mode a mesh's attributes belong to its edit copy (new ones get no values,
    and leaving Edit Mode overwrites the mesh), so results are written in Object Mode.
    Leaving Edit Mode also stores the edits made in it, so the mesh is what the user
    sees. Every object in Edit Mode in the context view layer leaves it (Blender's
    multi-object editing leaves and enters together).

    Raises
    ------
    InputError
        One of ``objects`` stays in Edit Mode (it is edited in another view layer).
    """
    objects = [o for o in objects if o is not None]
    if not any(o.mode == "EDIT" for o in objects):
        yield
        return
    view_layer = bpy.context.view_layer
    editing = [o for o in view_layer.objects if o is not None and o.mode == "EDIT"]
    active = view_layer.objects.active
    selected = [o for o in view_layer.objects if o is not None and o.select_get()]
    if editing:
        lead = active if active in editing else editing[0]
        with bpy.context.temp_override(active_object=lead, object=lead):
            bpy.ops.object.mode_set(mode="OBJECT")
    try:
        stuck = [o.name for o in objects if o.mode == "EDIT"]
        if stuck:
            raise InputError(None, f"{stuck[0]!r} is in Edit Mode in another view layer; leave Edit Mode there first")
        yield
    finally:
        back = [o for o in editing if o.name in view_layer.objects]
        if back:
            lead = active if active in back else back[0]
            _select_only(view_layer, back, lead)
            bpy.ops.object.mode_set(mode="EDIT")
            _select_only(
                view_layer,
                [o for o in selected if o.name in view_layer.objects],
                active if active is None or active.name in view_layer.objects else lead,
            )


def _base_colors(obj) -> np.ndarray:
    """(n, 3) float32 sRGB colours of the scan's own colour attribute (not ``Changes``)."""
    from .mesh import scan_from_object

    with original_colors_active(obj):
        return scan_from_object(obj, world=False).colors


def _set_point_attribute(mesh, name: str, kind: str, values: np.ndarray):
    attr = mesh.attributes.new(name, kind, "POINT")
    attr.data.foreach_set("value", values.ravel())
    return attr


def _write_scan_attributes(obj, labels: np.ndarray, scores: np.ndarray, types: dict, rgba: np.ndarray = None) -> None:
    """``rgba``: the (n, 4) linear colours of the ``Changes`` attribute, if computed."""
    mesh = obj.data
    if PREVIOUS_COLOR in mesh.keys():  # another scene's result on this (shared) mesh
        previous = str(mesh[PREVIOUS_COLOR])
        _remove_result_attributes(mesh)
    else:
        previous = mesh.color_attributes.active_color_name or ""
    _set_point_attribute(mesh, CHANGE_ID, "INT", labels.astype(np.int32))
    _set_point_attribute(mesh, CHANGE_SCORE, "FLOAT", scores.astype(np.float32))
    if rgba is None:
        rgba = np.ones((len(labels), 4), dtype=np.float32)
        # The change colours are sRGB values, like the scans' colours (see mesh.py), and
        # Blender stores them linear (converted here: writing "color_srgb" is ~70x slower).
        rgba[:, :3] = srgb_to_linear(change_colors(_base_colors(obj), labels, types))
    attr = mesh.color_attributes.new(COLOR_ATTRIBUTE, "FLOAT_COLOR", "POINT")
    attr.data.foreach_set("color", rgba.ravel())
    mesh[PREVIOUS_COLOR] = previous
    mesh.color_attributes.active_color_name = COLOR_ATTRIBUTE


def source_arrays(mesh) -> dict:
    """What :func:`cut_mesh` reads from a scan mesh (bulk copies: milliseconds for a
    million vertices), read once for all its changes."""
    corner_vert = corner_vertices(mesh)
    if len(corner_vert) == 3 * len(mesh.polygons):  # all triangles (slow to read otherwise)
        loop_start = np.arange(0, len(corner_vert), 3, dtype=np.int32)
    else:
        loop_start = np.empty(len(mesh.polygons), dtype=np.int32)
        mesh.polygons.foreach_get("loop_start", loop_start)
    colors = {}
    for src in mesh.color_attributes:
        if src.name == COLOR_ATTRIBUTE and PREVIOUS_COLOR in mesh.keys():
            continue  # the result's own colours are not part of the scan
        values = np.empty(4 * len(src.data), dtype=np.float32)
        src.data.foreach_get("color", values)
        colors[src.name] = (src.data_type, src.domain, values.reshape(-1, 4))
    return {"corner_vert": corner_vert, "loop_start": loop_start, "positions": positions(mesh), "colors": colors}


def _corner_index(arrays: dict) -> dict:
    """Per scan, once (kept in ``arrays``): polygon sizes, each corner's polygon, and the
    corners of each vertex (CSR), so a cut costs what the object touches, not the scan."""
    index = arrays.get("_corner_index")
    if index is None:
        corner_vert, loop_start = arrays["corner_vert"], arrays["loop_start"]
        sizes = np.diff(np.append(loop_start, len(corner_vert))).astype(np.int64)
        order = np.argsort(corner_vert, kind="stable")
        starts = np.searchsorted(corner_vert[order], np.arange(len(arrays["positions"]) + 1))
        index = arrays["_corner_index"] = {
            "sizes": sizes,
            "poly": np.repeat(np.arange(len(loop_start)), sizes),
            "order": order,
            "starts": starts,
        }
    return index


def _ranges(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """``concatenate([arange(s, s + c) for s, c in zip(starts, counts)])``, vectorised."""
    counts = np.asarray(counts, dtype=np.int64)
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    offsets = np.repeat(np.cumsum(counts) - counts, counts)
    return np.repeat(np.asarray(starts, dtype=np.int64), counts) + np.arange(total) - offsets


def _cut(arrays: dict, vertex_indices: np.ndarray) -> dict:
    """The numpy half of :func:`cut_mesh` (no bpy): the new mesh's arrays (the polygons
    whose corners are all in ``vertex_indices``, in the scan's order)."""
    idx = np.asarray(vertex_indices, dtype=np.int64)
    corner_vert, loop_start = arrays["corner_vert"], arrays["loop_start"]
    index = _corner_index(arrays)
    starts = index["starts"]
    touching = np.unique(index["poly"][index["order"][_ranges(starts[idx], starts[idx + 1] - starts[idx])]])
    sizes = index["sizes"][touching]
    corners = _ranges(np.asarray(loop_start, dtype=np.int64)[touching], sizes)
    verts = corner_vert[corners]
    pos = np.minimum(np.searchsorted(idx, verts), max(len(idx) - 1, 0))
    inside = (idx[pos] == verts) if len(idx) else np.zeros(len(verts), dtype=bool)
    if len(touching):
        keep = np.minimum.reduceat(inside.astype(np.int8), np.cumsum(sizes) - sizes) > 0
    else:
        keep = np.zeros(0, dtype=bool)
    corner_keep = np.repeat(keep, sizes)
    kept = sizes[keep]
    return {
        "positions": arrays["positions"][idx],
        "corners": pos[corner_keep].astype(np.int32),
        "starts": np.concatenate([[0], np.cumsum(kept)[:-1]]).astype(np.int32)[: len(kept)],
        "colors": {
            name: (data_type, domain, values[idx if domain == "POINT" else corners[corner_keep]])
            for name, (data_type, domain, values) in arrays["colors"].items()
        },
    }


def _mesh_from_cut(source_mesh, cut: dict, name: str):
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(cut["positions"]))
    mesh.loops.add(len(cut["corners"]))
    # Through the attributes where they exist (Blender 4.x/5.x): bulk copies, far faster.
    pos, corner = mesh.attributes.get("position"), mesh.attributes.get(".corner_vert")
    if pos is not None and pos.data_type == "FLOAT_VECTOR":
        pos.data.foreach_set("vector", cut["positions"].ravel())
    else:
        mesh.vertices.foreach_set("co", cut["positions"].ravel())
    if corner is not None and corner.data_type == "INT" and len(corner.data) == len(cut["corners"]):
        corner.data.foreach_set("value", cut["corners"])
    else:
        mesh.loops.foreach_set("vertex_index", cut["corners"])
    mesh.polygons.add(len(cut["starts"]))
    mesh.polygons.foreach_set("loop_start", cut["starts"])
    mesh.update()
    active = source_mesh.color_attributes.active_color_name
    for cname, (data_type, domain, values) in cut["colors"].items():
        dst = mesh.color_attributes.new(cname, data_type, domain)
        dst.data.foreach_set("color", values.ravel())
    previous = str(source_mesh.get(PREVIOUS_COLOR, "")) or active
    if previous and mesh.color_attributes.get(previous) is not None:
        mesh.color_attributes.active_color_name = previous
        mesh.color_attributes.default_color_name = previous
    return mesh


def cut_mesh(source_mesh, vertex_indices: np.ndarray, name: str, arrays: dict = None):
    """A new mesh made of ``vertex_indices`` of ``source_mesh`` (sorted, unique).

    Keeps the polygons whose corners all lie in the set; vertex ``i`` of the new mesh is
    source vertex ``vertex_indices[i]`` (position copied bit for bit). Colour attributes
    are copied (POINT or CORNER), the active one stays active. ``arrays``: the source's
    :func:`source_arrays`, when several cuts share it. Returns the mesh.
    """
    return _mesh_from_cut(source_mesh, _cut(arrays or source_arrays(source_mesh), vertex_indices), name)


def prepare_result(result: DetectionResult, arrays: dict, colors: dict) -> dict:
    """The numpy half of :func:`apply_result`, for any thread (no bpy).

    ``arrays``: scan -> :func:`source_arrays` of its mesh; ``colors``: scan -> (n, 3)
    sRGB colours of the scan. Pass the returned dict as ``apply_result(prepared=...)``.
    """
    shown = result.listed_only()
    types = {o.id: o.type for o in shown.objects}
    rgba = {}
    for name in SCANS:
        values = np.ones((len(shown.labels[name]), 4), dtype=np.float32)
        values[:, :3] = srgb_to_linear(change_colors(colors[name], np.asarray(shown.labels[name]), types))
        rgba[name] = values
    cuts = {o.id: _cut(arrays[o.scan], np.unique(np.asarray(o.vertex_indices, dtype=np.int64))) for o in result.objects}
    return {"result": result, "rgba": rgba, "cuts": cuts}


def _ensure_collections(scene, scan_objects: dict):
    root = bpy.data.collections.new(COLLECTION)
    root[OWNED] = "root"
    for name, prop in SCAN_MESH_PROPS.items():
        root[prop] = scan_objects[name].data
    scene.collection.children.link(root)
    children = {}
    for typ in TYPES:
        child = bpy.data.collections.new(TYPE_COLLECTIONS[typ])
        child[OWNED] = typ
        root.children.link(child)
        children[typ] = child
    return root, children


def apply_result(
    result: DetectionResult, reference_obj, rescan_obj, scene=None, prepared: dict = None, threshold: float = None
) -> dict:
    """Write ``result`` into Blender, replacing any earlier result.

    Parameters
    ----------
    result : DetectionResult
        Its labels index the vertices of the two objects' meshes (input vertex order).
        Every object becomes a change object; its own ``listed`` flag says whether it
        shows (:meth:`DetectionResult.listed_only` is what the scan attributes hold).
    reference_obj, rescan_obj : bpy.types.Object
        The scan mesh objects the result was computed on.
    scene : bpy.types.Scene, optional
        Where the ``Changes`` collection is linked (context scene by default).
    prepared : dict, optional
        :func:`prepare_result` of ``result``, computed off the main thread: only the bpy
        writes are left here.
    threshold : float, optional
        The confidence the listed flags were set at (the run's ``min_confidence``), stored
        as the result's threshold; by default ``result.params["min_confidence"]`` if there.

    Returns
    -------
    dict change id -> bpy.types.Object (the change objects).

    Everything is checked before the earlier result is removed: a result that does not
    fit the scans raises :class:`InputError` and leaves the earlier one whole. A scan in
    Edit Mode is checked as edited there, written in Object Mode and put back in Edit
    Mode (:func:`out_of_edit_mode`).
    """
    scene = scene or bpy.context.scene
    if prepared is not None and prepared["result"] is not result:
        raise ValueError("prepared is not this result's")
    objs = {"reference": reference_obj, "rescan": rescan_obj}
    for name in SCANS:
        obj = objs[name]
        if obj is None or obj.type != "MESH":
            raise InputError(None, f"the {name} must be a mesh object, not {getattr(obj, 'name', obj)!r}")
    if reference_obj == rescan_obj:
        raise InputError(None, "the reference and the rescan must be two different objects")
    # A scan in Edit Mode (the user went on working during a run): written in Object Mode,
    # checked against the mesh as edited, and nothing is removed before it fits.
    with out_of_edit_mode(objs.values()):
        for name in SCANS:
            _check_vertex_count(objs[name], name, len(result.labels[name]))
        for o in result.objects:
            if o.scan not in objs or o.type not in TYPES:
                raise InputError(None, f"change {o.id} has scan {o.scan!r} / type {o.type!r}")
            if len(o.vertex_indices) and (
                np.min(o.vertex_indices) < 0 or np.max(o.vertex_indices) >= len(result.labels[o.scan])
            ):
                raise InputError(None, f"change {o.id} indexes vertices outside the {o.scan}")
        if threshold is None:
            threshold = (result.params or {}).get("min_confidence")
        return _write_result(result, objs, scene, prepared, threshold)


def _show_object(obj, detected: ChangeObject, shown, children: dict) -> None:
    """Show change object ``obj`` as ``shown`` (its :meth:`~DetectionResult.listed_only`
    version) or hide it (``shown`` None): custom properties, visibility, name, colour
    and type collection."""
    o = shown if shown is not None else detected
    obj[LISTED_PROP] = shown is not None
    obj["type"] = o.type
    if o.match is None:
        for key in ("match", "transform"):
            if key in obj.keys():
                del obj[key]
    else:
        obj["match"] = int(o.match)
        obj["transform"] = [float(x) for x in np.asarray(o.transform).reshape(-1)]
    hidden = shown is None
    if obj.hide_viewport != hidden or obj.hide_render != hidden:
        obj.hide_viewport = obj.hide_render = hidden
    name = f"{o.id:03d}_{o.type}"
    if not obj.name.startswith(name):  # (keeps a ".001" Blender added to a taken name)
        obj.name = name
    obj.color = (*TYPE_COLORS[o.type], 1.0)  # the viewport's "Object" colour mode
    for typ, coll in children.items():
        inside = obj.name in coll.objects
        if typ == o.type and not inside:
            coll.objects.link(obj)
        elif typ != o.type and inside:
            coll.objects.unlink(obj)


def _type_collections(root) -> dict:
    return {str(c[OWNED]): c for c in root.children_recursive if c.get(OWNED) in TYPES}


def _write_result(result: DetectionResult, objs: dict, scene, prepared, threshold) -> dict:
    """:func:`apply_result`'s writes, once everything is checked."""
    clear_results(scene)
    shown = result.listed_only()
    types = {o.id: o.type for o in shown.objects}
    for name in SCANS:
        _write_scan_attributes(
            objs[name],
            np.asarray(shown.labels[name]),
            np.asarray(shown.scores[name]),
            types,
            None if prepared is None else prepared["rgba"][name],
        )
    root, children = _ensure_collections(scene, objs)
    if threshold is not None:
        root[THRESHOLD_PROP] = float(threshold)
    shown_by_id = {o.id: o for o in shown.objects}

    made = {}
    arrays = {}  # per scan, read once for all its changes
    for o in sorted(result.objects, key=lambda o: o.id):
        source = objs[o.scan]
        idx = np.unique(np.asarray(o.vertex_indices, dtype=np.int64))
        name = f"{o.id:03d}_{o.type}"
        if prepared is not None:
            mesh = _mesh_from_cut(source.data, prepared["cuts"][o.id], name)
        else:
            if o.scan not in arrays:
                arrays[o.scan] = source_arrays(source.data)
            mesh = cut_mesh(source.data, idx, name, arrays[o.scan])
        _set_point_attribute(mesh, CHANGE_ID, "INT", np.full(len(idx), o.id, dtype=np.int32))
        _set_point_attribute(mesh, CHANGE_SCORE, "FLOAT", np.asarray(result.scores[o.scan], dtype=np.float32)[idx])
        _set_point_attribute(mesh, SCAN_INDEX, "INT", idx.astype(np.int32))
        obj = bpy.data.objects.new(name, mesh)
        # Same placement as its scan: the cut overlays the scan exactly.
        obj.matrix_world = source.matrix_world.copy()
        # The fields without the vertex list (converting it to Python ints is slow).
        fields = dataclasses.replace(o, vertex_indices=o.vertex_indices[:0]).to_json()
        del fields["vertex_indices"]
        fields["n_vertices"] = len(o.vertex_indices)
        fields[CHANGE_ID_PROP] = fields.pop("id")
        fields["source"] = source.name
        for key, value in fields.items():
            obj[key] = value
        obj[DETECTED_TYPE] = o.type
        if o.match is not None:
            obj[DETECTED_MATCH] = fields["match"]
            obj[DETECTED_TRANSFORM] = fields["transform"]
        _show_object(obj, o, shown_by_id.get(o.id), children)
        made[o.id] = obj
    return made


def result_threshold(scene=None):
    """The confidence threshold ``scene``'s result is shown at, or None (no result, or
    one applied without a threshold)."""
    root = results_collection(scene)
    if root is None or THRESHOLD_PROP not in root.keys():
        return None
    return float(root[THRESHOLD_PROP])


def shown_change_objects(scene=None) -> list:
    """The change objects of ``scene``'s result that show at its threshold."""
    return [o for o in change_objects(scene) if bool(o.get(LISTED_PROP, True))]


def result_scans(scene=None) -> dict:
    """scan name -> the scan object ``scene``'s result was computed on: the object its
    change objects were cut from, else an object of the scene using the recorded mesh.

    Raises
    ------
    InputError
        No result, or a scan object is gone.
    """
    scene = scene or bpy.context.scene
    root = results_collection(scene)
    if root is None:
        raise InputError(None, "there are no results in this scene; run Detect changes first")
    changes = change_objects(scene)
    out = {}
    for name, prop in SCAN_MESH_PROPS.items():
        mesh = root.get(prop)
        sources = [bpy.data.objects.get(str(o.get("source"))) for o in changes if o.get("scan") == name]
        found = [o for o in sources if o is not None and o.type == "MESH" and (mesh is None or o.data == mesh)]
        if not found and mesh is not None:
            found = [o for o in scene.objects if o.type == "MESH" and o.data == mesh]
        if not found:
            raise InputError(None, f"the {name} scan of this result is gone; run Detect changes again")
        out[name] = found[0]
    return out


def filter_results(threshold: float, scene=None) -> DetectionResult:
    """Show ``scene``'s result at confidence ``threshold``, without running again: what
    :meth:`DetectionResult.listed_at` gives (the scan attributes, the change objects'
    visibility, type, pair, name and collection). Returns every detection, listed per
    ``threshold`` (:func:`result_from_scene` afterwards gives the same).

    Nothing is rewritten when the shown objects stay the same.

    Raises
    ------
    InputError
        No result, or the scans no longer fit it (edited, deleted).
    """
    scene = scene or bpy.context.scene
    threshold = float(min(1.0, max(0.0, threshold)))
    objs = result_scans(scene)
    root = results_collection(scene)
    with out_of_edit_mode(objs.values()):
        full = result_from_scene(objs["reference"], objs["rescan"], scene).with_threshold(threshold)
        shown = full.listed_only()
        shown_by_id = {o.id: o for o in shown.objects}
        changes = {int(c[CHANGE_ID_PROP]): c for c in change_objects(scene)}
        before = {cid: (bool(c.get(LISTED_PROP, True)), str(c["type"])) for cid, c in changes.items()}
        after = {o.id: (o.id in shown_by_id, shown_by_id.get(o.id, o).type) for o in full.objects}
        if after != before:
            types = {o.id: o.type for o in shown.objects}
            was_listed = [cid for cid, (listed, _) in before.items() if listed]
            changed = [o for o in full.objects if after[o.id] != before.get(o.id)]
            for name in SCANS:
                if not _update_scan_attributes(objs[name], full.labels[name], shown, name, was_listed, changed, types):
                    _write_scan_attributes(objs[name], shown.labels[name], shown.scores[name], types)
            children = _type_collections(root)
            for o in full.objects:
                _show_object(changes[o.id], o, shown_by_id.get(o.id), children)
        root[THRESHOLD_PROP] = threshold
    return full


def _update_scan_attributes(
    obj, labels: np.ndarray, shown: DetectionResult, name: str, was_listed: list, changed: list, types: dict
) -> bool:
    """:func:`filter_results`'s fast path: rewrite a scan's attributes in place, the
    colours only on the vertices of the ``changed`` objects (the slider stays live on
    scans of millions of vertices). The same values as :func:`_write_scan_attributes`.
    False (nothing written) unless the scan shows exactly the earlier state of this result
    (``labels`` with only ``was_listed`` ids) with its own colours in a POINT attribute."""
    mesh = obj.data
    ids_attr, score_attr = mesh.attributes.get(CHANGE_ID), mesh.attributes.get(CHANGE_SCORE)
    color = mesh.color_attributes.get(COLOR_ATTRIBUTE)
    own = mesh.color_attributes.get(str(mesh.get(PREVIOUS_COLOR, "")) or "\0")
    n = len(labels)
    if (
        ids_attr is None
        or score_attr is None
        or color is None
        or own is None
        or own.name == COLOR_ATTRIBUTE
        or own.domain != "POINT"
        or color.domain != "POINT"
        or color.data_type != "FLOAT_COLOR"
        or len(mesh.vertices) != n
    ):
        return False
    current = np.empty(n, dtype=np.int32)
    ids_attr.data.foreach_get("value", current)
    if not np.array_equal(current, np.where(np.isin(labels, was_listed), labels, -1)):
        return False  # another result's attributes (a scene sharing the mesh)
    ids_attr.data.foreach_set("value", shown.labels[name].astype(np.int32))
    score_attr.data.foreach_set("value", shown.scores[name].astype(np.float32))
    mine = [np.asarray(o.vertex_indices, dtype=np.int64) for o in changed if o.scan == name]
    if not mine:
        return True
    touched = np.concatenate(mine)
    rgba = np.empty(4 * n, dtype=np.float32)
    color.data.foreach_get("color", rgba)
    rgba = rgba.reshape(-1, 4)
    base = np.empty(4 * n, dtype=np.float32)
    own.data.foreach_get("color", base)  # linear, as read_mesh reads it
    base = linear_to_srgb(base.reshape(-1, 4)[touched, :3]).astype(np.float32)
    rgba[touched, :3] = srgb_to_linear(change_colors(base, shown.labels[name][touched], types))
    rgba[touched, 3] = 1.0
    color.data.foreach_set("color", rgba.ravel())
    return True


def _read_point_attribute(mesh, name: str, dtype) -> np.ndarray:
    attr = mesh.attributes.get(name)
    if attr is None or attr.domain != "POINT":
        raise InputError(None, f"{mesh.name!r} has no {name} attribute; run Detect changes first")
    out = np.empty(len(attr.data), dtype=dtype)
    attr.data.foreach_get("value", out)
    return out


def result_from_scene(reference_obj, rescan_obj, scene=None) -> DetectionResult:
    """The result in Blender, read back from the change objects: every detection, listed
    as the scene shows it (its threshold: :func:`filter_results`).

    The inverse of :func:`apply_result`: ids, the detections' own types, matches and
    transforms, vertex indices, scores, boxes, evidence and the listed flags; ``labels``
    and ``scores`` hold every detection (``.listed_only()`` is what the scan attributes
    show). ``params`` and ``timings`` are not stored in the scene. The scan ids are the
    objects' names.

    Raises
    ------
    InputError
        A scan holds no result attributes, or the change objects were not cut from it.
    """
    objs = {"reference": reference_obj, "rescan": rescan_obj}
    labels, scores = {}, {}
    for name, obj in objs.items():
        if obj is None or obj.type != "MESH":
            raise InputError(None, f"the {name} must be a mesh object")
        n = len(_read_point_attribute(obj.data, CHANGE_ID, np.int32))  # it holds a result
        labels[name] = np.full(n, -1, dtype=np.int32)
        scores[name] = np.zeros(n, dtype=np.float32)
    objects = []
    for obj in change_objects(scene):
        scan = str(obj["scan"])
        if scan not in objs or obj.get("source") != objs[scan].name:
            raise InputError(
                None,
                f"change object {obj.name!r} was cut from {obj.get('source')!r}, "
                "not from the chosen scans; run Detect changes again",
            )
        idx = _read_point_attribute(obj.data, SCAN_INDEX, np.int32).astype(np.int64)
        if len(idx) and (idx.min() < 0 or idx.max() >= len(labels[scan])):
            raise InputError(
                None,
                f"change object {obj.name!r} indexes vertices outside "
                f"{objs[scan].name!r}; was the mesh edited after detection?",
            )
        keys = obj.keys()
        cid = int(obj[CHANGE_ID_PROP])
        labels[scan][idx] = cid
        scores[scan][idx] = _read_point_attribute(obj.data, CHANGE_SCORE, np.float32)
        # The detection's own pair (``match`` / ``transform`` are what shows; a result
        # written before the detected_* properties shows its detection).
        detected = DETECTED_TYPE in keys
        match = obj.get(DETECTED_MATCH if detected else "match")
        transform = obj.get(DETECTED_TRANSFORM if detected else "transform")
        evidence = obj.get("evidence")
        objects.append(
            ChangeObject(
                id=cid,
                scan=scan,
                type=str(obj.get(DETECTED_TYPE, obj["type"])),
                vertex_indices=idx,
                score=float(obj["score"]),
                bbox_min=np.array(obj["bbox_min"], dtype=np.float64),
                bbox_max=np.array(obj["bbox_max"], dtype=np.float64),
                centroid=np.array(obj["centroid"], dtype=np.float64),
                match=None if match is None else int(match),
                transform=None if transform is None else np.array(transform, dtype=np.float64).reshape(4, 4),
                evidence=None if evidence is None else dict(evidence.to_dict()),
                listed=bool(obj.get(LISTED_PROP, True)),
            )
        )
    return DetectionResult(reference_obj.name, rescan_obj.name, objects, labels, scores)


def save_results_blend(path, reference, rescan, result: DetectionResult) -> None:
    """Write a .blend holding both scans (from :class:`Scan` arrays) with ``result`` applied:
    every detection, shown as the run listed them, at the run's ``min_confidence``
    (``result.params``), so the file opens as the outputs show it and its confidence
    slider can filter it.

    For the headless CLI (``--save-blend``): the objects it creates are removed again
    afterwards, so several pairs can be saved in one session.
    """
    from pathlib import Path

    from .mesh import object_from_scan

    scene = bpy.context.scene
    coll = bpy.data.collections.new("Scans")
    scene.collection.children.link(coll)
    ref_obj = object_from_scan(reference, f"reference {reference.id}", coll)
    res_obj = object_from_scan(rescan, f"rescan {rescan.id}", coll)
    try:
        apply_result(result, ref_obj, res_obj, scene)
        path = Path(path).resolve()
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise InputError(path.parent, f"cannot create the folder ({e.strerror or e})") from None
        bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True)
    finally:
        clear_results(scene)
        for obj in (ref_obj, res_obj):
            mesh = obj.data
            bpy.data.objects.remove(obj, do_unlink=True)
            bpy.data.meshes.remove(mesh)
        bpy.data.collections.remove(coll)
