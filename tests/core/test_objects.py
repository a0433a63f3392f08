"""Connected components of changed points on a 10 cm grid, and the detection score."""

import tracemalloc

import numpy as np
import pytest

from addon.core.objects import connected_objects, object_score


def blob(rng, lo, size=0.2, n=500):
    """n points uniformly in an axis-aligned cube of side ``size`` with corner ``lo``."""
    return np.asarray(lo, float) + rng.random((n, 3)) * size


def test_two_blobs_30cm_apart_are_two_objects_5cm_apart_one():
    rng = np.random.default_rng(0)
    a = blob(rng, [0.0, 0.0, 0.0])
    for gap, expected in ((0.30, 2), (0.05, 1)):
        b = blob(rng, [0.2 + gap, 0.0, 0.0], n=300)  # nearest faces `gap` apart
        objs = connected_objects(np.r_[a, b], min_points=10)
        assert len(objs) == expected, gap
        if expected == 2:
            assert objs[0].tolist() == list(range(500))  # larger first, sorted indices
            assert objs[1].tolist() == list(range(500, 800))
        else:
            assert objs[0].tolist() == list(range(800))


def test_diagonal_neighbours_connect_and_an_empty_voxel_separates():
    # 26-connectivity: voxels (0,0,0) and (1,1,1) touch at a corner only.
    pts = np.array([[0.05, 0.05, 0.05], [0.17, 0.17, 0.17]])
    assert len(connected_objects(pts, min_points=1)) == 1
    # Voxels 0 and 2 on x, with voxel 1 empty.
    pts = np.array([[0.05, 0.05, 0.05], [0.25, 0.05, 0.05]])
    assert [o.tolist() for o in connected_objects(pts, min_points=1)] == [[0], [1]]


def test_min_points_filter():
    rng = np.random.default_rng(1)
    pts = np.r_[blob(rng, [0, 0, 0], n=500), blob(rng, [2, 0, 0], n=50)]
    assert [len(o) for o in connected_objects(pts, min_points=100)] == [500]
    assert [len(o) for o in connected_objects(pts, min_points=10)] == [500, 50]
    assert connected_objects(pts, min_points=1000) == []
    assert connected_objects(np.zeros((0, 3))) == []


def test_a_chain_of_parts_joins_into_one_object_and_voxel_size_matters():
    # A couch-like object split by the masks into 5 flat 20 cm parts with 4 cm gaps.
    lattice = np.stack(np.meshgrid(np.arange(21) * 0.01, np.arange(21) * 0.01, [0.0], indexing="ij"), -1).reshape(
        -1, 3
    )  # 1 cm spacing
    pts = np.concatenate([lattice + [0.24 * k, 0.0, 0.0] for k in range(5)])
    assert len(connected_objects(pts, voxel=0.10, min_points=10)) == 1
    # 1.5 cm voxels: each part stays connected (1 cm spacing), the 4 cm gaps separate.
    objs = connected_objects(pts, voxel=0.015, min_points=10)
    assert [o.tolist() for o in objs] == [list(range(441 * k, 441 * (k + 1))) for k in range(5)]


def test_huge_extent_stays_sparse():
    # Two blobs 1 km apart: a dense 10 cm grid would hold 10^4 x 2 x 2 voxels, fine, but
    # over a 1 km cube 10^12 -- the sparse grid only stores the occupied ones.
    rng = np.random.default_rng(3)
    pts = np.r_[blob(rng, [0, 0, 0], n=20_000), blob(rng, [1000, 1000, 1000], n=20_000)]
    tracemalloc.start()
    objs = connected_objects(pts)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert [len(o) for o in objs] == [20_000, 20_000]
    assert peak < 50e6, peak


def test_a_20m_room_of_scattered_changes():
    # 200 chair-sized blobs on a 20 x 20 m grid, 1 m apart: 200 objects, nothing merged.
    rng = np.random.default_rng(4)
    corners = [(x, y, 0.0) for x in np.arange(0.0, 20.0, 1.0) for y in np.arange(0.0, 10.0, 1.0)]
    pts = np.concatenate([blob(rng, c, size=0.5, n=300) for c in corners])
    objs = connected_objects(pts)
    assert len(objs) == 200 and all(len(o) == 300 for o in objs)


