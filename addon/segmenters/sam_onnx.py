"""SAM and SAM2 through onnxruntime, with the paper's automatic mask generator.

Supported model pairs (told apart by the decoder's tensor names, DESIGN.md §4):

**SAM** (segment-anything ``scripts/export_onnx_model.py``; samexporter)
    decoder inputs ``image_embeddings [1,256,64,64]``, ``point_coords [1,N,2]``,
    ``point_labels [1,N]``, ``mask_input [1,1,256,256]``, ``has_mask_input [1]``,
    ``orig_im_size [2]``; outputs ``masks``, ``iou_predictions``, ``low_res_masks``.
    Point coordinates are in the frame of the image resized to long side 1024
    (``ResizeLongestSide``), with the padding point ``(0, 0)`` label -1 appended.
    The encoder's one input is either ``[1,3,1024,1024]`` (normalised with SAM's pixel
    mean / std, zero-padded bottom-right) or samexporter's preprocess-inside variant
    ``[H,W,3]`` (RGB 0..255, long side 1024) -> ``image_embeddings``.
    We read ``low_res_masks`` when present and upscale them ourselves: the exported
    ``masks`` bake the crop of the dummy image's aspect ratio into the graph when traced.
    Decoders returning 4 masks (all mask tokens) use tokens 1..3 (multimask output, as
    the generator does); ``--return-single-mask`` exports (1 mask) use theirs.
    Exports with a fixed batch of 1 prompt (the official one) run one prompt per call.

**SAM2** (samexporter / ONNX-SAM2 exports)
    encoder ``[1,3,1024,1024]`` (the image stretched to 1024x1024, same normalisation)
    -> ``high_res_feats_0``, ``high_res_feats_1``, ``image_embed``; batched decoder
    inputs ``image_embed``, ``high_res_feats_0``, ``high_res_feats_1``,
    ``point_coords [B,N,2]``, ``point_labels [B,N]``, ``mask_input [B,1,256,256]``,
    ``has_mask_input`` (+ ``orig_im_size`` in some exports); outputs ``masks`` (low
    resolution, 3 per prompt) and ``iou_predictions``. Coordinates are scaled by
    1024 / width and 1024 / height; the model adds its padding point itself.

The encoder's input is found from the session, never by name. Mask logits go back to
the image with one bilinear resampling of the low-resolution logits over exactly the
region the image occupies in the model frame (SAM upsamples, crops and resizes: the
same geometry with one interpolation instead of two). Resizing the image to the model
uses OpenCV bilinear (``INTER_AREA`` when shrinking, as anti-aliasing), where SAM uses
PIL bilinear.

**Modes.** ``amg`` is the paper's automatic mask generator; ``seeds`` encodes each
image once and prompts the decoder only around the render-and-compare seeds
(:func:`seed_prompts`), the same filters and label-map rule applied to those prompts.

**Where it runs.** Sessions ask for the first GPU execution provider onnxruntime
offers (CUDA, DirectML, Core ML: :func:`pick_providers`), then the CPU; ``threads``
sets onnxruntime's intra-op threads. The provider really used is ``provider``.

onnxruntime is imported only when a SAM segmenter is built; without it the error says
which package to install, and the default segmenter keeps working.
"""

from __future__ import annotations

import hashlib
import os

import cv2
import numpy as np

from ..core.errors import InputError
from .amg import AmgParams, MaskSet, Resampler, generate_masks, point_grid
from .base import COLOR, Segmenter, depth_to_rgb8, image_kind

