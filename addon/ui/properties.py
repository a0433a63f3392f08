"""Scene settings of the add-on (``scene.scan_changes``) and the results list items.

Every method parameter's default, name, tooltip, limits and choices come from
:class:`~..core.params.DetectParams` and its metadata (:func:`~..core.params.panel_limits`),
so the panel accepts exactly what the validation does, and the panel, the headless CLI
and the tests cannot drift apart (``tests/blender/test_panel_limits.py``).
"""

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    EnumProperty,
    FloatProperty,
    FloatVectorProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from ..core.params import DetectParams, panel_limits, spec

_D = DetectParams()


def _named(name: str) -> dict:
    """The panel's name and tooltip of a DetectParams field (its metadata's)."""
    lim = panel_limits(name)
    return {"name": lim["name"], "description": lim["description"]}


_METHOD_TEXT = {
    "sam-color": ("Masks on colour", "Seeds spread within 2D masks of the colour images (paper)"),
    "sam-depth": ("Masks on depth", "Seeds spread within 2D masks of the depth renders (paper)"),
    "sam-both": ("Masks on both", "Masks of colour and depth images together"),
    "seeds": ("Seeds only", "Render-and-compare seed supervoxels, no spreading (ablation)"),
    "photo": ("Photoconsistency", "Seeds spread along similar colours (Taneja baseline)"),
    "c2c": ("Cloud to cloud", "Distance between the scans' points (baseline)"),
}
_SEGMENTER_TEXT = {
    "default": ("Default", "Weights-free masks from image edges (no model files)"),
    "sam": ("SAM", "Segment Anything via ONNX; model files are set in the add-on preferences"),
}
_SAM_MODE_TEXT = {
    "amg": ("Automatic (paper)", "SAM's automatic mask generator: 21 crops per image (slow on a CPU)"),
    "seeds": ("At the seeds", "One encoder pass per view, prompts only at the seeds (much faster)"),
}
_RENDERER_TEXT = {
    "cycles": ("Cycles", "Blender's Cycles on the CPU (exact depth)"),
    "embree": ("Embree", "Ray casting with embreex (fast; needs the embreex package)"),
}


def _items(keys, text):
    return [(k, *text.get(k, (k, k))) for k in keys]


POSE_SOURCES = [
    ("SCAN", "Scan's frames", "The rescan's own camera poses (stored with the object on import)"),
    ("FILE", "frames.json", "Poses from a frames.json file, in the rescan mesh's own coordinates"),
    ("AUTO", "Automatic", "Viewpoints generated to cover the room"),
    ("BOTH", "Frames + automatic", "The rescan's frames plus generated viewpoints"),
]


def _is_mesh(self, obj):
    return obj.type == "MESH"


def _select_result(self, context):
    from .operators import select_change

    if 0 <= self.results_index < len(self.results):
        select_change(context, self.results[self.results_index])


class ScanChangesResultItem(bpy.types.PropertyGroup):
    """One changed object in the results list."""

    change_id: IntProperty(name="Id")
    change_type: StringProperty(name="Type")
    scan: StringProperty(name="Scan")
    n_vertices: IntProperty(name="Vertices")
    size: FloatVectorProperty(name="Size", size=3, subtype="XYZ_LENGTH", unit="LENGTH")
    score: FloatProperty(name="Score", min=0.0, max=1.0)
    listed: BoolProperty(
        name="Shown", default=True, description="Its confidence reaches the threshold (else the list hides it)"
    )
    object: PointerProperty(name="Object", type=bpy.types.Object)


def _get_min_confidence(self):
    """The threshold the scene's result shows at (stored with the result, so a saved file
    or another scene showing it agrees), else the last value set."""
    from ..blender.scene_results import result_threshold

    threshold = result_threshold(self.id_data)
    return self.min_confidence_value if threshold is None else threshold


def _set_min_confidence(self, value):
    """Moving the slider filters the result in place (no run: :func:`.detection_run.show_confidence`)."""
    from .detection_run import show_confidence

    lim = panel_limits("min_confidence")
    value = min(lim["max"], max(lim["min"], float(value)))
    self.min_confidence_value = value
    show_confidence(self.id_data, value)


