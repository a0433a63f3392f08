"""The synthetic benchmark: determinism, the 3RScan layout, and ground truth that holds."""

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

from addon.core.c2c import detect_c2c
from addon.core.geometry import backproject, is_rigid, transform_points
from addon.core.io_3rscan import load_3rscan_pair
from addon.core.io_mesh import read_mesh, read_ply_properties
from headless.benchmark import rooms as S
from headless.benchmark.evaluate import evaluate_root

REPO = Path(__file__).resolve().parents[2]
SEED = 5


def file_hashes(root: Path) -> dict:
    return {
        str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """One room with two rescans, generated twice with the same seed."""
    roots = []
    for k in range(2):
        root = tmp_path_factory.mktemp(f"bench{k}")
        S.generate_benchmark(root, pairs=2, seed=SEED)
        roots.append(root)
    return roots


def labels(root, sid):
    p = read_ply_properties(root / sid / "labels.instances.annotated.v2.ply")
    return np.column_stack([p["x"], p["y"], p["z"]]), p["objectId"].astype(np.int64)


def rescans(root):
    truth = json.loads((root / "benchmark_truth.json").read_text())["scans"]
    for e in json.loads((root / "3RScan.json").read_text()):
        for s in e["scans"]:
            yield e, s, truth[s["reference"]], truth


def test_same_seed_gives_identical_files(bench):
    a, b = (file_hashes(r) for r in bench)
    assert len(a) > 100 and a == b
    # ... and another seed another room.
    m5, _ = S.assemble(*(lambda r: (r, r.layout))(S.build_room(0, np.random.default_rng([SEED, 0]))))
    m6, _ = S.assemble(*(lambda r: (r, r.layout))(S.build_room(0, np.random.default_rng([SEED + 1, 0]))))
    assert m5.vertices.shape != m6.vertices.shape or not np.allclose(m5.vertices, m6.vertices)


def test_files_follow_the_3rscan_layout(bench):
    root = bench[0]
    index = json.loads((root / "3RScan.json").read_text())
    assert len(index) == 1 and len(index[0]["scans"]) == 2 and index[0]["type"] == "validation"
    for sid in [index[0]["reference"]] + [s["reference"] for s in index[0]["scans"]]:
        d = root / sid
        mesh = read_mesh(d / "mesh.refined.v2.obj")
        pts, ids = labels(root, sid)
        # Same vertex order in the OBJ and the label PLY; every vertex labelled.
        assert np.allclose(mesh.vertices, pts, atol=1e-9) and (ids > 0).all()
        assert 30_000 < len(pts) < 160_000
        assert mesh.colors.std() > 0.05  # textures, not flat colours
        sem = json.loads((d / "semseg.v2.json").read_text())
        assert {g["objectId"] for g in sem["segGroups"]} == set(np.unique(ids).tolist())
        # (a partial rescan may miss the door or the window; the reference sees them)
        wanted = {"floor", "wall", "door", "window"} if sid == index[0]["reference"] else {"floor", "wall"}
        assert wanted <= {g["label"] for g in sem["segGroups"]}
        info = dict(line.split(" = ") for line in (d / "sequence" / "_info.txt").read_text().splitlines())
        assert info["m_depthShift"] == "1000" and info["m_colorWidth"] == "320"
        K = [float(x) for x in info["m_calibrationColorIntrinsic"].split()]
        assert len(K) == 16 and K[0] == K[5] == 288.0 and K[2] == 159.5
        n = int(info["m_frames.size"])
        assert 25 <= n <= 40 and len(list((d / "sequence").glob("*.color.jpg"))) == n
        depth = cv2.imread(str(d / "sequence" / "frame-000000.depth.pgm"), cv2.IMREAD_UNCHANGED)
        color = cv2.imread(str(d / "sequence" / "frame-000000.color.jpg"))
        assert depth.dtype == np.uint16 and depth.shape == (240, 320) and color.shape == (240, 320, 3)
        assert 300 < np.median(depth[depth > 0]) < 6000  # millimetres
    for s in index[0]["scans"]:
        assert len(s["transform"]) == 16 and set(s) >= {"rigid", "removed", "nonrigid"}
        for r in s["rigid"]:
            assert r["instance_reference"] == r["instance_rescan"] and len(r["transform"]) == 16
    # The project's own 3RScan reader loads a pair with its frames.
    pair = load_3rscan_pair(root, index[0]["scans"][0]["reference"])
    assert pair.rescan.frames is not None and len(pair.rescan.frames) >= 25


def test_changes_are_where_the_ground_truth_says(bench):
    root = bench[0]
    all_moves = []
    for e, s, tr, truth in rescans(root):
        ref_pts, ref_ids = labels(root, e["reference"])
        resc_pts, resc_ids = labels(root, s["reference"])
        A = np.asarray(tr["true_transform"])
        changes = tr["changes"]
        top = [c for c in changes if c["carried_by"] is None]
        assert 2 <= len(top) <= 5
        moves = [c for c in top if c["type"] == "moved"]
        if len(moves) >= 2:
            assert sum(c["small"] for c in moves) >= math.ceil(len(moves) / 3)
        all_moves += moves
        for c in changes:
            n_ref, n_resc = np.sum(ref_ids == c["id"]), np.sum(resc_ids == c["id"])
            if c["type"] == "removed":
                assert c["id"] in s["removed"] and n_resc == 0 and n_ref >= S.MIN_VISIBLE_VERTICES
            elif c["type"] == "added":
                assert n_ref == 0 and n_resc >= S.MIN_VISIBLE_VERTICES
            else:
                rec = next(r for r in s["rigid"] if r["instance_rescan"] == c["id"])
                M = np.asarray(c["motion"])
                assert np.allclose(np.asarray(rec["transform"]).reshape(4, 4).T, M)
                if c["small"]:
                    assert c["shift_m"] < 0.2 + 1e-9
                # Undo the motion: the rescan's vertices land on the reference's.
                new = transform_points(A, resc_pts[resc_ids == c["id"]])
                tree = cKDTree(ref_pts[ref_ids == c["id"]])
                back = np.median(tree.query(transform_points(np.linalg.inv(M), new))[0])
                assert back < 0.015, (c, back)
                if c["shift_m"] > 0.3:
                    assert np.median(tree.query(new)[0]) > 0.1
        # Doors and curtains that changed are nonrigid, not ground truth.
        sem = {
            g["objectId"]: g["label"]
            for g in json.loads((root / e["reference"] / "semseg.v2.json").read_text())["segGroups"]
        }
        assert all(sem[i] in ("door", "curtain") for i in s["nonrigid"]) and s["nonrigid"]
    assert all_moves and sum(c["small"] for c in all_moves) >= math.ceil(len(all_moves) / 3)


def test_published_transform_carries_the_stated_registration_error(bench):
    root = bench[0]
    for e, s, tr, truth in rescans(root):
        A = np.asarray(tr["true_transform"])
        T = np.asarray(s["transform"]).reshape(4, 4).T
        assert is_rigid(T, 1e-9)
        err = tr["registration_error"]
        assert 0.005 < err["translation_m"] < 0.015 and 0.1 < err["rotation_deg"] < 0.3
        E = T @ np.linalg.inv(A)
        angle = math.degrees(math.acos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)))
        assert angle == pytest.approx(err["rotation_deg"], abs=1e-6)
        ref_pts, ref_ids = labels(root, e["reference"])
        resc_pts, resc_ids = labels(root, s["reference"])
        # Every vertex is off by at most the translation plus the rotation's arc.
        pivot = np.asarray(err["pivot"])
        true_pos = transform_points(A, resc_pts)
        off = np.linalg.norm(transform_points(T, resc_pts) - true_pos, axis=1)
        bound = err["translation_m"] + math.radians(err["rotation_deg"]) * np.linalg.norm(true_pos - pivot, axis=1)
        assert (off <= bound + 1e-9).all() and np.median(off) > 0.003
        # Unchanged surfaces meet the reference within that error plus noise and warp.
        changed = {c["id"] for c in tr["changes"]} | set(s["nonrigid"])
        static = ~np.isin(resc_ids, list(changed))
        tree = cKDTree(ref_pts)
        assert np.median(tree.query(transform_points(A, resc_pts[static]))[0]) < 0.012
        assert np.median(tree.query(transform_points(T, resc_pts[static]))[0]) < 0.025


