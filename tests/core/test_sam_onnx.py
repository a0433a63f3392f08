"""SAM / SAM2 through onnxruntime and the automatic mask generator, on tiny ONNX models
with the official tensor names and shapes whose answers are known (tiny_sam_models)."""

import sys

import numpy as np
import pytest

import tiny_sam_models as T
from addon.core.errors import InputError
from addon.segmenters import make_segmenter
from addon.segmenters.amg import (
    AmgParams,
    MaskSet,
    crop_boxes,
    layer_point_grids,
    mask_boxes,
    near_crop_edge,
    nms,
    point_grid,
    stability_score,
)
from addon.segmenters.base import depth_to_rgb8
from addon.segmenters.sam_onnx import OnnxSamPredictor, SamSegmenter

H, W = 96, 128
# (y0, y1, x0, x1, red, green, blue): red = mask strength, green = quality, blue/red = id.
A = (10, 34, 12, 40, 1.0, 1.0, 0.2)  # an object on its own
P = (50, 80, 20, 45, 1.0, 1.0, 0.6)  # P and Q: two parts of one group
Q = (50, 80, 45, 70, 1.0, 1.0, 0.68)
LOW_IOU = (15, 35, 80, 110, 1.0, 0.5, 0.9)  # predicted IoU 0.475 < 0.88
FAINT = (55, 85, 90, 120, 0.52, 1.0, 1.0)  # logits 0.86 inside: stability 0 < 0.95
SCENE = [A, P, Q, LOW_IOU, FAINT]
BOX = {"A": [12, 10, 39, 33], "P": [20, 50, 44, 79], "Q": [45, 50, 69, 79], "PQ": [20, 50, 69, 79]}


def rect(o, shape=(H, W)):
    m = np.zeros(shape, dtype=bool)
    m[o[0] : o[1], o[2] : o[3]] = True
    return m


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny_sam")
    return {
        "sam_enc": T.build_sam_encoder(d / "sam_encoder.onnx"),
        "sam_enc_pre": T.build_sam_encoder(d / "sam_encoder_preprocess.onnx", preprocess_inside=True),
        "sam_dec": T.build_sam_decoder(d / "sam_decoder.onnx"),
        "sam_dec_fast": T.build_sam_decoder(d / "sam_decoder_fast.onnx", official_upscale=False),
        "sam_dec_single": T.build_sam_decoder(d / "sam_decoder_single.onnx", single_mask=True, official_upscale=False),
        "sam2_enc": T.build_sam2_encoder(d / "sam2_encoder.onnx"),
        "sam2_dec": T.build_sam2_decoder(d / "sam2_decoder.onnx"),
        "dir": d,
    }


@pytest.fixture(scope="module")
def image():
    return T.draw(H, W, SCENE)


@pytest.fixture(scope="module")
def sam2_paper_run(models, image):
    """The whole generator with the paper's settings on the SAM2 pair (run once)."""
    seg = make_segmenter("sam", encoder=models["sam2_enc"], decoder=models["sam2_dec"])
    return seg, seg.masks(image)


def assert_expected_label_map(lab):
    """A, P and Q exactly; the group mask P+Q hidden under its parts; the rest -1."""
    assert lab.shape == (H, W) and lab.dtype == np.int32
    ids = [np.unique(lab[rect(o)]) for o in (A, P, Q)]
    assert all(len(i) == 1 and i[0] >= 0 for i in ids), ids
    assert len({int(i[0]) for i in ids}) == 3
    objects = rect(A) | rect(P) | rect(Q)
    assert (lab[~objects] == -1).all()
    assert sorted(np.unique(lab).tolist()) == [-1, 0, 1, 2]