def test_bad_points_raise():
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        connected_objects(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="finite"):
        connected_objects(np.array([[0.0, 0.0, np.nan]]))
    with pytest.raises(ValueError, match="positive"):
        connected_objects(np.zeros((5, 3)), voxel=0.0)


def test_object_score_terms():
    rng = np.random.default_rng(5)
    one_voxel = blob(rng, [0.01, 0.01, 0.01], size=0.05, n=100)
    all_seeded = np.ones(100, bool)
    assert object_score(one_voxel, all_seeded) == pytest.approx(1 / 9 * 100 / 600)
    # 20k points filling a 40 cm cube: 64 voxels -> size term 64 / 72, point term 20k / 20.5k.
    pt = 20_000 / 20_500
    cube = blob(rng, [0.0, 0.0, 0.0], size=0.4, n=20_000)
    n_vox = len(np.unique(np.floor((cube - cube.min(0)) / 0.1).astype(int), axis=0))
    assert n_vox == 64
    assert object_score(cube, np.ones(20_000, bool)) == pytest.approx(64 / 72 * pt)
    # Seed term: linear up to half seeded, then 1.
    quarter = np.arange(20_000) < 5_000
    assert object_score(cube, quarter) == pytest.approx(64 / 72 * 0.5 * pt)
    assert object_score(cube, np.arange(20_000) < 12_000) == pytest.approx(64 / 72 * pt)
    assert object_score(cube, np.zeros(20_000, bool)) == 0.0
    # Bigger and better seeded objects rank higher, always within [0, 1].
    scores = [object_score(blob(rng, [0, 0, 0], size=s, n=5000), np.ones(5000, bool)) for s in (0.05, 0.2, 0.5, 1.0)]
    assert scores == sorted(scores) and 0.0 < scores[0] and scores[-1] < 1.0
    # An object split out of a larger grid object: the same terms times the split factor.
    assert object_score(cube, quarter, split_factor=0.15) == pytest.approx(0.15 * 64 / 72 * 0.5 * pt)
    with pytest.raises(ValueError, match="seeded"):
        object_score(cube, np.ones(3, bool))
    with pytest.raises(ValueError, match="split_factor"):
        object_score(cube, quarter, split_factor=0.0)


def _row_of_supervoxels(n_sv: int):
    """A row of ``n_sv`` supervoxels, two vertices each, 2.5 cm apart (one grid object):
    (sv_of_vertex (2 n_sv,), vertices (2 n_sv, 3), edges (n_sv - 1, 2), agreement all 1)."""
    sv_of_vertex = np.repeat(np.arange(n_sv), 2)
    vertices = np.c_[np.arange(2 * n_sv) * 0.025, np.zeros((2 * n_sv, 2))]
    edges = np.c_[np.arange(n_sv - 1), np.arange(1, n_sv)]
    return sv_of_vertex, vertices, edges, np.ones(n_sv - 1)


def test_split_by_masks_parts_the_masks_hold_apart_become_objects_fragments_do_not():
    from addon.core.objects import split_by_masks

    # A row of 45 supervoxels: one grid object. Supervoxels 0-19 and 20-39 are two touching
    # objects (the masks agree along each but almost never across edge 19-20); 40-44 is a
    # 5-supervoxel face the masks cut off.
    n_sv = 45
    sv_of_vertex, vertices, edges, agreement = _row_of_supervoxels(n_sv)
    agreement[19] = 0.1
    agreement[39] = 0.0
    piece = [np.arange(2 * n_sv)]
    # A second piece far away, too small to split: it stays whole and is not "split".
    lone = np.arange(2 * n_sv, 2 * n_sv + 4)
    sv_all = np.r_[sv_of_vertex, np.full(4, n_sv)]
    v_all = np.r_[vertices, np.c_[np.full(4, 10.0), np.zeros((4, 2))]]
    parts, was_split = split_by_masks(piece + [lone], sv_all, edges, agreement, v_all, min_supervoxels=8)
    assert [p.tolist() for p in parts] == [list(range(40, 90)), list(range(40)), lone.tolist()]
    assert was_split.tolist() == [True, True, False]
    # A vertex outside any supervoxel goes with its nearest part.
    sv_lost = sv_of_vertex.copy()
    sv_lost[0] = -1
    parts, _ = split_by_masks(piece, sv_lost, edges, agreement, vertices, min_supervoxels=8)
    assert parts[1].tolist() == list(range(40))
    # The masks agreeing across the contact in half the views keep one object.
    agreement[19] = 0.5
    parts, was_split = split_by_masks(piece, sv_of_vertex, edges, agreement, vertices, min_supervoxels=8)
    assert [p.tolist() for p in parts] == [list(range(90))] and not was_split.any()
    # Parts smaller than min_supervoxels are fragments: nothing is split.
    agreement[19] = 0.1
    parts, was_split = split_by_masks(piece, sv_of_vertex, edges, agreement, vertices, min_supervoxels=21)
    assert [p.tolist() for p in parts] == [list(range(90))] and was_split.tolist() == [False]
    with pytest.raises(ValueError, match="agreement"):
        split_by_masks(piece, sv_of_vertex, edges, agreement[:-1], vertices)


