"""VCCS supervoxels: boundaries, adjacency, size scaling, labelling contract, speed."""

import time

import numpy as np
import pytest
from scipy.spatial import cKDTree

from addon.core.errors import InputError
from addon.core.normals import vertex_normals
from addon.core.supervoxels import Supervoxels, _Flow, scan_resolution, vccs
from scenes import merge

X, Y, Z = np.eye(3)


def sheet(origin, u, v, nu, nv, step):
    """Grid sheet ``origin + (i u + j v) step``: (nu*nv, 3) vertices and triangles
    wound so that the normal is u x v."""
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    p = np.asarray(origin, float) + (i.ravel()[:, None] * u + j.ravel()[:, None] * v) * step
    idx = i * nv + j
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return p, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def box_on_floor(step=0.01):
    """A red 0.4 m box standing on a 2 x 2 m grey floor (floor cut out under it).

    The box's lowest vertex row is 1.5 cm above the floor, one voxel up, the seam a
    scanner leaves: the two surfaces touch in the 26-neighbourhood but share no voxel.
    Returns vertices, faces, colours, and a bool per vertex (on the box).
    """
    fv, ff = sheet((0, 0, 0), X, Y, 201, 201, step)
    x0, y0, h, z0 = 0.805, 0.605, 0.4, 0.015
    under = (fv[:, 0] > x0) & (fv[:, 0] < x0 + h) & (fv[:, 1] > y0) & (fv[:, 1] < y0 + h)
    remap = np.cumsum(~under) - 1
    floor = (fv[~under], remap[ff[(~under)[ff].all(1)]])
    n = int(round(h / step)) + 1
    parts = [
        floor,
        sheet((x0, y0, z0), Z, Y, n, n, step),
        sheet((x0 + h, y0, z0), Y, Z, n, n, step),
        sheet((x0, y0, z0), X, Z, n, n, step),
        sheet((x0, y0 + h, z0), Z, X, n, n, step),
        sheet((x0, y0, z0 + h), X, Y, n, n, step),
    ]
    v, f, part = merge(parts)
    on_box = part > 0
    colors = np.where(on_box[:, None], [0.8, 0.1, 0.1], [0.5, 0.5, 0.5])
    return v, f, colors, on_box


def box_fraction(sv: Supervoxels, on_box):
    return np.bincount(sv.labels, weights=on_box.astype(float), minlength=sv.n) / sv.sizes


def check_contract(sv: Supervoxels, n_vertices):
    assert sv.labels.shape == (n_vertices,) and sv.labels.dtype == np.int64
    assert sv.labels.min() >= 0 and sv.labels.max() == sv.n - 1
    assert sv.sizes.dtype == np.int64 and sv.sizes.sum() == n_vertices
    assert np.array_equal(sv.sizes, np.bincount(sv.labels, minlength=sv.n))
    assert (sv.sizes > 0).all()
    assert sv.centroids.shape == sv.colors.shape == sv.normals.shape == (sv.n, 3)
    assert np.allclose(np.linalg.norm(sv.normals, axis=1), 1.0)
    e = sv.edges
    assert e.ndim == 2 and e.shape[1] == 2 and e.dtype == np.int64
    assert (e[:, 0] < e[:, 1]).all()  # no self-loops; each pair stored once
    assert len(np.unique(e, axis=0)) == len(e)
    assert e.min(initial=0) >= 0 and e.max(initial=0) < sv.n


@pytest.mark.parametrize("mode", ["mesh", "cloud+normals"])
def test_no_supervoxel_spans_box_and_floor(mode):
    v, f, c, on_box = box_on_floor()
    if mode == "mesh":
        sv = vccs(v, c, faces=f)
    else:  # a bare cloud with good normals: the clustering alone must keep the boundary
        sv = vccs(v, c, normals=vertex_normals(v, f))
    check_contract(sv, len(v))
    frac = box_fraction(sv, on_box)
    purity = np.maximum(frac, 1 - frac)
    assert purity.min() >= 0.99, f"{(purity < 0.99).sum()} mixed supervoxels"
    # The box (1 m^2 of side and top) and the floor (3.84 m^2) both get ~seed-sized pieces.
    is_box_sv = frac > 0.5
    assert 60 <= is_box_sv.sum() <= 160 and 300 <= (~is_box_sv).sum() <= 550
    # Adjacent across the contact: box-floor edges exist, ~one per 10 cm of the 1.6 m rim.
    cross = is_box_sv[sv.edges[:, 0]] != is_box_sv[sv.edges[:, 1]]
    assert 16 <= cross.sum() <= 80
    # Every cross edge involves a box supervoxel reaching down to the bottom rim.
    bottom = np.bincount(sv.labels, weights=(on_box & (v[:, 2] < 0.02)).astype(float), minlength=sv.n) > 0
    box_end = np.where(is_box_sv[sv.edges[cross, 0]], sv.edges[cross, 0], sv.edges[cross, 1])
    assert bottom[box_end].all()