# --------------------------------------------------------------------- generator parts
def test_point_grids_and_crop_boxes_follow_sam():
    g = point_grid(2)
    assert np.allclose(g, [[0.25, 0.25], [0.75, 0.25], [0.25, 0.75], [0.75, 0.75]])
    assert [len(x) for x in layer_point_grids(32, 2, 2)] == [1024, 256, 64]
    boxes, layers = crop_boxes(H, W, 2, 512 / 1500)
    assert layers == [0] + [1] * 4 + [2] * 16
    # Layer 1: overlap int(512/1500 * 96) = 32, crops ceil((32 + 128) / 2) = 80 x 64.
    assert boxes[:5] == [[0, 0, W, H], [0, 0, 80, 64], [0, 32, 80, 96], [48, 0, 128, 64], [48, 32, 128, 96]]
    # Layer 2: overlap 16, crops 44 x 36 starting every 28 / 20 pixels.
    assert boxes[5] == [0, 0, 44, 36] and boxes[6] == [0, 20, 44, 56] and boxes[-1] == [84, 60, 128, 96]


def test_stability_score_boxes_and_nms_numbers():
    logits = np.full((2, 10, 10), -5.0, dtype=np.float32)
    logits[0, :1, :] = 2.0  # 10 pixels above +1
    logits[0, 1, :5] = 0.5  # 5 between 0 and 1
    logits[0, 1, 5:] = -0.5  # 5 between -1 and 0
    s = stability_score(logits, 0.0, 1.0)
    assert s[0] == pytest.approx(10 / 20) and s[1] == 0.0  # empty mask scores 0
    masks = np.zeros((2, 10, 12), dtype=bool)
    masks[0, 2:5, 3:9] = True
    assert mask_boxes(masks).tolist() == [[3, 2, 8, 4], [0, 0, 0, 0]]
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [50, 50, 60, 60]], dtype=float)
    scores = np.array([0.8, 0.9, 0.7])
    # IoU of the first two: 81 / 119 = 0.68.
    assert nms(boxes, scores, 0.7).tolist() == [1, 0, 2]
    assert nms(boxes, scores, 0.6).tolist() == [1, 2]
    near = near_crop_edge(
        np.array([[30, 25, 50, 40], [5, 10, 30, 20], [50, 60, 62, 75]]), [0, 0, 80, 64], [0, 0, 128, 96], 20
    )
    assert near.tolist() == [False, False, True]  # 2nd touches x0 = image edge; 3rd nears y1 = 64


def test_label_map_paints_large_masks_first():
    # Masks are stored inside their (inclusive) boxes.
    big = np.ones((6, 6), dtype=bool)
    small = np.ones((3, 3), dtype=bool)
    twin = np.ones((2, 2), dtype=bool)
    ms = MaskSet(
        [small, big, twin, twin.copy()],
        np.array([[0, 0, 6, 6]] * 4),
        np.array([[1, 1, 3, 3], [0, 0, 5, 5], [4, 4, 5, 5], [4, 4, 5, 5]]),
        np.array([0.9, 0.9, 0.91, 0.95]),
        np.ones(4),
        np.zeros((4, 2)),
        (6, 6),
    )
    lab = ms.label_map()
    # Order painted: big (area 36), small (9), then the twins (4; lower IoU first).
    assert lab[0, 0] == 0 and lab[1, 1] == 1 and lab[5, 5] == 2
    assert sorted(np.unique(lab).tolist()) == [0, 1, 2]  # the twin with IoU 0.91 is covered


# ------------------------------------------------------------------ whole generator runs
def test_sam2_generator_with_paper_settings(sam2_paper_run):
    seg, ms = sam2_paper_run
    st = ms.stats
    assert seg.predictor.variant == "sam2"
    assert st["crops"] == 21 and st["points"] == 1024 + 4 * 256 + 16 * 64
    # Points in batches of 64: 16 + 4 x 4 + 16 x 1 decoder calls (the SAM2 decoder is batched).
    assert st["batches"] == 48 and seg.predictor.decoder_runs == 48
    assert st["predicted"] == 3 * 3072
    # Every stage removes something: background / low-IoU points, the faint object,
    # masks cut by crop edges, duplicates within crops, then duplicates across crops.
    assert st["predicted"] > st["after_iou"] > st["after_stability"] > st["after_edge"] > st["after_box_nms"]
    assert st["after_box_nms"] == 5 and st["after_crop_nms"] == 4
    assert sorted(ms.boxes.tolist()) == sorted(BOX.values())
    # A survives from the smallest crop holding it whole: layer-1 crop [0, 0, 80, 64].
    a = ms.boxes.tolist().index(BOX["A"])
    assert ms.crop_boxes[a].tolist() == [0, 0, 80, 64]
    assert np.allclose(sorted(ms.iou_preds), [0.93, 0.95, 0.95, 0.95], atol=1e-3)
    assert (ms.stability > 0.99).all()
    assert_expected_label_map(ms.label_map())
    assert np.array_equal(ms.full_mask(a), rect(A))


