"""Scene settings of the add-on (``scene.scan_changes``) and the results list items.

Every method parameter's default comes from :class:`~..core.pipeline.DetectParams` (the
paper's defaults), so the panel, the headless CLI and the tests cannot drift apart.
"""
import bpy
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty,
                       FloatVectorProperty, IntProperty, PointerProperty, StringProperty)

from ..core.pipeline import METHODS, RENDERERS, SAM_MODES, SEGMENTERS, DetectParams

_D = DetectParams()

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
    listed: BoolProperty(name="Shown", default=True,
                         description="Its confidence reaches the threshold (else the list hides it)")
    object: PointerProperty(name="Object", type=bpy.types.Object)


def _get_min_confidence(self):
    """The threshold the scene's result shows at (stored with the result, so a saved file
    or another scene showing it agrees), else the last value set."""
    from ..blender.results import result_threshold

    threshold = result_threshold(self.id_data)
    return self.min_confidence_value if threshold is None else threshold


def _set_min_confidence(self, value):
    """Moving the slider filters the result in place (no run: :func:`.run.show_confidence`)."""
    from .run import show_confidence

    value = min(1.0, max(0.0, float(value)))
    self.min_confidence_value = value
    show_confidence(self.id_data, value)


class ScanChangesSettings(bpy.types.PropertyGroup):
    """Inputs, parameters and results of Detect changes, per scene."""

    reference: PointerProperty(name="Reference", type=bpy.types.Object, poll=_is_mesh,
                               description="The earlier scan")
    rescan: PointerProperty(name="Rescan", type=bpy.types.Object, poll=_is_mesh,
                            description="The later scan, aligned to the reference")
    pose_source: EnumProperty(name="Poses", items=POSE_SOURCES, default="SCAN",
                              description="Where the render viewpoints come from")
    frames_path: StringProperty(name="frames.json", subtype="FILE_PATH",
                                description="Poses of the rescan (camera-to-world, OpenCV axes)")
    method: EnumProperty(name="Method", items=_items(METHODS, _METHOD_TEXT), default=_D.method)
    segmenter: EnumProperty(name="Segmenter", items=_items(SEGMENTERS, _SEGMENTER_TEXT),
                            default=_D.segmenter)
    sam_mode: EnumProperty(name="SAM masks", items=_items(SAM_MODES, _SAM_MODE_TEXT),
                           default=_D.sam_mode)
    renderer: EnumProperty(name="Renderer", items=_items(RENDERERS, _RENDERER_TEXT),
                           default=_D.renderer)
    width: IntProperty(name="Render width", default=_D.width, min=16, soft_max=1280,
                       subtype="PIXEL", description="Render width; the height keeps the frames' aspect")
    max_views: IntProperty(name="Views", default=_D.max_views, min=1, soft_max=200,
                           description="Poses used, evenly spaced along the sequence")
    refine_alignment: BoolProperty(name="Refine alignment", default=_D.refine_alignment,
                                   description="Refine the rescan-to-reference alignment (trimmed ICP)")
    seed_threshold: FloatProperty(name="Seed depth difference", default=_D.seed_threshold,
                                  min=0.001, soft_max=0.5, unit="LENGTH", precision=3,
                                  description="Depth difference that makes a pixel a seed")
    seed_view_share: FloatProperty(name="Seed view share", default=_D.seed_view_share,
                                   min=0.0, max=1.0, subtype="FACTOR",
                                   description="Share of its views that must seed a vertex")
    unary_seed: FloatProperty(name="Seed unary", default=_D.unary_seed, min=0.501, max=0.999,
                              description="Changed-probability given to seed supervoxels")
    lam: FloatProperty(name="Potts weight", default=_D.lam, min=0.0, soft_max=1.0, precision=4,
                       description="Weight of same-mask edges (how far a seed spreads)")
    voxel: FloatProperty(name="Object grid", default=_D.voxel, min=0.005, soft_max=0.5,
                         unit="LENGTH", precision=3,
                         description="Grid of the connected components that form objects")
    min_vertices: IntProperty(name="Smallest object", default=_D.min_vertices, min=1,
                              description="Objects with fewer vertices are dropped")

    min_confidence: FloatProperty(
        name="Confidence", min=0.0, max=1.0, subtype="FACTOR", default=_D.min_confidence,
        get=_get_min_confidence, set=_set_min_confidence,
        description="Show the changes at least this likely to be real. Moving it filters the "
                    "list, the colours and the collections without running again; a run "
                    "lists (changes.json) at this value")
    min_confidence_value: FloatProperty(default=_D.min_confidence, min=0.0, max=1.0,
                                        options={"HIDDEN"},
                                        description="The slider's value while no result holds one")
    run_seconds: FloatProperty(default=0.0, options={"HIDDEN"},
                               description="How long the last run took")

    results: CollectionProperty(type=ScanChangesResultItem)
    results_index: IntProperty(name="Change", default=-1, update=_select_result,
                               description="Click a change to select and frame it")
    summary: StringProperty(name="Last run", description="What the last run found")
    export_mode: EnumProperty(name="Export", default="PER_OBJECT", items=[
        ("PER_OBJECT", "One GLB per object", "<id>_<type>.glb for each change"),
        ("COMBINED", "One combined GLB", "changes.glb holding every change"),
    ])
    export_replace: BoolProperty(name="Replace existing files", default=False,
                                 description="Export over files of the same names in the "
                                             "folder (other files there are never touched)")


classes = (ScanChangesResultItem, ScanChangesSettings)

# DetectParams fields the panel sets directly (same names); the rest are built in
# :func:`.run.params_from_settings` (segmenter files, viewpoints, cache).
PARAM_FIELDS = ("method", "segmenter", "sam_mode", "renderer", "width", "max_views", "refine_alignment",
                "seed_threshold", "seed_view_share", "unary_seed", "lam", "voxel",
                "min_vertices", "min_confidence")
