"""The add-on preferences name the execution provider SAM runs on (issue 14)."""

import bpy
import pytest

from addon.ui.preferences import draw_sam_provider


class _Layout:
    def __init__(self):
        self.labels = []

    def label(self, text="", icon="NONE", **kw):
        assert icon in bpy.types.UILayout.bl_rna.functions["label"].parameters["icon"].enum_items
        self.labels.append(text)


def test_preferences_show_the_provider(monkeypatch):
    ort = pytest.importorskip("onnxruntime")
    layout = _Layout()
    draw_sam_provider(layout)
    assert layout.labels == [f"SAM runs on the CPU (onnxruntime {ort.__version__})"]
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["DmlExecutionProvider", "CPUExecutionProvider"])
    draw_sam_provider(layout)
    assert layout.labels[-1].startswith("SAM runs on DirectML (GPU)")
