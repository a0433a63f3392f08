"""Export SAM ViT-B, MobileSAM and SAM2-tiny with **random weights** to ONNX (a dev tool).

The models are built from their own published code with no checkpoint, so the ONNX
graphs have the real architectures and cost the real compute, while their answers mean
nothing. ``headless/bench.py sam --models DIR`` times them; nothing here is a runtime
dependency and the files are never committed (they are 40-400 MB).

Needs torch and the model packages, in a venv of their own (never the project's)::

    python3.11 -m venv ../i14-venv
    ../i14-venv/bin/pip install torch==2.14.1 onnx onnxruntime onnxscript segment-anything==1.0 \
        hydra-core iopath timm
    SAM2_BUILD_CUDA=0 ../i14-venv/bin/pip install --no-build-isolation --no-deps sam2==1.1.0 \
        mobilesam-mirror==1.0.0
    ../i14-venv/bin/python headless/export_random_sam.py out/random_sam [--only vit_b,mobile_sam,sam2_t]

With ``--checkpoint`` (one model in ``--only``) the official weights are loaded instead:
the same graphs, usable by the add-on, with the decoder batched and its output at low
resolution (the fastest form for the generator).

Where the model code comes from (PyPI):

* SAM ViT-B: ``segment-anything`` 1.0 (Meta's package); decoder exported from its own
  ``SamOnnxModel`` (the graph of ``scripts/export_onnx_model.py``) with the prompt batch
  axis dynamic (64 prompts per call) and only the low-resolution outputs (see
  :class:`_LowResDecoder`);
* MobileSAM: ``mobilesam-mirror`` 1.0.0, a packaging of the MobileSAM authors' code
  (TinyViT-5M image encoder + SAM's prompt encoder and mask decoder; the authors
  publish it on GitHub only), exported the same way;
* SAM2-tiny: ``sam2`` 1.1.0, a packaging of Meta's SAM 2 code with its configs
  (``sam2.1_hiera_t``); the encoder wrapper returns the backbone features the image
  predictor keeps (``high_res_feats_0/1``, ``image_embed`` with ``no_mem_embed``
  added), the decoder wrapper runs the prompt encoder and mask decoder on a batch of
  point prompts (``multimask_output``), the tensor names of samexporter's exports.

Every file gets the tensor names ``addon/segmenters/sam_onnx.py`` reads.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import torch
from torch import nn

OPSET = 17


def _export(module, args, path, input_names, output_names, dynamic_axes=None):
    t0 = time.perf_counter()
    with torch.no_grad():
        torch.onnx.export(
            module,
            args,
            path,
            input_names=input_names,
            output_names=output_names,
            dynamic_axes=dynamic_axes or {},
            opset_version=OPSET,
            do_constant_folding=True,
            dynamo=False,
        )
    size = os.path.getsize(path) / 2**20
    print(f"  {os.path.basename(path)}: {size:.0f} MB in {time.perf_counter() - t0:.0f} s", flush=True)


class _Encoder(nn.Module):
    """SAM / MobileSAM image encoder: normalised, padded ``[1, 3, 1024, 1024]`` -> embeddings."""

    def __init__(self, sam):
        super().__init__()
        self.encoder = sam.image_encoder

    def forward(self, x):
        return self.encoder(x)


class _LowResDecoder(nn.Module):
    """``SamOnnxModel`` without its in-graph upscaling: ``iou_predictions [B, 4]`` and
    ``low_res_masks [B, 4, 256, 256]`` only.

    onnxruntime computes every output of a graph, and the official ``masks`` output
    (bilinear to 1024 x 1024, crop, resize to ``orig_im_size``) costs more than the
    decoder itself once 64 prompts run per call; the generator reads ``low_res_masks``
    anyway. ``orig_im_size`` stays an input (the official interface) without effect.
    """

    def __init__(self, onnx_model):
        super().__init__()
        self.m = onnx_model

    def forward(self, image_embeddings, point_coords, point_labels, mask_input, has_mask_input, orig_im_size):
        m = self.m
        sparse = m._embed_points(point_coords, point_labels)
        dense = m._embed_masks(mask_input, has_mask_input)
        masks, scores = m.model.mask_decoder.predict_masks(
            image_embeddings=image_embeddings,
            image_pe=m.model.prompt_encoder.get_dense_pe(),
            sparse_prompt_embeddings=sparse,
            dense_prompt_embeddings=dense,
        )
        return scores + 0.0 * orig_im_size.sum(), masks


def export_sam_like(sam, onnx_model_cls, out_dir, name):
    """Encoder and (batch-dynamic, low-resolution output) decoder of a segment-anything
    style model."""
    sam.eval()
    _export(
        _Encoder(sam),
        (torch.randn(1, 3, 1024, 1024),),
        os.path.join(out_dir, f"{name}_encoder.onnx"),
        ["x"],
        ["image_embeddings"],
    )
    dec = _LowResDecoder(onnx_model_cls(sam, return_single_mask=False))
    b, n = 2, 2
    args = (
        torch.randn(1, 256, 64, 64),
        torch.randint(0, 1024, (b, n, 2)).float(),
        torch.tensor([[1.0, -1.0]] * b),
        torch.zeros(b, 1, 256, 256),
        torch.zeros(1),
        torch.tensor([768.0, 1024.0]),
    )
    _export(
        dec,
        args,
        os.path.join(out_dir, f"{name}_decoder.onnx"),
        ["image_embeddings", "point_coords", "point_labels", "mask_input", "has_mask_input", "orig_im_size"],
        ["iou_predictions", "low_res_masks"],
        {
            "point_coords": {0: "batch", 1: "num_points"},
            "point_labels": {0: "batch", 1: "num_points"},
            "mask_input": {0: "batch"},
            "iou_predictions": {0: "batch"},
            "low_res_masks": {0: "batch"},
        },
    )


def build_vit_b(out_dir, checkpoint=None):
    from segment_anything import sam_model_registry
    from segment_anything.utils.onnx import SamOnnxModel

    torch.manual_seed(0)
    export_sam_like(sam_model_registry["vit_b"](checkpoint=checkpoint), SamOnnxModel, out_dir, "sam_vit_b")


def build_mobile_sam(out_dir, checkpoint=None):
    from mobile_sam import sam_model_registry
    from mobile_sam.utils.onnx import SamOnnxModel

    torch.manual_seed(0)
    export_sam_like(sam_model_registry["vit_t"](checkpoint=checkpoint), SamOnnxModel, out_dir, "mobile_sam")


class _Sam2Encoder(nn.Module):
    """SAM2 ``image [1, 3, 1024, 1024]`` -> ``high_res_feats_0``, ``high_res_feats_1``, ``image_embed``."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, image):
        m = self.model
        backbone = m.forward_image(image)
        _, feats, _, _ = m._prepare_backbone_features(backbone)
        if m.directly_add_no_mem_embed:  # what the image predictor does with no memory
            feats[-1] = feats[-1] + m.no_mem_embed
        sizes = [(256, 256), (128, 128), (64, 64)]
        maps = [f.permute(1, 2, 0).reshape(1, -1, h, w) for f, (h, w) in zip(feats, sizes)]
        return maps[0], maps[1], maps[2]


