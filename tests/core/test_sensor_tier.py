"""The benchmark's sensor tier: simulated depth frames, TSDF reconstruction, ground truth.

A tiny room (3.0 x 2.6 m, its walls, door and window, one big box in the middle) is scanned
from one side only, reconstructed and written in the 3RScan layout; then rescanned with
the box removed. The tests measure holes, noise, determinism, ground-truth transfer, the
frames' format and that the project's own loader reads it all.
"""

import hashlib
import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from addon.core.io_3rscan import load_3rscan_pair, load_frames
from addon.core.io_mesh import read_ply_properties
from headless.benchmark import rooms as S, sensor as Z
from headless.benchmark.evaluate import evaluate_root


def tiny_room():
    """(room, box id, eyes, targets, lighting): the box's far side faces away from every eye."""
    rng = np.random.default_rng(11)
    room = S.Room(0, "office", np.array([3.0, 2.6]), {}, {}, [])
    S._build_structure(room, rng)
    box = room.new_thing(S.build_box(rng, big=True), "furniture")
    room.layout[box.id] = S.Placed(S._pose(1.5, 1.4, 0.0, 0.0))
    n = 8
    eyes = np.column_stack([np.linspace(0.9, 2.1, n), np.full(n, 0.35), np.full(n, 1.45)])
    targets = np.column_stack([np.linspace(1.2, 1.8, n), np.full(n, 1.6), np.full(n, 0.3)])
    light = S.Lighting.random(room, rng)
    return room, box.id, eyes, targets, light


def _write(root, scan_id, layout, seed, to_stored=np.eye(4)):
    room, _, eyes, targets, light = TINY
    return S._write_sensor_scan(
        root, scan_id, room, layout, eyes, targets, light, to_stored, np.random.default_rng(seed)
    )


TINY = tiny_room()


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    """The reference written twice with the same seed, and a rescan without the box."""
    room, box, *_ = TINY
    roots = [tmp_path_factory.mktemp(f"sensor{k}") for k in range(2)]
    ref = [_write(r, "ref", room.layout, seed=3) for r in roots]
    gone = {k: v for k, v in room.layout.items() if k != box}
    resc = _write(roots[0], "resc", gone, seed=4)
    entry = [
        {
            "reference": "ref",
            "type": "validation",
            "ambiguity": [],
            "scans": [
                {
                    "reference": "resc",
                    "transform": S._colmajor(np.eye(4)),
                    "rigid": [],
                    "removed": [box],
                    "nonrigid": [],
                }
            ],
        }
    ]
    (roots[0] / "3RScan.json").write_text(json.dumps(entry))
    return roots, ref, resc


def _hashes(root):
    return {
        str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "3RScan.json"
    }


def test_deterministic_for_a_seed(scans):
    roots, ref, _ = scans
    a, b = _hashes(roots[0] / "ref"), _hashes(roots[1] / "ref")
    assert len(a) > 20 and a == b
    assert ref[0] == ref[1]


def test_loader_reads_the_scans_and_separate_depth_intrinsics(scans):
    roots, ref, resc = scans
    pair = load_3rscan_pair(roots[0], "resc")
    assert len(pair.reference.vertices) == ref[0][0] and len(pair.rescan.vertices) == resc[0]
    fr = pair.rescan.frames  # the pipeline renders from the rescan's poses
    assert (fr.intrinsics.width, fr.intrinsics.height) == (960, 540)
    assert (fr.depth_intrinsics.width, fr.depth_intrinsics.height) == (224, 172)
    assert fr.depth_intrinsics.fx == Z.DEPTH_INTR.fx and fr.intrinsics.fx == Z.COLOR_INTR.fx
    assert len(fr.poses) == 2 * len(TINY[2]) - 1 == len(fr.depth_paths) == len(fr.color_paths)
    ref_frames = load_frames(roots[0] / "ref")
    assert ref_frames.names[0] == "frame-000000" and ref_frames.depth_intrinsics == fr.depth_intrinsics


def test_frames_are_portrait_rotated_and_depth_is_lower_resolution_sensor_depth(scans):
    roots, *_ = scans
    seq = roots[0] / "ref" / "sequence"
    color = cv2.imread(str(seq / "frame-000004.color.jpg"))
    depth = cv2.imread(str(seq / "frame-000004.depth.pgm"), cv2.IMREAD_UNCHANGED)
    assert color.shape == (540, 960, 3) and depth.shape == (172, 224) and depth.dtype == np.uint16
    frames = load_frames(roots[0] / "ref")
    for P in frames.poses:
        # The phone is held sideways: the image's y axis (rows) is (nearly) horizontal.
        assert abs(P[:3, 1] @ [0, 0, 1]) < 0.1
    # The stored depth is the sensor's: holes, and it differs from the true surface.
    room, box, eyes, targets, light = TINY
    mesh, _ = S.assemble(room, room.layout)
    # The written pose is the tracked one (mm to cm off the true one).
    _, exact, _, _ = S._Caster(mesh.vertices, mesh.faces).view(frames.poses[4], Z.DEPTH_INTR)
    exact = exact.reshape(172, 224)
    hit = np.isfinite(exact)
    assert hit.mean() > 0.95
    stored = depth / 1000.0
    # Holes (dropout blobs, filtered edges): ~3 % of this frame (2.8 % with these draws;
    # flying pixels fill a quarter of the edge pixels, tests/core/test_sensor_errors.py).
    assert 0.02 < (stored[hit] == 0).mean() < 0.5
    both = hit & (stored > 0)
    err = stored[both] - exact[both]
    # Bias (range, incidence, material, multipath: ~5-10 mm here) and the tracking and
    # loop-closure error of the pose: compare robustly.
    assert 0.001 < np.median(np.abs(err)) < 0.03