def _box_on_table(size=0.3, height=0.3):
    """A box (30 cm by default) standing on a 1.2 x 0.8 m table top (2 cm triangles, outward normals; no
    surface under the box, as a scan has none): (vertices (n, 3), faces, normals, is_box)."""
    from headless.benchmark.rooms import Mesh, _box, _grid

    def patch(x0, x1, y0, y1):  # the table top around the box, in four rectangles
        return _grid(np.array([x0, y0, 0.75]), np.array([x1 - x0, 0, 0]), np.array([0, y1 - y0, 0]), 0.02)

    x0, y0 = round(0.6 - size / 2, 6), round(0.4 - size / 2, 6)
    x1, y1 = round(x0 + size, 6), round(y0 + size, 6)
    top = Mesh.concat([patch(0, x0, 0, 0.8), patch(x1, 1.2, 0, 0.8), patch(x0, x1, 0, y0), patch(x0, x1, y1, 0.8)])
    box = _box([x0, y0, 0.75], [x1, y1, 0.75 + height], 0.02, skip=("-z",))
    mesh = Mesh.concat([top, box])
    is_box = np.r_[np.zeros(len(top.vertices), bool), np.ones(len(box.vertices), bool)]
    return mesh.vertices, mesh.faces, mesh.normals, is_box


def test_split_by_masks_parts_an_object_from_the_table_it_stands_on_at_the_concave_crease():
    from addon.core.graph import concave_edges
    from addon.core.objects import split_by_masks
    from addon.core.supervoxels import vccs

    vertices, faces, normals, is_box = _box_on_table()
    sv = vccs(vertices, np.full((len(vertices), 3), 0.5), normals, faces=faces)
    agreement = np.ones(len(sv.edges))  # masks that run from the box onto the table top
    piece = [np.arange(len(vertices))]
    parts, was_split = split_by_masks(piece, sv.labels, sv.edges, agreement, vertices, min_supervoxels=10)
    assert len(parts) == 1 and not was_split.any()
    apart = concave_edges(sv.edges, sv.centroids, sv.normals, 25.0)
    parts, was_split = split_by_masks(piece, sv.labels, sv.edges, agreement, vertices, min_supervoxels=10, apart=apart)
    assert len(parts) == 2 and was_split.all()
    box_part = max(parts, key=lambda q: is_box[q].sum())
    iou = is_box[box_part].sum() / (len(box_part) + is_box.sum() - is_box[box_part].sum())
    assert iou > 0.9
    # The box alone: its own edges are convex, it stays one object.
    only = np.flatnonzero(is_box)
    parts, was_split = split_by_masks([only], sv.labels, sv.edges, agreement, vertices, min_supervoxels=10, apart=apart)
    assert len(parts) == 1 and not was_split.any()
    with pytest.raises(ValueError, match="apart"):
        split_by_masks(piece, sv.labels, sv.edges, agreement, vertices, apart=apart[:-1])


