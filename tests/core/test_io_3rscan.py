"""3RScan layout and generic pairs: transforms applied, frames in order, errors named."""

from __future__ import annotations

import dataclasses
import json
import os
import zipfile

import cv2
import numpy as np
import pytest

from addon.core.errors import InputError
from addon.core.geometry import backproject, transform_points
from addon.core.io_3rscan import (
    find_rescan,
    list_rescans,
    load_3rscan_pair,
    load_frames,
    load_generic_pair,
    read_3rscan_index,
    read_frames_json,
    read_transform_file,
)
from addon.core.io_mesh import read_ply_properties, write_ply
from tests.core.fixtures_3rscan import PALETTE, make_tiny_3rscan


@pytest.fixture()
def tiny(tmp_path):
    return make_tiny_3rscan(tmp_path / "3rscan")


def _all_files(folder):
    return sorted(
        (p.relative_to(folder).as_posix(), p.stat().st_size, p.stat().st_mtime_ns)
        for p in folder.rglob("*")
        if p.is_file()
    )


def _check_pair(pair, tiny):
    T = tiny["transform"]
    assert np.array_equal(pair.transform, T)  # column-major in the json, read back exactly
    # A known rescan point (stored in the rescan's own frame) lands on its reference position.
    k = 123
    assert np.abs(pair.rescan.vertices[k] - tiny["rescan_vertices_reference"][k]).max() < 1e-9
    assert np.abs(pair.rescan.vertices - tiny["rescan_vertices_reference"]).max() < 1e-9
    assert np.array_equal(pair.reference.vertices, tiny["reference_vertices"])
    assert pair.reference.id == tiny["reference_id"] and pair.rescan.id == tiny["rescan_id"]
    # Texture sampled into vertex colours: each vertex shows its object's palette colour.
    expected = np.array([PALETTE[int(i)] for i in tiny["rescan_object_ids"]]) / 255.0
    assert np.abs(pair.rescan.colors - expected).max() < 1e-6
    frames = pair.rescan.frames
    assert frames.names == [f"frame-{i:06d}" for i in range(6)]
    assert np.abs(frames.poses - tiny["rescan_poses_reference"]).max() < 1e-9
    assert frames.intrinsics == tiny["intrinsics"] and frames.depth_intrinsics == tiny["depth_intrinsics"]
    assert frames.depth_shift == 1000.0
    assert all(os.path.isfile(p) for p in frames.color_paths + frames.depth_paths)


def test_load_pair_maps_the_rescan_into_the_reference_frame(tiny):
    pair = load_3rscan_pair(tiny["root"], tiny["rescan_id"])
    _check_pair(pair, tiny)
    # The reference's own frames (where it looked) are loaded too, in its own frame.
    ref_frames = pair.reference.frames
    assert len(ref_frames) == 6 and ref_frames.depth_paths is not None
    assert np.abs(ref_frames.poses - tiny["rescan_poses_reference"]).max() < 1e-9


def test_sequence_zip_is_extracted_to_a_cache_and_left_untouched(tmp_path):
    tiny = make_tiny_3rscan(tmp_path / "3rscan", zip_sequence=True)
    before = _all_files(tiny["root"])
    pair = load_3rscan_pair(tiny["root"], tiny["rescan_id"], cache_dir=tmp_path / "cache")
    _check_pair(pair, tiny)
    assert _all_files(tiny["root"]) == before  # the user's folder is not modified
    assert all(str(tmp_path / "cache") in p for p in pair.rescan.frames.color_paths)
    # A second load reuses the extracted files instead of writing them again.
    cached = _all_files(tmp_path / "cache")
    again = load_3rscan_pair(tiny["root"], tiny["rescan_id"], cache_dir=tmp_path / "cache")
    assert _all_files(tmp_path / "cache") == cached
    assert np.array_equal(again.rescan.frames.poses, pair.rescan.frames.poses)


def test_sequence_zip_with_a_folder_inside(tmp_path, tiny):
    scan_dir = tiny["root"] / tiny["rescan_id"]
    seq = scan_dir / "sequence"
    with zipfile.ZipFile(scan_dir / "sequence.zip", "w") as zf:
        for p in seq.iterdir():
            zf.write(p, f"sequence/{p.name}")
    for p in seq.iterdir():
        p.unlink()
    seq.rmdir()
    frames = load_frames(scan_dir, cache_dir=tmp_path / "cache")
    assert len(frames) == 6
    assert np.abs(frames.poses - tiny["rescan_poses_own"]).max() < 1e-12


