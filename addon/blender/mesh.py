"""The bridge between :class:`~addon.core.scan.Scan` arrays and Blender mesh objects.

* :func:`object_from_scan` builds a mesh object with bulk ``foreach_set`` calls (about
  0.5 s for 500k vertices; ``from_pydata`` is ~8x slower), keeping the vertex order.
* :func:`scan_from_object` reads a mesh object back as a Scan (vertex order kept).
* :func:`frames_to_json` / :func:`frames_from_json` store a scan's posed frames as the
  object's custom property :data:`FRAMES_PROPERTY` (a JSON string, so it survives
  .blend files); these two do not need bpy.

Colours: ``Scan.colors`` hold the values as stored in the scan's file (sRGB-encoded,
like the 8-bit colours of a PLY). Blender's colour attributes hold linear values and
display them through the view transform, so the colours are converted with the sRGB
transfer function (:func:`srgb_to_linear` on the way in, :func:`linear_to_srgb` on the
way out; what Blender's own PLY importer does by default). The mesh then looks right in
the viewport and ``scan_from_object`` returns the original values to ~1e-7 (Blender's own
``color_srgb`` accessor uses a faster approximation, off by up to 1e-4).

bpy is imported inside the functions that need it, so this module imports without it.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Optional

import numpy as np

from ..core.colors import linear_to_srgb, srgb_to_linear
from ..core.errors import InputError
from ..core.geometry import is_rigid
from ..core.scan import Frames, Intrinsics, Scan

if TYPE_CHECKING:  # pragma: no cover - typing only
    import bpy

FRAMES_PROPERTY = "scan_changes_frames"


def positions(mesh) -> np.ndarray:
    """(n, 3) float32 vertex positions exactly as stored (the ``position`` attribute: one
    bulk copy, ~50x faster than ``vertices.foreach_get("co")``)."""
    out = np.empty(3 * len(mesh.vertices), dtype=np.float32)
    attr = mesh.attributes.get("position")
    if attr is not None and attr.data_type == "FLOAT_VECTOR" and attr.domain == "POINT":
        attr.data.foreach_get("vector", out)
    else:
        mesh.vertices.foreach_get("co", out)
    return out.reshape(-1, 3)


def corner_vertices(mesh) -> np.ndarray:
    """(L,) int32 vertex index of each face corner (the ``.corner_vert`` attribute of
    Blender 4.x/5.x: ~75x faster than ``loops.foreach_get("vertex_index")``)."""
    out = np.empty(len(mesh.loops), dtype=np.int32)
    attr = mesh.attributes.get(".corner_vert")
    if attr is not None and attr.data_type == "INT" and len(attr.data) == len(out):
        attr.data.foreach_get("value", out)
    else:
        mesh.loops.foreach_get("vertex_index", out)
    return out


def _intrinsics_dict(intr: Intrinsics) -> dict:
    return {"fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy, "width": intr.width, "height": intr.height}


def _intrinsics_from(d, where: str) -> Intrinsics:
    try:
        return Intrinsics(
            fx=float(d["fx"]),
            fy=float(d["fy"]),
            cx=float(d["cx"]),
            cy=float(d["cy"]),
            width=int(d["width"]),
            height=int(d["height"]),
        )
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(where, f"frames JSON has bad intrinsics ({e!r})") from e


def frames_to_json(frames: Frames) -> str:
    """``frames`` as a JSON string.

    The layout extends the ``frames.json`` input contract (DESIGN.md §2):
    ``{"intrinsics": {fx, fy, cx, cy, width, height}, "frames": [{"pose": 16 floats
    row-major camera-to-world OpenCV, "color": path?, "depth": path?, "name": str}],
    "depth_intrinsics": {...}?, "depth_shift": float}``.
    """
    out_frames = []
    for i, pose in enumerate(frames.poses):
        item = {"pose": [float(x) for x in np.asarray(pose).ravel()], "name": frames.names[i]}
        if frames.color_paths is not None:
            item["color"] = frames.color_paths[i]
        if frames.depth_paths is not None:
            item["depth"] = frames.depth_paths[i]
        out_frames.append(item)
    doc = {
        "intrinsics": _intrinsics_dict(frames.intrinsics),
        "frames": out_frames,
        "depth_shift": float(frames.depth_shift),
    }
    if frames.depth_intrinsics is not None:
        doc["depth_intrinsics"] = _intrinsics_dict(frames.depth_intrinsics)
    return json.dumps(doc)


def frames_from_json(text: str, where: str = FRAMES_PROPERTY) -> Frames:
    """The :class:`Frames` stored by :func:`frames_to_json`.

    ``where`` names the source in error messages. Raises :class:`InputError` for text
    that is not such a JSON document, or whose poses are not 16 finite numbers.
    """
    try:
        doc = json.loads(text)
        items = doc["frames"]
        intr = _intrinsics_from(doc["intrinsics"], where)
    except (ValueError, KeyError, TypeError) as e:
        raise InputError(where, f"not a frames JSON document ({e!r})") from e
    try:
        poses = np.array([item["pose"] for item in items], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(where, f"frames JSON has a bad pose ({e!r})") from e
    if poses.size and (poses.shape[1:] != (16,) or not np.isfinite(poses).all()):
        raise InputError(where, "frames JSON poses must be 16 finite numbers each")

    def paths(key):
        present = [key in item for item in items]
        if not any(present):
            return None
        if not all(present):
            raise InputError(where, f"frames JSON gives {key!r} for some frames only")
        return [item[key] for item in items]

    names = [item.get("name", f"frame-{i:06d}") for i, item in enumerate(items)]
    depth_intr = doc.get("depth_intrinsics")
    return Frames(
        intrinsics=intr,
        poses=poses.reshape(-1, 4, 4),
        color_paths=paths("color"),
        depth_paths=paths("depth"),
        depth_intrinsics=None if depth_intr is None else _intrinsics_from(depth_intr, where),
        depth_shift=float(doc.get("depth_shift", 1000.0)),
        names=names,
    )


def object_from_scan(scan: Scan, name: str, collection=None, color_attribute: str = "Col") -> "bpy.types.Object":
    """A new mesh object holding ``scan``'s triangles, vertex order unchanged.

    Parameters
    ----------
    scan : Scan
        Vertices (n, 3) metres, faces (m, 3), colours (n, 3) in [0, 1].
    name : str
        Name of the new object and its mesh (Blender may append ``.001``).
    collection : bpy.types.Collection, optional
        Where to link the object; the context scene's collection when omitted.
    color_attribute : str
        Name of the FLOAT_COLOR POINT attribute holding ``scan.colors``; it becomes the
        active and the render colour attribute.

    The frames (if any) are stored in the custom property :data:`FRAMES_PROPERTY`.
    """
    import bpy

    where = scan.path or scan.id
    faces = np.asarray(scan.faces)
    if len(faces) and (faces.min() < 0 or faces.max() >= scan.n_vertices):
        raise InputError(where, f"a face index is outside the {scan.n_vertices} vertices")
    if len(scan.colors) != scan.n_vertices:
        raise InputError(where, f"{len(scan.colors)} colours for {scan.n_vertices} vertices")

    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(scan.n_vertices)
    mesh.vertices.foreach_set("co", scan.vertices.astype(np.float32).ravel())
    mesh.loops.add(3 * len(faces))
    mesh.loops.foreach_set("vertex_index", faces.astype(np.int32).ravel())
    mesh.polygons.add(len(faces))
    # Polygon sizes follow from the start offsets (loop_total is derived, read-only).
    mesh.polygons.foreach_set("loop_start", np.arange(0, 3 * len(faces), 3, dtype=np.int32))
    mesh.update()

    attr = mesh.color_attributes.new(color_attribute, "FLOAT_COLOR", "POINT")
    rgba = np.ones((scan.n_vertices, 4), dtype=np.float32)
    rgba[:, :3] = srgb_to_linear(scan.colors)
    attr.data.foreach_set("color", rgba.ravel())
    mesh.color_attributes.active_color_name = attr.name
    mesh.color_attributes.default_color_name = attr.name

    obj = bpy.data.objects.new(name, mesh)
    if scan.frames is not None:
        obj[FRAMES_PROPERTY] = frames_to_json(scan.frames)
    (collection if collection is not None else bpy.context.scene.collection).objects.link(obj)
    return obj


def scan_from_object(obj: "bpy.types.Object", scan_id: Optional[str] = None, world: bool = True) -> Scan:
    """The mesh of ``obj`` as a :class:`Scan`, vertex order unchanged.

    Parameters
    ----------
    obj : bpy.types.Object
        A mesh object. Its mesh data is read as stored (modifiers are not applied, so
        vertex indices match the mesh's own).
    scan_id : str, optional
        The Scan's id; the object's name when omitted.
    world : bool
        Map vertices (and stored frame poses) by ``obj.matrix_world`` into world space
        (:class:`InputError` if frames are stored and that matrix is not rigid).

    Returns
    -------
    Scan with vertices (n, 3) float64, faces (m, 3) triangulated with Blender's loop
    triangles (polygon order kept), colours (n, 3) float32 from the active colour
    attribute (POINT, or CORNER averaged per vertex; grey 0.5 without one), and frames
    from :data:`FRAMES_PROPERTY` when present.
    """
    return scan_from_raw(read_mesh(obj), scan_id=scan_id, world=world)


def read_mesh(obj: "bpy.types.Object") -> dict:
    """The bpy half of :func:`scan_from_object`: bulk copies of what it needs (a few
    milliseconds for a million vertices); :func:`scan_from_raw` does the rest anywhere."""
    if obj is None or obj.type != "MESH":
        raise InputError(None, f"{getattr(obj, 'name', obj)!r} is not a mesh object")
    mesh = obj.data
    corner_vertex = corner_vertices(mesh)
    if len(mesh.loops) == 3 * len(mesh.polygons):  # every polygon a triangle: the corners
        tris = corner_vertex
    else:
        mesh.calc_loop_triangles()
        tris = np.empty(3 * len(mesh.loop_triangles), dtype=np.int32)
        mesh.loop_triangles.foreach_get("vertices", tris)
    rgba, domain = None, None
    attr = mesh.color_attributes.active_color
    if attr is not None and attr.domain in ("POINT", "CORNER"):
        rgba = np.empty(4 * len(attr.data), dtype=np.float32)
        attr.data.foreach_get("color", rgba)  # linear, also for BYTE_COLOR attributes
        domain = attr.domain
    return {
        "name": obj.name,
        "positions": positions(mesh),
        "corner_vertex": corner_vertex,
        "tris": tris,
        "rgba": rgba,
        "color_domain": domain,
        "frames": str(obj[FRAMES_PROPERTY]) if FRAMES_PROPERTY in obj.keys() else None,
        "matrix": np.array(obj.matrix_world, dtype=np.float64),
    }


def scan_from_raw(raw: dict, scan_id: Optional[str] = None, world: bool = True) -> Scan:
    """:func:`scan_from_object` from :func:`read_mesh`'s arrays (no bpy; any thread)."""
    vertices = raw["positions"].astype(np.float64)
    n = len(vertices)
    colors = np.full((n, 3), 0.5, dtype=np.float32)
    if raw["rgba"] is not None:
        rgb = linear_to_srgb(raw["rgba"].reshape(-1, 4)[:, :3]).astype(np.float32)
        if raw["color_domain"] == "POINT":
            colors = rgb
        else:  # one colour per face corner: average the corners of each vertex
            corner_vertex = raw["corner_vertex"]
            count = np.bincount(corner_vertex, minlength=n)
            used = count > 0
            for c in range(3):
                total = np.bincount(corner_vertex, weights=rgb[:, c], minlength=n)
                colors[used, c] = total[used] / count[used]
    frames = None
    if raw["frames"] is not None:
        frames = frames_from_json(raw["frames"], f"{raw['name']}[{FRAMES_PROPERTY}]")
    scan = Scan(
        id=scan_id or raw["name"], vertices=vertices, faces=raw["tris"].reshape(-1, 3), colors=colors, frames=frames
    )
    matrix = raw["matrix"]
    if world and not np.array_equal(matrix, np.eye(4)):
        if frames is not None and not is_rigid(matrix):
            raise InputError(
                None,
                f"object {raw['name']!r} is scaled or sheared: its stored "
                "camera poses cannot follow it (apply the scale first)",
            )
        scan = scan.transformed(matrix)
    return scan
