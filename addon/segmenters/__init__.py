"""2D mask sources: the weights-free default segmenter and SAM / SAM2 through onnxruntime.

``make_segmenter(name, **options)`` builds one; every segmenter has ``.name``,
``.params`` (JSON-ready, written to ``changes.json``) and ``.segment(image)`` returning
an ``(H, W) int32`` label map with -1 = no mask (see :mod:`.base`). :class:`.cache.MaskCache`
keeps label maps on disk so reruns with other optimisation settings skip segmentation.
"""

from __future__ import annotations

from ..core.errors import InputError
from .base import Segmenter
from .default import DefaultSegmenter

NAMES = ("default", "sam")


def make_segmenter(name: str, **options) -> Segmenter:
    """Build the segmenter called ``name``.

    ``"default"``: options ``color`` / ``depth`` (dicts of overrides, see
    :class:`.default.DefaultSegmenter`). ``"sam"``: options ``encoder`` and ``decoder``
    (ONNX paths, required) and automatic-mask-generator settings (see
    :class:`.sam_onnx.SamSegmenter`); needs onnxruntime.
    """
    if name == "default":
        unknown = set(options) - {"color", "depth"}
        if unknown:
            raise InputError(None, f"unknown option(s) for the default segmenter: {', '.join(sorted(unknown))}")
        return DefaultSegmenter(**options)
    if name == "sam":
        encoder, decoder = options.pop("encoder", None), options.pop("decoder", None)
        if not encoder or not decoder:
            raise InputError(
                None, "the SAM segmenter needs an encoder and a decoder ONNX file (--sam-encoder, --sam-decoder)"
            )
        from .sam_onnx import SamSegmenter

        return SamSegmenter(encoder, decoder, **options)
    raise InputError(None, f"unknown segmenter {name!r}: expected one of {', '.join(NAMES)}")


__all__ = ["NAMES", "Segmenter", "DefaultSegmenter", "make_segmenter"]