def test_frames_are_in_numeric_order(tiny):
    # Unpadded numbers sort wrongly as text (frame-10 < frame-2): the loader must not.
    seq = tiny["root"] / tiny["rescan_id"] / "sequence"
    order = [0, 2, 10, 11, 3, 1]  # new number of old frames 0..5
    for old, new in enumerate(order):
        for kind in ("color.jpg", "depth.pgm", "pose.txt"):
            (seq / f"frame-{old:06d}.{kind}").rename(seq / f"frame-{new}.{kind}")
    frames = load_frames(tiny["root"] / tiny["rescan_id"])
    assert frames.names == ["frame-0", "frame-1", "frame-2", "frame-3", "frame-10", "frame-11"]
    old_of = [order.index(n) for n in (0, 1, 2, 3, 10, 11)]
    assert np.abs(frames.poses - tiny["rescan_poses_own"][old_of]).max() < 1e-12
    assert frames.color_paths[4].endswith("frame-10.color.jpg")


def test_captured_depth_agrees_with_poses_and_mesh(tiny):
    # Back-projected depth pixels must lie on the room's walls or a box: checks the
    # intrinsics, the pose convention and the depth units together.
    pair = load_3rscan_pair(tiny["root"], tiny["rescan_id"])
    frames = pair.rescan.frames
    boxes = tiny["rescan_boxes"]
    for i in (0, 3):
        depth = cv2.imread(frames.depth_paths[i], cv2.IMREAD_UNCHANGED).astype(np.float64) / frames.depth_shift
        pts = backproject(depth, frames.depth_intrinsics, frames.poses[i]).reshape(-1, 3)
        dist = np.minimum(np.abs(pts - [0, 0, 0]), np.abs(pts - [4, 3, 2.5])).min(axis=1)
        for lo, hi in boxes.values():
            lo, hi = np.array(lo), np.array(hi)
            outside = np.maximum(np.maximum(lo - pts, pts - hi), 0).max(axis=1)
            on_face = np.minimum(np.abs(pts - lo), np.abs(pts - hi)).min(axis=1)
            dist = np.minimum(dist, np.maximum(outside, on_face))
        assert np.percentile(dist, 99) < 0.01, dist.max()


def test_index_helpers(tiny):
    entries = read_3rscan_index(tiny["root"])
    assert [e["reference"] for e in entries] == [tiny["reference_id"]]
    assert list_rescans(tiny["root"]) == [tiny["rescan_id"]]
    ref_id, entry = find_rescan(tiny["root"], tiny["rescan_id"])
    assert ref_id == tiny["reference_id"] and entry["removed"] == [8]
    labels = read_ply_properties(tiny["root"] / tiny["rescan_id"] / "labels.instances.annotated.v2.ply")
    assert np.array_equal(labels["objectId"], tiny["rescan_object_ids"])


def test_millimetre_poses_are_rescaled_with_a_warning(tmp_path, caplog):
    tiny = make_tiny_3rscan(tmp_path / "mm", pose_scale=1000.0)
    with caplog.at_level("WARNING"):
        pair = load_3rscan_pair(tiny["root"], tiny["rescan_id"])
    assert "millimetres" in caplog.text
    assert np.abs(pair.rescan.frames.poses - tiny["rescan_poses_reference"]).max() < 1e-9


def test_poses_in_unknown_units_are_an_input_error(tmp_path):
    tiny = make_tiny_3rscan(tmp_path / "odd", pose_scale=37.0)
    with pytest.raises(InputError, match="outside the mesh's bounding box") as info:
        load_3rscan_pair(tiny["root"], tiny["rescan_id"])
    assert tiny["rescan_id"] in str(info.value)


def test_without_frames(tiny):
    pair = load_3rscan_pair(tiny["root"], tiny["rescan_id"], with_frames=False)
    assert pair.rescan.frames is None


# ----------------------------------------------------------------------------- generic pairs


def test_read_transform_file_forms(tmp_path):
    T = np.eye(4)
    c, s = np.cos(0.3), np.sin(0.3)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [1.0, 2.0, 3.0]
    (tmp_path / "one.txt").write_text(" ".join(repr(x) for x in T.ravel()))
    (tmp_path / "four.txt").write_text("\n".join(" ".join(repr(x) for x in row) for row in T))
    (tmp_path / "flat.json").write_text(json.dumps({"transform": T.ravel().tolist()}))
    (tmp_path / "nested.json").write_text(json.dumps(T.tolist()))
    for name in ("one.txt", "four.txt", "flat.json", "nested.json"):
        assert np.array_equal(read_transform_file(tmp_path / name), T), name
    bad = T.copy()
    bad[0, 0] = 2.0
    (tmp_path / "bad.txt").write_text(" ".join(map(str, bad.ravel())))
    with pytest.raises(InputError, match="not rigid") as info:
        read_transform_file(tmp_path / "bad.txt")
    assert "bad.txt" in str(info.value)
    (tmp_path / "short.txt").write_text("1 0 0 1")
    with pytest.raises(InputError, match="4 numbers, expected 16"):
        read_transform_file(tmp_path / "short.txt")
    (tmp_path / "nokey.json").write_text(json.dumps({"matrix": T.tolist()}))
    with pytest.raises(InputError, match="no 'transform' key"):
        read_transform_file(tmp_path / "nokey.json")


