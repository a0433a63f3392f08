"""The benchmark's real-sensor tier (headless/benchmark/hololens.py) on a slice of the real
HoloLens sequence: 32 frames (16 per part), one pair without change and one changed pair.

The tests check that the project's own loader reads the pairs, that the no-change pair's
ground truth is empty, that inserted objects are where the ground truth says (added only in
the rescan, removed only in the reference, moved in both, on the true surface), that the
z-test keeps an object behind a real surface out of the frames, that the fast and the
incremental fusion equal the sensor tier's full fusion bit for bit, and determinism.
"""

import hashlib
import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from addon.core.io_3rscan import load_3rscan_pair
from addon.core.io_mesh import read_ply_properties
from headless.benchmark import hololens as HL, rooms as S
from headless.benchmark.evaluate import evaluate_root
from headless.benchmark.sensor import TSDF, surface_samples

pytestmark = pytest.mark.skipif(not (HL.DATA / "poses.txt").is_file(), reason="hololens-000 not available")

FRAMES = range(48, 80)  # the big table, the floor around it, chairs: places for objects
SEED = 3


def _generate(root):
    return HL.generate_hololens(root, pairs=2, seed=SEED, frames=FRAMES)


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    root = tmp_path_factory.mktemp("hololens")
    truth = _generate(root)
    index = json.loads((root / "3RScan.json").read_text())
    return root, truth, index


@pytest.fixture(scope="module")
def seq():
    return HL.load_sequence(HL.DATA, FRAMES)


def _labels(root, sid):
    p = read_ply_properties(root / sid / "labels.instances.annotated.v2.ply")
    return np.column_stack([p["x"], p["y"], p["z"]]), p["objectId"].astype(np.int64)


