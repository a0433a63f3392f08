"""Tiny ONNX stand-ins for SAM and SAM2 with the official tensor names and shapes.

They are built with ``onnx.helper`` ops only and their answers are known, so the
automatic mask generator can be run end to end on them in a test.

What they compute
-----------------
The encoders keep the (normalised) image at 1/4 of the model resolution inside the
official embedding shapes: ``AveragePool(4)`` to 256x256, then ``SpaceToDepth(4)`` to
48 x 64 x 64, zero-padded to ``image_embeddings [1, 256, 64, 64]`` (SAM2 also returns
the 256x256 and 128x128 pools as ``high_res_feats_0/1``). The decoders undo that and
read three channels of the test images, which are drawn so each channel has a job:

* blue / red = object id: a *part* mask is every cell whose id is within ``PART_TOL``
  of the id under the prompt point, a *group* mask within ``GROUP_TOL`` (objects whose
  ids differ by less form a group, like SAM's part / whole outputs);
* red   = mask strength: logits are ``LOGIT_GAIN * (red - 0.5)`` inside the mask and
  ``-20`` outside, so a faint object (red just above 0.5) gives masks that are not
  stable under the +-1 logit offset;
* green = quality: predicted IoUs are green-at-the-point times ``IOU_FACTORS``.

Outputs follow the exports: the SAM decoder returns the 4 mask tokens (token 0, the
single-mask output, is a decoy: all foreground with IoU 1.0, which the multimask
generator must ignore), ``low_res_masks [1, 4, 256, 256]`` and the upscaled
``masks [1, 4, H, W]`` made inside the graph exactly as segment-anything's
``mask_postprocessing`` (bilinear to 1024, crop to the resized image, bilinear to
``orig_im_size``). ``single_mask=True`` mimics ``--return-single-mask``. The SAM2
decoder is batched (``point_coords [B, N, 2]``) and returns low-resolution
``masks [B, 3, 256, 256]`` and ``iou_predictions [B, 3]`` (samexporter's export).
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

PART_TOL = 0.045
GROUP_TOL = 0.12
LOGIT_GAIN = 40.0
OUTSIDE = -20.0
IOU_FACTORS = (0.5, 0.95, 0.93)  # multimask tokens 1, 2, 3
MEAN = np.array([123.675, 116.28, 103.53], dtype=np.float32)
STD = np.array([58.395, 57.12, 57.375], dtype=np.float32)
OPSET = 17
F = TensorProto.FLOAT
I64 = TensorProto.INT64


class _Graph:
    """A little builder: nodes, constants and unique names."""

    def __init__(self):
        self.nodes, self.inits, self._n = [], [], 0

    def name(self, base):
        self._n += 1
        return f"{base}_{self._n}"

    def const(self, value, dtype=np.float32):
        name = self.name("c")
        self.inits.append(numpy_helper.from_array(np.asarray(value, dtype=dtype), name))
        return name

    def op(self, op_type, inputs, out=None, **attrs):
        out = out or self.name(op_type.lower())
        self.nodes.append(helper.make_node(op_type, inputs, [out], **attrs))
        return out

    def model(self, inputs, outputs, path):
        graph = helper.make_graph(self.nodes, "tiny_sam", inputs, outputs, self.inits)
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
        model.ir_version = 8
        onnx.checker.check_model(model)
        onnx.save(model, str(path))
        return str(path)

    def slice(self, x, start, end, axis):
        return self.op(
            "Slice", [x, self.const([start], np.int64), self.const([end], np.int64), self.const([axis], np.int64)]
        )

    def pad_channels(self, x, have, want, rank=4):
        pads = [0] * (2 * rank)
        pads[rank + 1] = want - have
        return self.op("Pad", [x, self.const(pads, np.int64)])


# ------------------------------------------------------------------------------ encoders
def _embed_from_nchw(g: _Graph, x: str, out_embed: str) -> str:
    """[1,3,1024,1024] -> image embedding [1,256,64,64]; returns the 256x256 pool's name."""
    p4 = g.op("AveragePool", [x], kernel_shape=[4, 4], strides=[4, 4])
    s2d = g.op("SpaceToDepth", [p4], blocksize=4)
    g.op("Pad", [s2d, g.const([0, 0, 0, 0, 0, 256 - 48, 0, 0], np.int64)], out=out_embed)
    return p4