SAM_DECODER_INPUTS = (
    "image_embeddings",
    "point_coords",
    "point_labels",
    "mask_input",
    "has_mask_input",
    "orig_im_size",
)
SAM2_DECODER_INPUTS = (
    "image_embed",
    "high_res_feats_0",
    "high_res_feats_1",
    "point_coords",
    "point_labels",
    "mask_input",
    "has_mask_input",
)
SAM2_OPTIONAL_INPUTS = ("orig_im_size",)
SAM_ENCODER_OUTPUTS = ("image_embeddings",)
SAM2_ENCODER_OUTPUTS = ("image_embed", "high_res_feats_0", "high_res_feats_1")
# SAM's pixel normalisation (0..255 RGB); SAM2's ImageNet mean / std on 0..1 is the same.
PIXEL_MEAN = np.array([123.675, 116.28, 103.53], dtype=np.float32)
PIXEL_STD = np.array([58.395, 57.12, 57.375], dtype=np.float32)
MODEL_SIZE = 1024
# Execution providers tried before the CPU, in this order, when onnxruntime has them.
GPU_PROVIDERS = ("CUDAExecutionProvider", "DmlExecutionProvider", "CoreMLExecutionProvider")
PROVIDER_NAMES = {
    "CUDAExecutionProvider": "CUDA (NVIDIA GPU)",
    "DmlExecutionProvider": "DirectML (GPU)",
    "CoreMLExecutionProvider": "Core ML (Apple)",
    "CPUExecutionProvider": "the CPU",
}
MODES = ("amg", "seeds")
# Seed-prompted mode: coarse grid cells prompted around each cell holding seeds, and how
# much finer the grid of points put on the seed pixels themselves is.
SEED_RING = 1
SEED_FINE = 2
_ORT_TYPES = {
    "tensor(float)": np.float32,
    "tensor(float16)": np.float16,
    "tensor(double)": np.float64,
    "tensor(int64)": np.int64,
    "tensor(int32)": np.int32,
    "tensor(uint8)": np.uint8,
}


def import_onnxruntime():
    """The onnxruntime module, or :class:`InputError` naming the package to install."""
    try:
        import onnxruntime
    except ImportError:
        raise InputError(None, "SAM needs the onnxruntime package: pip install onnxruntime") from None
    return onnxruntime


def model_fingerprint(path) -> str:
    """12 hex digits identifying a model file cheaply: sha1 of its size and first and
    last MiB (weights in external data files are not covered)."""
    size = os.path.getsize(path)
    h = hashlib.sha1(str(size).encode())
    with open(path, "rb") as f:
        h.update(f.read(1 << 20))
        if size > 2 << 20:
            f.seek(-(1 << 20), os.SEEK_END)
            h.update(f.read())
    return h.hexdigest()[:12]


def pick_providers(available) -> list:
    """The execution providers to ask onnxruntime for, best first, from the ``available``
    ones (``onnxruntime.get_available_providers()``): the first of
    :data:`GPU_PROVIDERS` present, then the CPU (onnxruntime falls back to it when the
    GPU provider cannot start, e.g. without the CUDA libraries)."""
    gpu = [name for name in GPU_PROVIDERS if name in available]
    return gpu[:1] + ["CPUExecutionProvider"]


def describe_providers() -> str:
    """One line for the user: which execution provider SAM would run on here."""
    try:
        ort = import_onnxruntime()
    except InputError as e:
        return str(e)
    chosen = pick_providers(ort.get_available_providers())[0]
    return f"SAM runs on {PROVIDER_NAMES.get(chosen, chosen)} (onnxruntime {ort.__version__})"


def _open_session(ort, path, role: str, providers=None, threads: int = 0):
    if not path:
        raise InputError(None, f"no SAM {role} ONNX file given")
    if not os.path.isfile(path):
        raise InputError(path, f"SAM {role} model not found")
    options = ort.SessionOptions()
    options.log_severity_level = 3  # errors only: unused-initialiser warnings are noise here
    if threads > 0:
        options.intra_op_num_threads = int(threads)
    providers = providers or pick_providers(ort.get_available_providers())
    try:
        return ort.InferenceSession(os.fspath(path), options, providers=list(providers))
    except Exception as e:  # onnxruntime raises its own pybind exception types
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(path, f"cannot load the SAM {role} as an ONNX model ({first[:200]})") from None


def _names(items) -> list:
    return [x.name for x in items]


def _static(dim):
    """A declared dimension as an int, or None when it is dynamic."""
    return dim if isinstance(dim, int) and dim > 0 else None