def test_sam_official_decoder_one_prompt_per_run(models, image):
    seg = SamSegmenter(models["sam_enc"], models["sam_dec_fast"], points_per_side=8)
    ms = seg.masks(image)
    assert seg.predictor.variant == "sam"
    # The official export fixes point_coords' batch at 1: one decoder call per point.
    assert ms.stats["points"] == 64 + 4 * 16 + 16 * 4 == seg.predictor.decoder_runs
    assert ms.stats["batches"] == 21  # every crop's grid fits one batch of 64
    assert sorted(ms.boxes.tolist()) == sorted(BOX.values())
    assert_expected_label_map(ms.label_map())


def test_thresholds_decide_what_is_kept(models, image):
    quick = dict(points_per_side=8, crop_n_layers=0)
    enc, dec = models["sam2_enc"], models["sam2_dec"]
    lab = SamSegmenter(enc, dec, **quick).segment(image)
    assert_expected_label_map(lab)
    # Lower the IoU threshold below 0.475: the low-quality object appears.
    lab = SamSegmenter(enc, dec, pred_iou_thresh=0.4, **quick).segment(image)
    assert len(np.unique(lab[rect(LOW_IOU)])) == 1 and lab[rect(LOW_IOU)][0] >= 0
    assert (lab[rect(FAINT)] == -1).all()
    # Switch the stability filter off: the faint object appears.
    lab = SamSegmenter(enc, dec, stability_score_thresh=0.0, **quick).segment(image)
    # (its soft edge, logits between -20 and 0.86, falls under 0 on the rim pixels)
    faint = lab[rect(FAINT)]
    assert (faint >= 0).mean() > 0.85 and len(np.unique(faint[faint >= 0])) == 1
    # Without box NMS every grid point inside an object keeps its own copy.
    ms = SamSegmenter(enc, dec, box_nms_thresh=1.0, **quick).masks(image)
    assert ms.stats["after_box_nms"] == ms.stats["after_edge"] > 12
    assert SamSegmenter(enc, dec, **quick).masks(image).stats["after_box_nms"] == 4


def test_crop_edge_filter_and_crop_nms(models, image):
    enc, dec = models["sam2_enc"], models["sam2_dec"]
    one_layer = dict(points_per_side=8, crop_n_layers=1)
    ms = SamSegmenter(enc, dec, **one_layer).masks(image)
    assert ms.stats["after_box_nms"] == 5 and len(ms) == 4  # A found twice, kept once
    assert_expected_label_map(ms.label_map())
    kept_twice = SamSegmenter(enc, dec, crop_nms_thresh=1.0, **one_layer).masks(image)
    assert sorted(kept_twice.boxes.tolist()).count(BOX["A"]) == 2
    # Keeping masks cut by crop edges: P cut at y = 64 by crop [0, 0, 80, 64] survives
    # (its box overlaps the whole P's by IoU 0.47) and, being smaller, splits P in two.
    cut = SamSegmenter(enc, dec, edge_tolerance_px=0, **one_layer).masks(image)
    assert [20, 50, 44, 63] in cut.boxes.tolist() and len(cut) > 4
    assert len(np.unique(cut.label_map()[rect(P)])) == 2


@pytest.mark.parametrize("pair", [("sam_enc", "sam_dec_fast"), ("sam2_enc", "sam2_dec")])
def test_prompt_points_land_where_they_should(models, image, pair):
    """A point on an object's last pixel row / column gets that object's mask: the point
    transform (ResizeLongestSide for SAM, stretch for SAM2) is right to the pixel."""
    pred = OnnxSamPredictor(models[pair[0]], models[pair[1]])
    pred.set_image(image)
    corners = np.array([[39.0, 33.0], [20.0, 79.0], [69.0, 50.0], [12.0, 10.0]])  # A, P, Q, A
    low, iou = pred.predict(corners)
    assert low.shape[:2] == iou.shape == (4, 3)
    logits = pred.to_image(low[:, 1])  # the part mask
    boxes = mask_boxes(logits > 0).tolist()
    assert boxes == [BOX["A"], BOX["P"], BOX["Q"], BOX["A"]]