def build_sam_encoder(path, preprocess_inside: bool = False) -> str:
    """SAM encoder: ``x [1,3,1024,1024]`` normalised and padded -> ``image_embeddings``.

    ``preprocess_inside``: samexporter's ``--use-preprocess`` variant, input
    ``input_image [H, W, 3]`` float RGB 0..255 (long side already 1024); the graph
    normalises, pads to 1024x1024 and adds the batch axis.
    """
    g = _Graph()
    if preprocess_inside:
        inp = helper.make_tensor_value_info("input_image", F, ["image_height", "image_width", 3])
        x = g.op("Div", [g.op("Sub", ["input_image", g.const(MEAN)]), g.const(STD)])
        chw = g.op("Transpose", [x], perm=[2, 0, 1])
        hw = g.op(
            "Slice",
            [g.op("Shape", ["input_image"]), g.const([0], np.int64), g.const([2], np.int64), g.const([0], np.int64)],
        )
        missing = g.op("Sub", [g.const([1024, 1024], np.int64), hw])
        pads = g.op("Concat", [g.const([0, 0, 0, 0], np.int64), missing], axis=0)
        padded = g.op("Pad", [chw, pads])
        x = g.op("Unsqueeze", [padded, g.const([0], np.int64)])
    else:
        inp = helper.make_tensor_value_info("x", F, [1, 3, 1024, 1024])
        x = "x"
    _embed_from_nchw(g, x, "image_embeddings")
    out = helper.make_tensor_value_info("image_embeddings", F, [1, 256, 64, 64])
    return g.model([inp], [out], path)


def build_sam2_encoder(path) -> str:
    """SAM2 encoder: ``image [1,3,1024,1024]`` -> ``high_res_feats_0 [1,32,256,256]``,
    ``high_res_feats_1 [1,64,128,128]``, ``image_embed [1,256,64,64]``."""
    g = _Graph()
    p4 = _embed_from_nchw(g, "image", "image_embed")
    g.op("Pad", [p4, g.const([0, 0, 0, 0, 0, 32 - 3, 0, 0], np.int64)], out="high_res_feats_0")
    p8 = g.op("AveragePool", ["image"], kernel_shape=[8, 8], strides=[8, 8])
    g.op("Pad", [p8, g.const([0, 0, 0, 0, 0, 64 - 3, 0, 0], np.int64)], out="high_res_feats_1")
    inp = helper.make_tensor_value_info("image", F, [1, 3, 1024, 1024])
    outs = [
        helper.make_tensor_value_info("high_res_feats_0", F, [1, 32, 256, 256]),
        helper.make_tensor_value_info("high_res_feats_1", F, [1, 64, 128, 128]),
        helper.make_tensor_value_info("image_embed", F, [1, 256, 64, 64]),
    ]
    return g.model([inp], outs, path)


# ------------------------------------------------------------------------------ decoders
def _masks_and_ious(g: _Graph, img01: str, point_coords: str):
    """From the 0..1 RGB image [1,3,256,256] and prompts, the part / group logits
    ([B,1,256,256] each) and the green-at-the-point quality [B,1]."""
    p = g.op("Squeeze", [g.slice(point_coords, 0, 1, 1), g.const([1], np.int64)])  # [B, 2]
    cell = g.op("Floor", [g.op("Div", [g.op("Add", [p, g.const(0.5)]), g.const(4.0)])])
    cell = g.op("Cast", [g.op("Clip", [cell, g.const(0.0), g.const(255.0)])], to=I64)
    ix, iy = g.slice(cell, 0, 1, 1), g.slice(cell, 1, 2, 1)
    flat = g.op(
        "Squeeze", [g.op("Add", [g.op("Mul", [iy, g.const(256, np.int64)]), ix]), g.const([1], np.int64)]
    )  # [B]
    table = g.op("Reshape", [img01, g.const([3, 256 * 256], np.int64)])
    vals = g.op("Transpose", [g.op("Gather", [table, flat], axis=1)], perm=[1, 0])  # [B, 3]
    shape4 = g.const([-1, 1, 1, 1], np.int64)
    red_p, green_p, blue_p = (g.slice(vals, c, c + 1, 1) for c in range(3))  # [B, 1]
    red, blue = g.slice(img01, 0, 1, 1), g.slice(img01, 2, 3, 1)  # [1,1,256,256]
    strength = g.op("Mul", [g.op("Sub", [red, g.const(0.5)]), g.const(LOGIT_GAIN)])
    # The id is blue / red: mixing with the black background at edges keeps the ratio, so
    # a mask ends where the object covers half a cell, as a real edge would.
    ratio = g.op("Div", [blue, g.op("Max", [red, g.const(0.01)])])
    ratio_p = g.op("Div", [blue_p, g.op("Max", [red_p, g.const(0.01)])])
    dist = g.op("Abs", [g.op("Sub", [ratio, g.op("Reshape", [ratio_p, shape4])])])  # [B,1,256,256]
    # in * (strength - OUTSIDE) + OUTSIDE: a Where without onnxruntime's slow broadcasting one
    lift = g.op("Sub", [strength, g.const(OUTSIDE)])
    part, group = (
        g.op("Add", [g.op("Mul", [g.op("Cast", [g.op("Less", [dist, g.const(tol)])], to=F), lift]), g.const(OUTSIDE)])
        for tol in (PART_TOL, GROUP_TOL)
    )
    return part, group, green_p