def test_point_cloud_normals_leak_little_across_the_contact():
    # PCA normals (no faces) bend near the contact line; a few vertices of that line
    # may join the other side, but no more than a thin fraction of the 47k.
    v, _, c, on_box = box_on_floor()
    sv = vccs(v, c)
    major = box_fraction(sv, on_box)[sv.labels] > 0.5
    wrong = (major != on_box).sum()
    assert wrong <= 0.005 * len(v), wrong
    assert (np.abs(v[major != on_box, 2]) < 0.06).all()  # only near the contact


def test_adjacency_matches_vertex_neighbourhoods():
    v, f, c, _ = box_on_floor()
    sv = vccs(v, c, faces=f)
    edges = {tuple(e) for e in sv.edges}
    # Every pair of grid-neighbour vertices (1 cm) in different supervoxels is an edge ...
    pairs = cKDTree(v).query_pairs(0.0101, output_type="ndarray")
    a, b = sv.labels[pairs[:, 0]], sv.labels[pairs[:, 1]]
    diff = a != b
    needed = {(min(x, y), max(x, y)) for x, y in zip(a[diff], b[diff])}
    assert needed <= edges
    # ... and every edge joins supervoxels with vertices in adjacent voxels (<= 2 sqrt(3) voxels).
    reach = 2 * np.sqrt(3) * sv.voxel
    close = cKDTree(v).query_pairs(reach, output_type="ndarray")
    la, lb = sv.labels[close[:, 0]], sv.labels[close[:, 1]]
    near = {(min(x, y), max(x, y)) for x, y in zip(la[la != lb], lb[la != lb])}
    assert edges <= near


def test_count_scales_as_area_over_seed_squared():
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(0, 2, (40000, 2)), np.full(40000, 0.3)]  # 4 m^2, ~1 cm
    grid, gf = sheet((0.013, 0.027, 0.3), X, Y, 201, 201, 0.01)
    counts = {}
    for name, (p, f) in {"random cloud": (plane, None), "grid mesh": (grid, gf)}.items():
        for seed in (0.1, 0.2, 0.4):
            sv = vccs(p, np.full((len(p), 3), 0.5), seed=seed, faces=f)
            check_contract(sv, len(p))
            counts[name, seed] = sv.n
            expected = 4.0 / seed**2
            # A grid-aligned 2 m plane adds a partial row of cells per side.
            assert 0.85 * expected <= sv.n <= 1.5 * expected, (name, seed, sv.n)
        assert 3.0 <= counts[name, 0.1] / counts[name, 0.2] <= 5.0
        assert 3.0 <= counts[name, 0.2] / counts[name, 0.4] <= 5.0


def test_supervoxels_follow_a_colour_edge_the_grid_ignores():
    # A flat plane, red and blue, split along a slanted line: only colour separates them.
    v, f = sheet((0, 0, 0), X, Y, 201, 201, 0.01)
    red = v[:, 0] > 0.537 + 0.3 * v[:, 1]
    c = np.where(red[:, None], [0.9, 0.1, 0.1], [0.1, 0.1, 0.9])
    sv = vccs(v, c, faces=f)
    wrong = ((box_fraction(sv, red)[sv.labels] > 0.5) != red).sum()
    # The seed grid itself (10 cm cells) cuts ~500 vertices off their side of the line.
    cell = np.floor(v[:, :2] / 0.1).astype(int)
    _, g = np.unique(cell, axis=0, return_inverse=True)
    g = g.ravel()
    grid_wrong = (((np.bincount(g, weights=red) / np.bincount(g))[g] > 0.5) != red).sum()
    assert grid_wrong > 300 and wrong <= 0.05 * grid_wrong, (wrong, grid_wrong)
    # Supervoxel colours are their members' means: pure red or pure blue.
    assert np.allclose(np.sort(sv.colors[:, 0])[[0, -1]], [0.1, 0.9], atol=0.02)