class ScanChangesSettings(bpy.types.PropertyGroup):
    """Inputs, parameters and results of Detect changes, per scene."""

    reference: PointerProperty(name="Reference", type=bpy.types.Object, poll=_is_mesh, description="The earlier scan")
    rescan: PointerProperty(
        name="Rescan", type=bpy.types.Object, poll=_is_mesh, description="The later scan, aligned to the reference"
    )
    pose_source: EnumProperty(
        name="Poses", items=POSE_SOURCES, default="SCAN", description="Where the render viewpoints come from"
    )
    frames_path: StringProperty(
        name="frames.json", subtype="FILE_PATH", description="Poses of the rescan (camera-to-world, OpenCV axes)"
    )
    method: EnumProperty(items=_items(spec("method").choices, _METHOD_TEXT), default=_D.method, **_named("method"))
    segmenter: EnumProperty(
        items=_items(spec("segmenter").choices, _SEGMENTER_TEXT), default=_D.segmenter, **_named("segmenter")
    )
    sam_mode: EnumProperty(
        items=_items(spec("sam_mode").choices, _SAM_MODE_TEXT), default=_D.sam_mode, **_named("sam_mode")
    )
    renderer: EnumProperty(
        items=_items(spec("renderer").choices, _RENDERER_TEXT), default=_D.renderer, **_named("renderer")
    )
    width: IntProperty(default=_D.width, subtype="PIXEL", **panel_limits("width"))
    max_views: IntProperty(default=_D.max_views, **panel_limits("max_views"))
    refine_alignment: BoolProperty(default=_D.refine_alignment, **_named("refine_alignment"))
    seed_threshold: FloatProperty(
        default=_D.seed_threshold, unit="LENGTH", precision=3, **panel_limits("seed_threshold")
    )
    seed_view_share: FloatProperty(default=_D.seed_view_share, subtype="FACTOR", **panel_limits("seed_view_share"))
    unary_seed: FloatProperty(default=_D.unary_seed, precision=3, **panel_limits("unary_seed"))
    lam: FloatProperty(default=_D.lam, precision=4, **panel_limits("lam"))
    voxel: FloatProperty(default=_D.voxel, unit="LENGTH", precision=3, **panel_limits("voxel"))
    min_vertices: IntProperty(default=_D.min_vertices, **panel_limits("min_vertices"))

    min_confidence: FloatProperty(
        subtype="FACTOR",
        default=_D.min_confidence,
        get=_get_min_confidence,
        set=_set_min_confidence,
        **{
            **panel_limits("min_confidence"),
            "description": "Show the changes at least this likely to be real. Moving it filters "
            "the list, the colours and the collections without running again; "
            "a run lists (changes.json) at this value",
        },
    )
    min_confidence_value: FloatProperty(
        default=_D.min_confidence,
        options={"HIDDEN"},
        **{**panel_limits("min_confidence"), "description": "The slider's value while no result holds one"},
    )
    run_seconds: FloatProperty(default=0.0, options={"HIDDEN"}, description="How long the last run took")

    results: CollectionProperty(type=ScanChangesResultItem)
    results_index: IntProperty(
        name="Change", default=-1, update=_select_result, description="Click a change to select and frame it"
    )
    summary: StringProperty(name="Last run", description="What the last run found")
    export_mode: EnumProperty(
        name="Export",
        default="PER_OBJECT",
        items=[
            ("PER_OBJECT", "One GLB per object", "<id>_<type>.glb for each change"),
            ("COMBINED", "One combined GLB", "changes.glb holding every change"),
        ],
    )
    export_replace: BoolProperty(
        name="Replace existing files",
        default=False,
        description="Export over files of the same names in the folder (other files there are never touched)",
    )


classes = (ScanChangesResultItem, ScanChangesSettings)

#: The Parameters sub-panel's fields, in its order.
PARAMETERS_PANEL_FIELDS = (
    "width",
    "max_views",
    "refine_alignment",
    "seed_threshold",
    "seed_view_share",
    "unary_seed",
    "lam",
    "voxel",
    "min_vertices",
)
# DetectParams fields the panel sets directly (same names); the rest are built in
# :func:`.detection_run.params_from_settings` (segmenter files, viewpoints, cache).
PARAM_FIELDS = ("method", "segmenter", "sam_mode", "renderer", *PARAMETERS_PANEL_FIELDS, "min_confidence")