def _resize(image: np.ndarray, width: int, height: int) -> np.ndarray:
    shrink = width < image.shape[1] or height < image.shape[0]
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


class OnnxSamPredictor:
    """A promptable SAM / SAM2 predictor on an encoder and a decoder ONNX file.

    Implements the predictor interface of :mod:`.amg` (``set_image``, ``predict``,
    ``low_res_extent``; ``to_image`` resamples whole masks). ``variant`` is ``"sam"`` or
    ``"sam2"``; ``decoder_runs`` counts
    decoder calls.
    """

    def __init__(self, encoder_path, decoder_path, providers=None, threads: int = 0):
        ort = import_onnxruntime()
        self.encoder_path, self.decoder_path = os.fspath(encoder_path), os.fspath(decoder_path)
        self._enc = _open_session(ort, self.encoder_path, "encoder", providers, threads)
        self._dec = _open_session(ort, self.decoder_path, "decoder", providers, threads)
        #: The provider onnxruntime really runs the encoder on (after any fallback).
        self.provider = self._enc.get_providers()[0]
        self.threads = int(threads)
        self.variant = self._check_decoder()
        self._check_encoder()
        self.decoder_runs = 0
        self._no_mask = None
        self._image_shape = None
        self._embedding = None

    # -- interface checks ------------------------------------------------------------
    def _check_decoder(self) -> str:
        inputs = _names(self._dec.get_inputs())
        have = set(inputs)
        if set(SAM_DECODER_INPUTS) == have:
            variant = "sam"
        elif set(SAM2_DECODER_INPUTS) <= have <= set(SAM2_DECODER_INPUTS + SAM2_OPTIONAL_INPUTS):
            variant = "sam2"
        else:
            raise InputError(
                self.decoder_path,
                f"not a SAM or SAM2 decoder: its inputs are [{', '.join(inputs)}]; expected "
                f"SAM [{', '.join(SAM_DECODER_INPUTS)}] or SAM2 [{', '.join(SAM2_DECODER_INPUTS)}"
                f" (+ orig_im_size)]",
            )
        outputs = _names(self._dec.get_outputs())
        mask_out = [n for n in ("low_res_masks", "masks") if n in outputs]
        if "iou_predictions" not in outputs or not mask_out:
            raise InputError(
                self.decoder_path,
                f"{variant.upper()} decoder outputs are [{', '.join(outputs)}]; expected "
                "iou_predictions and masks (or low_res_masks)",
            )
        self._dec_outputs = ["iou_predictions", mask_out[0]]
        dims = {i.name: i.shape for i in self._dec.get_inputs()}
        batch = _static(dims["point_coords"][0]) if len(dims["point_coords"]) == 3 else None
        if batch not in (None, 1):
            raise InputError(
                self.decoder_path,
                f"decoder takes a fixed batch of {batch} prompts; only 1 or a dynamic batch is supported",
            )
        self._batched = batch is None
        self._dec_types = {i.name: _ORT_TYPES.get(i.type, np.float32) for i in self._dec.get_inputs()}
        self._dec_dims = dims
        return variant

    def _check_encoder(self):
        inputs = self._enc.get_inputs()
        if len(inputs) != 1:
            raise InputError(
                self.encoder_path, f"a SAM encoder has one input, this one has [{', '.join(_names(inputs))}]"
            )
        inp = inputs[0]
        self._enc_input, self._enc_type = inp.name, _ORT_TYPES.get(inp.type, np.float32)
        shape = list(inp.shape)
        if len(shape) == 4 and _static(shape[1]) == 3:
            self._enc_layout = "nchw"
            self._size = _static(shape[2]) or MODEL_SIZE
        elif len(shape) == 3 and _static(shape[2]) == 3 and self.variant == "sam":
            self._enc_layout = "hwc"  # samexporter --use-preprocess: normalises and pads inside
            self._size = MODEL_SIZE
        else:
            raise InputError(
                self.encoder_path,
                f"encoder input {inp.name} has shape {shape}; expected [1, 3, 1024, 1024] (or [H, W, 3] for SAM)",
            )
        want = SAM_ENCODER_OUTPUTS if self.variant == "sam" else SAM2_ENCODER_OUTPUTS
        outputs = _names(self._enc.get_outputs())
        if not set(want) <= set(outputs):
            raise InputError(
                self.encoder_path,
                f"encoder outputs are [{', '.join(outputs)}]; the {self.variant.upper()} "
                f"decoder needs [{', '.join(want)}]",
            )
        self._enc_outputs = list(want)

    # -- the predictor interface -----------------------------------------------------
    def _model_frame(self, h: int, w: int):
        """(frame_h, frame_w): the image's size inside the model's square input."""
        if self.variant == "sam2":
            return self._size, self._size  # stretched to the whole square
        scale = self._size / max(h, w)
        return int(h * scale + 0.5), int(w * scale + 0.5)  # ResizeLongestSide

    def set_image(self, image: np.ndarray) -> None:
        """Encode an ``(h, w, 3) uint8`` RGB image."""
        h, w = image.shape[:2]
        fh, fw = self._model_frame(h, w)
        resized = _resize(image, fw, fh)
        if self._enc_layout == "hwc":
            x = resized.astype(np.float32)
        else:
            x = np.zeros((1, 3, self._size, self._size), dtype=np.float32)
            for c in range(3):  # per channel, in place: 4x faster than one transposed expression
                plane = x[0, c, :fh, :fw]
                plane[...] = resized[:, :, c]
                plane -= PIXEL_MEAN[c]
                plane /= PIXEL_STD[c]
        out = self._enc.run(self._enc_outputs, {self._enc_input: x.astype(self._enc_type, copy=False)})
        # Cast once here, not on every decoder call (embeddings are megabytes).
        self._embedding = {
            k: v.astype(self._dec_types.get(k, v.dtype), copy=False) for k, v in zip(self._enc_outputs, out)
        }
        self._image_shape = (h, w)

    def _feeds(self, coords: np.ndarray, labels: np.ndarray) -> dict:
        h, w = self._image_shape
        n = coords.shape[0]
        emb = self._embedding["image_embeddings" if self.variant == "sam" else "image_embed"]
        mask_dims = self._dec_dims["mask_input"]
        mh = _static(mask_dims[2]) or 4 * emb.shape[2]
        mw = _static(mask_dims[3]) or 4 * emb.shape[3]
        t = self._dec_types
        feeds = {k: v for k, v in self._embedding.items() if k in t}
        if self._no_mask is None or self._no_mask.shape[0] != n:  # megabytes: made once per batch size
            self._no_mask = np.zeros((n, 1, mh, mw), dtype=t["mask_input"])
        feeds.update(
            point_coords=coords.astype(t["point_coords"]),
            point_labels=labels.astype(t["point_labels"]),
            mask_input=self._no_mask,
            # shape [1] broadcasts against any batch inside the exported graphs
            has_mask_input=np.zeros(1, dtype=t["has_mask_input"]),
        )
        if "orig_im_size" in t:
            feeds["orig_im_size"] = np.array([h, w], dtype=t["orig_im_size"])
        return feeds

    def predict(self, points: np.ndarray):
        """Masks for single-point prompts: points ``(B, 2)`` ``(x, y)`` image pixels.

        Returns ``low_res (B, C, mh, mw)`` float32 logits and ``iou (B, C)`` float32.
        """
        h, w = self._image_shape
        fh, fw = self._model_frame(h, w)
        pts = np.asarray(points, dtype=np.float64) * np.array([fw / w, fh / h])
        if self.variant == "sam":  # the official export expects the padding point
            coords = np.stack([pts, np.zeros_like(pts)], axis=1)
            labels = np.tile(np.array([[1.0, -1.0]]), (len(pts), 1))
        else:
            coords, labels = pts[:, None, :], np.ones((len(pts), 1))
        if self._batched:
            chunks = [(coords, labels)]
        else:
            chunks = [(coords[i : i + 1], labels[i : i + 1]) for i in range(len(pts))]
        ious, masks = [], []
        for c, lab in chunks:
            iou, m = self._dec.run(self._dec_outputs, self._feeds(c, lab))
            self.decoder_runs += 1
            ious.append(iou)
            masks.append(m)
        iou, masks = (ious[0], masks[0]) if len(ious) == 1 else (np.concatenate(ious), np.concatenate(masks))
        C = iou.shape[1]
        if C == 4:  # all mask tokens: token 0 is the single-mask output
            iou, masks = iou[:, 1:], masks[:, 1:]
        elif C not in (1, 3):
            raise InputError(self.decoder_path, f"decoder returns {C} masks per prompt; expected 1, 3 or 4")
        return masks.astype(np.float32, copy=False), iou.astype(np.float32, copy=False)

    def low_res_extent(self, mh: int, mw: int):
        """(rows, cols): the image's part of ``(mh, mw)`` low-resolution logits (floats)."""
        h, w = self._image_shape
        fh, fw = self._model_frame(h, w)
        return fh * mh / self._size, fw * mw / self._size

    def to_image(self, low_res: np.ndarray) -> np.ndarray:
        """``(N, mh, mw)`` decoder logits -> ``(N, h, w)`` float32 logits on the whole image."""
        h, w = self._image_shape
        n, mh, mw = low_res.shape
        rs = Resampler(mh, mw, *self.low_res_extent(mh, mw), h, w)
        return np.stack([rs.resample(m) for m in low_res]) if n else np.zeros((0, h, w), np.float32)