def _hashes(root):
    return {
        str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_pairs_load_with_the_projects_loader(bench):
    root, truth, index = bench
    assert truth["realism"] == "hololens" and truth["pairs"] == 2 and len(index) == 2
    parts = truth["parts"]
    want = HL.split_parts(len(FRAMES), *HL.seed_split(SEED))  # seed 3: chunks of 9 -> 14 + 18
    assert [len(parts[r]) for r in ("reference", "rescan")] == [len(w) for w in want] == [14, 18]
    assert not set(parts["reference"]) & set(parts["rescan"])
    for entry in index:
        rid = entry["scans"][0]["reference"]
        pair = load_3rscan_pair(root, rid)
        assert np.allclose(pair.transform, np.eye(4))
        for scan, sid in ((pair.reference, entry["reference"]), (pair.rescan, rid)):
            rec = truth["scans"][sid]
            assert scan.n_vertices == rec["sensor"]["vertices"] > 1000
            fr = scan.frames
            assert (fr.intrinsics.width, fr.intrinsics.height) == (540, 360)
            assert fr.depth_intrinsics == fr.intrinsics and len(fr.poses) == len(rec["frames"])
            # Poses are in the stored frame, +Z up: the cameras stand 1.4-1.9 m above the floor.
            assert np.all((fr.poses[:, 2, 3] > 1.3) & (fr.poses[:, 2, 3] < 2.0))
            assert np.allclose(fr.poses[:, :3, :3].transpose(0, 2, 1) @ fr.poses[:, :3, :3], np.eye(3), atol=1e-4)


def test_the_stored_frame_has_the_floor_at_zero_and_up_along_z(bench, seq):
    root, truth, index = bench
    pts, _ = _labels(root, index[0]["reference"])
    hist, edges = np.histogram(pts[:, 2], bins=np.arange(-0.3, 2.5, 0.02))
    assert abs(edges[np.argmax(hist)] + 0.01) < 0.03, "the floor is the strongest level, at z = 0"
    # The floor's points lie in a plane normal to +Z: its fitted normal is within 1 degree.
    floor = pts[np.abs(pts[:, 2]) < 0.03]
    _, _, vt = np.linalg.svd(floor - floor.mean(0), full_matrices=False)
    assert abs(vt[2, 2]) > np.cos(np.radians(1.0))
    assert np.allclose(seq.to_stored, np.array(truth["to_stored"]))


def test_no_change_pair_has_empty_ground_truth(bench, tmp_path):
    root, truth, index = bench
    entry = index[0]
    rid = entry["scans"][0]["reference"]
    assert truth["scans"][rid]["no_change"] and truth["scans"][rid]["changes"] == []
    assert entry["scans"][0]["rigid"] == [] and entry["scans"][0]["removed"] == []
    for sid in (entry["reference"], rid):
        assert not _labels(root, sid)[1].any()
    m = evaluate_root(root, tmp_path, rescans=[rid])
    assert m["n_gt"] == 0 and m["per_rescan"][0]["n_gt"] == 0


def test_inserted_objects_are_where_the_ground_truth_says(bench, tmp_path):
    root, truth, index = bench
    entry = index[1]
    rec = entry["scans"][0]
    rid = rec["reference"]
    changes = truth["scans"][rid]["changes"]
    types = [c["type"] for c in changes]
    assert {"added", "removed", "moved"} <= set(types) and 3 <= len(changes) <= 5
    assert any(c["kind"] in HL.LOW for c in changes), "a low or flat object in every changed pair"
    ids = {"reference": _labels(root, entry["reference"]), "rescan": _labels(root, rid)}
    for c in changes:
        for role in ("reference", "rescan"):
            pts, oid = ids[role]
            there = oid == c["id"]
            if role not in c["poses"]:
                assert not there.any(), f"{c['type']} object {c['id']} must not be in the {role}"
                continue
            assert c["depth_pixels"][role] >= HL.MIN_PIXELS and there.sum() >= 5, c
            # Its ground-truth vertices lie on its true surface (the inserted mesh).
            T = np.array(c["poses"][role])
            thing = next(p for p in _rebuilt(truth, rid) if p[0] == c["id"])[1]
            mesh = thing.mesh.transformed(T)
            sp, _, _ = surface_samples(mesh.vertices, mesh.faces, np.zeros(len(mesh.vertices), np.int32), 0.005)
            d, _ = cKDTree(sp).query(pts[there])
            assert np.median(d) < 0.012 and np.mean(d < 0.02) > 0.85 and d.max() <= 0.05 + 1e-6, (
                c,
                np.percentile(d, [50, 90, 100]),
            )
            # ... standing on a real surface at its support height.
            assert abs(T[2, 3] - c["support_z"][role]) < 1e-9
    assert sorted(rec["removed"]) == sorted(c["id"] for c in changes if c["type"] == "removed")
    moved = [c for c in changes if c["type"] == "moved"]
    assert [r["instance_reference"] for r in rec["rigid"]] == [c["id"] for c in moved]
    for r, c in zip(rec["rigid"], moved):
        motion = np.array(r["transform"]).reshape(4, 4).T  # column-major
        assert np.allclose(motion @ np.array(c["poses"]["reference"]), np.array(c["poses"]["rescan"]))
    m = evaluate_root(root, tmp_path, rescans=[rid])
    want = {
        "added": types.count("added"),
        "removed": types.count("removed"),
        "moved_old": types.count("moved"),
        "moved_new": types.count("moved"),
    }
    assert m["n_gt_by_type"] == want


def _rebuilt(truth, rid):
    """(id, Thing) of a pair's objects, rebuilt from the generator's own draws."""
    k = truth["scans"][rid]["pair"]
    return [(p.thing.id, p.thing) for p in _plan_cache[k]]


_plan_cache = {}


@pytest.fixture(scope="module", autouse=True)
def _plans(bench, seq):
    """The generator's plan of each pair, redrawn from its seed: the exact object meshes."""
    root, truth, index = bench
    parts = dict(zip(("reference", "rescan"), HL.split_parts(len(seq.poses), *HL.seed_split(SEED))))
    lo, hi = HL.volume_bounds(seq)
    grid = np.random.default_rng([SEED, HL.STREAM])
    offsets = {role: grid.uniform(0, HL.VOXEL, 3) for role in parts}
    meshes = {r: HL.mesh_volume(HL.fuse_part(seq, idx, lo, hi, offsets[r]).volume) for r, idx in parts.items()}
    scene = HL.build_scene(meshes, seq, parts)
    for k in range(1, 2):
        prng = np.random.default_rng([SEED, k, HL.STREAM])
        _plan_cache[k] = HL.plan_pair(scene, prng, int(prng.integers(3, 6)))
    rid = index[1]["scans"][0]["reference"]
    got = [(c["id"], c["kind"], c["type"]) for c in truth["scans"][rid]["changes"]]
    assert got == [(p.thing.id, p.kind, p.change) for p in _plan_cache[1]]
    _plan_cache["scene"] = (scene, meshes, parts)
    yield


def test_z_test_keeps_an_object_behind_a_real_wall_out_of_the_frames():
    """Frame 00185 faces a wall 3 m away (with the reprojection lattice's thin holes): a
    12 cm box 40 cm behind the wall leaves the frame untouched; 40 cm in front, it is
    written with its own depth. Without the reconstruction as occluder, the box would
    show through the holes."""
    wall = HL.load_sequence(HL.DATA, range(176, 192))
    lo, hi = HL.volume_bounds(wall)
    v, f, _ = HL.mesh_volume(HL.fuse_part(wall, np.arange(len(wall.poses)), lo, hi, np.zeros(3)).volume)
    occluder = S._Caster(v, f)
    j = wall.names.index("00185")
    intr, P = wall.intr, wall.poses[j]
    d = wall.depth[j].astype(float) / 1000.0
    # The 40 px window of flat wall (85 % measured, 2 cm spread) with the most lattice holes.
    best = None
    for v0 in range(40, 280, 10):
        for u0 in range(100, 460, 10):
            patch = d[v0 : v0 + 40, u0 : u0 + 40]
            if (patch > 0).mean() > 0.85 and np.std(patch[patch > 0]) < 0.02:
                holes = int((patch == 0).sum())
                if best is None or holes > best[0]:
                    best = (holes, v0 + 20, u0 + 20, float(np.median(patch[patch > 0])))
    assert best is not None and best[0] > 20, "a wall with lattice holes"
    _, vc, uc, z = best
    ray = P[:3, :3] @ np.array([(uc - intr.cx) / intr.fx, (vc - intr.cy) / intr.fy, 1.0])
    hit = P[:3, 3] + z * ray  # the wall point at the window's centre
    ray /= np.linalg.norm(ray)
    box = S._box((-0.06, -0.06, 0), (0.06, 0.06, 0.12), 0.01).painted(
        S.tex_solid((0.8, 0.2, 0.2), np.random.default_rng(0))
    )
    thing = S.Thing(1, "box", 29, box, np.array([0.06, 0.06]), 0.12, "small")
    frames = (wall.color[j : j + 1], wall.depth[j : j + 1], wall.poses[j : j + 1], intr)

    def insert(shift, occ):
        pose = np.eye(4)
        pose[:3, 3] = hit + shift * ray - [0, 0, 0.06]
        objs = HL._object_scene([HL.Prop(thing, "cube", "added", {"rescan": pose}, {"rescan": 0.0})], "rescan")
        return HL.insert_objects(*frames, objs, occ, np.ones(1), np.random.default_rng(1))

    col, dep, wr, changed = insert(0.4, occluder)
    assert not changed[0] and wr[1][0] == 0
    assert np.array_equal(dep[0], wall.depth[j]) and np.array_equal(col[0], wall.color[j])
    col, dep, wr, changed = insert(0.4, None)
    assert changed[0] and not np.array_equal(col[0], wall.color[j]), "through the holes without the occluder"
    col, dep, wr, changed = insert(-0.4, occluder)
    new = dep[0] != wall.depth[j]
    assert changed[0] and wr[1][0] > 200 and (new & (dep[0] > 0)).sum() > 200
    zc = float((hit - 0.4 * ray - P[:3, 3]) @ P[:3, 2])  # the box's camera depth, about
    got = dep[0][new & (dep[0] > 0)] / 1000.0
    assert np.all(np.abs(got - zc) < 0.1) and abs(np.median(got) - zc) < 0.06


def test_fast_and_incremental_fusion_equal_the_sensor_tiers_full_fusion(seq):
    scene, meshes, parts = _plan_cache["scene"]
    idx = parts["rescan"][:10]
    lo, hi = HL.volume_bounds(seq)
    off = np.array([0.004, 0.013, 0.009])
    base = HL.fuse_part(seq, idx, lo, hi, off)
    ref = TSDF(np.asarray(lo) + off, np.asarray(hi) + off)
    for i in idx:
        ref.integrate(seq.metres(i), seq.intr, seq.poses[i])
    assert np.array_equal(ref.tsdf, base.volume.tsdf) and np.array_equal(ref.weight, base.volume.weight)
    # Objects rendered in, then re-fused incrementally: the same as fusing the new frames.
    props = [p for p in _plan_cache[1] if "rescan" in p.poses]
    occluder = S._Caster(*HL._concat_meshes([meshes[r][:2] for r in parts]))
    col, dep, _, changed = HL.insert_objects(
        seq.color[idx],
        seq.depth[idx],
        seq.poses[idx],
        seq.intr,
        HL._object_scene(props, "rescan"),
        occluder,
        np.ones(len(idx)),
        np.random.default_rng(2),
    )
    assert changed.any()
    js = np.nonzero(changed)[0]
    inc = HL.refuse_part(base, seq, idx, {j: dep[j] for j in js})
    full = TSDF(np.asarray(lo) + off, np.asarray(hi) + off)
    for j, i in enumerate(idx):
        full.integrate(dep[j].astype(np.float32) / np.float32(1000.0), seq.intr, seq.poses[i])
    assert np.array_equal(full.tsdf, inc.tsdf) and np.array_equal(full.weight, inc.weight)
    assert not np.array_equal(full.tsdf, base.volume.tsdf)
    # Colours: recomputed only where they can change, equal to colouring everything.
    v0, f0, n0 = HL.mesh_volume(base.volume)
    c0 = HL.colour_mesh(v0, f0, n0, seq.color[idx], seq.depth[idx], seq.poses[idx], seq.intr)
    v, f, n = HL.mesh_volume(inc)
    part = HL.recolour(c0, v, f, n, col, dep, seq.poses[idx], seq.intr, seq.color[idx], seq.depth[idx], js)
    whole = HL.colour_mesh(v, f, n, col, dep, seq.poses[idx], seq.intr)
    assert np.array_equal(part.hits, whole.hits) and np.allclose(part.colors, whole.colors, atol=1e-6)


def test_deterministic_for_a_seed(bench, tmp_path):
    root, truth, index = bench
    again = _generate(tmp_path / "again")
    assert again == json.loads(json.dumps(truth))
    a, b = _hashes(root), _hashes(tmp_path / "again")
    assert len(a) > 80 and a == b


def test_each_seed_has_its_own_captures():
    """Six consecutive seeds split the 373 frames six ways: any two seeds' references share
    40-60 % of their frames (independent splits share about half), and each part keeps
    chunks of consecutive frames (35-65 % of the frames)."""
    refs = {s: HL.split_parts(373, *HL.seed_split(s))[0] for s in range(6)}
    assert len({HL.seed_split(s)[0] for s in range(6)}) == 6
    for s, ref in refs.items():
        assert 0.35 < len(ref) / 373 < 0.65
        for t in range(s):
            shared = len(np.intersect1d(ref, refs[t])) / len(ref)
            assert 0.4 < shared < 0.6, (s, t, shared)
