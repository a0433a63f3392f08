"""Exact depth and colour renders with Blender's Cycles (CPU) through bpy.

:class:`CyclesRenderer` builds its own scene once (the scan's mesh with an unlit
emission material fed by the vertex colours, and one camera) and, per pose, only moves
the camera. Measured on this machine (DESIGN.md §6): the first frame syncs the
whole mesh (~1.5 s for 200k triangles); with persistent data and the camera assigned
once, later frames cost tens of milliseconds.

Settings and why:

* 1 sample, a box pixel filter of width 0.01 px: one camera ray through (within
  0.005 px of) each pixel centre, so depth is exact and edges are not blended.
* ``max_bounces = 0`` and an Emission shader: the colour is the vertex colour itself,
  no lights involved. The EXR holds scene-linear values; vertex colours are stored
  linear by :mod:`.mesh` (converted from the scan's sRGB values), so the sRGB transfer
  function brings the render back to the scan's values.
* The Depth pass is camera-space z in metres; rays that hit nothing read 1e10 (-> NaN).
* Triangle per pixel: each face carries its index + 1 as a FACE float attribute, read
  by an Attribute node into a Value AOV (face attributes are constant over a face, and a
  single sample through the pixel centre is not blended). 0 = miss. float32 holds
  integers exactly up to 2**24, so meshes with more faces are refused.
* Pixels come back only through a file in background mode: an uncompressed,
  32-bit, single-part ("interleaved") multilayer EXR in a temporary folder, read by
  :func:`.exr.read_exr`.

Camera: Blender's camera looks down -Z with +Y up; OpenCV's looks down +Z with +Y
down, so ``matrix_world = c2w @ diag(1, -1, -1, 1)``. Intrinsics map to a horizontal
sensor fit (see :func:`camera_settings`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import sys
import tempfile

import bpy
import numpy as np
from mathutils import Matrix

from ..core.errors import InputError
from ..core.rendering import (
    RenderedView,
    Renderer,
    check_intrinsics,
    check_pose,
    check_scan,
    colors_to_uint8,
    register_backend,
)
from ..core.scan import Intrinsics, Scan
from .exr import read_exr
from .mesh import linear_to_srgb, object_from_scan

_CV_TO_BLENDER = np.diag([1.0, -1.0, -1.0, 1.0])
_MISS_DEPTH = 1e9  # Cycles writes 1e10 where a camera ray leaves the scene
_SENSOR_WIDTH = 36.0  # mm; any value works, lens is scaled with it
_COLOR_ATTRIBUTE = "Col"
_FACE_ATTRIBUTE = "scan_changes_face"  # face index + 1 per face (0 in the AOV: a miss)
_FACE_AOV = "face"
_MAX_FACES = 2**24 - 1  # float32 integers are exact up to 2**24
_LAYER = "ViewLayer"


def camera_settings(intr: Intrinsics) -> dict:
    """Blender camera and render settings reproducing the OpenCV intrinsics ``intr``.

    With ``sensor_fit='HORIZONTAL'`` the sensor width spans the image width, so
    ``fx = lens / sensor_width * W``. Non-square pixels (fx != fy) use the render's
    pixel aspect, which scales the vertical field: ``fy = fx * aspect_x / aspect_y``
    (Blender needs both aspects >= 1). The shifts move the principal point: the view
    plane spans ``W`` pixels horizontally around ``shift_x * W``, and the centre of pixel
    ``u`` (OpenCV: integer coordinates are centres) sits at ``u + 0.5`` from its left
    edge, so ``cx = W/2 - 0.5 - shift_x * W``; vertically the plane spans ``H`` pixels of
    height ``aspect_y / aspect_x`` (in horizontal pixel units) and Blender's y points up.

    Returns
    -------
    dict with ``lens``, ``sensor_width``, ``shift_x``, ``shift_y``, ``pixel_aspect_x``,
    ``pixel_aspect_y``, ``resolution_x``, ``resolution_y``.
    """
    w, h = intr.width, intr.height
    lens = intr.fx * _SENSOR_WIDTH / w
    if lens < 1.0:  # Blender clamps the focal length at 1 mm
        raise InputError(None, f"field of view too wide for Blender (fx={intr.fx} for {w} px)")
    ratio = intr.fy / intr.fx
    aspect_x, aspect_y = (ratio, 1.0) if ratio >= 1.0 else (1.0, 1.0 / ratio)
    return {
        "lens": lens,
        "sensor_width": _SENSOR_WIDTH,
        "shift_x": (w / 2 - (intr.cx + 0.5)) / w,
        "shift_y": ((intr.cy + 0.5) - h / 2) / w * (aspect_y / aspect_x),
        "pixel_aspect_x": aspect_x,
        "pixel_aspect_y": aspect_y,
        "resolution_x": w,
        "resolution_y": h,
    }


@contextlib.contextmanager
def _quiet_stdout():
    """Send file descriptor 1 to /dev/null: each render prints a "Saved: ..." line."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no standard output at all (a GUI process): nothing to silence
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


