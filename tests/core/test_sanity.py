"""Pre-run checks of a scan pair: wrong units, no overlap, bad frames, broken faces, too big."""

from __future__ import annotations

import re
import tracemalloc
from dataclasses import replace

import numpy as np
import pytest

from addon.core.errors import InputError
from addon.core.sanity import _duplicates, check_pair
from addon.core.scan import Frames, Scan
from tests.scenes import changing_room, merge, quad

REF, RES = "/data/reference.ply", "/data/rescan.ply"


@pytest.fixture(scope="module")
def room():
    r = changing_room(spacing=0.05)
    return replace(r["reference"], path=REF), replace(r["rescan"], path=RES)


def scaled(scan: Scan, s: float) -> Scan:
    return replace(
        scan, vertices=scan.vertices * s, frames=None if scan.frames is None else _scaled_frames(scan.frames, s)
    )


def _scaled_frames(frames: Frames, s: float) -> Frames:
    poses = frames.poses.copy()
    poses[:, :3, 3] *= s
    return replace(frames, poses=poses)


def raises(reference, rescan, **kw) -> InputError:
    with pytest.raises(InputError) as err:
        check_pair(reference, rescan, log=lambda m: None, **kw)
    return err.value


# --------------------------------------------------------------------------- a good pair


def test_a_good_pair_passes_untouched_with_numbers(room):
    ref, res = room
    before = [a.copy() for a in (ref.vertices, ref.faces, res.vertices, res.faces)]
    logged = []
    rep = check_pair(ref, res, log=logged.append)
    assert rep.overlap > 0.9  # only the cabinet moved
    assert rep.scale_ratio == pytest.approx(
        np.linalg.norm(np.ptp(res.vertices, 0)) / np.linalg.norm(np.ptp(ref.vertices, 0))
    )
    assert rep.diagonal_reference == pytest.approx(np.sqrt(4**2 + 4**2 + 2.5**2), abs=1e-9)
    # Nothing dropped: the scans' own face arrays come back, not copies.
    assert rep.faces_reference is ref.faces and rep.faces_rescan is res.faces
    assert rep.dropped_rescan == {"repeated_index": 0, "zero_area": 0, "duplicate": 0}
    assert not rep.coverage_viewpoints and rep.cameras_outside == 0 and rep.warnings == []
    assert logged == rep.notes and any("overlap: " in n for n in rep.notes)
    for a, b in zip(before, (ref.vertices, ref.faces, res.vertices, res.faces)):
        assert np.array_equal(a, b)


# --------------------------------------------------------------------------- units


def test_a_rescan_in_millimetres_is_named_with_the_fix(room):
    ref, res = room
    err = raises(ref, scaled(res, 1000.0))
    assert err.path == RES
    assert "millimetres" in err.problem and "scale it by 0.001" in err.problem
    assert "6185 m across" in err.problem and "1,000x the reference (6.18 m)" in err.problem
    assert "would then be 6.18 m across" in err.problem


def test_a_reference_in_centimetres_is_named(room):
    ref, res = room
    err = raises(scaled(ref, 100.0), res)
    assert err.path == REF and "centimetres" in err.problem and "scale it by 0.01" in err.problem
    assert "618.5 m across" in err.problem and "100x the rescan" in err.problem


def test_both_in_millimetres_is_still_an_error(room):
    ref, res = room
    err = raises(scaled(ref, 1000.0), scaled(res, 1000.0))
    assert err.path == REF and "millimetres" in err.problem  # no plausible partner: a room-sized target


def test_a_room_far_too_small_asks_to_scale_up(room):
    ref, res = room
    err = raises(ref, scaled(res, 0.01))
    assert err.path == RES and "too small" in err.problem and "scale it by 100" in err.problem
    assert "0.0618 m across" in err.problem and "1/100 of the reference" in err.problem


def test_plausible_sizes_but_a_hundredfold_apart(room):
    ref, res = room
    # 19 m and 0.32 m are each possible alone; together they cannot be one room in one unit.
    err = raises(scaled(ref, 3.0), scaled(res, 0.05))
    assert err.path == REF and "60x the size of the rescan" in err.problem
    assert "centimetres, scale it by 0.01" in err.problem