def test_holes_where_the_sensor_never_looked(scans):
    roots, ref, resc = scans
    room, box, *_ = TINY
    mesh, ids = S.assemble(room, room.layout)
    pair = load_3rscan_pair(roots[0], "resc")
    rec = cKDTree(pair.reference.vertices)
    bv, bn = mesh.vertices[ids == box], mesh.normals[ids == box]
    top = bv[:, 2].max()
    side = (bv[:, 2] > 0.08) & (bv[:, 2] < top - 0.08)
    far = side & (bn[:, 1] > 0.9)  # faces +y: away from every eye
    near = side & (bn[:, 1] < -0.9)  # faces the eyes
    assert far.sum() > 30 and near.sum() > 30
    d_far, _ = rec.query(bv[far])
    d_near, _ = rec.query(bv[near])
    assert np.median(d_near) < 0.015
    assert (d_far > 0.04).mean() > 0.9, "the box's hidden side must stay a hole"
    # A third or more of the true surface (backs, undersides, the far room) is missing.
    assert ref[0][1]["sensor"]["true_surface_missing_share"] > 0.3
    # Under the box: never seen in the reference; the rescan (box gone) sees that floor.
    floor_id = next(t for t, th in room.things.items() if th.label == "floor")
    floor = mesh.vertices[ids == floor_id]
    x0, x1 = 1.5 - room.things[box].half[0] + 0.05, 1.5 + room.things[box].half[0] - 0.05
    y0, y1 = 1.4 - room.things[box].half[1] + 0.05, 1.4 + room.things[box].half[1] - 0.05
    under = floor[(floor[:, 0] > x0) & (floor[:, 0] < x1) & (floor[:, 1] > y0) & (floor[:, 1] < y1)]
    assert len(under) > 20
    d_ref, _ = rec.query(under)
    d_resc, _ = cKDTree(pair.rescan.vertices).query(under)
    assert (d_ref > 0.04).mean() > 0.95  # under the box: never seen in the reference
    assert (d_resc < 0.03).mean() > 0.8  # seen once the box is gone