def test_rescans_are_partial_and_frames_match_the_mesh(bench):
    root = bench[0]
    for e, s, tr, truth in rescans(root):
        ref_pts, _ = labels(root, e["reference"])
        resc_pts, resc_ids = labels(root, s["reference"])
        assert len(resc_pts) < 0.85 * len(ref_pts)
        # Frames: depth back-projected with the pose lies on the rescan's own mesh.
        d = root / s["reference"] / "sequence"
        tree = cKDTree(resc_pts)
        for i in (0, 10, 20):
            depth = cv2.imread(str(d / f"frame-{i:06d}.depth.pgm"), cv2.IMREAD_UNCHANGED).astype(float) / 1000
            pose = np.loadtxt(d / f"frame-{i:06d}.pose.txt")
            pts = backproject(np.where(depth > 0, depth, np.nan), S.INTRINSICS, pose).reshape(-1, 3)
            pts = pts[np.isfinite(pts).all(1)][::7]
            assert len(pts) > 5000 and np.median(tree.query(pts)[0]) < 0.02


def test_hidden_surfaces_are_culled():
    """Floor under a cabinet is never seen from standing height, so it is not in the mesh."""
    rng = np.random.default_rng(1)
    room = S.Room(0, "test", np.array([3.5, 3.0]), {}, {}, [])
    S._add_static(
        room,
        (
            "floor",
            2,
            S._grid((0, 0, 0), (3.5, 0, 0), (0, 3.0, 0), 0.03).painted(
                S.tex_tiles((0.8, 0.8, 0.8), (0.6, 0.6, 0.6), (0.3, 0.3, 0.3), 0.4)
            ),
        ),
    )
    cab = room.new_thing(S.build_cabinet(rng, "cabinet"), "furniture")
    room.layout[cab.id] = S.Placed(S._pose(1.75, 1.5, 0.0, 0.3))
    eyes, targets = S.trajectory((0.0, 3.5, 0.0, 3.0), 12, rng)
    sim = S.simulate_scan(room, room.layout, eyes, targets, S.Lighting.random(room, rng), rng)
    floor_kept = sim.vertices[sim.ids == 1]
    rect = S._rect(cab, room.layout[cab.id].pose, -0.05)  # 5 cm inside the footprint
    c, sn = math.cos(rect[2]), math.sin(rect[2])
    local = (floor_kept[:, :2] - rect[:2]) @ np.array([[c, -sn], [sn, c]])
    under = (np.abs(local[:, 0]) < rect[3]) & (np.abs(local[:, 1]) < rect[4])
    assert under.sum() == 0 and len(floor_kept) > 5000
    assert (sim.ids == cab.id).sum() > 500
    # The frames see the cabinet and carry depth in metres.
    assert np.nanmedian(sim.depth) > 1.0 and sim.color.mean() > 20