class _Sam2Decoder(nn.Module):
    """Point prompts ``[B, N, 2]`` (1024 frame; the prompt encoder pads) -> 3 low-res masks each."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(
        self, image_embed, high_res_feats_0, high_res_feats_1, point_coords, point_labels, mask_input, has_mask_input
    ):
        pe = self.model.sam_prompt_encoder
        sparse, _ = pe(points=(point_coords, point_labels), boxes=None, masks=None)
        has = has_mask_input.reshape(-1, 1, 1, 1)
        dense = has * pe.mask_downscaling(mask_input) + (1 - has) * pe.no_mask_embed.weight.reshape(1, -1, 1, 1)
        masks, iou, _, _ = self.model.sam_mask_decoder(
            image_embeddings=image_embed,
            image_pe=pe.get_dense_pe(),
            sparse_prompt_embeddings=sparse,
            dense_prompt_embeddings=dense,
            multimask_output=True,
            repeat_image=True,
            high_res_features=[high_res_feats_0, high_res_feats_1],
        )
        return masks, iou


def build_sam2_t(out_dir, checkpoint=None):
    from sam2.build_sam import build_sam2

    torch.manual_seed(0)
    model = build_sam2("configs/sam2.1/sam2.1_hiera_t.yaml", ckpt_path=checkpoint, device="cpu", mode="eval")
    _export(
        _Sam2Encoder(model).eval(),
        (torch.randn(1, 3, 1024, 1024),),
        os.path.join(out_dir, "sam2_t_encoder.onnx"),
        ["image"],
        ["high_res_feats_0", "high_res_feats_1", "image_embed"],
    )
    b, n = 2, 1
    args = (
        torch.randn(1, 256, 64, 64),
        torch.randn(1, 32, 256, 256),
        torch.randn(1, 64, 128, 128),
        torch.randint(0, 1024, (b, n, 2)).float(),
        torch.ones(b, n),
        torch.zeros(b, 1, 256, 256),
        torch.zeros(b),
    )
    _export(
        _Sam2Decoder(model).eval(),
        args,
        os.path.join(out_dir, "sam2_t_decoder.onnx"),
        [
            "image_embed",
            "high_res_feats_0",
            "high_res_feats_1",
            "point_coords",
            "point_labels",
            "mask_input",
            "has_mask_input",
        ],
        ["masks", "iou_predictions"],
        {
            "point_coords": {0: "batch", 1: "num_points"},
            "point_labels": {0: "batch", 1: "num_points"},
            "mask_input": {0: "batch"},
            "has_mask_input": {0: "batch"},
            "masks": {0: "batch"},
            "iou_predictions": {0: "batch"},
        },
    )


BUILDERS = {"vit_b": build_vit_b, "mobile_sam": build_mobile_sam, "sam2_t": build_sam2_t}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", help="folder for the .onnx files")
    ap.add_argument("--only", default=",".join(BUILDERS), help="comma-separated: " + ", ".join(BUILDERS))
    ap.add_argument(
        "--checkpoint",
        default=None,
        help="the official weights (.pth / .pt) of the one model named by --only: the same "
        "graphs with real weights (batched, low-resolution decoder)",
    )
    args = ap.parse_args(argv)
    if args.checkpoint and "," in args.only:
        ap.error("--checkpoint goes with one model in --only")
    os.makedirs(args.out, exist_ok=True)
    torch.set_num_threads(2)
    failed = []
    for name in args.only.split(","):
        print(f"{name}:", flush=True)
        try:
            BUILDERS[name](args.out, args.checkpoint)
        except Exception as e:  # report and go on with the others
            print(f"  FAILED: {type(e).__name__}: {str(e).splitlines()[0][:300]}", flush=True)
            failed.append(name)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