def test_postprocessing_matches_official_upscaling(models):
    """Our one-step resampling of low_res_masks against segment-anything's in-graph
    upscale / crop / resize (``masks``), on a landscape and a portrait image."""
    import onnxruntime as ort

    dec = ort.InferenceSession(models["sam_dec"], providers=["CPUExecutionProvider"])
    for shape in ((96, 128), (110, 70)):
        img = T.draw(*shape, [(20, 60, 10, 50, 1.0, 1.0, 0.3), (65, 90, 30, 60, 1.0, 1.0, 0.7)])
        pred = OnnxSamPredictor(models["sam_enc"], models["sam_dec"])
        pred.set_image(img)
        pts = np.array([[30.0, 40.0], [45.0, 75.0]])
        low, _ = pred.predict(pts)
        ours = pred.to_image(low.reshape(-1, *low.shape[2:]))
        scale = 1024 / max(shape)
        for k, (x, y) in enumerate(pts):
            feeds = {
                "image_embeddings": pred._embedding["image_embeddings"],
                "point_coords": np.array([[[x * scale, y * scale], [0, 0]]], np.float32),
                "point_labels": np.array([[1, -1]], np.float32),
                "mask_input": np.zeros((1, 1, 256, 256), np.float32),
                "has_mask_input": np.zeros(1, np.float32),
                "orig_im_size": np.array(shape, np.float32),
            }
            official = dec.run(["masks"], feeds)[0][0, 1:]  # tokens 1..3
            assert official.shape == (3, *shape)
            agree = ((official > 0) == (ours[3 * k : 3 * k + 3] > 0)).mean()
            assert agree > 0.999, (shape, agree)


def test_preprocess_inside_encoder_and_single_mask_decoder(models, image):
    quick = dict(points_per_side=8, crop_n_layers=0)
    lab = SamSegmenter(models["sam_enc_pre"], models["sam_dec_fast"], **quick).segment(image)
    assert_expected_label_map(lab)
    ms = SamSegmenter(models["sam_enc"], models["sam_dec_single"], **quick).masks(image)
    # --return-single-mask exports give one mask per prompt: no group mask P+Q.
    assert sorted(ms.boxes.tolist()) == sorted([BOX["A"], BOX["P"], BOX["Q"]])


def test_depth_images_are_stretched_near_bright(models):
    depth = np.full((H, W), 3.0, dtype=np.float32)
    depth[20:50, 30:70] = 1.0
    depth[:, :5] = np.nan
    rgb = depth_to_rgb8(depth)
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
    assert (rgb[25, 40] == 255).all() and (rgb[80, 100] == 1).all() and (rgb[10, 2] == 0).all()
    seg = SamSegmenter(models["sam2_enc"], models["sam2_dec"], points_per_side=16, crop_n_layers=0)
    lab = seg.segment(depth)
    box = np.zeros((H, W), dtype=bool)
    box[20:50, 30:70] = True
    # The bright near box is the tiny model's one object; the far wall is dark (no mask).
    assert len(np.unique(lab[box])) == 1 and lab[25, 40] >= 0 and (lab[~box] == -1).all()
    assert seg.params["depth_to_rgb8"]["near"] == "bright"
    assert seg.params["variant"] == "sam2" and seg.params["amg"]["crop_n_layers"] == 0


def test_params_are_json_and_name_the_models(models):
    import json

    seg = make_segmenter("sam", encoder=models["sam_enc"], decoder=models["sam_dec_fast"])
    p = json.loads(json.dumps(seg.params))
    assert p["encoder"] == "sam_encoder.onnx" and len(p["encoder_fingerprint"]) == 12
    assert p["amg"] == AmgParams().to_json()
    assert p["amg"]["points_per_side"] == 32 and p["amg"]["crop_n_layers"] == 2
    assert p["amg"]["pred_iou_thresh"] == 0.88 and p["amg"]["stability_score_thresh"] == 0.95


