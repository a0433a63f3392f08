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
* ``to_image(low_res) -> logits``: ``(N, mh, mw)`` -> ``(N, h, w)`` float32 logits at
  the image's resolution. Split from ``predict`` so that only masks passing the IoU
  threshold (a small share: most grid points fall on nothing) are upsampled.
"""
from __future__ import annotations

import math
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
            raise InputError(None, "SAM options leave no points in the smallest crops: lower "
                                   "crop_n_layers or crop_n_points_downscale_factor")
        for name in ("pred_iou_thresh", "stability_score_thresh", "box_nms_thresh",
                     "crop_nms_thresh", "crop_overlap_ratio"):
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
    return [point_grid(int(n_per_side / downscale ** i)) for i in range(n_layers + 1)]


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
    """The generator's masks, stored at the resolution and place of the crop they came from.

    Attributes
    ----------
    masks : list of (h_i, w_i) bool
        Mask i inside its crop ``crop_boxes[i]``.
    crop_boxes : (N, 4) int64
        ``[x0, y0, x1, y1]`` (exclusive) of each mask's crop in the image.
    boxes : (N, 4) int64
        ``[x0, y0, x1, y1]`` (inclusive) of each mask in image pixels.
    iou_preds, stability : (N,) float64
    points : (N, 2) float64
        The prompt point ``(x, y)`` in image pixels.
    image_shape : (H, W)
    stats : dict
        Counts along the way (see :func:`generate_masks`).
    """

    masks: list
    crop_boxes: np.ndarray
    boxes: np.ndarray
    iou_preds: np.ndarray
    stability: np.ndarray
    points: np.ndarray
    image_shape: tuple
    stats: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.masks)

    def areas(self) -> np.ndarray:
        """(N,) int64 pixel count of each mask."""
        return np.array([int(m.sum()) for m in self.masks], dtype=np.int64)

    def full_mask(self, i: int) -> np.ndarray:
        """Mask ``i`` as an (H, W) bool image."""
        out = np.zeros(self.image_shape, dtype=bool)
        x0, y0, x1, y1 = self.crop_boxes[i]
        out[y0:y1, x0:x1] = self.masks[i]
        return out

    def label_map(self) -> np.ndarray:
        """(H, W) int32 label map by the documented rule (largest painted first), -1 = none."""
        out = np.full(self.image_shape, -1, dtype=np.int32)
        order = np.lexsort((self.iou_preds, -self.areas()))
        for k, i in enumerate(order):
            x0, y0, x1, y1 = self.crop_boxes[i]
            out[y0:y1, x0:x1][self.masks[i]] = k
        return relabel_consecutive(out)


def generate_masks(image: np.ndarray, predictor, params: AmgParams = AmgParams()) -> MaskSet:
    """Run the automatic mask generator on an ``(H, W, 3) uint8`` RGB image.

    ``stats`` of the result counts: ``crops``, ``points``, ``batches`` (predict calls),
    ``predicted`` (masks out of the predictor), ``after_iou``, ``after_stability``,
    ``after_edge``, ``after_box_nms`` (summed over crops) and ``after_crop_nms``.
    """
    H, W = image.shape[:2]
    p = params
    grids = layer_point_grids(p.points_per_side, p.crop_n_layers, p.crop_n_points_downscale_factor)
    crops, layers = crop_boxes(H, W, p.crop_n_layers, p.crop_overlap_ratio)
    stats = dict.fromkeys(("crops", "points", "batches", "predicted", "after_iou", "after_stability",
                           "after_edge", "after_box_nms", "after_crop_nms"), 0)
    stats["crops"] = len(crops)
    masks, cboxes, boxes, ious, stabs, points = [], [], [], [], [], []
    for crop, layer in zip(crops, layers):
        x0, y0, x1, y1 = crop
        predictor.set_image(np.ascontiguousarray(image[y0:y1, x0:x1]))
        pts = grids[layer] * np.array([x1 - x0, y1 - y0], dtype=np.float64)
        stats["points"] += len(pts)
        c_masks, c_boxes, c_iou, c_stab, c_pts = [], [], [], [], []
        for s in range(0, len(pts), p.points_per_batch):
            batch = pts[s:s + p.points_per_batch]
            low_res, iou = predictor.predict(batch)
            stats["batches"] += 1
            B, C = iou.shape
            low_res = low_res.reshape(B * C, *low_res.shape[2:])
            iou = iou.reshape(-1).astype(np.float64)
            bpts = np.repeat(batch, C, axis=0)
            stats["predicted"] += len(iou)
            keep = iou > p.pred_iou_thresh
            iou, bpts = iou[keep], bpts[keep]
            stats["after_iou"] += len(iou)
            if not len(iou):
                continue
            logits = predictor.to_image(low_res[keep])
            stab = stability_score(logits, p.mask_threshold, p.stability_score_offset)
            keep = stab >= p.stability_score_thresh
            logits, iou, bpts, stab = logits[keep], iou[keep], bpts[keep], stab[keep]
            stats["after_stability"] += len(iou)
            m = logits > p.mask_threshold
            b = mask_boxes(m) + np.array([x0, y0, x0, y0])
            keep = ~near_crop_edge(b, crop, [0, 0, W, H], p.edge_tolerance_px)
            stats["after_edge"] += int(keep.sum())
            c_masks.extend(m[keep])
            c_boxes.append(b[keep])
            c_iou.append(iou[keep])
            c_stab.append(stab[keep])
            c_pts.append(bpts[keep] + np.array([x0, y0]))
        if not c_masks:
            continue
        c_boxes, c_iou = np.concatenate(c_boxes), np.concatenate(c_iou)
        c_stab, c_pts = np.concatenate(c_stab), np.concatenate(c_pts)
        keep = nms(c_boxes, c_iou, p.box_nms_thresh)
        stats["after_box_nms"] += len(keep)
        masks.extend(c_masks[i] for i in keep)
        cboxes.append(np.repeat(np.array([crop], dtype=np.int64), len(keep), axis=0))
        boxes.append(c_boxes[keep])
        ious.append(c_iou[keep])
        stabs.append(c_stab[keep])
        points.append(c_pts[keep])
    if not masks:
        empty4 = np.zeros((0, 4), dtype=np.int64)
        return MaskSet([], empty4, empty4, np.zeros(0), np.zeros(0), np.zeros((0, 2)), (H, W), stats)
    cboxes, boxes = np.concatenate(cboxes), np.concatenate(boxes)
    ious, stabs, points = np.concatenate(ious), np.concatenate(stabs), np.concatenate(points)
    if len(crops) > 1:
        # Prefer masks from smaller crops: they saw the object at a higher resolution.
        crop_area = (cboxes[:, 2] - cboxes[:, 0]) * (cboxes[:, 3] - cboxes[:, 1])
        keep = nms(boxes, 1.0 / crop_area, p.crop_nms_thresh)
        masks = [masks[i] for i in keep]
        cboxes, boxes, ious, stabs, points = cboxes[keep], boxes[keep], ious[keep], stabs[keep], points[keep]
    stats["after_crop_nms"] = len(masks)
    return MaskSet(masks, cboxes, boxes, ious, stabs, points, (H, W), stats)