def _unnormalise(g: _Graph, x: str) -> str:
    """Normalised RGB [1,3,h,w] back to 0..1."""
    std = g.const((STD / 255.0).reshape(1, 3, 1, 1))
    mean = g.const((MEAN / 255.0).reshape(1, 3, 1, 1))
    return g.op("Add", [g.op("Mul", [x, std]), mean])


def build_sam_decoder(
    path, single_mask: bool = False, official_upscale: bool = True, rename: dict | None = None
) -> str:
    """The official segment-anything decoder interface (``scripts/export_onnx_model.py``).

    Inputs ``image_embeddings [1,256,64,64]``, ``point_coords [1,N,2]``,
    ``point_labels [1,N]``, ``mask_input [1,1,256,256]``, ``has_mask_input [1]``,
    ``orig_im_size [2]``; outputs ``masks``, ``iou_predictions``, ``low_res_masks``.
    ``official_upscale=False`` makes ``masks`` with one bilinear resize instead of the
    official two (onnxruntime computes every output, and the 1024x1024 step costs
    ~15 ms per prompt: too slow for a whole generator run in a test).
    ``rename`` maps official input names to others (to test the name check).
    """
    rename = rename or {}
    g = _Graph()
    emb = rename.get("image_embeddings", "image_embeddings")
    coords = rename.get("point_coords", "point_coords")
    orig = rename.get("orig_im_size", "orig_im_size")
    e48 = g.slice(emb, 0, 48, 1)
    img01 = _unnormalise(g, g.op("DepthToSpace", [e48], blocksize=4, mode="DCR"))
    part, group, green = _masks_and_ious(g, img01, coords)
    if single_mask:
        low = g.op("Identity", [part])
        iou = g.op("Mul", [green, g.const(IOU_FACTORS[1])])
        n_masks = 1
    else:
        decoy = g.op("Add", [g.op("Mul", [part, g.const(0.0)]), g.const(20.0)])
        low = g.op("Concat", [decoy, part, part, group], axis=1)
        ious = [g.op("Mul", [green, g.const(f)]) for f in IOU_FACTORS]
        iou = g.op("Concat", [g.op("Add", [g.op("Mul", [green, g.const(0.0)]), g.const(1.0)])] + ious, axis=1)
        n_masks = 4
    g.op("Identity", [low], out="low_res_masks")
    g.op("Identity", [iou], out="iou_predictions")
    # segment-anything's mask_postprocessing: to 1024, crop the unpadded part, to orig size.
    scale = g.op("Div", [g.const(1024.0), g.op("ReduceMax", [orig], keepdims=0)])
    pre = g.op("Cast", [g.op("Floor", [g.op("Add", [g.op("Mul", [orig, scale]), g.const(0.5)])])], to=I64)
    if official_upscale:
        up = g.op(
            "Resize",
            [low, "", g.const([1.0, 1.0, 4.0, 4.0])],
            mode="linear",
            coordinate_transformation_mode="half_pixel",
        )
        cropped = g.op("Slice", [up, g.const([0, 0], np.int64), pre, g.const([2, 3], np.int64)])
    else:
        low_pre = g.op("Cast", [g.op("Ceil", [g.op("Div", [g.op("Cast", [pre], to=F), g.const(4.0)])])], to=I64)
        cropped = g.op("Slice", [low, g.const([0, 0], np.int64), low_pre, g.const([2, 3], np.int64)])
    sizes = g.op("Concat", [g.const([1, n_masks], np.int64), g.op("Cast", [orig], to=I64)], axis=0)
    g.op("Resize", [cropped, "", "", sizes], out="masks", mode="linear", coordinate_transformation_mode="half_pixel")
    names = [
        (emb, [1, 256, 64, 64]),
        (coords, [1, "num_points", 2]),
        (rename.get("point_labels", "point_labels"), [1, "num_points"]),
        (rename.get("mask_input", "mask_input"), [1, 1, 256, 256]),
        (rename.get("has_mask_input", "has_mask_input"), [1]),
        (orig, [2]),
    ]
    inputs = [helper.make_tensor_value_info(n, F, s) for n, s in names]
    outputs = [
        helper.make_tensor_value_info("masks", F, [1, n_masks, "h", "w"]),
        helper.make_tensor_value_info("iou_predictions", F, [1, n_masks]),
        helper.make_tensor_value_info("low_res_masks", F, [1, n_masks, 256, 256]),
    ]
    return g.model(inputs, outputs, path)


