"""The weights-free default segmenter on synthetic images of known shapes."""

import json

import cv2
import numpy as np
import pytest

from addon.core.errors import InputError
from addon.core.geometry import look_at, pixel_rays
from addon.core.scan import Intrinsics
from addon.segmenters import make_segmenter
from addon.segmenters.default import DefaultSegmenter, color_regions, depth_regions

H, W = 240, 320


def best_iou(labels, mask):
    """IoU of ``mask`` with the label region that overlaps it best (-1 never counts)."""
    best = 0.0
    for lab in np.unique(labels[mask]):
        if lab < 0:
            continue
        region = labels == lab
        best = max(best, (region & mask).sum() / (region | mask).sum())
    return best


def assert_label_map(lab, shape):
    assert lab.shape == shape and lab.dtype == np.int32
    ids = np.unique(lab[lab >= 0])
    assert np.array_equal(ids, np.arange(len(ids)))  # consecutive from 0


# ------------------------------------------------------------------------------ colour
def textured_scene(seed=0):
    """Boxes and a disc on a textured plane: (H, W, 3) uint8 RGB and the shapes' masks."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    texture = 15 * np.sin(xx / 3.0) * np.sin(yy / 4.0) + rng.normal(0, 8, (H, W))
    img = np.array([150, 130, 110], np.float32) + texture[..., None]
    shapes = []
    for (y0, y1, x0, x1), colour in [
        ((40, 100, 30, 110), (200, 40, 40)),
        ((120, 200, 150, 230), (40, 60, 190)),
        ((60, 150, 240, 300), (60, 170, 60)),
        # low contrast: about 25 CIE-Lab units from the plane
        ((165, 225, 30, 100), (120, 130, 160)),
        ((20, 32, 250, 262), (30, 30, 30)),
    ]:  # a small one
        m = np.zeros((H, W), bool)
        m[y0:y1, x0:x1] = True
        shapes.append((m, colour))
    disc = np.zeros((H, W), np.uint8)
    cv2.circle(disc, (140, 60), 25, 1, -1)
    shapes.append((disc.astype(bool), (230, 210, 60)))
    for m, colour in shapes:
        img[m] = np.array(colour, np.float32) + rng.normal(0, 6, (m.sum(), 1))
    return np.clip(img, 0, 255).astype(np.uint8), [m for m, _ in shapes]


def test_colour_shapes_on_textured_plane_are_recovered():
    img, shapes = textured_scene()
    lab = DefaultSegmenter().segment(img)
    assert_label_map(lab, (H, W))
    ious = [best_iou(lab, m) for m in shapes]
    assert min(ious) > 0.9, ious
    plane = ~np.any(shapes, axis=0)
    # The textured plane stays in few large pieces rather than noise-sized fragments.
    sizes = np.bincount(lab[plane])
    assert (sizes[sizes > 0] >= 100).sum() <= 6 and sizes.max() > 0.6 * plane.sum()


def test_colour_merge_threshold_is_what_separates_similar_colours():
    img, shapes = textured_scene(seed=1)
    low_contrast = shapes[3]
    assert best_iou(color_regions(img), low_contrast) > 0.9
    # With a merge threshold above the box / plane colour difference they become one region.
    merged = color_regions(img, merge_delta_e=40.0)
    assert best_iou(merged, low_contrast) < 0.2


# ------------------------------------------------------------------------------- depth
def raycast(intr, pose, boxes, wall_y=None):
    """Analytic depth of axis-aligned boxes on the floor z = 0 (and a wall y = wall_y).

    Returns (H, W) float32 camera z (NaN = no hit) and (H, W) int ids: -1 nothing,
    0 floor, 1 wall, 2 + i box i.
    """
    d = pixel_rays(intr)
    d = d / np.linalg.norm(d, axis=2, keepdims=True)
    R, o = pose[:3, :3], pose[:3, 3]
    dw = d @ R.T
    best = np.full(d.shape[:2], np.inf)
    ids = np.full(d.shape[:2], -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        planes = [(2, 0.0, 0)] + ([(1, wall_y, 1)] if wall_y is not None else [])
        for axis, value, pid in planes:
            t = (value - o[axis]) / dw[..., axis]
            hit = (t > 0) & (t < best)
            best[hit], ids[hit] = t[hit], pid
        for i, (lo, hi) in enumerate(boxes):
            t1, t2 = (np.asarray(lo) - o) / dw, (np.asarray(hi) - o) / dw
            tn = np.nanmax(np.minimum(t1, t2), axis=2)
            tf = np.nanmin(np.maximum(t1, t2), axis=2)
            hit = (tn <= tf) & (tn > 0) & (tn < best)
            best[hit], ids[hit] = tn[hit], 2 + i
    z = (best * d[..., 2]).astype(np.float32)
    z[~np.isfinite(best)] = np.nan
    return z, ids


INTR = Intrinsics(fx=260, fy=260, cx=159.5, cy=119.5, width=W, height=H)
BOXES = [
    ([-0.8, 0.0, 0.0], [-0.3, 0.5, 0.5]),
    ([0.1, -0.2, 0.0], [0.5, 0.3, 0.3]),
    ([0.7, 0.8, 0.0], [1.2, 1.2, 0.8]),
    ([-0.2, 1.0, 0.0], [0.2, 1.3, 0.15]),
]


@pytest.mark.parametrize("noise", [0.0, 0.002])
def test_depth_boxes_floor_and_wall_are_recovered(noise):
    pose = look_at([0.3, -2.0, 1.4], [0.0, 1.0, 0.3])
    z, ids = raycast(INTR, pose, BOXES, wall_y=2.0)
    z = z + np.random.default_rng(3).normal(0, noise, z.shape).astype(np.float32)
    lab = DefaultSegmenter(depth={"focal_px": INTR.fx}).segment(z)
    assert_label_map(lab, (H, W))
    ious = [best_iou(lab, ids == k) for k in range(2 + len(BOXES))]
    # Every box is one region although we see two or three of its faces (convex edges),
    # and floor, wall and boxes are cut apart at concave creases and depth jumps.
    assert min(ious) > 0.9, ious
    assert len(np.unique(lab)) <= 2 + len(BOXES) + 4


def test_depth_without_intrinsics_no_depth_and_grazing_floor():
    # Looking far across a floor (grazing at the top of the image), sky above the horizon.
    pose = look_at([0.0, -3.0, 1.0], [0.0, 3.0, 0.6])
    z, ids = raycast(INTR, pose, BOXES)
    assert np.isnan(z).any() and (ids == -1).sum() > 1000
    # Neighbouring floor pixels near the horizon differ by far more than 3 %: a plain
    # relative-step test would cut the floor into bands, the inverse-depth one does not.
    rel = np.abs(np.diff(z.astype(np.float64), axis=0)) / z[1:]
    assert np.sum((rel > 0.03) & (ids[1:] == 0) & (ids[:-1] == 0)) > 1000
    lab = depth_regions(z, jump=0.03)  # focal length assumed (0.8 x width)
    assert (lab[ids == -1] == -1).all()
    ious = [best_iou(lab, ids == k) for k in (0, 2, 3, 4, 5)]
    assert min(ious) > 0.9, ious
    assert (depth_regions(np.full((20, 30), np.nan, np.float32)) == -1).all()


def test_depth_jump_threshold_decides_a_step():
    # A fronto-parallel plane at 2 m with a square 2 cm (1 %) or 10 cm (5 %) in front.
    for step, separate in ((0.02, False), (0.10, True)):
        z = np.full((60, 80), 2.0, np.float32)
        z[20:40, 30:50] -= step
        square = np.zeros(z.shape, bool)
        square[20:40, 30:50] = True
        lab = depth_regions(z, jump=0.03)
        assert (best_iou(lab, square) > 0.9) == separate


def rounded_corner_scan(radius=0.08, cell=0.02):
    """Floor (z = 0, y < 2 - r) and wall (y = 2, z > r) joined by a quarter-cylinder fillet
    of ``radius`` metres, as a TSDF fusion rounds a concave corner; a Scan and, per vertex,
    0 floor / 1 fillet / 2 wall."""
    from addon.core.scan import Scan

    t = np.r_[
        np.linspace(-1.5, 2.0 - radius, int((3.5 - radius) / cell) + 1)[:-1],
        (2.0 - radius) + radius * np.sin(np.linspace(0, np.pi / 2, 12)),
        np.full(int((1.5 - radius) / cell), 2.0),
    ]
    z = np.r_[
        np.zeros(int((3.5 - radius) / cell)),
        radius * (1 - np.cos(np.linspace(0, np.pi / 2, 12))),
        np.linspace(radius, 1.5, int((1.5 - radius) / cell) + 1)[1:],
    ]
    part = np.r_[np.zeros(int((3.5 - radius) / cell), int), np.ones(12, int), np.full(int((1.5 - radius) / cell), 2)]
    xs = np.linspace(-1.5, 1.5, 76)
    n = len(t)
    V = np.array([[x, y, h] for x in xs for y, h in zip(t, z)])
    F = []
    for i in range(len(xs) - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            F += [(a, c, b), (b, c, d)]
    scan = Scan("corner", V, np.array(F), colors=np.full((len(V), 3), 128, np.uint8))
    return scan, np.tile(part, len(xs))


@pytest.mark.parametrize("radius", [0.04, 0.08, 0.12])
def test_depth_a_rounded_concave_corner_needs_a_wider_crease_span(radius):
    # A reconstruction rounds the corner where the floor meets a wall over 4-12 cm: at 2 m the
    # normals of pixels two apart differ by only a few degrees, so a crease test on the
    # direct neighbours never cuts, while normals three pixels either side straddle it.
    from addon.core.projection import pixel_vertices_from_tri
    from addon.core.rendering import make_renderer

    scan, part = rounded_corner_scan(radius)
    pose = look_at([0.0, 0.2, 1.2], [0.0, 2.0, 0.3])
    with make_renderer("embree", scan, INTR) as renderer:
        view = renderer.render(pose)
    pv = pixel_vertices_from_tri(view.tri_id, view.depth, INTR, pose, scan.vertices, scan.faces)
    kind = np.where(pv >= 0, part[np.maximum(pv, 0)], -1)
    floor, wall = kind == 0, kind == 2
    assert floor.sum() > 5000 and wall.sum() > 5000
    narrow = depth_regions(view.depth, focal_px=INTR.fx, crease_spans=(1,))
    wide = depth_regions(view.depth, focal_px=INTR.fx)  # the default spans (1, 2, 4)
    # One span: floor and wall are one region; the default spans: two.
    assert best_iou(narrow, floor) < 0.7 and best_iou(narrow, wall) < 0.7
    assert best_iou(wide, floor) > 0.85 and best_iou(wide, wall) > 0.85


# ------------------------------------------------------------------ interface and speed
def test_params_options_and_bad_input():
    seg = make_segmenter("default", depth={"crease_deg": 40.0})
    assert seg.name == "default"
    p = json.loads(json.dumps(seg.params))
    assert p["depth"]["crease_deg"] == 40.0 and p["color"]["work_size"] == 160
    with pytest.raises(InputError, match="unknown depth option"):
        DefaultSegmenter(depth={"jmup": 0.1})
    with pytest.raises(InputError, match="unknown option"):
        make_segmenter("default", colour={})
    with pytest.raises(InputError, match=r"shape \(10, 10, 4\) dtype uint8"):
        seg.segment(np.zeros((10, 10, 4), np.uint8))
    with pytest.raises(InputError, match="dtype int64"):
        seg.segment(np.zeros((10, 10), np.int64))
