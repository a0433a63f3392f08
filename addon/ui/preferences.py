"""Add-on preferences: the SAM model files and the mask cache folder."""

import bpy
from bpy.props import StringProperty

# The extension's package (``bl_ext.<repo>.scan_changes`` when installed, the test's name
# when registered by hand): AddonPreferences are looked up under it.
ADDON_PACKAGE = __package__.removesuffix(".ui").removesuffix(".addon")


class ScanChangesPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_PACKAGE

    sam_encoder: StringProperty(
        name="SAM encoder", subtype="FILE_PATH", description="ONNX image encoder (SAM or SAM2 export)"
    )
    sam_decoder: StringProperty(
        name="SAM decoder", subtype="FILE_PATH", description="ONNX mask decoder matching the encoder"
    )
    cache_dir: StringProperty(
        name="Mask cache", subtype="DIR_PATH", description="Folder caching masks between runs (empty: no cache)"
    )

    def draw(self, context):
        col = self.layout.column()
        col.label(text="Segment Anything (used when the segmenter is SAM):")
        col.prop(self, "sam_encoder")
        col.prop(self, "sam_decoder")
        col.prop(self, "cache_dir")
        draw_sam_provider(col)


def draw_sam_provider(layout):
    """One line: the execution provider SAM would run on (CUDA / DirectML / Core ML / CPU)."""
    try:
        from ..segmenters.sam_onnx import describe_providers
    except ImportError as e:  # a build without the bundled wheels (OpenCV)
        layout.label(text=f"SAM cannot run here: {e}", icon="ERROR")
        return
    layout.label(text=describe_providers(), icon="INFO")


def get_preferences(context=None):
    """The add-on's preferences, or None when it was registered without the add-on system
    (e.g. by a script calling ``register()``)."""
    context = context or bpy.context
    addon = context.preferences.addons.get(ADDON_PACKAGE)
    return addon.preferences if addon is not None else None


classes = (ScanChangesPreferences,)