# --------------------------------------------------------------------------- bad input
def test_missing_and_corrupt_model_files(models, tmp_path):
    missing = tmp_path / "nope.onnx"
    with pytest.raises(InputError) as e:
        make_segmenter("sam", encoder=missing, decoder=models["sam_dec"])
    assert str(missing) in str(e.value) and "not found" in str(e.value)
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(b"\x08\x07this is not a protobuf" * 10)
    with pytest.raises(InputError) as e:
        make_segmenter("sam", encoder=models["sam_enc"], decoder=corrupt)
    assert str(corrupt) in str(e.value) and "cannot load the SAM decoder" in str(e.value)
    with pytest.raises(InputError, match="needs an encoder and a decoder"):
        make_segmenter("sam", encoder=models["sam_enc"])


def test_other_tensor_names_are_reported(models, tmp_path):
    odd = T.build_sam_decoder(
        tmp_path / "odd.onnx",
        official_upscale=False,
        rename={"image_embeddings": "embeddings", "point_coords": "coords"},
    )
    with pytest.raises(InputError) as e:
        make_segmenter("sam", encoder=models["sam_enc"], decoder=odd)
    msg = str(e.value)
    assert msg.startswith(odd) and "embeddings, coords, point_labels" in msg  # what was found
    assert "image_embeddings, point_coords" in msg and "high_res_feats_0" in msg  # what was expected
    # A SAM2 encoder with a SAM decoder: the encoder lacks image_embeddings.
    with pytest.raises(InputError) as e:
        make_segmenter("sam", encoder=models["sam2_enc"], decoder=models["sam_dec"])
    assert "high_res_feats_0" in str(e.value) and "[image_embeddings]" in str(e.value)


def test_bad_options_and_images(models):
    with pytest.raises(InputError, match="unknown SAM option"):
        make_segmenter("sam", encoder=models["sam_enc"], decoder=models["sam_dec"], points=3)
    with pytest.raises(InputError, match="pred_iou_thresh"):
        AmgParams(pred_iou_thresh=1.5)
    with pytest.raises(InputError, match="unknown segmenter"):
        make_segmenter("maskrcnn")
    seg = SamSegmenter(models["sam2_enc"], models["sam2_dec"], points_per_side=4, crop_n_layers=0)
    with pytest.raises(InputError, match="uint8 colour image"):
        seg.segment(np.zeros((8, 8, 4), dtype=np.uint8))