def _frames_json(tmp_path, poses, intr, color_files):
    frames = [{"pose": p.ravel().tolist(), "color": c} for p, c in zip(poses, color_files)]
    data = {
        "intrinsics": dataclasses.asdict(intr),
        "frames": frames,
    }
    (tmp_path / "frames.json").write_text(json.dumps(data))
    return tmp_path / "frames.json"


def test_generic_pair_applies_the_transform_to_mesh_and_frames(tmp_path, tiny):
    ref_dir, res_dir = tiny["root"] / tiny["reference_id"], tiny["root"] / tiny["rescan_id"]
    ref_ply = tmp_path / "ref.ply"
    write_ply(ref_ply, tiny["reference_vertices"], np.zeros((0, 3), int))
    T = tiny["transform"]
    (tmp_path / "T.txt").write_text("\n".join(" ".join(repr(x) for x in row) for row in T))
    seq = res_dir / "sequence"
    images = tmp_path / "images"
    images.mkdir()
    for i in range(6):
        (images / f"c{i}.jpg").write_bytes((seq / f"frame-{i:06d}.color.jpg").read_bytes())
    frames_path = _frames_json(
        tmp_path, tiny["rescan_poses_own"], tiny["intrinsics"], [f"images/c{i}.jpg" for i in range(6)]
    )
    pair = load_generic_pair(ref_ply, res_dir / "mesh.refined.v2.obj", tmp_path / "T.txt", frames_path)
    assert np.array_equal(pair.reference.vertices, tiny["reference_vertices"])
    assert np.abs(pair.rescan.vertices - tiny["rescan_vertices_reference"]).max() < 1e-9
    assert np.abs(pair.rescan.frames.poses - tiny["rescan_poses_reference"]).max() < 1e-9
    assert pair.rescan.frames.color_paths[2] == str(tmp_path / "images" / "c2.jpg")
    assert pair.rescan.frames.depth_paths is None
    # Without a transform the rescan stays where it is.
    plain = load_generic_pair(ref_ply, res_dir / "mesh.refined.v2.obj")
    assert np.array_equal(plain.transform, np.eye(4))
    assert np.abs(plain.rescan.vertices - tiny["rescan_vertices_own"]).max() < 1e-12
    assert ref_dir.is_dir()


def test_frames_json_errors_name_the_key(tmp_path, tiny):
    good = {
        "intrinsics": {"fx": 1, "fy": 1, "cx": 0, "cy": 0, "width": 4, "height": 3},
        "frames": [{"pose": np.eye(4).ravel().tolist()}],
    }
    assert len(read_frames_json(_write_json(tmp_path / "ok.json", good))) == 1
    broken = json.loads(json.dumps(good))
    del broken["intrinsics"]["cy"]
    with pytest.raises(InputError, match=r"intrinsics\.cy") as info:
        read_frames_json(_write_json(tmp_path / "nocy.json", broken))
    assert "nocy.json" in str(info.value)
    broken = json.loads(json.dumps(good))
    broken["frames"][0]["pose"][0] = 3.0
    with pytest.raises(InputError, match=r"frames\[0\]\.pose' is not a rigid"):
        read_frames_json(_write_json(tmp_path / "shear.json", broken))
    broken = json.loads(json.dumps(good))
    broken["frames"][0]["color"] = "missing.jpg"
    with pytest.raises(InputError, match="missing.jpg"):
        read_frames_json(_write_json(tmp_path / "img.json", broken))
    broken["frames"][0]["color"] = str(tiny["root"] / tiny["rescan_id"] / "sequence" / "frame-000000.color.jpg")
    with pytest.raises(InputError, match="64x48 but size.json says 4x3"):
        read_frames_json(_write_json(tmp_path / "size.json", broken))
    del broken["frames"][0]["color"]
    broken["frames"][0]["depth"] = str(tiny["root"] / tiny["rescan_id"] / "sequence" / "frame-000000.depth.pgm")
    with pytest.raises(InputError, match="32x24 but depth.json says 4x3"):
        read_frames_json(_write_json(tmp_path / "depth.json", broken))


def _write_json(path, obj):
    path.write_text(json.dumps(obj))
    return path


# ----------------------------------------------------------------------------- bad input


def _raises(match, fn, *args, names=None, **kw):
    with pytest.raises(InputError, match=match) as info:
        fn(*args, **kw)
    if names is not None:
        assert str(names) in str(info.value), str(info.value)
    return info.value