def test_a_partial_rescan_is_a_warning_not_an_error(room):
    ref, _ = room
    v, f = quad((0.0, 0.0, 0.0), (1.2, 0.0, 0.0), (0.0, 1.2, 0.0), 0.05)  # a corner of the floor
    part = Scan("part", v, f, np.full((len(v), 3), 0.5), path=RES)
    rep = check_pair(ref, part, log=lambda m: None)
    assert rep.scale_ratio == pytest.approx(np.hypot(1.2, 1.2) / np.sqrt(38.25))
    assert rep.overlap == 1.0
    assert len(rep.warnings) == 1 and "partial scan" in rep.warnings[0]
    assert rep.coverage_viewpoints  # it has no frames


# --------------------------------------------------------------------------- overlap


def test_a_pair_that_was_never_aligned_has_disjoint_boxes(room):
    ref, res = room
    shifted = res.transformed(np.array([[1, 0, 0, 25.0], [0, 1, 0, -8.0], [0, 0, 1, 0], [0, 0, 0, 1]]))
    err = raises(ref, shifted)
    assert err.path == RES and "does not meet" in err.problem and "overlap 0 %" in err.problem
    assert "--transform" in err.problem


def test_a_wrong_alignment_reports_the_measured_overlap(room):
    ref, res = room
    # Boxes still intersect (shifted 2 m, raised 1 m) but hardly any surface meets.
    T = np.eye(4)
    T[:3, 3] = (2.0, 2.0, 1.0)
    err = raises(ref, res.transformed(T))
    m = re.search(r"only ([\d.]+) % of the rescan's vertices \(([\d,]+) sampled\)", err.problem)
    assert m and float(m.group(1)) < 10.0 and int(m.group(2).replace(",", "")) == res.n_vertices
    assert err.path == RES and "--transform" in err.problem


def test_overlap_counts_big_triangles_as_surface():
    # A reference floor and wall of two triangles each: their corners are metres from most of
    # the dense rescan, but the surface is not.
    fl = (np.array([[0, 0, 0], [4, 0, 0], [4, 4, 0], [0, 4, 0.0]]), np.array([[0, 1, 2], [0, 2, 3]]))
    wall = (np.array([[0, 4, 0], [4, 4, 0], [4, 4, 2.5], [0, 4, 2.5]]), np.array([[0, 1, 2], [0, 2, 3]]))
    v, f, _ = merge([fl, wall])
    coarse = Scan("coarse", v, f, np.full((8, 3), 0.5), path=REF)
    v, f, _ = merge([quad((0, 0, 0.02), (4, 0, 0), (0, 4, 0), 0.05), quad((0, 3.97, 0), (4, 0, 0), (0, 0, 2.5), 0.05)])
    dense = Scan("dense", v, f, np.full((len(v), 3), 0.5), path=RES)
    rep = check_pair(coarse, dense, log=lambda m: None)
    assert rep.overlap == 1.0  # every rescan vertex is 2-3 cm from the surface


def test_a_shifted_rescan_loses_overlap_gradually(room):
    ref, res = room
    T = np.eye(4)
    T[2, 3] = 0.05  # within the 10 cm radius: all of it still overlaps
    assert check_pair(ref, res.transformed(T), log=lambda m: None).overlap > 0.9
    T[2, 3] = 0.3  # floor and table leave the radius, the walls (vertical) stay
    rep = check_pair(ref, res.transformed(T), log=lambda m: None)
    assert 0.3 < rep.overlap < 0.75


# --------------------------------------------------------------------------- frames


def test_no_frames_is_a_note_about_coverage_viewpoints(room):
    ref, res = room
    logged = []
    rep = check_pair(ref, replace(res, frames=None), log=logged.append)
    assert rep.coverage_viewpoints and rep.warnings == []
    assert "the rescan has no frames: coverage viewpoints will be used" in logged
    empty = Frames(res.frames.intrinsics, np.zeros((0, 4, 4)))
    assert check_pair(ref, replace(res, frames=empty), log=lambda m: None).coverage_viewpoints


def test_cameras_all_outside_the_room_are_an_error_some_a_warning(room):
    ref, res = room
    poses = res.frames.poses.copy()
    poses[:, :3, 3] += (40.0, 0.0, 0.0)  # e.g. another scan's trajectory
    err = raises(ref, replace(res, frames=replace(res.frames, poses=poses)))
    assert err.path == RES and "all 16 camera centres" in err.problem and "outside" in err.problem
    assert "margin 1.50 m" in err.problem  # 0.5 m + a quarter of the 4 m room
    poses = res.frames.poses.copy()
    poses[[3, 9], :3, 3] = (2.0, 2.0, 9.0)  # 6.5 m above the ceiling: beyond the 1.5 m margin
    rep = check_pair(ref, replace(res, frames=replace(res.frames, poses=poses)), log=lambda m: None)
    assert rep.cameras_outside == 2 and "2 of 16 rescan camera centres" in rep.warnings[0]


