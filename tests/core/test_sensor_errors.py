"""The sensor tier's structured errors, each measured (``headless/benchmark/sensor.py``).

Random depth noise averages away in fusion; these do not, because they depend on where
the camera was. Each test builds the smallest scene that shows one error, simulates the
sensor on it and measures the error in millimetres (or gains, or faces), against the
magnitudes ``SensorModel`` cites, and against the same model with that error switched off
where a control is needed. Last, the benchmark's unchanged pair: empty ground truth,
``no_change: true``, two different trajectories.
"""

import dataclasses as dc
import json
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from addon.core.geometry import look_at, pixel_rays
from headless.benchmark import rooms as S, sensor as Z

MODEL = Z.SensorModel()
#: Every structured error off: the tier before issue 24 (a control).
CLEAN = dc.replace(
    MODEL,
    bias_per_m=0.0,
    wiggle_m=0.0,
    angle_bias=0.0,
    dark_bias=0.0,
    shiny_bias=0.0,
    soft_bias=0.0,
    multipath=0.0,
    flying_keep=0.0,
    loop_warp=(0.0, 0.0),
)
H, W = Z.DEPTH_INTR.height, Z.DEPTH_INTR.width


def _scene(*meshes):
    g = S.Mesh.concat(list(meshes))
    fv = g.vertices[g.faces]
    fn = np.cross(fv[:, 1] - fv[:, 0], fv[:, 2] - fv[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    return g, S._Caster(g.vertices, g.faces), fn


def _frames(g, caster, fn, P, model, n, seed=0, lum=0.6, shiny=False, soft=None):
    rng = np.random.default_rng(seed)
    lum = np.full(len(g.vertices), lum) if np.isscalar(lum) else lum
    shiny = np.full(len(g.vertices), shiny)
    out = [Z.simulate_depth(caster, P, fn, lum, shiny, g.faces, model, rng, soft=soft) for _ in range(n)]
    return np.array([d for d, _ in out]), out[0][1]


def _centre(exact, half=25):
    m = np.zeros((H, W), bool)
    m[H // 2 - half : H // 2 + half, W // 2 - half : W // 2 + half] = True
    return m & np.isfinite(exact)


def _mean_residual(dep, exact, mask):
    ok = (dep > 0) & mask[None]
    return float(np.mean((dep - exact[None])[ok]))


def _wall(dist, tilt_deg=0.0):
    """A 12 m wall ``dist`` m in front of a camera at the origin looking along +y, turned
    ``tilt_deg`` about the vertical (so the centre pixel sees it at that incidence)."""
    g = S._grid((-6, 0, -6), (12, 0, 0), (0, 0, 12), 0.1)
    c, s = math.cos(math.radians(tilt_deg)), math.sin(math.radians(tilt_deg))
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return S.Mesh(g.vertices @ R.T + [0, dist, 0], g.faces, g.albedo, g.normals @ R.T)


P0 = look_at((0, 0, 0), (0, 1, 0))


def test_range_bias_grows_from_a_few_mm_at_1m_to_about_a_centimetre_at_3m():
    bias = {}
    for dist in (1.0, 3.0):
        g, caster, fn = _scene(_wall(dist))
        for name, m in (("model", MODEL), ("clean", CLEAN)):
            dep, exact = _frames(g, caster, fn, P0, m, 8)
            bias[name, dist] = _mean_residual(dep, exact, _centre(exact))
    # The clean sensor is unbiased (noise, inverse-depth quantisation and mm storage only).
    assert abs(bias["clean", 1.0]) < 0.0005 and abs(bias["clean", 3.0]) < 0.0015
    # Published ToF range error: a few mm at 1 m, ~1 cm at 3-4 m.
    assert 0.002 < bias["model", 1.0] < 0.005
    assert 0.006 < bias["model", 3.0] < 0.012
    assert bias["model", 3.0] - bias["model", 1.0] > 0.003


def test_oblique_and_dark_shiny_and_soft_surfaces_read_deeper():
    """Incidence: a wall at 2 m turned 60 deg vs facing the camera. Material: the frontal
    wall dark (albedo luminance 0.15), glazed (shiny) or fabric (soft) vs bright."""
    g, caster, fn = _scene(_wall(2.0))
    front, exact = _frames(g, caster, fn, P0, MODEL, 8)
    mask = _centre(exact)
    base = _mean_residual(front, exact, mask)
    gt, ct, ft = _scene(_wall(2.0, 60.0))
    tilted, ex_t = _frames(gt, ct, ft, P0, MODEL, 8)
    inc = _mean_residual(tilted, ex_t, _centre(ex_t)) - base
    # a few mm at 60 deg (range equal along the centre ray)
    assert 0.0015 < inc < 0.0045
    dark, ex = _frames(g, caster, fn, P0, MODEL, 8, lum=0.15)
    shiny, _ = _frames(g, caster, fn, P0, MODEL, 8, shiny=True)  # frontal: shiny returns kept
    soft, _ = _frames(g, caster, fn, P0, MODEL, 8, soft=np.ones(len(g.vertices), bool))
    d_dark = _mean_residual(dark, ex, mask) - base
    d_shiny = _mean_residual(shiny, ex, mask) - base
    d_soft = _mean_residual(soft, ex, mask) - base
    assert 0.003 < d_dark < 0.008  # weak returns: several mm deeper
    assert 0.003 < d_shiny < 0.008  # glass, screens, glazed ceramics
    assert 0.0015 < d_soft < 0.0045  # textiles: subsurface scattering
    # The control: the clean sensor reads dark and bright alike.
    dark_c, _ = _frames(g, caster, fn, P0, CLEAN, 8, lum=0.15)
    front_c, _ = _frames(g, caster, fn, P0, CLEAN, 8)
    assert abs(_mean_residual(dark_c, ex, mask) - _mean_residual(front_c, ex, mask)) < 0.0007


def _box_before_wall():
    return _scene(_wall(3.0), S._box((-0.4, 1.3, -0.4), (0.4, 1.7, 0.4), 0.02))


def test_flying_pixels_between_foreground_and_background_at_depth_edges():
    g, caster, fn = _box_before_wall()
    dep, exact = _frames(g, caster, fn, P0, MODEL, 4)
    dep0, _ = _frames(g, caster, fn, P0, CLEAN, 4)
    fg, bg = 1.3, 3.0  # the box's front face and the wall along the centre ray
    gap = (dep > fg + 0.1) & (dep < bg - 0.1)
    gap0 = (dep0 > fg + 0.1) & (dep0 < bg - 0.1)
    assert gap0.sum() == 0, "without flying pixels nothing lies between box and wall"
    # The box's silhouette is ~4 x 2 x 0.8 m / 1.4 m * 177 px ~ 800 pixels long; both sides
    # of the edge are mixed pixels, a quarter of which survive the filter.
    per_frame = gap.sum() / len(dep)
    assert 100 < per_frame < 600
    z = dep[gap]
    t = (z - fg) / (bg - fg)
    # interpolated over the whole gap, not stuck to one side
    assert (t < 0.4).mean() > 0.2 and (t > 0.6).mean() > 0.2


def _corner():
    a = S._grid((0, 0, -1.5), (0, 4, 0), (0, 0, 3), 0.05)  # wall x = 0
    b = S._grid((0, 0, -1.5), (4, 0, 0), (0, 0, 3), 0.05)  # wall y = 0
    return _scene(a, b)


def test_multipath_raises_depth_in_a_concave_corner_and_not_on_a_flat_wall():
    g, caster, fn = _corner()
    P = look_at((1.5, 1.5, 0.0), (0, 0, 0))  # into the corner from 2.1 m
    off = dc.replace(MODEL, multipath=0.0)
    dep, exact = _frames(g, caster, fn, P, MODEL, 3)
    dep0, _ = _frames(g, caster, fn, P, off, 3)  # the same draws: multipath uses none
    X = (pixel_rays(Z.DEPTH_INTR).reshape(-1, 3) * exact.reshape(-1, 1)) @ P[:3, :3].T + P[:3, 3]
    r = np.hypot(X[:, 0], X[:, 1]).reshape(H, W)  # distance from the corner's line
    both = (dep > 0) & (dep0 > 0)
    extra = {}
    for lo, hi in ((0.1, 0.6), (0.8, 1.5)):
        m = both & ((r >= lo) & (r < hi))[None]
        extra[lo] = float(np.mean((dep - dep0)[m]))
    # mm to cm in a corner (Fuchs 2010: up to several cm), much less far from it
    assert 0.004 < extra[0.1] < 0.02
    assert extra[0.8] < 0.5 * extra[0.1]
    # A flat wall: no surface sees another, so multipath adds exactly nothing.
    g, caster, fn = _scene(_wall(2.0, 30.0))
    a, _ = _frames(g, caster, fn, P0, MODEL, 2)
    b, _ = _frames(g, caster, fn, P0, off, 2)
    assert np.array_equal(a, b)


def _loop(n=60, W_=5.0, D_=4.0):
    """A hand-held loop around a W x D room: true poses and the points they look at."""
    t = np.linspace(0, 2 * math.pi, n, endpoint=False)
    eyes = np.column_stack([W_ / 2 + 1.4 * np.cos(t), D_ / 2 + 1.0 * np.sin(t), np.full(n, 1.5)])
    look = t + math.pi + 0.6 * np.sin(3 * t)
    targets = np.column_stack([W_ / 2 + 2.2 * np.cos(look), D_ / 2 + 1.8 * np.sin(look), np.full(n, 0.7)])
    poses = np.array([look_at(e, g) for e, g in zip(eyes, targets)])
    return poses, targets, ((0, 0, 0), (W_, D_, S.ROOM_HEIGHT))


def test_loop_closure_warp_is_centimetres_across_the_room_and_millimetres_locally():
    poses, anchors, extent = _loop()
    warp_only = dc.replace(MODEL, drift_m=0.0, drift_deg=0.0, jitter_m=0.0, jitter_deg=0.0)
    spans, local, amps = [], [], []
    for seed in range(6):
        tracked, info = Z.tracked_poses(poses, warp_only, np.random.default_rng(seed), anchors=anchors, extent=extent)
        amps.append(info["loop_warp_m"])
        M = np.einsum("nij,njk->nik", tracked, np.linalg.inv(poses))  # each frame's map motion
        d = np.einsum("nij,nj->ni", M[:, :3, :3], anchors) + M[:, :3, 3] - anchors
        assert np.allclose(d, info["anchor_displacement"], atol=1e-9)
        spans.append(np.linalg.norm(d[:, None] - d[None], axis=2).max())
        # Two frames looking at places 15-30 cm apart move a point between them alike.
        dist = np.linalg.norm(anchors[:, None] - anchors[None], axis=2)
        i, j = np.nonzero((dist > 0.15) & (dist < 0.3))
        mid = (anchors[i] + anchors[j]) / 2
        pi = np.einsum("nij,nj->ni", M[i, :3, :3], mid) + M[i, :3, 3]
        pj = np.einsum("nij,nj->ni", M[j, :3, :3], mid) + M[j, :3, 3]
        local.append(np.linalg.norm(pi - pj, axis=1).max())
    assert all(MODEL.loop_warp[0] <= a <= MODEL.loop_warp[1] for a in amps)
    # Across the room: 1-5 cm between the most displaced places of a scan.
    assert 0.01 < min(spans) and max(spans) < 0.08
    # Locally: millimetres.
    assert max(local) < 0.003
    # With the tracker's own drift and jitter on top (its jitter, ~1.5 mm and 0.05 deg per
    # frame, dominates), consecutive frames still agree to millimetres.
    tracked = Z.tracked_poses(poses, MODEL, np.random.default_rng(0), anchors=anchors, extent=extent)[0]
    M = np.einsum("nij,njk->nik", tracked, np.linalg.inv(poses))
    p = anchors[1:]
    a = np.einsum("nij,nj->ni", M[1:, :3, :3], p) + M[1:, :3, 3]
    b = np.einsum("nij,nj->ni", M[:-1, :3, :3], p) + M[:-1, :3, 3]
    assert np.median(np.linalg.norm(a - b, axis=1)) < 0.008


def _tiny_room():
    rng = np.random.default_rng(11)
    room = S.Room(0, "office", np.array([3.0, 2.6]), {}, {}, [])
    S._build_structure(room, rng)
    box = room.new_thing(S.build_box(rng, big=True), "furniture")
    room.layout[box.id] = S.Placed(S._pose(1.5, 1.4, 0.0, 0.0))
    n = 6
    eyes = np.column_stack([np.linspace(0.9, 2.1, n), np.full(n, 0.35), np.full(n, 1.45)])
    targets = np.column_stack([np.linspace(1.2, 1.8, n), np.full(n, 1.6), np.full(n, 0.3)])
    return room, eyes, targets, S.Lighting.random(room, rng)


def test_exposure_and_white_balance_differ_between_two_scans_of_the_same_state():
    room, eyes, targets, light = _tiny_room()
    recs = [Z.reconstruct(room, room.layout, eyes, targets, light, np.random.default_rng(s)) for s in (1, 2)]
    gains = [r.stats["exposure_gain"] * np.array(r.stats["white_balance"]) for r in recs]
    expect = gains[1] / gains[0]
    # The same surface in both scans: vertices matched within 1 cm, away from saturation.
    d, k = cKDTree(recs[0].vertices).query(recs[1].vertices)
    c0, c1 = recs[0].colors[k[d < 0.01]], recs[1].colors[d < 0.01]
    ok = (c0.max(1) < 0.9) & (c1.max(1) < 0.9) & (c0.min(1) > 0.1)
    measured = np.median(c1[ok] / c0[ok], axis=0)
    assert ok.sum() > 2000
    # White balance: the red/green and blue/green ratios of the two scans' colours are
    # the recorded gains' (to 1 %).
    wb_m, wb_e = measured[[0, 2]] / measured[1], expect[[0, 2]] / expect[1]
    assert np.abs(wb_m - wb_e).max() < 0.01
    # Exposure: the recorded session gains' ratio, up to the frames' slow exposure wander
    # (a few %, averaged over the frames that colour each vertex).
    assert abs(measured[1] - expect[1]) < 0.05
    # The two sessions of one room state differ visibly: here ~10 % in blue, ~4 % in red.
    assert np.abs(measured - 1).max() > 0.05 and np.abs(wb_m - 1).max() > 0.03
    for r in recs:
        assert MODEL.exposure[0] <= r.stats["exposure_gain"] <= MODEL.exposure[1]


def _board_sheets(yaw_deg):
    """A 1 cm board (normals +-y) seen from both sides, 1.8 m away, at +-``yaw_deg``
    incidence; returns the fused mesh's two sheets' median y (+ side, - side)."""
    board = S._box((-0.5, -0.005, -0.4), (0.5, 0.005, 0.4), 0.01)
    g, caster, fn = _scene(board)
    vol = Z.TSDF((-1, -1, -1), (1, 1, 1))
    rng = np.random.default_rng(0)
    for side in (1, -1):
        for k, yaw in enumerate((-yaw_deg, yaw_deg, -0.9 * yaw_deg, 0.9 * yaw_deg)):
            y = math.radians(yaw)
            P = look_at((1.8 * math.sin(y), side * 1.8 * math.cos(y), 0.03 * k), (0, 0, 0))
            dep, _ = Z.simulate_depth(
                caster, P, fn, np.full(len(g.vertices), 0.6), np.zeros(len(g.vertices), bool), g.faces, MODEL, rng
            )
            vol.integrate(dep, Z.DEPTH_INTR, P)
    v, f = vol.mesh()
    n = Z.vertex_normals(v, f)
    mid = (np.abs(v[:, 0]) < 0.3) & (np.abs(v[:, 2]) < 0.3)
    plus, minus = v[mid & (n[:, 1] > 0.7), 1], v[mid & (n[:, 1] < -0.7), 1]
    assert len(plus) > 300 and len(minus) > 300
    return float(np.median(plus)), float(np.median(minus))


def test_fusion_doubles_thin_surfaces_seen_from_both_sides():
    """Projective TSDF fusion (``TSDF``, as KinectFusion and its descendants): each side's
    views write "inside" values through a board thinner than the truncation band into
    the other side's free space, so a 1 cm board comes out as two sheets far apart.
    Seen near-frontally the sheets sit ~2 truncation distances apart; seen at grazing
    incidence (70 deg) the band is shorter across the board and the sheets closer, yet
    still twice as far apart as the board is thick."""
    plus, minus = _board_sheets(10.0)
    assert plus > 0 > minus
    assert 1.3 * Z.TRUNC < plus - minus < 2.0 * Z.TRUNC  # 8-12 cm for a 1 cm board
    plus, minus = _board_sheets(70.0)
    assert 0.015 < plus - minus < 0.05


# --------------------------------------------------------------------------- the unchanged pair


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """One sensor-tier room: its reference, one changed rescan and the unchanged one.

    Every trajectory keeps one key pose in five (``trajectory`` wrapped: the same draws,
    fewer frames) so that the three reconstructions take seconds, not minutes."""
    root = tmp_path_factory.mktemp("nochange")
    orig = S.trajectory

    def sparse(*args, **kwargs):
        eyes, targets = orig(*args, **kwargs)
        return eyes[::5].copy(), targets[::5].copy()

    mp = pytest.MonkeyPatch()
    mp.setattr(S, "trajectory", sparse)
    try:
        truth = S.generate_benchmark(root, pairs=1, seed=2, realism="sensor")
    finally:
        mp.undo()
    return root, truth


def test_every_sensor_seed_has_an_unchanged_pair_scanned_along_another_path(bench, tmp_path):
    from headless.benchmark.evaluate import evaluate_root

    root, truth = bench
    index = json.loads((root / "3RScan.json").read_text())
    scans = [s for e in index for s in e["scans"]]
    assert truth["pairs"] == 1 and truth["no_change_pairs"] == 1 and len(scans) == 2
    last = scans[-1]
    rec = truth["scans"][last["reference"]]
    assert rec["no_change"] is True and rec["changes"] == [] and rec["nonrigid"] == []
    assert last["rigid"] == [] and last["removed"] == [] and last["nonrigid"] == []
    changed = truth["scans"][scans[0]["reference"]]
    assert not changed.get("no_change") and len(changed["changes"]) >= 2
    ref = truth["scans"][rec["reference"]]
    assert rec["reference"] == changed["reference"] and ref["role"] == "reference"
    # Another path: its own frames and poses, the eyes elsewhere than the reference's.
    from addon.core.io_3rscan import load_frames

    A = np.array(rec["true_transform"])
    ref_poses = load_frames(root / rec["reference"]).poses
    resc = np.einsum("ij,njk->nik", A, load_frames(root / last["reference"]).poses)  # room frame
    # For every rescan frame, the closest reference frame in position and view direction
    # (0.5 m per radian between the optical axes): the paths differ by decimetres.
    dist = np.linalg.norm(resc[:, None, :3, 3] - ref_poses[None, :, :3, 3], axis=2)
    ang = np.arccos(np.clip(np.einsum("ni,mi->nm", resc[:, :3, 2], ref_poses[:, :3, 2]), -1, 1))
    closest = (dist + 0.5 * ang).min(1)
    assert np.median(closest) > 0.15
    # Its own sensor session: another warp and exposure than the reference's.
    assert rec["sensor"]["exposure_gain"] != ref["sensor"]["exposure_gain"]
    assert rec["sensor"]["loop_warp_m"] != ref["sensor"]["loop_warp_m"]
    # The evaluator: empty ground truth, counted as a no-change pair.
    pred = tmp_path / "pred"
    pred.mkdir()
    m = evaluate_root(root, pred)
    rows = {r["rescan"]: r for r in m["per_rescan"]}
    assert rows[last["reference"]]["n_gt"] == 0 and rows[scans[0]["reference"]]["n_gt"] >= 2
    assert m["nochange_pairs"] == 1 and m["n_rescans"] == 2