def test_missing_root_and_index(tmp_path):
    _raises("not found", load_3rscan_pair, tmp_path / "nowhere", "x", names=tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    _raises("missing", list_rescans, tmp_path / "empty", names=tmp_path / "empty" / "3RScan.json")


def test_malformed_index(tiny):
    index = tiny["root"] / "3RScan.json"
    index.write_text('[{"reference": "a", "scans": [}]')
    _raises("malformed JSON at line 1", list_rescans, tiny["root"], names=index)
    index.write_text(json.dumps([{"reference": "a", "scans": [{"transform": [1] * 16}]}]))
    _raises("scan 0 has no 'reference' key", list_rescans, tiny["root"], names=index)
    index.write_text(json.dumps([{"scans": []}]))
    _raises("entry 0 has no 'reference' key", list_rescans, tiny["root"], names=index)
    index.write_text(json.dumps([{"reference": "a", "scans": [{"reference": "b", "transform": [1, 2]}]}]))
    _raises("not 16 finite numbers", list_rescans, tiny["root"], names=index)
    index.write_text(json.dumps([{"reference": "a", "scans": [{"reference": "b"}]}]))
    _raises("no 'transform' key", load_3rscan_pair, tiny["root"], "b", names=index)


def test_unknown_rescan_id(tiny):
    err = _raises("not listed", load_3rscan_pair, tiny["root"], "no-such-scan", names=tiny["root"] / "3RScan.json")
    assert "lists 1 rescan ids" in str(err) and tiny["rescan_id"] in str(err)
    _raises("is a reference scan", load_3rscan_pair, tiny["root"], tiny["reference_id"])


def test_missing_mesh(tiny):
    mesh = tiny["root"] / tiny["reference_id"] / "mesh.refined.v2.obj"
    mesh.unlink()
    _raises("missing", load_3rscan_pair, tiny["root"], tiny["rescan_id"], names=mesh)


def test_non_rigid_pose(tiny):
    pose = tiny["root"] / tiny["rescan_id"] / "sequence" / "frame-000004.pose.txt"
    M = np.loadtxt(pose)
    M[:3, :3] *= 1.1
    np.savetxt(pose, M)
    _raises("not a rigid transform", load_3rscan_pair, tiny["root"], tiny["rescan_id"], names=pose)


def test_non_rigid_pose_inside_zip(tmp_path):
    tiny = make_tiny_3rscan(tmp_path / "z", zip_sequence=True, n_frames=2)
    archive = tiny["root"] / tiny["rescan_id"] / "sequence.zip"
    with zipfile.ZipFile(archive) as zf:
        files = {n: zf.read(n) for n in zf.namelist()}
    files["frame-000001.pose.txt"] = b"1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n"
    with zipfile.ZipFile(archive, "w") as zf:
        for n, d in files.items():
            zf.writestr(n, d)
    _raises(
        "not a rigid", load_frames, archive.parent, cache_dir=tmp_path / "c", names=f"{archive}:frame-000001.pose.txt"
    )


def test_info_without_intrinsics(tiny):
    info = tiny["root"] / tiny["rescan_id"] / "sequence" / "_info.txt"
    info.write_text(
        "\n".join(line for line in info.read_text().splitlines() if not line.startswith("m_calibrationColorIntrinsic"))
    )
    _raises("no m_calibrationColorIntrinsic", load_3rscan_pair, tiny["root"], tiny["rescan_id"], names=info)


def test_image_size_disagrees_with_info(tiny):
    seq = tiny["root"] / tiny["rescan_id"] / "sequence"
    cv2.imwrite(str(seq / "frame-000000.color.jpg"), np.zeros((40, 30, 3), np.uint8))
    err = _raises("30x40 but _info.txt says 64x48", load_frames, seq.parent, names=seq / "frame-000000.color.jpg")
    assert err.path.endswith("frame-000000.color.jpg")
    cv2.imwrite(str(seq / "frame-000000.color.jpg"), np.zeros((48, 64, 3), np.uint8))
    cv2.imwrite(str(seq / "frame-000000.depth.pgm"), np.zeros((48, 64), np.uint16))
    _raises("64x48 but _info.txt says 32x24", load_frames, seq.parent, names=seq / "frame-000000.depth.pgm")


def test_missing_frame_image(tiny):
    seq = tiny["root"] / tiny["rescan_id"] / "sequence"
    (seq / "frame-000002.color.jpg").unlink()
    _raises("5 of 6 frames", load_frames, seq.parent, names=seq / "frame-000002.color.jpg")


def test_known_point_survives_a_round_trip_through_the_transform(tiny):
    # The rescan file's coordinates are the reference positions mapped by T^-1.
    T = tiny["transform"]
    back = transform_points(np.linalg.inv(T), tiny["rescan_vertices_reference"][:5])
    assert np.abs(back - tiny["rescan_vertices_own"][:5]).max() < 1e-12
