"""Seeds by depth render-and-compare on analytic box scenes (both directions)."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from addon.core.errors import InputError
from addon.core.geometry import look_at, pixel_rays
from addon.core.projection import pixel_vertices
from addon.core.scan import Intrinsics
from addon.core.seeds import compute_seeds, depth_edges

INTR = Intrinsics(fx=120.0, fy=120.0, cx=79.5, cy=59.5, width=160, height=120)
SPACING = 0.025  # vertex grid spacing of the synthetic "meshes", metres

# Axis-aligned boxes (lo, hi). The room is open at the front (y < 0).
FLOOR = ((0.0, 0.0, -0.1), (4.0, 3.0, 0.0))
BACK = ((0.0, 3.0, 0.0), (4.0, 3.1, 2.5))
LEFT = ((-0.1, 0.0, 0.0), (0.0, 3.0, 2.5))
RIGHT = ((4.0, 0.0, 0.0), (4.1, 3.0, 2.5))
CABINET = ((0.3, 2.5, 0.0), (1.1, 3.0, 1.2))  # static furniture: silhouettes
BOX = ((2.2, 1.6, 0.0), (2.9, 2.2, 0.6))  # the changed object
ROOM = [FLOOR, BACK, LEFT, RIGHT, CABINET]


def render(boxes, pose):
    """(H, W) camera z of the nearest box hit (slab method), NaN for a miss."""
    d = (pixel_rays(INTR) @ pose[:3, :3].T).reshape(-1, 3)  # world dirs, camera z = 1
    o = pose[:3, 3]
    best = np.full(len(d), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for lo, hi in boxes:
            t1, t2 = (np.array(lo) - o) / d, (np.array(hi) - o) / d
            tn = np.nanmax(np.minimum(t1, t2), 1)
            tf = np.nanmin(np.maximum(t1, t2), 1)
            hit = (tn <= tf) & (tn > 0)
            best = np.where(hit & (tn < best), tn, best)
    return np.where(np.isfinite(best), best, np.nan).reshape(INTR.height, INTR.width)


def surface_vertices(box):
    """Vertices on a SPACING grid over the 6 faces of a box, (n, 3)."""
    lo, hi = np.array(box[0]), np.array(box[1])
    axes = [np.linspace(lo[i], hi[i], max(2, int(round((hi[i] - lo[i]) / SPACING)) + 1)) for i in range(3)]
    out = []
    for i in range(3):
        j, k = [a for a in range(3) if a != i]
        gj, gk = np.meshgrid(axes[j], axes[k], indexing="ij")
        for value in (lo[i], hi[i]):
            p = np.empty((gj.size, 3))
            p[:, i], p[:, j], p[:, k] = value, gj.ravel(), gk.ravel()
            out.append(p)
    return np.unique(np.round(np.concatenate(out), 6), axis=0)


POSES = [
    look_at(eye, target)
    for eye, target in [
        ((2.0, 0.2, 1.4), (2.2, 2.5, 0.5)),
        ((1.0, 0.4, 1.6), (2.5, 2.0, 0.3)),
        ((3.5, 0.3, 1.2), (2.3, 2.3, 0.4)),
        ((2.6, 0.6, 0.9), (2.0, 3.0, 0.8)),
        ((0.8, 0.8, 1.5), (0.9, 3.0, 0.6)),
    ]
]


def scene(boxes, shift=(0.0, 0.0, 0.0)):
    """(vertices, renders, pixel->vertex maps) of a scan made of ``boxes``, shifted."""
    s = np.array(shift)
    moved = [(tuple(np.add(lo, s)), tuple(np.add(hi, s))) for lo, hi in boxes]
    parts = [surface_vertices(b) for b in moved]
    verts = np.concatenate(parts)
    owner = np.repeat(np.arange(len(parts)), [len(p) for p in parts])
    tree = cKDTree(verts)
    depths = [render(moved, p) for p in POSES]
    pix = [pixel_vertices(z, INTR, p, tree, max_dist=0.03) for z, p in zip(depths, POSES)]
    return verts, owner, depths, pix


def seeds_between(ref_boxes, rescan_boxes, shift=(0, 0, 0), **kw):
    vr, own_r, zr, pr = scene(ref_boxes)
    vs, own_s, zs, ps = scene(rescan_boxes, shift)
    res = compute_seeds(zr, zs, pr, ps, len(vr), len(vs), **kw)
    return res, own_r, own_s


def test_added_box_seeds_rescan_side_only():
    res, own_r, own_s = seeds_between(ROOM, ROOM + [BOX])
    box = own_s == len(ROOM)
    seen_box = box & (res.rescan_seen > 0)
    assert seen_box.sum() > 500
    share = res.rescan_seed[seen_box].mean()
    assert share > 0.5  # most of the visible box is seeded
    assert res.rescan_seed[~box].sum() == 0  # nothing in the static room
    assert res.ref_seed.sum() == 0  # nothing on the reference side
    assert res.threshold == pytest.approx(0.10)  # the floor wins: noise-free renders
    # The box's top is seeded, its bottom rim (d < 10 cm against the floor) is not.
    vs = scene(ROOM + [BOX])[0]
    top = box & (np.abs(vs[:, 2] - 0.6) < 1e-6) & (res.rescan_seen > 0)
    rim = box & (vs[:, 2] < 0.03) & (res.rescan_seen > 0)
    assert res.rescan_seed[top].mean() > 0.9
    assert res.rescan_seed[rim].mean() < 0.2


def test_removed_box_seeds_reference_side_only():
    res, own_r, own_s = seeds_between(ROOM + [BOX], ROOM)
    box = own_r == len(ROOM)
    assert res.ref_seed[box & (res.ref_seen > 0)].mean() > 0.5
    assert res.ref_seed[~box].sum() == 0
    assert res.rescan_seed.sum() == 0


def test_three_cm_misalignment_gives_almost_no_seeds():
    res, _, _ = seeds_between(ROOM + [BOX], ROOM + [BOX], shift=(0.03, 0.0, 0.0))
    n_seed = res.ref_seed.sum() + res.rescan_seed.sum()
    n_seen = (res.ref_seen > 0).sum() + (res.rescan_seen > 0).sum()
    assert n_seed <= 0.001 * n_seen
    assert max(res.diagnostics["view_seed_fraction"]) < 0.002


def test_added_box_survives_three_cm_misalignment():
    # The GHT split rises with the wider unchanged mode (0.124 m here), not past the box.
    res, _, own_s = seeds_between(ROOM, ROOM + [BOX], shift=(0.03, 0.03, 0.02))
    box = own_s == len(ROOM)
    assert 0.10 < res.threshold < 0.2
    assert res.rescan_seed[box & (res.rescan_seen > 0)].mean() > 0.8
    assert res.rescan_seed[~box].sum() == 0 and res.ref_seed.sum() == 0


def test_edge_pixels_are_dropped():
    # Without the edge band the shifted silhouettes of the cabinet and the box (~2 px at
    # 2 m) become seed pixels; with edge_px=2 they are dropped.
    shift = (0.03, 0.0, 0.0)
    raw, _, _ = seeds_between(ROOM + [BOX], ROOM + [BOX], shift, edge_px=0)
    banded, _, _ = seeds_between(ROOM + [BOX], ROOM + [BOX], shift, edge_px=2)
    n_raw = sum(raw.diagnostics["view_added_pixels"]) + sum(raw.diagnostics["view_removed_pixels"])
    n_banded = sum(banded.diagnostics["view_added_pixels"]) + sum(banded.diagnostics["view_removed_pixels"])
    assert n_raw > 100
    assert n_banded < 0.05 * n_raw
    assert banded.diagnostics["n_edge_pixels"] > 1000


def test_depth_edges_band_width():
    z = np.full((20, 30), 3.0)
    z[:, 15:] = 2.0  # a 1 m jump between columns 14 | 15
    z[0, 0] = np.nan  # a miss is a border too
    for px in (1, 2, 3):
        e = depth_edges(z, edge_jump=0.05, edge_px=px)
        cols = np.flatnonzero(e[10])
        assert cols.tolist() == list(range(15 - px, 15 + px))
    assert depth_edges(z, edge_px=1)[0, 1] and depth_edges(z, edge_px=1)[1, 0]
    # 4 % steps are not edges at edge_jump=0.05.
    ramp = 2.0 * 1.04 ** np.arange(30)[None, :].repeat(5, 0)
    assert not depth_edges(ramp, edge_jump=0.05, edge_px=2).any()


def test_pixels_valid_in_one_render_are_not_seeds():
    # The reference covers only x < 4 (no right wall, floor ends); the rescan covers more
    # and holds a box beyond the reference's coverage: nothing behind it to compare with.
    wide_floor = ((0.0, 0.0, -0.1), (5.0, 3.0, 0.0))
    wide_back = ((0.0, 3.0, 0.0), (5.0, 3.1, 2.5))
    outside_box = ((4.3, 1.8, 0.0), (4.8, 2.4, 0.7))
    res, _, own_s = seeds_between([FLOOR, BACK, LEFT, CABINET], [wide_floor, wide_back, LEFT, CABINET, outside_box])
    box = own_s == 4
    assert res.rescan_seed[box].sum() == 0
    assert res.rescan_seed.sum() == 0 and res.ref_seed.sum() == 0


def test_view_share_vote():
    # 5 views of a 1-vertex-per-pixel scene; vertex 0 is in front in 1 view only,
    # vertex 1 in 2 views, vertex 2 in 5 views (4x4 images, pixel p shows vertex p).
    n_views, H, W = 5, 4, 4
    pix = [np.arange(H * W).reshape(H, W) for _ in range(n_views)]
    zr = [np.full((H, W), 3.0) for _ in range(n_views)]
    zs = [np.full((H, W), 3.0) for _ in range(n_views)]
    for k in range(n_views):
        zs[k].flat[2] = 2.0
    zs[0].flat[0] = 2.0
    zs[0].flat[1] = zs[1].flat[1] = 2.0
    res = compute_seeds(zr, zs, pix, pix, H * W, H * W, edge_px=0, min_view_share=0.3)
    assert res.rescan_votes[:3].tolist() == [1, 2, 5]
    assert res.rescan_seen[:3].tolist() == [5, 5, 5]
    assert res.rescan_seed[:3].tolist() == [False, True, True]  # 1/5 < 0.3 <= 2/5
    assert res.rescan_seed[3:].sum() == 0 and res.ref_seed.sum() == 0
    res2 = compute_seeds(zr, zs, pix, pix, H * W, H * W, edge_px=0, min_view_share=0.3, min_votes=3)
    assert res2.rescan_seed[:3].tolist() == [False, False, True]


def test_ght_raises_threshold_above_floor_for_a_wide_unchanged_mode():
    # Unchanged pixels with ~6 cm noise (e.g. a poor alignment) and a 1 m change: the GHT
    # split lands above min_diff, removing the noise tail the floor alone would keep.
    rng = np.random.default_rng(0)
    H, W = 100, 100
    zr = [np.full((H, W), 3.0)]
    zs = [3.0 - np.abs(rng.normal(0, 0.06, (H, W)))]  # rescan noise in front: d >= 0
    zs[0][:20, :20] = 2.0  # the change: d = 1 m
    pix = [np.arange(H * W).reshape(H, W)]
    res = compute_seeds(zr, zs, pix, pix, H * W, H * W, edge_px=0, min_view_share=0.3)
    assert 0.15 < res.threshold < 0.9
    assert res.diagnostics["ght_threshold_m"] == res.threshold
    seeded = res.rescan_seed.reshape(H, W)
    assert seeded[:20, :20].all()
    assert seeded.sum() - 400 < 20  # floor alone: ~1000 noise seeds
    assert (np.abs(zr[0] - zs[0]) > 0.10).sum() - 400 > 500


def test_bad_inputs_raise_input_error():
    z = [np.ones((4, 4))]
    pix = [np.zeros((4, 4), dtype=np.int64)]
    with pytest.raises(InputError, match="views"):
        compute_seeds(z, z + z, pix, pix, 1, 1)
    with pytest.raises(InputError, match="shape"):
        compute_seeds(z, [np.ones((4, 5))], pix, pix, 1, 1)
    with pytest.raises(InputError, match="indexes vertices"):
        compute_seeds(z, z, [np.full((4, 4), 7)], pix, 3, 1)
    with pytest.raises(InputError, match="integer"):
        compute_seeds(z, z, [np.zeros((4, 4))], pix, 1, 1)