def seed_prompts(seeds: np.ndarray, n_per_side: int = 32, ring: int = SEED_RING, fine: int = SEED_FINE) -> np.ndarray:
    """Prompt points for seed-prompted masks: ``(K, 2)`` float pixel ``(x, y)``.

    ``seeds`` (H, W) bool: pixels showing a seed vertex. The image is cut into the
    ``n_per_side`` x ``n_per_side`` cells of the generator's grid; the points are

    * the grid points of every cell within ``ring`` cells of a cell holding seeds (so the
      surroundings of a change are prompted as the full grid would, and a mask reaching
      beyond the seeds finds the rest of the object);
    * the points of a ``fine`` times finer grid lying on seed pixels (small changes get a
      prompt even where no coarse grid point falls on them).

    Points are in the generator's order (rows of the coarse grid, then the fine ones),
    without duplicates.
    """
    seeds = np.asarray(seeds, dtype=bool)
    H, W = seeds.shape
    n = int(n_per_side)
    if not seeds.any():
        return np.zeros((0, 2))
    ys, xs = np.nonzero(seeds)
    cells = np.zeros((n, n), dtype=bool)
    cells[(ys * n) // H, (xs * n) // W] = True
    near = cells.copy()
    for dy in range(-ring, ring + 1):
        for dx in range(-ring, ring + 1):
            shifted = np.zeros_like(cells)
            shifted[max(dy, 0) : n + min(dy, 0), max(dx, 0) : n + min(dx, 0)] = cells[
                max(-dy, 0) : n + min(-dy, 0), max(-dx, 0) : n + min(-dx, 0)
            ]
            near |= shifted
    coarse = point_grid(n).reshape(n, n, 2)[near] * np.array([W, H])
    on = point_grid(fine * n) * np.array([W, H])
    fx = np.clip(on[:, 0].astype(int), 0, W - 1)
    fy = np.clip(on[:, 1].astype(int), 0, H - 1)
    return np.concatenate([coarse, on[seeds[fy, fx]]])


class SamSegmenter(Segmenter):
    """SAM / SAM2 masks from the automatic mask generator, or prompted at the seeds.

    Parameters
    ----------
    encoder, decoder : path
        The ONNX pair (SAM or SAM2, detected from the tensor names).
    depth_low_pct, depth_high_pct : float
        Percentiles stretched to the 8-bit range when a depth image is segmented
        (:func:`.base.depth_to_rgb8`).
    mode : "amg" | "seeds"
        ``amg``: the paper's automatic mask generator (21 crops, 3072 prompts per image).
        ``seeds``: each image is encoded once (no crops) and prompted only at its seed
        pixels and the grid around them (:func:`seed_prompts`); ``segment`` then needs
        the image's seed pixels. Same filters, same label-map rule.
    threads : int
        onnxruntime's intra-op threads (0: its default, one per physical core).
    providers : list of str, optional
        Execution providers to ask for (default: :func:`pick_providers`).
    **amg_options
        :class:`.amg.AmgParams` fields (defaults: the paper's settings).
    """

    name = "sam"

    def __init__(
        self,
        encoder,
        decoder,
        depth_low_pct: float = 1.0,
        depth_high_pct: float = 99.0,
        mode: str = "amg",
        threads: int = 0,
        providers=None,
        **amg_options,
    ):
        known = set(AmgParams.__dataclass_fields__)
        unknown = set(amg_options) - known
        if unknown:
            raise InputError(
                None, f"unknown SAM option(s): {', '.join(sorted(unknown))}; known: {', '.join(sorted(known))}"
            )
        if mode not in MODES:
            raise InputError(None, f"SAM mode must be one of {', '.join(MODES)}, not {mode!r}")
        if int(threads) < 0:
            raise InputError(None, f"SAM threads must be >= 0 (0 = onnxruntime's default), not {threads}")
        self.amg = AmgParams(**amg_options)
        self.mode = mode
        self.predictor = OnnxSamPredictor(encoder, decoder, providers=providers, threads=int(threads))
        self._depth = {"low_pct": float(depth_low_pct), "high_pct": float(depth_high_pct)}
        self._models = {
            "encoder": os.path.basename(self.predictor.encoder_path),
            "encoder_fingerprint": model_fingerprint(self.predictor.encoder_path),
            "decoder": os.path.basename(self.predictor.decoder_path),
            "decoder_fingerprint": model_fingerprint(self.predictor.decoder_path),
        }

    #: The pipeline hands ``segment`` each view's seed pixels when this is true.
    @property
    def wants_seeds(self) -> bool:
        return self.mode == "seeds"

    @property
    def params(self) -> dict:
        # Provider and threads are left out: they change the speed, not the masks.
        p = {
            "variant": self.predictor.variant,
            **self._models,
            "mode": self.mode,
            "amg": self.amg.to_json(),
            "depth_to_rgb8": {**self._depth, "near": "bright", "no_depth": 0},
        }
        if self.mode == "seeds":
            p["seed_prompts"] = {"grid": self.amg.points_per_side, "ring": SEED_RING, "fine": SEED_FINE}
        return p

    @property
    def runtime(self) -> dict:
        """How the models run (not part of ``params``): provider and threads."""
        return {"provider": self.predictor.provider, "threads": self.predictor.threads}

    def masks(self, image: np.ndarray, seeds: "np.ndarray | None" = None) -> MaskSet:
        """All masks kept for ``image`` (colour or depth); ``seeds`` (H, W) bool in seeds mode."""
        if image_kind(image) == COLOR:
            rgb = image
        else:
            rgb = depth_to_rgb8(image, self._depth["low_pct"], self._depth["high_pct"])
        if self.mode == "amg":
            return generate_masks(rgb, self.predictor, self.amg)
        if seeds is None or np.shape(seeds) != rgb.shape[:2]:
            raise InputError(
                None,
                "seed-prompted SAM needs the image's seed pixels: an (H, W) bool "
                f"array for the {rgb.shape[1]}x{rgb.shape[0]} image",
            )
        points = seed_prompts(seeds, self.amg.points_per_side)
        return generate_masks(rgb, self.predictor, self.amg, points=points)

    def segment(self, image: np.ndarray, seeds: "np.ndarray | None" = None) -> np.ndarray:
        return self.masks(image, seeds).label_map()