def test_c2c_and_the_evaluator_run_on_the_benchmark(bench, tmp_path):
    root = bench[0]
    pred = tmp_path / "pred"
    n_gt = 0
    for e, s, tr, truth in rescans(root):
        pair = load_3rscan_pair(root, s["reference"], with_frames=False)
        res = detect_c2c(pair.reference, pair.rescan)
        (pred / s["reference"]).mkdir(parents=True)
        with open(pred / s["reference"] / "changes.json", "w") as fh:
            json.dump(res.to_json(), fh)
        n_gt += sum(1 + (c["type"] == "moved") for c in tr["changes"])
    m = evaluate_root(root, pred)
    assert m["n_gt"] == n_gt and m["missing_predictions"] == []
    # The obvious tool finds most added and removed objects on a clean synthetic pair.
    assert m["recall_voxel@0.25"] > 30.0 and m["n_pred"] > 0


def test_cli_rejects_bad_arguments(tmp_path):
    cli = [sys.executable, str(REPO / "headless" / "synth.py")]
    r = subprocess.run(cli + ["--out", str(tmp_path / "b"), "--pairs", "0"], capture_output=True, text=True)
    assert r.returncode == 2 and "at least 1" in r.stderr and r.stderr.count("\n") == 1
    (tmp_path / "real").mkdir()
    (tmp_path / "real" / "3RScan.json").write_text("[]")
    r = subprocess.run(cli + ["--out", str(tmp_path / "real")], capture_output=True, text=True)
    assert r.returncode == 2 and "refusing to overwrite" in r.stderr
