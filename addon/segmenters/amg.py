"""SAM's automatic mask generator, in numpy, for any promptable predictor.

The algorithm and its defaults are segment-anything's ``SamAutomaticMaskGenerator``
with the settings the paper uses (ARCHITECTURE §4): a 32x32 point grid on the whole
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

**Where the work is done.** SAM filters full-resolution masks. Here the predicted-IoU
test, the stability score, the mask boxes, the crop-edge test and the box NMS run on
the decoder's low-resolution logits (256 x 256, over the image's part of them), for a
whole batch at once; only the masks surviving the NMS of their crop are resampled to
pixels, inside their box. A box from the low-resolution mask is placed half a low-res
pixel beyond its outermost cells (where a sharp edge's logits cross 0); after
resampling, the exact box of the pixel mask replaces it (the box the crop NMS and the
result use). At 320 x 240 one low-res cell is 1.25 px of the whole image (less in
crops), so the low-res tests can differ from SAM's only for masks at a threshold's
margin; on the tiny test models the label maps are identical to the full-resolution
generator's (tests/core/test_sam_onnx.py).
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
        Predicted IoU; stability score (on the low-resolution logits).
    points : (N, 2) float64
        The prompt point ``(x, y)`` in image pixels.
    image_shape : (H, W)
    stats : dict
        Counts along the way (see :func:`generate_masks`).
    seconds : dict
        Wall time of ``encode`` (``set_image``), ``decode`` (``predict``) and the
        generator's own work (``filter``: tests, boxes, NMS, resampling).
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
        out[y0:y1 + 1, x0:x1 + 1] = self.masks[i]
        return out

    def label_map(self) -> np.ndarray:
        """(H, W) int32 label map by the documented rule (largest painted first), -1 = none."""
        out = np.full(self.image_shape, -1, dtype=np.int32)
        order = np.lexsort((self.iou_preds, -self.areas()))
        for k, i in enumerate(order):
            x0, y0, x1, y1 = self.boxes[i]
            out[y0:y1 + 1, x0:x1 + 1][self.masks[i]] = k
        return relabel_consecutive(out)


def low_res_boxes(masks: np.ndarray, scale_x: float, scale_y: float, width: int, height: int) -> np.ndarray:
    """(N, 4) int64 inclusive pixel boxes of (N, mh, mw) low-resolution bool masks.

    One low-res cell is ``scale_x`` x ``scale_y`` pixels of a ``width`` x ``height``
    image (half-pixel rule). A mask edge is put half a cell beyond its outermost cells,
    where the logits of a sharp edge cross the threshold. Empty masks get ``[0, 0, 0, 0]``.
    """
    cells = mask_boxes(masks).astype(np.float64)
    out = np.empty(cells.shape, dtype=np.int64)
    out[:, 0] = np.ceil(cells[:, 0] * scale_x - 0.5)
    out[:, 1] = np.ceil(cells[:, 1] * scale_y - 0.5)
    out[:, 2] = np.floor((cells[:, 2] + 1) * scale_x - 0.5)
    out[:, 3] = np.floor((cells[:, 3] + 1) * scale_y - 0.5)
    out[:, [0, 2]] = np.clip(out[:, [0, 2]], 0, width - 1)
    out[:, [1, 3]] = np.clip(out[:, [1, 3]], 0, height - 1)
    out[:, 2] = np.maximum(out[:, 2], out[:, 0])
    out[:, 3] = np.maximum(out[:, 3], out[:, 1])
    out[~masks.any(axis=(1, 2))] = 0
    return out


def _taps(pixels: np.ndarray, scale: float, size: int):
    """Bilinear taps along one axis: for pixel indices, the two source cells (clamped to
    ``[0, size)``, i.e. edge replication) and the weight of the second."""
    u = (pixels + 0.5) / scale - 0.5
    i0 = np.floor(u)
    frac = (u - i0).astype(np.float32)
    i0 = i0.astype(np.int64)
    return np.clip(i0, 0, size - 1), np.clip(i0 + 1, 0, size - 1), frac


@dataclass
class _Candidate:
    """A mask that passed the low-resolution tests: its logits around its box."""

    logits: np.ndarray   # (rows, cols) float32, the low-res cells the resampling reads
    origin: tuple        # (row, col) of logits[0, 0] in the low-res frame
    region: tuple        # (x0, y0, x1, y1) inclusive crop pixels to resample


def _candidate(low: np.ndarray, box: np.ndarray, scale_x: float, scale_y: float, width: int,
               height: int) -> _Candidate:
    """Keep the part of one (mh, mw) low-res mask needed to resample it around ``box``."""
    # The threshold crossing lies within one cell of the outermost cells: pad by a cell.
    px, py = int(math.ceil(scale_x)) + 1, int(math.ceil(scale_y)) + 1
    x0, y0 = max(int(box[0]) - px, 0), max(int(box[1]) - py, 0)
    x1, y1 = min(int(box[2]) + px, width - 1), min(int(box[3]) + py, height - 1)
    mh, mw = low.shape
    c0 = _taps(np.array([x0]), scale_x, mw)[0][0]
    c1 = _taps(np.array([x1]), scale_x, mw)[1][0]
    r0 = _taps(np.array([y0]), scale_y, mh)[0][0]
    r1 = _taps(np.array([y1]), scale_y, mh)[1][0]
    return _Candidate(low[r0:r1 + 1, c0:c1 + 1].copy(), (int(r0), int(c0)), (x0, y0, x1, y1))


def _resample(c: _Candidate, scale_x: float, scale_y: float, shape: tuple) -> np.ndarray:
    """Bilinear (half-pixel rule) logits of a candidate over its pixel region, (ny, nx) float32."""
    mh, mw = shape
    x0, y0, x1, y1 = c.region
    r_a, r_b, fy = _taps(np.arange(y0, y1 + 1), scale_y, mh)
    c_a, c_b, fx = _taps(np.arange(x0, x1 + 1), scale_x, mw)
    r_a, r_b = r_a - c.origin[0], r_b - c.origin[0]
    c_a, c_b = c_a - c.origin[1], c_b - c.origin[1]
    rows = c.logits[r_a] * (1 - fy)[:, None] + c.logits[r_b] * fy[:, None]
    return rows[:, c_a] * (1 - fx)[None] + rows[:, c_b] * fx[None]


def generate_masks(image: np.ndarray, predictor, params: AmgParams = AmgParams(),
                   points: "np.ndarray | None" = None) -> MaskSet:
    """Run the automatic mask generator on an ``(H, W, 3) uint8`` RGB image.

    ``points`` (K, 2) pixel ``(x, y)``: prompt only these, on the whole image (no crops,
    no grids); the filters are the same. ``stats`` of the result counts: ``crops``,
    ``points``, ``batches`` (predict calls), ``predicted`` (masks out of the predictor),
    ``after_iou``, ``after_stability``, ``after_edge``, ``after_box_nms`` (summed over
    crops), ``resampled`` (masks brought to pixels) and ``after_crop_nms``.
    """
    H, W = image.shape[:2]
    p = params
    if points is None:
        grids = layer_point_grids(p.points_per_side, p.crop_n_layers, p.crop_n_points_downscale_factor)
        crops, layers = crop_boxes(H, W, p.crop_n_layers, p.crop_overlap_ratio)
    else:
        crops, layers = [[0, 0, W, H]], [0]
    stats = dict.fromkeys(("crops", "points", "batches", "predicted", "after_iou", "after_stability",
                           "after_edge", "after_box_nms", "resampled", "after_crop_nms"), 0)
    stats["crops"] = len(crops)
    t_start = time.perf_counter()
    seconds = {"encode": 0.0, "decode": 0.0}
    masks, cboxes, boxes, ious, stabs, pts_out = [], [], [], [], [], []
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
        cands, c_boxes, c_iou, c_stab, c_pts = [], [], [], [], []
        for s in range(0, len(pts), p.points_per_batch):
            batch = pts[s:s + p.points_per_batch]
            t0 = time.perf_counter()
            low_res, iou = predictor.predict(batch)
            seconds["decode"] += time.perf_counter() - t0
            stats["batches"] += 1
            B, Cm = iou.shape
            shape = low_res.shape[2:]
            rows, cols = predictor.low_res_extent(*shape)
            R, C = int(math.ceil(rows - 1e-9)), int(math.ceil(cols - 1e-9))
            sx, sy = cw / cols, ch / rows  # crop pixels per low-res cell
            low_res = low_res.reshape(B * Cm, *shape)
            iou = iou.reshape(-1).astype(np.float64)
            bpts = np.repeat(batch, Cm, axis=0)
            stats["predicted"] += len(iou)
            keep = np.flatnonzero(iou > p.pred_iou_thresh)
            stats["after_iou"] += len(keep)
            if not len(keep):
                continue
            region = low_res[keep, :R, :C]
            stab = stability_score(region, p.mask_threshold, p.stability_score_offset)
            ok = stab >= p.stability_score_thresh
            keep, region, stab = keep[ok], region[ok], stab[ok]
            stats["after_stability"] += len(keep)
            b = low_res_boxes(region > p.mask_threshold, sx, sy, cw, ch)
            ok = ~near_crop_edge(b + np.array([x0, y0, x0, y0]), crop, [0, 0, W, H], p.edge_tolerance_px)
            keep, b, stab = keep[ok], b[ok], stab[ok]
            stats["after_edge"] += len(keep)
            cands.extend(_candidate(low_res[k], b[j], sx, sy, cw, ch) for j, k in enumerate(keep))
            c_boxes.append(b)
            c_iou.append(iou[keep])
            c_stab.append(stab)
            c_pts.append(bpts[keep])
        if not cands:
            continue
        c_boxes, c_iou = np.concatenate(c_boxes), np.concatenate(c_iou)
        c_stab, c_pts = np.concatenate(c_stab), np.concatenate(c_pts)
        kept = nms(c_boxes, c_iou, p.box_nms_thresh)
        stats["after_box_nms"] += len(kept)
        for i in kept:  # only these are brought to pixels
            cand = cands[i]
            m = _resample(cand, sx, sy, shape) > p.mask_threshold
            stats["resampled"] += 1
            if not m.any():
                continue
            bx = mask_boxes(m[None])[0]
            ox, oy = cand.region[0] + x0, cand.region[1] + y0
            masks.append(m[bx[1]:bx[3] + 1, bx[0]:bx[2] + 1])
            boxes.append(bx + np.array([ox, oy, ox, oy]))
            cboxes.append(crop)
            ious.append(c_iou[i])
            stabs.append(c_stab[i])
            pts_out.append(c_pts[i] + np.array([x0, y0]))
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