def test_nan_and_non_rigid_poses_are_refused(room):
    ref, res = room
    poses = res.frames.poses.copy()
    poses[5, 0, 3] = np.nan
    err = raises(ref, replace(res, frames=replace(res.frames, poses=poses)))
    assert "1 of 16 frame poses have NaN" in err.problem and "frame-000005" in err.problem
    poses = res.frames.poses.copy()
    poses[7, :3, :3] *= 1.1  # scaled, not a rotation
    err = raises(ref, replace(res, frames=replace(res.frames, poses=poses)))
    assert "frame-000007 is not a rigid" in err.problem and "error 0.331" in err.problem  # det 1.1^3


# --------------------------------------------------------------------------- faces


def _broken(res: Scan):
    """The rescan with known bad faces interleaved, and the expected counts."""
    n = res.n_vertices
    # Extra vertices (appended, so existing indices stay valid): a copy of vertex 0 and a
    # 1 mm triangle with a 0.1 um sliver beside it.
    extra = np.array([res.vertices[0], [1, 1, 1.0], [1.001, 1, 1], [1, 1.001, 1], [1.0005, 1 + 1e-7, 1]])
    vertices = np.concatenate([res.vertices, extra])
    colors = np.concatenate([res.colors, np.full((5, 3), 0.5, np.float32)])
    f = res.faces
    bad = {
        "repeated_index": [[0, 0, 5], [7, 8, 7], [9, 10, 10], [3, 3, 3]],
        # Vertex 0 and its copy coincide; floor vertices 0, 1, 2 lie on one grid line; the sliver.
        "zero_area": [[0, n, 5], [0, 1, 2], [n + 1, n + 2, n + 4]],
        # The same triangles again, also with rotated or reversed vertex order.
        "duplicate": [f[10].tolist(), f[11, [1, 2, 0]].tolist(), f[12, [0, 2, 1]].tolist(), f[10].tolist()],
    }
    rows = list(f[:20]) + [r for k in bad for r in bad[k]] + [[n + 1, n + 2, n + 3]] + list(f[20:])
    expected = np.concatenate([f[:20], [[n + 1, n + 2, n + 3]], f[20:]])  # the 1 mm triangle stays
    scan = replace(res, vertices=vertices, colors=colors, faces=np.array(rows))
    return scan, expected, {k: len(v) for k, v in bad.items()}


def test_degenerate_and_duplicate_faces_are_dropped_and_counted(room):
    ref, res = room
    broken, expected, counts = _broken(res)
    faces_before, vertices_before = broken.faces.copy(), broken.vertices.copy()
    rep = check_pair(ref, broken, log=lambda m: None)
    assert rep.dropped_rescan == counts == {"repeated_index": 4, "zero_area": 3, "duplicate": 4}
    assert np.array_equal(rep.faces_rescan, expected)  # remaining faces in file order
    assert np.array_equal(broken.faces, faces_before) and np.array_equal(broken.vertices, vertices_before)
    msg = next(n for n in rep.notes if n.startswith("rescan: dropped"))
    assert f"dropped 11 of {len(faces_before):,} faces (0.0" in msg and "vertices and their order" in msg
    assert rep.warnings == []  # 11 of ~30k faces: under 1 %
    cleaned_ref, cleaned_res = rep.cleaned(ref, broken)
    assert np.shares_memory(cleaned_res.vertices, broken.vertices)
    assert np.array_equal(cleaned_res.faces, expected) and np.shares_memory(cleaned_ref.faces, ref.faces)


def test_more_than_one_percent_dropped_is_a_warning(room):
    ref, res = room
    doubled = replace(res, faces=np.concatenate([res.faces, res.faces[::-1, ::-1]]))  # every face twice
    logged = []
    rep = check_pair(ref, doubled, log=logged.append)
    assert rep.dropped_rescan["duplicate"] == len(res.faces)
    assert np.array_equal(rep.faces_rescan, res.faces)  # the first copy of each, in order
    assert any(m.startswith("warning: rescan: dropped") and "(50.00 %)" in m for m in logged)