def test_without_onnxruntime_sam_fails_clearly_and_default_works(models, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # makes `import onnxruntime` fail
    with pytest.raises(InputError) as e:
        make_segmenter("sam", encoder=models["sam_enc"], decoder=models["sam_dec"])
    assert str(e.value) == "SAM needs the onnxruntime package: pip install onnxruntime"
    lab = make_segmenter("default").segment(T.draw(40, 60, [(5, 30, 10, 40, 1.0, 0.2, 0.2)]))
    assert lab.shape == (40, 60) and len(np.unique(lab)) == 2


# ------------------------------------------------- low-resolution filters (issue 14)
def test_label_maps_identical_to_the_full_resolution_generator(models, image):
    """tests/core/data/amg_reference.npz holds the label maps of the generator before it
    resampled masks inside windows (commit b358441: every mask passing the IoU test
    resampled over its whole crop): identical on the test scene and on random scenes of
    overlapping rectangles (ids mixing at edges, group masks)."""
    from pathlib import Path

    ref = np.load(Path(__file__).parent / "data" / "amg_reference.npz")
    sam2, sam = (models["sam2_enc"], models["sam2_dec"]), (models["sam_enc"], models["sam_dec_fast"])
    assert np.array_equal(SamSegmenter(*sam2).segment(image), ref["test_sam2"])
    assert np.array_equal(SamSegmenter(*sam, points_per_side=8).segment(image), ref["test_sam_8"])
    for key, seg, img in (
        ("random_sam2", SamSegmenter(*sam2), T.random_scene(1, 120, 160, 12)),
        ("random_sam_16", SamSegmenter(*sam, points_per_side=16), T.random_scene(2, 90, 120, 10)),
    ):
        assert np.array_equal(seg.segment(img), ref[key]), key


def test_masks_are_resampled_only_inside_their_window(sam2_paper_run):
    _, ms = sam2_paper_run
    st = ms.stats
    # SAM's order resamples every mask passing the IoU test over its whole crop.
    assert st["after_iou"] > 300 and st["resampled_px"] < 0.2 * st["crop_px"]
    assert set(ms.seconds) == {"encode", "decode", "filter"} and all(v >= 0 for v in ms.seconds.values())
    # Masks are stored inside their boxes.
    assert all(m.shape == (b[3] - b[1] + 1, b[2] - b[0] + 1) for m, b in zip(ms.masks, ms.boxes))


# ----------------------------------------------------------- seed-prompted masks
def test_seed_prompts_cover_the_seeds_and_their_neighbourhood():
    from addon.segmenters.sam_onnx import seed_prompts

    seeds = np.zeros((96, 128), dtype=bool)
    assert seed_prompts(seeds).shape == (0, 2)
    seeds[39:42, 60:64] = True  # in coarse cell (row 13, col 15) of 32 x 32 (3 x 4 px cells)
    pts = seed_prompts(seeds, n_per_side=32, ring=1)
    coarse, fine = pts[:9], pts[9:]
    # 3 x 3 coarse cells around the seeds' cell, at the grid's points.
    assert np.allclose(np.unique(coarse[:, 0]), (np.arange(14, 17) + 0.5) * 4)
    assert np.allclose(np.unique(coarse[:, 1]), (np.arange(12, 15) + 0.5) * 3)
    # The finer (64 x 64) grid's points on seed pixels.
    assert len(fine) == 4 and seeds[fine[:, 1].astype(int), fine[:, 0].astype(int)].all()


def test_seed_mode_gives_the_amg_masks_where_it_prompts(models, image, sam2_paper_run):
    """Seeds on A only: one encoder pass, 65 prompts instead of 3072, and the mask of A
    is pixel for pixel the full generator's; P and Q (far from the seeds) are not
    prompted."""
    _, amg = sam2_paper_run
    seg = SamSegmenter(models["sam2_enc"], models["sam2_dec"], mode="seeds")
    assert seg.wants_seeds and seg.params["mode"] == "seeds"
    seeds = np.zeros((H, W), dtype=bool)
    seeds[15:25, 20:30] = True  # inside A
    ms = seg.masks(image, seeds)
    # 6 x 5 coarse cells (the seeds' 4 x 3 and a ring) + 35 finer-grid points on the seeds.
    assert ms.stats["crops"] == 1 and ms.stats["points"] == 65 and ms.stats["batches"] == 2
    a_amg = amg.full_mask(amg.boxes.tolist().index(BOX["A"]))
    assert [b for b in ms.boxes.tolist()] == [BOX["A"]]
    assert np.array_equal(ms.full_mask(0), a_amg)
    lab = seg.segment(image, seeds)
    assert (lab[rect(A)] == 0).all() and (lab[~rect(A)] == -1).all()
    # No seeds: nothing prompted, the encoder not even run.
    runs = seg.predictor.decoder_runs
    assert (seg.segment(image, np.zeros((H, W), bool)) == -1).all() and seg.predictor.decoder_runs == runs
    with pytest.raises(InputError, match="needs the image's seed pixels"):
        seg.segment(image)


def test_seed_mode_cache_key_depends_on_the_seeds(models, image, tmp_path):
    from addon.segmenters.cache import MaskCache

    seg = SamSegmenter(models["sam2_enc"], models["sam2_dec"], mode="seeds", points_per_side=8)
    cache = MaskCache(tmp_path)
    s1 = np.zeros((H, W), dtype=bool)
    s1[15:25, 20:30] = True
    s2 = np.zeros((H, W), dtype=bool)
    s2[60:70, 30:40] = True
    first = cache.get(seg, image, s1)
    runs = seg.predictor.decoder_runs
    assert np.array_equal(cache.get(seg, image, s1), first) and seg.predictor.decoder_runs == runs
    assert cache.hits == 1 and cache.misses == 1
    other = cache.get(seg, image, s2)  # other seeds: computed, and another mask (P)
    assert cache.misses == 2 and not np.array_equal(other, first)


# ------------------------------------------------------ providers and threads
def test_provider_choice_prefers_a_gpu_then_the_cpu():
    from addon.segmenters.sam_onnx import pick_providers

    assert pick_providers(["CPUExecutionProvider"]) == ["CPUExecutionProvider"]
    assert pick_providers(["AzureExecutionProvider", "CPUExecutionProvider"]) == ["CPUExecutionProvider"]
    assert pick_providers(["CoreMLExecutionProvider", "CPUExecutionProvider"]) == [
        "CoreMLExecutionProvider",
        "CPUExecutionProvider",
    ]
    both = ["DmlExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]
    assert pick_providers(both) == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    assert pick_providers(["TensorrtExecutionProvider", "DmlExecutionProvider", "CPUExecutionProvider"]) == [
        "DmlExecutionProvider",
        "CPUExecutionProvider",
    ]


def test_threads_and_the_provider_in_use_are_reported(models):
    import onnxruntime as ort

    seg = SamSegmenter(models["sam2_enc"], models["sam2_dec"], threads=1)
    assert seg.runtime == {"provider": "CPUExecutionProvider", "threads": 1}
    assert "CPUExecutionProvider" in ort.get_available_providers()
    assert "threads" not in json_keys(seg.params) and "provider" not in json_keys(seg.params)
    with pytest.raises(InputError, match="threads must be >= 0"):
        SamSegmenter(models["sam2_enc"], models["sam2_dec"], threads=-1)
    with pytest.raises(InputError, match="mode must be one of amg, seeds"):
        SamSegmenter(models["sam2_enc"], models["sam2_dec"], mode="grid")


def json_keys(d) -> set:
    import json

    return set(json.dumps(d).replace('"', " ").split())


def test_pipeline_prompts_seed_mode_at_each_views_seed_pixels(models):
    """DetectParams(sam_mode="seeds"): the pipeline hands every view its projected seed
    pixels, and changes.json names the mode, the provider and the threads."""
    from addon.core.pipeline import Detection, DetectParams
    from scenes import changing_room

    room = changing_room()
    params = DetectParams(
        renderer="embree",
        refine_alignment=False,
        method="sam-color",
        segmenter="sam",
        sam_encoder=models["sam2_enc"],
        sam_decoder=models["sam2_dec"],
        sam_mode="seeds",
        sam_threads=1,
        max_views=3,
        width=96,
    )
    seen = []

    class Recording(SamSegmenter):
        def segment(self, image, seeds=None):
            seen.append(seeds)
            return super().segment(image, seeds)

    seg = Recording(models["sam2_enc"], models["sam2_dec"], mode="seeds", threads=1)
    run = Detection(room["reference"], room["rescan"], params, segmenter=seg)
    result = run.run()
    views = run.info["views"]
    assert len(seen) == 2 * views and all(s is not None and s.dtype == bool for s in seen)
    for k, side in enumerate(run.sides):  # the seeds given are the side's seed vertices in view
        for i in range(views):
            pv = side.pixel_vertex[i]
            assert np.array_equal(seen[k * views + i], (pv >= 0) & side.seed[np.maximum(pv, 0)])
    assert sum(int(s.sum()) for s in seen) > 0
    info = result.params["segmenter"]
    assert info["params"]["mode"] == "seeds" and info["runtime"] == {"provider": "CPUExecutionProvider", "threads": 1}
    assert result.params["sam_mode"] == "seeds" and result.params["sam_threads"] == 1
    with pytest.raises(InputError, match="--sam-mode must be one of amg, seeds"):
        DetectParams(sam_mode="grid").validate()


def test_provider_line_for_the_preferences(monkeypatch):
    import onnxruntime as ort

    from addon.segmenters.sam_onnx import describe_providers

    assert describe_providers().startswith("SAM runs on the CPU (onnxruntime ")
    # What the line says where onnxruntime-gpu offers CUDA (a fake list; nothing is run).
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CUDAExecutionProvider", "CPUExecutionProvider"])
    assert describe_providers().startswith("SAM runs on CUDA (NVIDIA GPU)")
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    assert describe_providers() == "SAM needs the onnxruntime package: pip install onnxruntime"