def test_every_vertex_labelled_with_noise_and_fragments():
    v, f = sheet((0, 0, 0), X, Y, 101, 101, 0.01)
    far = np.array([[5, 5, 5], [5.004, 5, 5], [-3, 0, 1]])  # stray, far from all
    speck = np.array([[0.5, 0.5, 0.03], [0.505, 0.5, 0.03]])  # 3 cm above the plane
    allv = np.vstack([v, far, speck])
    rng = np.random.default_rng(5)
    c = rng.uniform(0, 1, (len(allv), 3))
    sv = vccs(allv, c, faces=f)
    check_contract(sv, len(allv))
    n = len(v)
    # Far strays: their own supervoxels (one for the 4 mm pair, one for the lone point).
    lf = sv.labels[n : n + 3]
    assert lf[0] == lf[1] != lf[2] and sv.sizes[lf[0]] == 2 and sv.sizes[lf[2]] == 1
    assert not np.isin(sv.edges, lf).any()
    # The speck is noise next to a surface: it joins the supervoxel right below it.
    below = sv.labels[np.argmin(np.linalg.norm(v - [0.5, 0.5, 0], axis=1))]
    assert (sv.labels[n + 3 :] == below).all()
    # Centroids and colours are vertex means.
    for s in (lf[0], below):
        assert np.allclose(sv.centroids[s], allv[sv.labels == s].mean(0))
        assert np.allclose(sv.colors[s], c[sv.labels == s].mean(0))


def test_growth_continues_until_connected_voxels_are_covered():
    # A chain of 60 voxels, one seed at the end, zero fixed iterations: still all owned.
    k = 60
    xyz = np.c_[np.arange(k) * 0.01, np.zeros(k), np.zeros(k)]
    flow = _Flow(xyz, np.full((k, 3), 0.5), np.tile(Z, (k, 1)), 0.1, 0.2, 0.4, 1.0)
    flow.add_seeds(np.array([0]))
    src = np.r_[np.arange(k - 1), np.arange(1, k)]
    dst = np.r_[np.arange(1, k), np.arange(k - 1)]
    flow.grow(src, dst, n_iter=0)
    assert (flow.owner == 0).all()
    assert np.allclose(flow.cx[0], xyz.mean(0))
    # Voxel k joins at layer k, measured from the centroid of voxels 0..k-1; only the
    # spatial term 0.4 * distance / 0.1 is non-zero.
    k_last = 0.01 * (k - 1)
    assert flow.dist[-1] == pytest.approx(0.4 * (k_last - k_last / 2 + 0.005) / 0.1)


def test_voxel_finer_than_scan_uses_scan_resolution():
    v, f = sheet((0, 0, 0), X, Y, 101, 101, 0.02)  # 2 m plane, 2 cm spacing
    assert scan_resolution(v) == pytest.approx(0.02, rel=1e-6)
    sv = vccs(v, np.full((len(v), 3), 0.5), voxel=0.008)  # no faces: 26-neighbourhood only
    assert sv.voxel == pytest.approx(0.02, rel=1e-6)
    assert 0.85 * 400 <= sv.n <= 1.5 * 400  # not one supervoxel per vertex
    sv = vccs(v, np.full((len(v), 3), 0.5), voxel=0.05)  # coarser than the scan: kept
    assert sv.voxel == 0.05


def test_mesh_edges_connect_a_sparsely_sampled_part():
    # 1 m^2 at 1 cm (sets the resolution) beside 1 m^2 at 5 cm, one Delaunay mesh.
    from scipy.spatial import Delaunay

    dense = np.stack(np.meshgrid(np.arange(101) * 0.01, np.arange(101) * 0.01), -1)
    coarse = np.stack(np.meshgrid(1.05 + np.arange(20) * 0.05, np.arange(21) * 0.05), -1)
    p2 = np.vstack([dense.reshape(-1, 2), coarse.reshape(-1, 2)])
    v = np.c_[p2, np.zeros(len(p2))]
    c = np.full((len(v), 3), 0.5)
    in_coarse = v[:, 0] > 1.001
    sv = vccs(v, c, faces=Delaunay(p2).simplices)
    check_contract(sv, len(v))
    labs = np.unique(sv.labels[in_coarse])
    # 26-neighbours alone would leave 420 single-vertex pieces; the mesh edges keep the
    # coarse part in a few supervoxels, all tied into the graph.
    assert len(labs) <= 30 and np.isin(labs, sv.edges).all()
    # Without faces the coarse part falls apart into disconnected specks.
    cloud = vccs(v, c)
    labs = np.unique(cloud.labels[in_coarse])
    assert len(labs) >= 0.7 * in_coarse.sum() and not np.isin(labs, cloud.edges).any()