def build_sam2_decoder(path) -> str:
    """samexporter's SAM2 decoder: inputs ``image_embed``, ``high_res_feats_0``,
    ``high_res_feats_1``, ``point_coords [B,N,2]``, ``point_labels [B,N]``,
    ``mask_input [B,1,256,256]``, ``has_mask_input [B]``; outputs low-resolution
    ``masks [B,3,256,256]`` and ``iou_predictions [B,3]`` (the padding point is added
    inside the real model, so callers send only their own points)."""
    g = _Graph()
    img01 = _unnormalise(g, g.slice("high_res_feats_0", 0, 3, 1))
    part, group, green = _masks_and_ious(g, img01, "point_coords")
    g.op("Concat", [part, part, group], out="masks", axis=1)
    g.op("Concat", [g.op("Mul", [green, g.const(f)]) for f in IOU_FACTORS], out="iou_predictions", axis=1)
    names = [
        ("image_embed", [1, 256, 64, 64]),
        ("high_res_feats_0", [1, 32, 256, 256]),
        ("high_res_feats_1", [1, 64, 128, 128]),
        ("point_coords", ["num_labels", "num_points", 2]),
        ("point_labels", ["num_labels", "num_points"]),
        ("mask_input", ["num_labels", 1, 256, 256]),
        ("has_mask_input", ["num_labels"]),
    ]
    inputs = [helper.make_tensor_value_info(n, F, s) for n, s in names]
    outputs = [
        helper.make_tensor_value_info("masks", F, ["num_labels", 3, 256, 256]),
        helper.make_tensor_value_info("iou_predictions", F, ["num_labels", 3]),
    ]
    return g.model(inputs, outputs, path)


# ------------------------------------------------------------------------------- images
def draw(height: int, width: int, objects) -> np.ndarray:
    """An (H, W, 3) uint8 test image: black, with rectangles ``(y0, y1, x0, x1, red,
    green, blue)`` in 0..1 (see the module docstring for what each channel means)."""
    img = np.zeros((height, width, 3), dtype=np.float64)
    for y0, y1, x0, x1, r, gr, b in objects:
        img[y0:y1, x0:x1] = (r, gr, b)
    return np.round(img * 255).astype(np.uint8)


def random_scene(seed: int, height: int, width: int, n: int) -> np.ndarray:
    """A reproducible test image of ``n`` overlapping rectangles (full mask strength, good
    quality, random ids), for comparing generator versions on more than a few objects."""
    rng = np.random.default_rng(seed)
    objects = []
    for _ in range(n):
        y0, x0 = int(rng.integers(0, height - 10)), int(rng.integers(0, width - 10))
        objects.append(
            (
                y0,
                y0 + int(rng.integers(6, height // 3)),
                x0,
                x0 + int(rng.integers(6, width // 3)),
                1.0,
                float(rng.uniform(0.9, 1)),
                float(rng.uniform(0.05, 1)),
            )
        )
    return draw(height, width, objects)
