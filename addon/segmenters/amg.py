"""SAM's automatic mask generator, in numpy, for any promptable predictor.

The algorithm and its defaults are segment-anything's ``SamAutomaticMaskGenerator``
with the settings the paper uses (DESIGN.md §4): a 32x32 point grid on the whole
image, ``crop_n_layers=2`` (2x2 and 4x4 overlapping crops, overlap 512/1500 of the
short side in the first layer) prompted with 16x16 and 8x8 grids
(``crop_n_points_downscale_factor=2``), points run in batches, masks kept when the
predicted IoU is > 0.88 and the stability score (IoU of the masks thresholded at
logit +1 and -1) is >= 0.95, masks whose box touches a crop edge that is not an image
edge dropped, duplicates removed by box NMS (0.7) within each crop and by box NMS
(0.7) across crops preferring masks from smaller crops. ``min_mask_region_area`` is
left at SAM's default 0 (no hole filling).

Box NMS is a small greedy numpy implementation with torchvision's box convention
(``xyxy``, area ``(x1 - x0) * (y1 - y0)``, boxes with IoU > threshold against a
better box removed); torchvision is not a dependency.

**Label map rule.** Overlapping masks become one label map by painting them from the
largest to the smallest area (equal areas: higher predicted IoU painted last), so
small masks (object parts) stay visible on top of the masks that contain them; a
mask completely covered by smaller ones disappears. Pixels under no mask are -1.

The predictor is anything with

* ``set_image(image)``: image ``(h, w, 3) uint8`` RGB (a crop of the input);
* ``predict(points) -> (low_res, iou)``: points ``(B, 2)`` float pixel ``(x, y)`` in
  that image; ``low_res`` ``(B, C, mh, mw)`` float32 mask logits in the model's own
  frame (the C multimask outputs, threshold 0); ``iou`` ``(B, C)`` predicted IoU;
* ``low_res_extent(mh, mw) -> (rows, cols)``: the image occupies ``low_res[:rows, :cols]``
  (floats; the rest is the model's padding) and goes back to its ``(h, w)`` pixels by
  bilinear resampling with the half-pixel rule (SAM's upscale-crop-resize geometry in
  one step).

**Where the work is done.** SAM tests the predicted IoU and then resamples every
surviving mask over its whole crop to score its stability. Here a mask passing the IoU
test is resampled only inside the window of its low-resolution cells above the
stability score's low threshold (windows found for the whole batch at once): a bilinear
value is a convex combination of 4 cells, so every pixel above a threshold lies in that
window, and the stability score, the mask and its box are exactly those of resampling
the whole crop (:class:`Resampler`). Masks are kept inside their boxes, not as
crop-sized arrays. How much is saved depends on the masks' sizes: ``stats`` counts the
pixels resampled (``resampled_px``) against whole-crop resampling (``crop_px``).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from itertools import product

import numpy as np

from ..core.errors import InputError
from .base import relabel_consecutive


@dataclass(frozen=True)
class AmgParams:
    """Automatic mask generator settings (defaults: the paper's)."""

    points_per_side: int = 32
    points_per_batch: int = 64
    pred_iou_thresh: float = 0.88
    stability_score_thresh: float = 0.95
    stability_score_offset: float = 1.0
    box_nms_thresh: float = 0.7
    crop_n_layers: int = 2
    crop_nms_thresh: float = 0.7
    crop_overlap_ratio: float = 512 / 1500
    crop_n_points_downscale_factor: int = 2
    mask_threshold: float = 0.0
    edge_tolerance_px: float = 20.0

    def __post_init__(self):
        ints = ("points_per_side", "points_per_batch", "crop_n_points_downscale_factor")
        for name in ints:
            if int(getattr(self, name)) < 1:
                raise InputError(None, f"SAM option {name} must be >= 1, got {getattr(self, name)}")
        if int(self.crop_n_layers) < 0:
            raise InputError(None, f"SAM option crop_n_layers must be >= 0, got {self.crop_n_layers}")
        if int(self.points_per_side) // int(self.crop_n_points_downscale_factor) ** int(self.crop_n_layers) < 1:
            raise InputError(
                None,
                "SAM options leave no points in the smallest crops: lower "
                "crop_n_layers or crop_n_points_downscale_factor",
            )
        for name in (
            "pred_iou_thresh",
            "stability_score_thresh",
            "box_nms_thresh",
            "crop_nms_thresh",
            "crop_overlap_ratio",
        ):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise InputError(None, f"SAM option {name} must be in [0, 1], got {getattr(self, name)}")

    def to_json(self) -> dict:
        return asdict(self)


def point_grid(n_per_side: int) -> np.ndarray:
    """(n*n, 2) float64 points ``(x, y)`` in [0, 1]^2 at the centres of an n x n grid."""
    offset = 1.0 / (2 * n_per_side)
    side = np.linspace(offset, 1.0 - offset, n_per_side)
    xs, ys = np.meshgrid(side, side)
    return np.stack([xs.ravel(), ys.ravel()], axis=1)


def layer_point_grids(n_per_side: int, n_layers: int, downscale: int) -> list:
    """One normalised grid per crop layer: layer i has ``int(n / downscale**i)`` per side."""
    return [point_grid(int(n_per_side / downscale**i)) for i in range(n_layers + 1)]


def crop_boxes(height: int, width: int, n_layers: int, overlap_ratio: float):
    """SAM's crop boxes: the whole image, then layer i (1-based) has 2^i x 2^i crops.

    Returns ``(boxes, layers)``: list of ``[x0, y0, x1, y1]`` int (x1, y1 exclusive)
    and the layer index of each box.
    """
    boxes, layers = [[0, 0, width, height]], [0]
    short = min(height, width)
    for i in range(n_layers):
        n = 2 ** (i + 1)
        overlap = int(overlap_ratio * short * (2 / n))
        cw = int(math.ceil((overlap * (n - 1) + width) / n))
        ch = int(math.ceil((overlap * (n - 1) + height) / n))
        x0s = [int((cw - overlap) * k) for k in range(n)]
        y0s = [int((ch - overlap) * k) for k in range(n)]
        for x0, y0 in product(x0s, y0s):
            boxes.append([x0, y0, min(x0 + cw, width), min(y0 + ch, height)])
            layers.append(i + 1)
    return boxes, layers


def stability_score(logits: np.ndarray, threshold: float, offset: float) -> np.ndarray:
    """(N,) IoU of ``logits > threshold + offset`` and ``logits > threshold - offset``.

    ``logits`` (N, h, w). The first mask lies inside the second, so the IoU is the
    ratio of their areas; an empty second mask scores 0.
    """
    inter = (logits > threshold + offset).sum(axis=(1, 2))
    union = (logits > threshold - offset).sum(axis=(1, 2))
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


def mask_boxes(masks: np.ndarray) -> np.ndarray:
    """(N, 4) int64 ``[x0, y0, x1, y1]`` (inclusive) around each of (N, h, w) bool masks;
    ``[0, 0, 0, 0]`` for an empty mask."""
    n = masks.shape[0]
    out = np.zeros((n, 4), dtype=np.int64)
    if n == 0:
        return out
    rows, cols = masks.any(axis=2), masks.any(axis=1)
    has = rows.any(axis=1)
    h, w = masks.shape[1:]
    out[:, 0] = np.argmax(cols, axis=1)
    out[:, 1] = np.argmax(rows, axis=1)
    out[:, 2] = w - 1 - np.argmax(cols[:, ::-1], axis=1)
    out[:, 3] = h - 1 - np.argmax(rows[:, ::-1], axis=1)
    out[~has] = 0
    return out


def box_iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one ``xyxy`` box (4,) against (N, 4) boxes (torchvision's area convention)."""
    ix = np.clip(np.minimum(box[2], boxes[:, 2]) - np.maximum(box[0], boxes[:, 0]), 0, None)
    iy = np.clip(np.minimum(box[3], boxes[:, 3]) - np.maximum(box[1], boxes[:, 1]), 0, None)
    inter = ix * iy
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    union = area + areas - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def nms(boxes: np.ndarray, scores: np.ndarray, iou_thresh: float) -> np.ndarray:
    """Greedy non-maximum suppression; indices kept, best score first (ties: input order).

    ``boxes`` (N, 4) xyxy, ``scores`` (N,). A box is dropped when its IoU with a kept,
    better-scoring box is > ``iou_thresh``.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    keep = []
    while len(order):
        i = order[0]
        keep.append(i)
        rest = order[1:]
        order = rest[box_iou(boxes[i], boxes[rest]) <= iou_thresh]
    return np.asarray(keep, dtype=np.int64)


def near_crop_edge(boxes: np.ndarray, crop: list, image_box: list, atol: float) -> np.ndarray:
    """(N,) bool: a box side lies within ``atol`` px of a crop side that is not an image side.

    ``boxes`` (N, 4) in image coordinates; ``crop`` and ``image_box`` ``[x0, y0, x1, y1]``.
    """
    crop = np.asarray(crop, dtype=np.float64)[None]
    image_box = np.asarray(image_box, dtype=np.float64)[None]
    b = boxes.astype(np.float64)
    near_crop = np.abs(b - crop) <= atol
    near_image = np.abs(b - image_box) <= atol
    return (near_crop & ~near_image).any(axis=1)


@dataclass
class MaskSet:
    """The generator's masks, each stored inside its own box.

    Attributes
    ----------
    masks : list of (y1 - y0 + 1, x1 - x0 + 1) bool
        Mask i inside its box ``boxes[i]``.
    crop_boxes : (N, 4) int64
        ``[x0, y0, x1, y1]`` (exclusive) of the crop each mask came from.
    boxes : (N, 4) int64
        ``[x0, y0, x1, y1]`` (inclusive) of each mask in image pixels.
    iou_preds, stability : (N,) float64
        Predicted IoU; stability score.
    points : (N, 2) float64
        The prompt point ``(x, y)`` in image pixels.
    image_shape : (H, W)
    stats : dict
        Counts along the way (see :func:`generate_masks`).
    seconds : dict
        Wall time of ``encode`` (``set_image``), ``decode`` (``predict``) and the
        generator's own work (``filter``: resampling, tests, boxes, NMS).
    """

    masks: list
    crop_boxes: np.ndarray
    boxes: np.ndarray
    iou_preds: np.ndarray
    stability: np.ndarray
    points: np.ndarray
    image_shape: tuple
    stats: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.masks)

    def areas(self) -> np.ndarray:
        """(N,) int64 pixel count of each mask."""
        return np.array([int(m.sum()) for m in self.masks], dtype=np.int64)

    def full_mask(self, i: int) -> np.ndarray:
        """Mask ``i`` as an (H, W) bool image."""
        out = np.zeros(self.image_shape, dtype=bool)
        x0, y0, x1, y1 = self.boxes[i]
        out[y0 : y1 + 1, x0 : x1 + 1] = self.masks[i]
        return out

    def label_map(self) -> np.ndarray:
        """(H, W) int32 label map by the documented rule (largest painted first), -1 = none."""
        out = np.full(self.image_shape, -1, dtype=np.int32)
        order = np.lexsort((self.iou_preds, -self.areas()))
        for k, i in enumerate(order):
            x0, y0, x1, y1 = self.boxes[i]
            out[y0 : y1 + 1, x0 : x1 + 1][self.masks[i]] = k
        return relabel_consecutive(out)


class Resampler:
    """Bilinear resampling (half-pixel rule, edges replicated) of ``(mh, mw)`` low-res
    logits onto an ``(h, w)`` image occupying ``low_res[:rows, :cols]``: the geometry of
    SAM's upscale, crop and resize, in one step, over any pixel window.

    A resampled value is a convex combination of the 4 cells around the pixel, so the
    pixels above a threshold all lie in the windows of the cells above it dilated by
    one cell: :meth:`window` gives that window, and resampling only inside it gives the
    same mask, area and box as resampling the whole image.
    """

    def __init__(self, mh: int, mw: int, rows: float, cols: float, h: int, w: int):
        self.shape = (mh, mw)
        self.ya, self.yb, self.fy = self._taps(h, rows, mh)
        self.xa, self.xb, self.fx = self._taps(w, cols, mw)

    @staticmethod
    def _taps(n: int, extent: float, size: int):
        u = (np.arange(n) + 0.5) * (extent / n) - 0.5
        i0 = np.floor(u)
        frac = (u - i0).astype(np.float32)
        i0 = i0.astype(np.int64)
        return np.clip(i0, 0, size - 1), np.clip(i0 + 1, 0, size - 1), frac

    def window(self, cells: np.ndarray) -> np.ndarray:
        """(N, 4) inclusive pixel windows ``[x0, y0, x1, y1]`` reading any cell of the
        (N, 4) inclusive cell boxes ``[c0, r0, c1, r1]`` (a pixel reads cells a and b)."""
        out = np.empty(cells.shape, dtype=np.int64)
        out[:, 0] = np.searchsorted(self.xb, cells[:, 0], side="left")
        out[:, 2] = np.searchsorted(self.xa, cells[:, 2], side="right") - 1
        out[:, 1] = np.searchsorted(self.yb, cells[:, 1], side="left")
        out[:, 3] = np.searchsorted(self.ya, cells[:, 3], side="right") - 1
        return out

    def resample(self, low: np.ndarray, window=None) -> np.ndarray:
        """(ny, nx) float32 logits of one (mh, mw) low-res map over ``window`` (inclusive
        ``[x0, y0, x1, y1]``; default the whole image)."""
        if window is None:
            window = (0, 0, len(self.xa) - 1, len(self.ya) - 1)
        x0, y0, x1, y1 = (int(v) for v in window)
        xa, xb, fx = self.xa[x0 : x1 + 1], self.xb[x0 : x1 + 1], self.fx[x0 : x1 + 1]
        c0 = int(xa[0])
        sub = low[:, c0 : int(xb[-1]) + 1]  # only the columns the window reads
        fy = self.fy[y0 : y1 + 1, None]
        a, b = sub[self.ya[y0 : y1 + 1]], sub[self.yb[y0 : y1 + 1]]
        b -= a  # a + (b - a) * f: one product per value instead of two
        b *= fy
        a += b
        left, right = a[:, xa - c0], a[:, xb - c0]
        right -= left
        right *= fx
        left += right
        return left


def generate_masks(
    image: np.ndarray, predictor, params: AmgParams = AmgParams(), points: "np.ndarray | None" = None
) -> MaskSet:
    """Run the automatic mask generator on an ``(H, W, 3) uint8`` RGB image.

    ``points`` (K, 2) pixel ``(x, y)``: prompt only these, on the whole image (no crops,
    no grids); the filters are the same. ``stats`` of the result counts: ``crops``,
    ``points``, ``batches`` (predict calls), ``predicted`` (masks out of the predictor),
    ``after_iou``, ``after_stability``, ``after_edge``, ``after_box_nms`` (summed over
    crops), ``resampled_px`` (pixels resampled), ``crop_px`` (what resampling every mask
    passing the IoU test over its whole crop, SAM's order, would have been) and
    ``after_crop_nms``.
    """
    H, W = image.shape[:2]
    p = params
    if points is None:
        grids = layer_point_grids(p.points_per_side, p.crop_n_layers, p.crop_n_points_downscale_factor)
        crops, layers = crop_boxes(H, W, p.crop_n_layers, p.crop_overlap_ratio)
    else:
        crops, layers = [[0, 0, W, H]], [0]
    stats = dict.fromkeys(
        (
            "crops",
            "points",
            "batches",
            "predicted",
            "after_iou",
            "after_stability",
            "after_edge",
            "after_box_nms",
            "resampled_px",
            "crop_px",
            "after_crop_nms",
        ),
        0,
    )
    stats["crops"] = len(crops)
    t_start = time.perf_counter()
    seconds = {"encode": 0.0, "decode": 0.0}
    masks, cboxes, boxes, ious, stabs, pts_out = [], [], [], [], [], []
    lo = p.mask_threshold - p.stability_score_offset  # the stability score's loose mask
    for crop, layer in zip(crops, layers):
        x0, y0, x1, y1 = crop
        cw, ch = x1 - x0, y1 - y0
        if points is None:
            pts = grids[layer] * np.array([cw, ch], dtype=np.float64)
        else:
            pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        stats["points"] += len(pts)
        if not len(pts):
            continue
        t0 = time.perf_counter()
        predictor.set_image(np.ascontiguousarray(image[y0:y1, x0:x1]))
        seconds["encode"] += time.perf_counter() - t0
        c_masks, c_boxes, c_iou, c_stab, c_pts = [], [], [], [], []
        rs = None
        for s in range(0, len(pts), p.points_per_batch):
            batch = pts[s : s + p.points_per_batch]
            t0 = time.perf_counter()
            low_res, iou = predictor.predict(batch)
            seconds["decode"] += time.perf_counter() - t0
            stats["batches"] += 1
            B, Cm = iou.shape
            mh, mw = low_res.shape[2:]
            if rs is None:
                rs = Resampler(mh, mw, *predictor.low_res_extent(mh, mw), ch, cw)
            low_res = low_res.reshape(B * Cm, mh, mw)
            iou = iou.reshape(-1).astype(np.float64)
            stats["predicted"] += len(iou)
            keep = np.flatnonzero(iou > p.pred_iou_thresh)
            stats["after_iou"] += len(keep)
            stats["crop_px"] += len(keep) * cw * ch
            if not len(keep):
                continue
            # Every pixel above the low stability threshold reads a cell above it: resample
            # each mask only over the window of those cells, found for the whole batch at once.
            loose = low_res[keep] > lo
            windows = rs.window(mask_boxes(loose))
            present = loose.any(axis=(1, 2))
            b_pts = np.repeat(batch, Cm, axis=0)[keep]
            for j, k in enumerate(keep):
                if not present[j]:  # nothing above -1: stability 0, as SAM scores an empty union
                    if p.stability_score_thresh <= 0:
                        c_masks.append(np.zeros((1, 1), dtype=bool))
                        c_boxes.append(np.zeros(4, dtype=np.int64))
                        c_iou.append(iou[k]), c_stab.append(0.0), c_pts.append(b_pts[j])
                    continue
                win = windows[j]
                logits = rs.resample(low_res[k], win)
                stats["resampled_px"] += logits.size
                stab = float(stability_score(logits[None], p.mask_threshold, p.stability_score_offset)[0])
                if stab < p.stability_score_thresh:
                    continue
                m = logits > p.mask_threshold
                if m.any():
                    bx = mask_boxes(m[None])[0]
                    c_masks.append(m[bx[1] : bx[3] + 1, bx[0] : bx[2] + 1])
                    c_boxes.append(bx + np.array([win[0], win[1], win[0], win[1]]))
                else:
                    c_masks.append(np.zeros((1, 1), dtype=bool))
                    c_boxes.append(np.zeros(4, dtype=np.int64))
                c_iou.append(iou[k])
                c_stab.append(stab)
                c_pts.append(b_pts[j])
        stats["after_stability"] += len(c_masks)
        if not c_masks:
            continue
        c_boxes = np.array(c_boxes, dtype=np.int64) + np.array([x0, y0, x0, y0])
        c_iou, c_stab, c_pts = np.array(c_iou), np.array(c_stab), np.array(c_pts) + np.array([x0, y0])
        edge = np.flatnonzero(~near_crop_edge(c_boxes, crop, [0, 0, W, H], p.edge_tolerance_px))
        stats["after_edge"] += len(edge)
        if not len(edge):
            continue
        kept = edge[nms(c_boxes[edge], c_iou[edge], p.box_nms_thresh)]
        stats["after_box_nms"] += len(kept)
        for i in kept:
            masks.append(c_masks[i])
            boxes.append(c_boxes[i])
            cboxes.append(crop)
            ious.append(c_iou[i])
            stabs.append(c_stab[i])
            pts_out.append(c_pts[i])
    if not masks:
        empty4 = np.zeros((0, 4), dtype=np.int64)
        seconds["filter"] = time.perf_counter() - t_start - seconds["encode"] - seconds["decode"]
        return MaskSet([], empty4, empty4, np.zeros(0), np.zeros(0), np.zeros((0, 2)), (H, W), stats, seconds)
    cboxes, boxes = np.array(cboxes, dtype=np.int64), np.array(boxes, dtype=np.int64)
    ious, stabs, pts_out = np.array(ious), np.array(stabs), np.array(pts_out, dtype=np.float64)
    if len(crops) > 1:
        # Prefer masks from smaller crops: they saw the object at a higher resolution.
        crop_area = (cboxes[:, 2] - cboxes[:, 0]) * (cboxes[:, 3] - cboxes[:, 1])
        keep = nms(boxes, 1.0 / crop_area, p.crop_nms_thresh)
        masks = [masks[i] for i in keep]
        cboxes, boxes, ious, stabs, pts_out = cboxes[keep], boxes[keep], ious[keep], stabs[keep], pts_out[keep]
    stats["after_crop_nms"] = len(masks)
    seconds["filter"] = time.perf_counter() - t_start - seconds["encode"] - seconds["decode"]
    return MaskSet(masks, cboxes, boxes, ious, stabs, pts_out, (H, W), stats, seconds)