class CyclesRenderer(Renderer):
    """Render a scan with Cycles on the CPU; see the module docstring for the settings.

    Everything it creates (a scene, the mesh object, its material, the camera, a
    temporary folder) is removed by :meth:`close`; other scenes are not touched.
    ``tri_id`` is the triangle hit per pixel (through a face-index AOV), as Embree's.
    """

    name = "cycles"

    def __init__(self, scan: Scan, intrinsics: Intrinsics):
        check_scan(scan)
        check_intrinsics(intrinsics)
        settings = camera_settings(intrinsics)
        self.intrinsics = intrinsics
        self._tmpdir = tempfile.mkdtemp(prefix="scan_changes_cycles_")
        self._path = os.path.join(self._tmpdir, "view.exr")
        self._scene = self._camera = self._camera_data = None
        self._mesh_obj = self._mesh = self._material = None
        try:
            self._build(scan, settings)
        except BaseException:
            self.close()
            raise

    def _build(self, scan: Scan, settings: dict) -> None:
        scene = bpy.data.scenes.new("ScanChanges Render")
        self._scene = scene
        self._configure(scene, settings)
        scene.render.filepath = self._path

        # The frames are not needed by the render mesh; skip storing them on it.
        obj = object_from_scan(
            dataclasses.replace(scan, frames=None),
            "ScanChanges Render Mesh",
            collection=scene.collection,
            color_attribute=_COLOR_ATTRIBUTE,
        )
        self._mesh_obj, self._mesh = obj, obj.data
        if len(scan.faces) > _MAX_FACES:
            raise InputError(
                scan.path or scan.id,
                f"{len(scan.faces)} faces: the Cycles renderer handles at most {_MAX_FACES} (decimate the mesh)",
            )
        face_id = self._mesh.attributes.new(_FACE_ATTRIBUTE, "FLOAT", "FACE")
        face_id.data.foreach_set("value", np.arange(1, len(scan.faces) + 1, dtype=np.float32))
        self._material = self._emission_material()
        self._mesh.materials.append(self._material)

        self._camera_data = bpy.data.cameras.new("ScanChanges Render Camera")
        self._camera_data.sensor_fit = "HORIZONTAL"
        self._camera_data.sensor_width = settings["sensor_width"]
        self._camera_data.lens = settings["lens"]
        self._camera_data.shift_x = settings["shift_x"]
        self._camera_data.shift_y = settings["shift_y"]
        self._camera_data.clip_start = 1e-3
        self._camera_data.clip_end = 1e5
        self._camera = bpy.data.objects.new("ScanChanges Render Camera", self._camera_data)
        scene.collection.objects.link(self._camera)
        # Assigned once: reassigning scene.camera makes Cycles re-sync the whole scene.
        scene.camera = self._camera

    @staticmethod
    def _configure(scene, settings: dict) -> None:
        render = scene.render
        render.engine = "CYCLES"
        render.resolution_x = settings["resolution_x"]
        render.resolution_y = settings["resolution_y"]
        render.resolution_percentage = 100
        render.pixel_aspect_x = settings["pixel_aspect_x"]
        render.pixel_aspect_y = settings["pixel_aspect_y"]
        render.use_persistent_data = True
        render.use_compositing = False
        render.use_sequencer = False
        render.film_transparent = False
        cycles = scene.cycles
        cycles.device = "CPU"
        cycles.samples = 1
        cycles.use_adaptive_sampling = False
        cycles.use_denoising = False
        cycles.max_bounces = 0
        cycles.pixel_filter_type = "BOX"
        cycles.filter_width = 0.01
        view = scene.view_settings
        view.view_transform = "Standard"
        view.look = "None"
        view.exposure = 0.0
        view.gamma = 1.0
        layer = scene.view_layers[0]
        layer.name = _LAYER
        layer.use_pass_z = True
        aov = layer.aovs.add()
        aov.name, aov.type = _FACE_AOV, "VALUE"
        # Image format set once, before any render.
        image = render.image_settings
        if hasattr(image, "media_type"):  # Blender 5.0+; before, the format alone says it
            image.media_type = "MULTI_LAYER_IMAGE"
        image.file_format = "OPEN_EXR_MULTILAYER"
        image.color_depth = "32"
        image.exr_codec = "NONE"
        if hasattr(image, "use_exr_interleave"):  # 5.0+ can write parts; before, always one
            image.use_exr_interleave = True  # one part: what read_exr reads
        render.use_file_extension = False

    @staticmethod
    def _emission_material():
        material = bpy.data.materials.new("ScanChanges Render Emission")
        if material.node_tree is None:  # before Blender 5.0 node trees are opt-in
            material.use_nodes = True
        nodes, links = material.node_tree.nodes, material.node_tree.links
        nodes.clear()
        attribute = nodes.new("ShaderNodeVertexColor")
        attribute.layer_name = _COLOR_ATTRIBUTE
        emission = nodes.new("ShaderNodeEmission")
        emission.inputs["Strength"].default_value = 1.0
        output = nodes.new("ShaderNodeOutputMaterial")
        links.new(attribute.outputs["Color"], emission.inputs["Color"])
        links.new(emission.outputs["Emission"], output.inputs["Surface"])
        face = nodes.new("ShaderNodeAttribute")
        face.attribute_type, face.attribute_name = "GEOMETRY", _FACE_ATTRIBUTE
        aov = nodes.new("ShaderNodeOutputAOV")
        aov.aov_name = _FACE_AOV
        links.new(face.outputs["Fac"] if "Fac" in face.outputs else face.outputs["Factor"], aov.inputs["Value"])
        return material

    def render(self, pose_c2w: np.ndarray) -> RenderedView:
        if self._scene is None:
            raise RuntimeError("render() on a closed CyclesRenderer")
        pose = check_pose(pose_c2w)
        self._camera.matrix_world = Matrix((pose @ _CV_TO_BLENDER).tolist())
        with _quiet_stdout():
            bpy.ops.render.render(write_still=True, scene=self._scene.name)
        channels = read_exr(self._path)
        depth = channels[f"{_LAYER}.Depth.Z"].astype(np.float32)
        hit = depth < _MISS_DEPTH
        depth[~hit] = np.nan
        linear = np.stack([channels[f"{_LAYER}.Combined.{c}"] for c in "RGB"], -1)
        color = colors_to_uint8(linear_to_srgb(linear))
        color[~hit] = 0
        face = np.rint(channels[self._face_channel(channels)]).astype(np.int64) - 1
        tri_id = np.where(hit & (face >= 0), face, -1).astype(np.int32)
        return RenderedView(depth=depth, color=color, tri_id=tri_id)

    @staticmethod
    def _face_channel(channels: dict) -> str:
        """Name of the face AOV's channel (``ViewLayer.face.X`` or similar)."""
        prefix = f"{_LAYER}.{_FACE_AOV}."
        names = [c for c in channels if c.startswith(prefix)]
        if not names:
            raise RuntimeError(f"the render has no {_FACE_AOV!r} AOV (channels: {sorted(channels)})")
        return names[0]

    def close(self) -> None:
        # Remove only what this renderer created (users first, then the data they use).
        for obj in (self._camera, self._mesh_obj):
            if obj is not None:
                bpy.data.objects.remove(obj)
        for collection, item in (
            (bpy.data.cameras, self._camera_data),
            (bpy.data.meshes, self._mesh),
            (bpy.data.materials, self._material),
            (bpy.data.scenes, self._scene),
        ):
            if item is not None:
                collection.remove(item)
        self._scene = self._camera = self._camera_data = None
        self._mesh_obj = self._mesh = self._material = None
        shutil.rmtree(self._tmpdir, ignore_errors=True)


# The core knows renderers only by name; this bridge module provides "cycles".
register_backend("cycles", CyclesRenderer)