def test_noise_grows_with_distance_squared_and_returns_are_lost_where_real_sensors_lose_them():
    """A tilted plane from 0.8 m to beyond 5 m: depth residuals against the exact cast."""
    model = Z.SensorModel()
    g = S._grid((-3, 0.5, -0.6), (6, 0, 0), (0, 6, 0), 0.05)
    P = S.look_at((0, 0, 0), (0, 3, -0.6))  # the camera 0.6 m above the plane, looking along it
    caster = S._Caster(g.vertices, g.faces)
    fv = g.vertices[g.faces]
    fn = np.cross(fv[:, 1] - fv[:, 0], fv[:, 2] - fv[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    lum = np.full(len(g.vertices), 0.6)
    shiny = np.zeros(len(g.vertices), bool)
    res = {1: [], 2: [], 3: []}
    kept, n = {1: 0, 2: 0, 3: 0, 5: 0}, {1: 0, 2: 0, 3: 0, 5: 0}
    rng = np.random.default_rng(0)
    for _ in range(6):
        dep, exact = Z.simulate_depth(caster, P, fn, lum, shiny, g.faces, model, rng)
        for z0 in (1, 2, 3, 5):
            band = np.isfinite(exact) & (np.abs(exact - (z0 + 0.0 if z0 < 5 else 5.0)) < (0.1 if z0 < 5 else 1.0))
            n[z0] += band.sum()
            kept[z0] += (band & (dep > 0)).sum()
            if z0 in res:
                ok = band & (dep > 0)
                res[z0].append(dep[ok] - exact[ok])
    sd = {z0: np.std(np.concatenate(r)) for z0, r in res.items()}
    # sigma(z) of the model at a normal-ish incidence is 2.4 / 6.1 / 12 mm at 1 / 2 / 3 m
    # (plus the angle term and quantisation): the measured spread grows like it.
    assert 0.0015 < sd[1] < 0.006
    assert sd[3] > 2.5 * sd[1] and sd[2] > 1.5 * sd[1]
    assert kept[1] / n[1] > 0.8
    # Grazing pixels lose their returns: from 0.6 m up, the plane 3 m away is seen at
    # |cos| ~0.2, inside the model's fade-out.
    assert model.grazing[0] < 0.6 / math.hypot(0.6, 3.0) < model.grazing[1]
    assert kept[3] / n[3] < 0.6 and kept[5] / max(n[5], 1) < 0.05 and n[5] > 50


def test_dark_and_shiny_surfaces_lose_returns():
    P = S.look_at((0, 0, 0), (0, 1, 0))
    rng = np.random.default_rng(1)
    share = {}
    for name, lum, shiny, dist in (
        ("bright", 0.6, False, 2.0),
        ("dark", 0.08, False, 2.0),
        ("shiny", 0.6, True, 2.0),
        ("far", 0.6, False, 5.0),
    ):
        g = S._grid((-6, dist, -6), (12, 0, 0), (0, 0, 12), 0.1)  # a wall facing the camera
        caster = S._Caster(g.vertices, g.faces)
        fn = np.tile([0.0, -1.0, 0.0], (len(g.faces), 1))
        dep, exact = Z.simulate_depth(
            caster, P, fn, np.full(len(g.vertices), lum), np.full(len(g.vertices), shiny), g.faces, Z.SensorModel(), rng
        )
        share[name] = (dep > 0).sum() / np.isfinite(exact).sum()
    assert share["bright"] > 0.9
    assert share["dark"] < 0.3 and share["shiny"] < 0.4
    assert share["far"] < 0.05, "no returns beyond ~4.5 m"


def test_reconstruction_is_noisy_decimated_where_asked_and_carries_ground_truth(scans):
    roots, ref, resc = scans
    room, box, *_ = TINY
    st = ref[0][1]["sensor"]
    # Fused surface: millimetres off the true surface, never exact.
    assert 0.001 < st["surface_error_median_m"] < 0.012 and st["surface_error_p90_m"] < 0.03
    props = read_ply_properties(roots[0] / "ref" / "labels.instances.annotated.v2.ply")
    ids = np.asarray(props["objectId"])
    pair = load_3rscan_pair(roots[0], "resc")
    v = pair.reference.vertices
    mesh, src = S.assemble(room, room.layout)
    d, k = cKDTree(mesh.vertices).query(v)
    close = d < 0.01
    agree = (ids[close] == src[k[close]]).mean()
    assert agree > 0.97
    assert (ids == 0).mean() < 0.01
    assert (ids == box).sum() > 100
    r_ids = np.asarray(read_ply_properties(roots[0] / "resc" / "labels.instances.annotated.v2.ply")["objectId"])
    assert box not in set(r_ids.tolist())
    # The evaluator sees the removed box on the reference with its reconstructed vertices.
    pred = roots[0] / "pred"
    pred.mkdir(exist_ok=True)
    m = evaluate_root(roots[0], pred)
    assert m["n_gt"] == 1 and m["n_gt_by_type"]["removed"] == 1


def test_decimation_makes_centimetre_triangles():
    rng = np.random.default_rng(0)
    g = S._grid((0, 0, 0), (2, 0, 0), (0, 2, 0), 0.01)
    v, f, c = Z.decimate(
        g.vertices + rng.normal(0, 0.001, g.vertices.shape),
        g.faces,
        np.full((len(g.vertices), 3), 0.5, np.float32),
        0.04,
        offset=(0.01, 0.01, 0.02),
    )
    e = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1)
    assert 0.03 < np.median(e) < 0.06 and len(v) < len(g.vertices) / 10
    assert f.min() >= 0 and f.max() < len(v) and len(np.unique(np.sort(f, 1), axis=0)) == len(f)


def test_tsdf_meshes_one_surface_per_wall():
    """A plane seen from one side: one surface at the measured depth, none at the back of
    the truncation band (an unobserved-corner artefact this code once had)."""
    vol = Z.TSDF((-1, -1, -0.5), (1, 1, 2.5))
    dep = np.full((172, 224), 2.0, np.float32)
    for dx in (-0.1, 0.0, 0.1):
        P = np.eye(4)
        P[0, 3] = dx
        vol.integrate(dep, Z.DEPTH_INTR, P)
    v, f = vol.mesh()
    assert len(f) > 1000
    assert np.abs(v[:, 2] - 2.0).max() < 0.011
    n = Z.vertex_normals(v, f)
    assert np.median(n[:, 2]) < -0.99  # outward: towards the camera


def test_synth_cli_rejects_an_unknown_realism(tmp_path):
    synth = Path(__file__).resolve().parents[2] / "headless" / "synth.py"
    r = subprocess.run(
        [sys.executable, str(synth), "--out", str(tmp_path / "b"), "--realism", "photoreal"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "realism" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "b").exists()