def test_normal_sign_of_supervoxels_follows_mesh_winding():
    v, f = sheet((0, 0, 0), X, Y, 101, 101, 0.01)
    up = vccs(v, np.full((len(v), 3), 0.5), faces=f)
    down = vccs(v, np.full((len(v), 3), 0.5), faces=f[:, ::-1])
    assert np.allclose(up.normals, Z) and np.allclose(down.normals, -Z)
    assert np.array_equal(up.labels, down.labels)


def test_150k_vertex_room_under_10_seconds(capsys):
    # A 5 x 4 x 2.5 m room (floor, 4 walls) at 2 cm with three boxes: ~170k vertices.
    s = 0.02
    parts = [
        sheet((0, 0, 0), X, Y, 251, 201, s),
        sheet((0, 0, 0), Y, Z, 201, 126, s),
        sheet((5, 0, 0), Z, Y, 126, 201, s),
        sheet((0, 0, 0), Z, X, 126, 251, s),
        sheet((0, 4, 0), X, Z, 251, 126, s),
    ]
    for bx, by, h in ((1.0, 1.0, 0.5), (3.0, 2.0, 0.8), (2.0, 3.0, 0.3)):
        n = int(round(h / s)) + 1
        parts += [
            sheet((bx, by, s), Z, Y, n, n, s),
            sheet((bx + h, by, s), Y, Z, n, n, s),
            sheet((bx, by, s), X, Z, n, n, s),
            sheet((bx, by + h, s), Z, X, n, n, s),
            sheet((bx, by, s + h), X, Y, n, n, s),
        ]
    v, f, part = merge(parts)
    rng = np.random.default_rng(7)
    c = np.clip(0.5 + 0.3 * (part[:, None] >= 5) * [0.6, -0.5, -0.5] + rng.normal(0, 0.02, (len(v), 3)), 0, 1)
    assert len(v) >= 150_000
    t0 = time.perf_counter()
    sv = vccs(v, c, faces=f)
    elapsed = time.perf_counter() - t0
    with capsys.disabled():
        print(
            f"\nVCCS on {len(v)} vertices: {elapsed:.2f} s, {sv.n} supervoxels, "
            f"{len(sv.edges)} edges, voxel {sv.voxel:.4f} m"
        )
    check_contract(sv, len(v))
    area = 20 + 2 * (5 + 4) * 2.5 + sum(5 * h * h for h in (0.5, 0.8, 0.3))
    assert 0.85 * area / 0.01 <= sv.n <= 1.3 * area / 0.01
    assert elapsed < 10.0


@pytest.mark.parametrize(
    "kwargs, fragment",
    [
        (dict(vertices=np.zeros((5, 2)), colors=np.zeros((5, 3))), "(n, 3)"),
        (dict(vertices=np.zeros((0, 3)), colors=np.zeros((0, 3))), "no vertices"),
        (dict(vertices=np.eye(3), colors=np.zeros((2, 3))), "colours must be (3, 3)"),
        (dict(vertices=np.eye(3), colors=np.full((3, 3), 255.0)), "[0, 1]"),
        (dict(vertices=np.eye(3), colors=np.zeros((3, 3)), normals=np.zeros((3, 2))), "normals"),
        (dict(vertices=np.eye(3), colors=np.zeros((3, 3)), faces=np.array([[0, 1, 7]])), "outside"),
        (dict(vertices=np.eye(3), colors=np.zeros((3, 3)), seed=0.0), "seed resolution"),
        (dict(vertices=np.eye(3), colors=np.zeros((3, 3)), w_color=-1.0), "w_color"),
    ],
)
def test_bad_input_raises_input_error(kwargs, fragment):
    import re

    with pytest.raises(InputError, match=re.escape(fragment)):
        vccs(**kwargs)