def test_split_by_masks_a_small_part_standing_on_the_rest_is_an_object_of_its_own():
    from addon.core.objects import split_by_masks

    # A row of 30 supervoxels: a desk top (0-23, 75 cm high) and books on it (24-29, 6
    # supervoxels, 80 cm), fewer than a part normally needs. The masks join everything; the
    # concave crease at the books' foot (edge 23) parts them.
    n_sv = 30
    sv_of_vertex, vertices, edges, agreement = _row_of_supervoxels(n_sv)
    piece = [np.arange(2 * n_sv)]
    apart = np.zeros(n_sv - 1, dtype=bool)
    apart[23] = True
    heights = np.r_[np.full(24, 0.75), np.full(6, 0.80)]
    parts, was_split = split_by_masks(
        piece,
        sv_of_vertex,
        edges,
        agreement,
        vertices,
        min_supervoxels=10,
        apart=apart,
        heights=heights,
        min_standing=5,
    )
    assert [p.tolist() for p in parts] == [list(range(48)), list(range(48, 60))]
    # The books are cut out of the grid object; the desk they stood on is still the desk.
    assert was_split.tolist() == [False, True]
    # Above min_standing the books are a fragment, and the piece stays whole; so it does
    # with the rule off (0), without heights, and where the books are level with the desk.
    for kw in (
        {"heights": heights, "min_standing": 7},
        {"heights": heights, "min_standing": 0},
        {"min_standing": 5},
        {"heights": np.full(30, 0.75), "min_standing": 5},
        {"heights": np.r_[np.full(24, 0.75), np.full(6, 0.755)], "min_standing": 5},
    ):
        parts, _ = split_by_masks(
            piece, sv_of_vertex, edges, agreement, vertices, min_supervoxels=10, apart=apart, **kw
        )
        assert len(parts) == 1, kw
    # A small part that also touches the desk where it does not rest on it (an edge to a
    # supervoxel as high as itself, which the masks alone cut) is a fragment too.
    edges2 = np.r_[edges, [[20, 27]]]
    heights2 = heights.copy()
    heights2[20] = 0.80
    parts, _ = split_by_masks(
        piece,
        sv_of_vertex,
        edges2,
        np.r_[agreement, 0.0],
        vertices,
        min_supervoxels=10,
        apart=np.r_[apart, False],
        heights=heights2,
        min_standing=5,
    )
    assert len(parts) == 1
    with pytest.raises(ValueError, match="heights"):
        split_by_masks(piece, sv_of_vertex, edges, agreement, vertices, heights=heights[:-1])
    with pytest.raises(ValueError, match="min_standing"):
        split_by_masks(piece, sv_of_vertex, edges, agreement, vertices, min_standing=-1)


def test_split_by_masks_a_box_too_small_for_a_part_is_lifted_off_the_table_it_stands_on():
    from addon.core.graph import concave_edges
    from addon.core.objects import split_by_masks
    from addon.core.supervoxels import vccs

    # An 18 x 18 x 12 cm box on a table top (real VCCS, 2 cm triangles): the part the
    # creases leave of it is smaller than split_min_supervoxels, so without the standing
    # rule it stays in the table's object (IoU ~0.13 with the box).
    vertices, faces, normals, is_box = _box_on_table(0.18, 0.12)
    sv = vccs(vertices, np.full((len(vertices), 3), 0.5), normals, faces=faces)
    agreement = np.ones(len(sv.edges))  # masks that run from the box onto the table top
    apart = concave_edges(sv.edges, sv.centroids, sv.normals, 25.0)
    piece = [np.arange(len(vertices))]

    def box_iou(min_standing):
        parts, was_split = split_by_masks(
            piece,
            sv.labels,
            sv.edges,
            agreement,
            vertices,
            min_supervoxels=10,
            apart=apart,
            heights=sv.centroids[:, 2],
            min_standing=min_standing,
        )
        k = max(range(len(parts)), key=lambda i: is_box[parts[i]].sum())
        q = parts[k]
        return len(parts), is_box[q].sum() / (len(q) + is_box.sum() - is_box[q].sum()), was_split

    n, iou, _ = box_iou(0)
    assert n == 1 and iou < 0.2
    n, iou, was_split = box_iou(5)
    assert n == 2 and iou > 0.8
    assert sorted(was_split.tolist()) == [False, True]  # the table is no fragment
