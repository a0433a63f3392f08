"""The segmenter interface shared by every 2D mask source, and image helpers.

A segmenter turns one image into a label map:

* colour images: ``(H, W, 3) uint8`` **RGB**;
* depth images: ``(H, W)`` float (float32 in the pipeline), camera z in metres, NaN (or
  ``<= 0``) where nothing was seen.

``segment(image)`` returns an ``(H, W) int32`` map where pixels sharing a value belong to
one mask and ``-1`` means "no mask". Ids are consecutive from 0; they carry no meaning
across images. ``name`` and ``params`` (a JSON-ready dict) go into ``changes.json`` and
into the mask cache key, so two segmenters with equal ``name`` and ``params`` must give
equal label maps for equal images.
"""

from __future__ import annotations

import abc

import numpy as np

from ..core.errors import InputError

COLOR = "color"
DEPTH = "depth"


class Segmenter(abc.ABC):
    """A 2D mask source: ``segment(image) -> (H, W) int32`` label map, -1 = no mask."""

    #: Short identifier written to ``changes.json`` ("default", "sam").
    name: str = ""

    @property
    @abc.abstractmethod
    def params(self) -> dict:
        """Every setting that changes the output, as a JSON-ready dict."""

    @abc.abstractmethod
    def segment(self, image: np.ndarray) -> np.ndarray:
        """Label map of ``image``: ``(H, W) int32``, ids 0..K-1, -1 = no mask."""


def image_kind(image) -> str:
    """Tell a colour image from a depth image, or raise :class:`InputError`.

    Returns ``"color"`` for ``(H, W, 3) uint8`` and ``"depth"`` for ``(H, W)`` float.
    """
    if not isinstance(image, np.ndarray):
        raise InputError(None, f"a segmenter needs a numpy image, got {type(image).__name__}")
    if image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8:
        kind = COLOR
    elif image.ndim == 2 and np.issubdtype(image.dtype, np.floating):
        kind = DEPTH
    else:
        raise InputError(
            None,
            "a segmenter needs an (H, W, 3) uint8 colour image or an (H, W) "
            f"float depth image, got shape {image.shape} dtype {image.dtype}",
        )
    if image.shape[0] < 2 or image.shape[1] < 2:
        raise InputError(None, f"image of {image.shape[1]}x{image.shape[0]} pixels is too small to segment")
    return kind


def valid_depth(depth: np.ndarray) -> np.ndarray:
    """``(H, W) bool``: pixels holding a finite, positive depth."""
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth) & (depth > 0)


def depth_to_rgb8(depth: np.ndarray, low_pct: float = 1.0, high_pct: float = 99.0) -> np.ndarray:
    """Depth as the 8-bit 3-channel picture SAM sees (the paper runs SAM on depth images).

    Valid depth is stretched per image between its ``low_pct`` and ``high_pct``
    percentiles (robust to a few stray far or near pixels), **near = bright**: the
    nearest valid pixels map to 255 and the farthest to 1, so 0 is left for pixels
    without depth. The grey value is copied to all three channels.

    Parameters
    ----------
    depth : (H, W) float, metres, NaN / <= 0 = no depth

    Returns
    -------
    (H, W, 3) uint8
    """
    depth = np.asarray(depth, dtype=np.float32)
    ok = valid_depth(depth)
    out = np.zeros(depth.shape, dtype=np.uint8)
    if ok.any():
        lo, hi = np.percentile(depth[ok], [low_pct, high_pct])
        span = max(float(hi - lo), 1e-6)
        t = np.clip((hi - depth[ok]) / span, 0.0, 1.0)  # 1 = near
        out[ok] = np.round(1.0 + 254.0 * t).astype(np.uint8)
    return np.repeat(out[:, :, None], 3, axis=2)


def relabel_consecutive(labels: np.ndarray) -> np.ndarray:
    """Renumber a label map so used ids become 0..K-1 in increasing order; -1 stays -1.

    ``labels`` : (H, W) integer, values >= -1. Returns (H, W) int32.
    """
    flat = labels.ravel()
    keep = flat >= 0
    if not keep.any():
        return np.full(labels.shape, -1, dtype=np.int32)
    used = np.bincount(flat[keep]) > 0
    new_id = np.cumsum(used) - 1
    out = np.full(flat.shape, -1, dtype=np.int32)
    out[keep] = new_id[flat[keep]]
    return out.reshape(labels.shape)