def test_all_faces_degenerate_or_none_is_an_error(room):
    ref, res = room
    points = np.repeat(np.arange(len(res.faces))[:, None], 3, axis=1) % res.n_vertices  # (i, i, i)
    err = raises(ref, replace(res, faces=points))
    assert err.path == RES and f"all {len(res.faces):,} faces are degenerate" in err.problem
    err = raises(replace(ref, faces=np.zeros((0, 3))), res)
    assert err.path == REF and "no faces" in err.problem


def test_duplicate_detection_agrees_between_the_packed_key_and_lexsort():
    rng = np.random.default_rng(3)
    rows = np.sort(rng.integers(0, 15, (3000, 3)), axis=1)  # many repeats among 680 sorted triples
    seen, expected = set(), []
    for r in map(tuple, rows):
        expected.append(r in seen)
        seen.add(r)
    packed = _duplicates(*rows.T, 15)
    wide = _duplicates(*rows.T, 3_000_000)  # 3e6^3 overflows int64: the lexsort path
    assert np.array_equal(packed, expected) and np.array_equal(wide, expected)
    assert 0.3 < np.mean(expected) < 0.9


# --------------------------------------------------------------------------- bad values, size


def test_nan_vertices_colours_and_bad_indices_name_the_file(room):
    ref, res = room
    v = ref.vertices.copy()
    v[17, 0], v[40, 2] = np.inf, np.nan
    err = raises(replace(ref, vertices=v), res)
    assert err.path == REF and "2 of" in err.problem and "first: vertex 17" in err.problem
    c = res.colors.copy()
    c[9, 1] = np.nan
    err = raises(ref, replace(res, colors=c))
    assert err.path == RES and "1 vertex colours are NaN" in err.problem and "vertex 9" in err.problem
    f = res.faces.copy()
    f[4, 2] = res.n_vertices + 3
    err = raises(ref, replace(res, faces=f))
    assert f"refers to vertex {res.n_vertices + 3}" in err.problem
    err = raises(ref, replace(res, path=None, faces=f))  # built in Blender: named by its id
    assert err.path == "rescan scan 'rescan'"


def test_a_mesh_over_the_limit_is_refused_before_anything_is_allocated(room):
    ref, _ = room
    n = 5_000_000
    # 120 MB of vertices as a zero-stride view: the check must read only the length.
    huge = Scan(
        "huge",
        np.broadcast_to(np.zeros(3), (n, 3)),
        np.zeros((1, 3), np.int64),
        np.broadcast_to(np.zeros(3, np.float32), (n, 3)),
        path=RES,
    )
    tracemalloc.start()
    try:
        err = raises(ref, huge)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1_000_000, peak
    assert err.path == RES and "5,000,000 vertices" in err.problem and "limit of 3,000,000" in err.problem
    assert "decimate it" in err.problem and "ratio 0.60" in err.problem
    err = raises(ref, huge, max_vertices=6_000_000)  # under the limit now: the next check speaks
    assert "all 5,000,000 vertices lie at one point" in err.problem
    err = raises(ref, room[1], max_vertices=1000)
    assert err.path == REF and "limit of 1,000" in err.problem


def test_a_million_vertex_pair_passes():
    # Its speed (about 0.4 s) is measured in headless/bench.py, not asserted here.
    v, f = quad((0, 0, 0), (5, 0, 0), (0, 5, 0), 5 / 999)  # 1000 x 1000 vertices, ~2M faces
    assert len(v) == 1_000_000
    ref = Scan("ref", v, f, np.full((len(v), 3), 0.5), path=REF)
    res = Scan("res", v + (0, 0, 0.01), f, np.full((len(v), 3), 0.5), path=RES)
    rep = check_pair(ref, res, log=lambda m: None)
    assert rep.overlap == 1.0 and sum(rep.dropped_rescan.values()) == 0


def test_a_pair_loaded_from_3rscan_passes_and_names_its_files(tmp_path):
    from addon.core.io_3rscan import load_3rscan_pair
    from tests.core.fixtures_3rscan import make_tiny_3rscan

    tiny = make_tiny_3rscan(tmp_path / "3rscan")
    pair = load_3rscan_pair(tiny["root"], tiny["rescan_id"])
    rep = check_pair(pair.reference, pair.rescan, log=lambda m: None)
    assert rep.overlap > 0.8 and rep.cameras_outside == 0 and not rep.coverage_viewpoints
    err = raises(pair.reference, scaled(pair.rescan, 1000.0))
    assert err.path.endswith(f"{tiny['rescan_id']}/mesh.refined.v2.obj") and "millimetres" in err.problem
