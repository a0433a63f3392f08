"""``report.png`` rendered by Blender: both scans seen from above, changes coloured by type.

The reference is drawn on the left, the rescan on the right (same scale, same reference
frame, shifted side by side), each change labelled with its id at its centroid, a title
over each panel and a legend below. Cycles renders it in a temporary scene holding
temporary objects that *share* the scans' meshes (nothing is copied or modified): a view
layer material override emits each mesh's ``Changes`` colour attribute
(:mod:`.scene_results`), so the picture shows exactly what the viewport shows. Text has no such
attribute and comes out black on the white background.

Rooms usually have a ceiling: geometry higher than :data:`CUT_HEIGHT` above the floor
(the 1st percentile of the vertex heights) is cut away by the camera's clip plane.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from ..core.detection_result import SCANS, TYPES, DetectionResult
from ..core.errors import InputError
from ..core.output_folder import TYPE_COLORS, atomic_file
from .scene_results import COLOR_ATTRIBUTE

CUT_HEIGHT = 2.0  # metres above the floor kept in the top view


@dataclass
class ReportLayout:
    """Where the world lands in the picture.

    Attributes
    ----------
    width, height : int
        Picture size, pixels.
    px_per_m : float
        Scale, pixels per metre.
    left, top : float
        World x of the picture's left edge and y of its top edge (metres, after the shift).
    offsets : dict scan -> float
        The shift along x applied to that scan's panel, metres.
    """

    width: int
    height: int
    px_per_m: float
    left: float
    top: float
    offsets: dict = field(default_factory=dict)

    def pixels(self, scan: str, points) -> np.ndarray:
        """(n, 2) float64 (column, row) picture coordinates of (n, 3) or (n, 2) world points
        of ``scan``; pixel ``(c, r)`` covers ``[c, c + 1) x [r, r + 1)``."""
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        col = (p[:, 0] + self.offsets[scan] - self.left) * self.px_per_m
        row = (self.top - p[:, 1]) * self.px_per_m
        return np.stack([col, row], axis=1)


def _world_vertices(obj) -> np.ndarray:
    co = np.empty(3 * len(obj.data.vertices), dtype=np.float32)
    obj.data.vertices.foreach_get("co", co)
    M = np.array(obj.matrix_world, dtype=np.float64)
    return co.reshape(-1, 3).astype(np.float64) @ M[:3, :3].T + M[:3, 3]


def _emission_material():
    mat = bpy.data.materials.new("scan_changes_report")
    if mat.node_tree is None:  # Blender 4.x: node trees are opt-in
        mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    nodes.clear()
    attr = nodes.new("ShaderNodeAttribute")
    attr.attribute_type = "GEOMETRY"
    attr.attribute_name = COLOR_ATTRIBUTE
    emit = nodes.new("ShaderNodeEmission")
    out = nodes.new("ShaderNodeOutputMaterial")
    links.new(attr.outputs["Color"], emit.inputs["Color"])
    links.new(emit.outputs["Emission"], out.inputs["Surface"])
    return mat


def _white_world():
    world = bpy.data.worlds.new("scan_changes_report")
    if world.node_tree is None:
        world.use_nodes = True
    bg = next(n for n in world.node_tree.nodes if n.bl_idname == "ShaderNodeBackground")
    bg.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    bg.inputs["Strength"].default_value = 1.0
    return world


class _Temp:
    """Everything the report creates, removed again in :meth:`remove`."""

    def __init__(self):
        self.ids = []

    def add(self, datablock):
        self.ids.append(datablock)
        return datablock

    def remove(self):
        collections = {
            bpy.types.Object: bpy.data.objects,
            bpy.types.Mesh: bpy.data.meshes,
            bpy.types.Curve: bpy.data.curves,
            bpy.types.Camera: bpy.data.cameras,
            bpy.types.Material: bpy.data.materials,
            bpy.types.World: bpy.data.worlds,
            bpy.types.Scene: bpy.data.scenes,
        }
        for block in reversed(self.ids):  # objects before their data, the scene last
            for kind, store in collections.items():
                if isinstance(block, kind):
                    store.remove(block)
                    break


def _text(temp, scene, body, x, y, z, size, align="CENTER"):
    curve = temp.add(bpy.data.curves.new(f"report_text_{body}", "FONT"))
    curve.body = body
    curve.size = size
    curve.align_x = align
    curve.align_y = "CENTER"
    obj = temp.add(bpy.data.objects.new(curve.name, curve))
    obj.location = (x, y, z)
    scene.collection.objects.link(obj)
    return obj


def _swatch(temp, scene, rgb, x, y, z, size):
    """A square of colour ``rgb`` (sRGB) centred at (x, y, z), via the Changes attribute."""
    mesh = temp.add(bpy.data.meshes.new("report_swatch"))
    h = size / 2
    mesh.from_pydata([(x - h, y - h, z), (x + h, y - h, z), (x + h, y + h, z), (x - h, y + h, z)], [], [(0, 1, 2, 3)])
    attr = mesh.color_attributes.new(COLOR_ATTRIBUTE, "FLOAT_COLOR", "POINT")
    attr.data.foreach_set("color_srgb", np.tile([*rgb, 1.0], 4).astype(np.float32))
    obj = temp.add(bpy.data.objects.new("report_swatch", mesh))
    scene.collection.objects.link(obj)
    return obj


def report_path(path) -> Path:
    """The file :func:`render_report` writes for ``path``: absolute (Blender's ``//`` is
    the .blend's folder), with ``.png`` added unless it ends so (any case)."""
    if not str(path).strip():
        raise InputError(None, "choose a file to write the report picture to")
    path = Path(bpy.path.abspath(str(path))).resolve()
    return path if path.suffix.lower() == ".png" else path.with_name(path.name + ".png")


def _sample_progress(progress, start: float, end: float):
    """A ``render_stats`` handler mapping Cycles' "Sample k/n" onto [start, end] of
    ``progress``."""

    def handler(stats, *_):
        m = re.search(r"Sample (\d+)/(\d+)", str(stats))
        if m and int(m.group(2)) > 0:
            progress(start + (end - start) * min(1.0, int(m.group(1)) / int(m.group(2))))

    return handler


def render_report(
    path,
    reference_obj,
    rescan_obj,
    result: DetectionResult,
    width: int = 1600,
    samples: int = 4,
    labels: bool = True,
    progress=None,
) -> ReportLayout:
    """Render ``path`` (PNG) for a result applied with :func:`.scene_results.apply_result`.

    Parameters
    ----------
    path : path
        The PNG to write (folders are created; ``.png`` is added when missing:
        :func:`report_path`), written atomically (a complete picture or none).
    reference_obj, rescan_obj : bpy.types.Object
        The scan objects; both meshes must carry the ``Changes`` colour attribute.
    result : DetectionResult
        For the labels (ids at centroids) and the legend's counts.
    width : int
        Picture width in pixels; the height follows the scene's aspect.
    samples : int
        Cycles samples per pixel (anti-aliasing only: the shading is pure emission).
    progress : callable(float), optional
        Called with the share done, in [0, 1], never decreasing: 0 at the start, as the
        scene is built and Cycles' samples complete, 1 once the file is written.

    Returns
    -------
    ReportLayout mapping world points to picture pixels.
    """
    objs = {"reference": reference_obj, "rescan": rescan_obj}
    for name, obj in objs.items():
        if obj is None or obj.type != "MESH" or COLOR_ATTRIBUTE not in obj.data.color_attributes:
            raise InputError(
                None, f"the {name} {getattr(obj, 'name', obj)!r} holds no results; run Detect changes first"
            )
    if width < 64 or samples < 1:
        raise InputError(None, "the report needs width >= 64 pixels and samples >= 1")
    path = report_path(path)
    progress = progress or (lambda fraction: None)
    progress(0.0)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(path.parent, f"cannot create the folder ({e.strerror or e})") from None

    verts = {name: _world_vertices(obj) for name, obj in objs.items()}
    both = np.concatenate([v for v in verts.values() if len(v)] or [np.zeros((1, 3))])
    lo, hi = both.min(axis=0), both.max(axis=0)
    floor = float(np.percentile(both[:, 2], 1))
    cut_z = min(float(hi[2]), floor + CUT_HEIGHT)
    span = max(float(max(hi[0] - lo[0], hi[1] - lo[1])), 0.1)
    gap, margin = 0.08 * span, 0.04 * span
    title_h, legend_h = 0.10 * span, 0.10 * span
    panel_w, panel_h = float(hi[0] - lo[0]), float(hi[1] - lo[1])
    offsets = {"reference": 0.0, "rescan": panel_w + gap}
    world_w = 2 * panel_w + gap + 2 * margin
    world_h = panel_h + title_h + legend_h + 2 * margin
    height = max(16, int(round(width * world_h / world_w)))
    px_per_m = width / world_w
    cx = lo[0] - margin + world_w / 2
    cy = lo[1] - margin - legend_h + (height / px_per_m) / 2
    layout = ReportLayout(
        width, height, px_per_m, left=cx - world_w / 2, top=cy + (height / px_per_m) / 2, offsets=offsets
    )

    temp = _Temp()
    try:
        scene = temp.add(bpy.data.scenes.new("scan_changes_report"))
        scene.render.engine = "CYCLES"
        scene.cycles.device = "CPU"
        scene.cycles.samples = samples
        scene.cycles.use_adaptive_sampling = False
        scene.cycles.use_denoising = False
        scene.cycles.max_bounces = 0
        scene.view_settings.view_transform = "Standard"
        scene.view_settings.look = "None"
        scene.render.resolution_x, scene.render.resolution_y = width, height
        scene.render.resolution_percentage = 100
        scene.render.film_transparent = False
        scene.render.image_settings.file_format = "PNG"
        scene.render.image_settings.color_mode = "RGB"
        scene.render.use_file_extension = False  # the name is report_path's, exactly
        scene.world = temp.add(_white_world())
        scene.view_layers[0].material_override = temp.add(_emission_material())

        for name, obj in objs.items():
            view = temp.add(bpy.data.objects.new(f"report {name}", obj.data))  # shares the mesh
            shift = np.eye(4)
            shift[0, 3] = offsets[name]
            view.matrix_world = Matrix((shift @ np.array(obj.matrix_world)).tolist())
            scene.collection.objects.link(view)

        z_text = cut_z - 1e-3  # above every surface the clip plane keeps
        title_y = hi[1] + title_h / 2
        for name in SCANS:
            scan_id = result.reference_id if name == "reference" else result.rescan_id
            _text(
                temp, scene, f"{name}: {scan_id}", lo[0] + offsets[name] + panel_w / 2, title_y, z_text, 0.45 * title_h
            )
        if labels:
            for o in result.objects:
                _text(temp, scene, str(o.id), o.centroid[0] + offsets[o.scan], o.centroid[1], z_text, 0.05 * span)
        legend_y = lo[1] - legend_h / 2
        x = lo[0]
        for typ in TYPES:
            n = sum(o.type == typ for o in result.objects)
            _swatch(temp, scene, TYPE_COLORS[typ], x + 0.2 * legend_h, legend_y, z_text, 0.4 * legend_h)
            _text(temp, scene, f"{typ} ({n})", x + 0.55 * legend_h, legend_y, z_text, 0.4 * legend_h, align="LEFT")
            x += (world_w - 2 * margin) / 3

        cam_data = temp.add(bpy.data.cameras.new("report_camera"))
        cam_data.type = "ORTHO"
        cam_data.sensor_fit = "HORIZONTAL"
        cam_data.ortho_scale = world_w
        cam_z = float(hi[2]) + 1.0
        cam_data.clip_start = cam_z - cut_z
        cam_data.clip_end = cam_z - float(lo[2]) + 1.0
        cam = temp.add(bpy.data.objects.new("report_camera", cam_data))
        cam.location = (cx, cy, cam_z)  # looking down -Z, image up = +Y
        scene.collection.objects.link(cam)
        scene.camera = cam
        progress(0.1)
        on_stats = _sample_progress(progress, 0.1, 0.95)
        bpy.app.handlers.render_stats.append(on_stats)
        try:
            with atomic_file(path) as tmp:
                scene.render.filepath = str(tmp)
                bpy.ops.render.render(write_still=True, scene=scene.name)
                if tmp.stat().st_size == 0:
                    raise RuntimeError(f"Cycles did not write {path}")
        finally:
            bpy.app.handlers.render_stats.remove(on_stats)
    finally:
        temp.remove()
    progress(1.0)
    return layout


def write_report(path, reference, rescan, result: DetectionResult, **kw) -> None:
    """``report_writer`` for :func:`addon.core.output_folder.write_outputs`: renders the report
    from two :class:`Scan` objects (temporary Blender objects, removed afterwards)."""
    from .mesh import object_from_scan
    from .scene_results import apply_result, clear_results

    scene = bpy.context.scene
    made = []
    try:
        made = [
            object_from_scan(reference, f"report reference {reference.id}", scene.collection),
            object_from_scan(rescan, f"report rescan {rescan.id}", scene.collection),
        ]
        apply_result(result, *made, scene=scene)
        render_report(path, *made, result, **kw)
    finally:
        clear_results(scene)
        for obj in made:
            mesh = obj.data
            bpy.data.objects.remove(obj, do_unlink=True)
            bpy.data.meshes.remove(mesh)
