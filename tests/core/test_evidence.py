"""Per-object evidence (addon/core/evidence.py) on hand-made meshes: every number by hand."""

import numpy as np

from addon.core.evidence import MAX_OTHER_DISTANCE, border_vertices, long_edge_vertices, object_evidence, thickness


def grid(nx, ny, step=0.01):
    """An nx x ny vertex grid (metres), two triangles per cell."""
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    v = np.stack([i.ravel() * step, j.ravel() * step, np.zeros(i.size)], 1)
    k = lambda a, b: a * ny + b  # noqa: E731
    f = []
    for a in range(nx - 1):
        for b in range(ny - 1):
            f += [(k(a, b), k(a + 1, b), k(a + 1, b + 1)), (k(a, b), k(a + 1, b + 1), k(a, b + 1))]
    return v, np.array(f, np.int64)


def test_border_is_the_rim_of_the_surface():
    v, f = grid(5, 5)
    border = border_vertices(len(v), f)
    assert border.sum() == 16  # the 5 x 5 grid's outer ring
    assert not border[12]  # the centre vertex
    # A hole: the two faces of the centre's upper-right cell removed.
    holed = f[~np.isin(np.arange(len(f)), [2 * (2 * 4 + 2), 2 * (2 * 4 + 2) + 1])]
    assert border_vertices(len(v), holed).sum() == 16 + 4


def test_long_edges_mark_a_fan():
    v, f = grid(6, 6)
    v = v.copy()
    v[35] = [0.5, 0.5, 0.0]  # one corner pulled 45 cm away: a fan
    long_edge = long_edge_vertices(v, f)
    # Its faces' corners: the corner itself and its neighbours in the last cell (2 faces).
    assert long_edge[35] and long_edge.sum() == 4
    assert not long_edge_vertices(*grid(6, 6)).any()


def test_object_evidence_by_hand():
    v, f = grid(4, 4)  # 16 vertices, 1 cm apart
    idx = np.array([0, 1, 4, 5])  # a 2 x 2 corner patch
    seed = np.zeros(16, bool)
    seed[[0, 1]] = True
    votes = np.zeros(16, np.int32)
    votes[[0, 1, 4]] = [2, 4, 1]
    seen = np.zeros(16, np.int32)
    seen[[0, 1, 4, 5]] = [4, 4, 2, 0]
    border = border_vertices(16, f)
    long_edge = np.zeros(16, bool)
    sv = np.array([0, 1, 2, 2] * 4)  # supervoxels by grid column
    edges = np.array([[0, 1], [1, 2]])
    agreement = np.array([0.75, 0.1])
    e = object_evidence(
        idx, v, seed, votes, seen, border, long_edge, voxel=0.1, sv_labels=sv, edges=edges, agreement=agreement
    )
    assert e["n_vertices"] == 4 and e["voxels"] == 1
    assert np.isclose(e["extent_m"], np.sqrt(2) * 0.01)
    assert e["seed_share"] == 0.5
    assert np.isclose(e["vote_share"], (2 / 4 + 4 / 4 + 1 / 2) / 3)  # vertex 5 never seen
    assert e["seen_views"] == 3.0  # median of 4, 4, 2, 0
    assert e["border_share"] == 0.75  # 0, 1, 4 are on the rim
    assert e["long_edge_share"] == 0.0
    assert e["mask_agreement"] == 0.75  # only edge (0, 1) lies inside it
    assert object_evidence(idx, v, seed, votes, seen, border, long_edge, 0.1)["mask_agreement"] == -1.0
    # A flat patch has no thickness; the other scan's distance is the median, clipped.
    assert e["thickness_m"] < 1e-9 and e["other_distance_m"] == 0.0
    far = object_evidence(
        idx, v, seed, votes, seen, border, long_edge, 0.1, other_distance=np.array([0.01, 0.03, 0.05, 2.0])
    )
    assert np.isclose(far["other_distance_m"], 0.04)
    assert (
        object_evidence(idx, v, seed, votes, seen, border, long_edge, 0.1, other_distance=np.full(4, 2.0))[
            "other_distance_m"
        ]
        == MAX_OTHER_DISTANCE
    )


def test_thickness_is_the_thinnest_extent():
    rng = np.random.default_rng(0)
    box = rng.uniform(0, 1, (4000, 3)) * [0.4, 0.3, 0.1]  # uniform: std = side / sqrt(12)
    assert np.isclose(thickness(box), 4 * 0.1 / np.sqrt(12), rtol=0.05)
    assert thickness(box[:3]) == 0.0
