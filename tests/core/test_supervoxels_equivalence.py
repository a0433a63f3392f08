"""The fast VCCS flow labels exactly as the one it replaced (issue 28).

The first half of this file is ``addon/core/supervoxels.py`` as of commit 02018e5, frozen
(test-only; the add-on never imports it): the flow that, every iteration, scores every
directed voxel edge against every supervoxel centroid. The tests run both on fixed inputs
(sizes, resolutions, seeds, a two-scan scene, clouds without faces, noise and fragments
that exercise the uncovered-voxel path, exact ties on symmetric grids) and require the
same result bit for bit: labels, supervoxel count, adjacency, sizes, centroids, colours,
normals and voxel edge.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from addon.core import supervoxels as fast
from addon.core.errors import InputError
from addon.core.normals import check_faces, check_vertices, vertex_normals

# ----------------------------------------------------------------- frozen reference (02018e5)
# The 13 offsets of one half of the 26-neighbourhood (the other half is their negatives).
_HALF_26 = np.array(
    [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1) if (dx, dy, dz) > (0, 0, 0)],
    dtype=np.int64,
)

# At most this many vertices are queried for the resolution estimate (it is a median).
_RES_SAMPLE = 20000


@dataclass
class Supervoxels:
    """A supervoxel over-segmentation of a scan's vertices.

    Attributes
    ----------
    labels : (n,) int64
        Supervoxel of each input vertex, in [0, ``n``).
    n : int
        Number of supervoxels S.
    edges : (E, 2) int64
        Adjacent supervoxel pairs, unique, ``edges[:, 0] < edges[:, 1]``.
    centroids : (S, 3) float64
        Mean position of each supervoxel's vertices, metres.
    colors : (S, 3) float64
        Mean colour of its vertices, [0, 1].
    normals : (S, 3) float64
        Unit mean normal of its vertices (sign: the majority of the vertex normals).
    sizes : (S,) int64
        Number of vertices per supervoxel (sums to the number of vertices).
    voxel : float
        Voxel edge actually used, metres (see the module docstring).
    """

    labels: np.ndarray
    n: int
    edges: np.ndarray
    centroids: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    sizes: np.ndarray
    voxel: float


def scan_resolution(vertices: np.ndarray) -> float:
    """Sampling resolution of a scan, metres.

    The median distance from a vertex to its 4th-nearest other vertex, over at most
    20000 evenly strided vertices: on a regular grid of spacing s it is s (four
    neighbours at s), so voxels of that edge put grid neighbours in adjacent voxels.

    Parameters
    ----------
    vertices : (n, 3) float64

    Returns
    -------
    float; 0.0 for fewer than 5 vertices.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if len(v) < 5:
        return 0.0
    sample = v[:: max(1, len(v) // _RES_SAMPLE)]
    d, _ = cKDTree(v).query(sample, k=5)
    return float(np.median(d[:, 4]))


def _voxelise(v: np.ndarray, voxel: float):
    """Voxel of each vertex.

    Returns
    -------
    vox : (n,) int64 voxel index per vertex, in [0, V)
    keys : (V,) int64 sorted linear grid keys of the occupied voxels
    strides : (3,) int64 key step per +1 along x, y, z
    """
    ijk = np.floor((v - v.min(0)) / voxel).astype(np.int64) + 1  # +1: room for offset -1
    dims = ijk.max(0) + 2
    strides = np.array([dims[1] * dims[2], dims[2], 1], dtype=np.int64)
    keys, vox = np.unique(ijk @ strides, return_inverse=True)
    return vox.ravel(), keys, strides


def _unique_pairs(e: np.ndarray, V: int) -> np.ndarray:
    """Unique unordered pairs of the (E, 2) int64 ``e`` (entries in [0, V)) without
    self-pairs, as (E', 2) int64 rows with a < b, sorted."""
    e = np.sort(e[e[:, 0] != e[:, 1]], axis=1)
    code = np.unique(e[:, 0] * V + e[:, 1])
    return np.stack([code // V, code % V], 1)


def _voxel_edges(keys: np.ndarray, strides: np.ndarray, vox: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Undirected voxel adjacency: 26-neighbourhood plus mesh edges; (E, 2) int64, a < b."""
    V = len(keys)
    pairs = []
    for off in _HALF_26 @ strides:
        target = keys + off
        pos = np.minimum(np.searchsorted(keys, target), V - 1)
        hit = keys[pos] == target
        pairs.append(np.stack([np.flatnonzero(hit), pos[hit]], 1))
    if len(faces):
        fv = vox[faces]
        pairs.append(np.concatenate([fv[:, [0, 1]], fv[:, [1, 2]], fv[:, [2, 0]]]))
    return _unique_pairs(np.concatenate(pairs), V)


def _group_mean(values: np.ndarray, group: np.ndarray, count: np.ndarray) -> np.ndarray:
    """(G, d) mean of the (k, d) ``values`` per ``group`` (k,) in [0, G); rows with
    ``count`` 0 come back as 0."""
    G = len(count)
    sums = np.stack([np.bincount(group, weights=values[:, j], minlength=G) for j in range(values.shape[1])], 1)
    return sums / np.maximum(count, 1)[:, None]


def _aligned_normal(normals: np.ndarray, group: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Unit mean normal per group after flipping each normal to agree with its group's
    reference ``ref`` (G, 3): the mean of a surface's line, whatever the input signs.
    A group whose aligned sum vanishes keeps its reference."""
    sign = np.where(np.einsum("ij,ij->i", normals, ref[group]) < 0, -1.0, 1.0)
    acc = _group_mean(normals * sign[:, None], group, np.ones(len(ref)))
    length = np.linalg.norm(acc, axis=1)
    ok = length > 1e-12
    out = ref.copy()
    out[ok] = acc[ok] / length[ok, None]
    return out


def _grid_seeds(xyz: np.ndarray, cand: np.ndarray, origin: np.ndarray, seed: float) -> np.ndarray:
    """The voxel among ``cand`` nearest the centre of each seed-grid cell ``cand`` occupies.

    xyz : (V, 3) voxel centroids; cand : (k,) int64 indices into it; origin : (3,)
    grid corner; seed : cell edge (metres). Returns sorted unique int64 voxel indices.
    """
    cells = np.unique(np.floor((xyz[cand] - origin) / seed).astype(np.int64), axis=0)
    _, j = cKDTree(xyz[cand]).query(origin + (cells + 0.5) * seed)
    return np.unique(cand[j])


class _Flow:
    """State of the flow-constrained clustering over V voxels (see the module docstring).

    owner : (V,) int64 supervoxel per voxel, -1 while unowned
    dist : (V,) float64 distance D at which the owner took the voxel
    cx, cc, cn : (S, 3) centroid position, colour and unit normal per supervoxel
    """

    def __init__(self, xyz, rgb, nrm, seed, w_color, w_spatial, w_normal):
        self.xyz, self.rgb, self.nrm = xyz, rgb, nrm
        self.seed, self.wc, self.ws, self.wn = seed, w_color, w_spatial, w_normal
        self.owner = np.full(len(xyz), -1, dtype=np.int64)
        self.dist = np.full(len(xyz), np.inf)
        self.cx = np.zeros((0, 3))
        self.cc = np.zeros((0, 3))
        self.cn = np.zeros((0, 3))

    def add_seeds(self, seeds: np.ndarray) -> None:
        """New supervoxels, one per seed voxel, initialised with that voxel's features."""
        first = len(self.cx)
        self.owner[seeds] = np.arange(first, first + len(seeds))
        self.dist[seeds] = 0.0
        self.cx = np.vstack([self.cx, self.xyz[seeds]])
        self.cc = np.vstack([self.cc, self.rgb[seeds]])
        self.cn = np.vstack([self.cn, self.nrm[seeds]])

    def distance(self, s: np.ndarray, v: np.ndarray) -> np.ndarray:
        """D between supervoxel centroids ``s`` and voxels ``v`` (both (k,) int64)."""
        dn = 1.0 - np.abs(np.einsum("ij,ij->i", self.cn[s], self.nrm[v]))
        dc = np.linalg.norm(self.cc[s] - self.rgb[v], axis=1)
        ds = np.linalg.norm(self.cx[s] - self.xyz[v], axis=1)
        return self.wn * dn + self.wc * dc + (self.ws / self.seed) * ds

    def grow(self, src: np.ndarray, dst: np.ndarray, n_iter: int) -> None:
        """Expand along the directed voxel edges ``src -> dst`` for ``n_iter`` layers,
        then on until no unowned voxel touches an owned one."""
        it = 0
        while True:
            os_, od = self.owner[src], self.owner[dst]
            cand = (os_ >= 0) & (os_ != od)
            if not cand.any() or (it >= n_iter and not (cand & (od < 0)).any()):
                return
            s, v = os_[cand], dst[cand]
            d = self.distance(s, v)
            # Best offer per voxel; a voxel changes hands only for a smaller distance.
            best = np.full(len(self.owner), np.inf)
            np.minimum.at(best, v, d)
            win = (d == best[v]) & (d < self.dist[v])
            self.owner[v[win]] = s[win]
            self.dist[v[win]] = d[win]
            self._update_centroids()
            it += 1

    def _update_centroids(self) -> None:
        owned = np.flatnonzero(self.owner >= 0)
        grp = self.owner[owned]
        count = np.bincount(grp, minlength=len(self.cx)).astype(np.float64)
        live = count > 0  # an emptied supervoxel keeps its (now unused) centroid
        self.cx[live] = _group_mean(self.xyz[owned], grp, count)[live]
        self.cc[live] = _group_mean(self.rgb[owned], grp, count)[live]
        self.cn = _aligned_normal(self.nrm[owned], grp, self.cn)


def _check_inputs(vertices, colors, normals, faces, voxel, seed, weights):
    v = check_vertices(vertices)
    n = len(v)
    if n == 0:
        raise InputError(None, "the scan has no vertices")
    c = np.asarray(colors, dtype=np.float64)
    if c.shape != (n, 3):
        raise InputError(None, f"colours must be ({n}, 3) like the vertices, got {c.shape}")
    if not np.isfinite(c).all() or c.min() < -1e-6 or c.max() > 1 + 1e-6:
        raise InputError(
            None, f"colours must be finite and in [0, 1] (got range {np.nanmin(c):.3g} .. {np.nanmax(c):.3g})"
        )
    f = check_faces(faces, n) if faces is not None else np.zeros((0, 3), np.int64)
    for name, val in (("voxel", voxel), ("seed", seed)):
        if not (np.isfinite(val) and val > 0):
            raise InputError(None, f"VCCS {name} resolution must be > 0 metres, got {val}")
    for name, val in weights.items():
        if not (np.isfinite(val) and val >= 0):
            raise InputError(None, f"VCCS weight {name} must be >= 0, got {val}")
    if normals is None:
        nrm = vertex_normals(v, f if len(f) else None)
    else:
        nrm = np.asarray(normals, dtype=np.float64)
        if nrm.shape != (n, 3) or not np.isfinite(nrm).all():
            raise InputError(None, f"normals must be a finite ({n}, 3) array, got {nrm.shape}")
        length = np.linalg.norm(nrm, axis=1)
        zero = length < 1e-12
        nrm = nrm / np.where(zero, 1.0, length)[:, None]
        if zero.any():  # estimate only the normals the caller could not give
            nrm[zero] = vertex_normals(v, f if len(f) else None)[zero]
    return v, c, nrm, f


def vccs(
    vertices,
    colors,
    normals=None,
    voxel: float = 0.008,
    seed: float = 0.1,
    w_color: float = 0.2,
    w_spatial: float = 0.4,
    w_normal: float = 1.0,
    faces=None,
) -> Supervoxels:
    """Voxel Cloud Connectivity Segmentation of a scan's vertices.

    Parameters
    ----------
    vertices : (n, 3) float, metres
    colors : (n, 3) float in [0, 1]
    normals : (n, 3) float or None
        Per-vertex normals (any sign; need not be unit). ``None``: estimated with
        :func:`addon.core.normals.vertex_normals` (from ``faces`` when given).
    voxel : float
        Requested voxel edge, metres. The edge used is ``max(voxel, scan_resolution)``
        (module docstring: a voxel finer than the sampling disconnects the graph).
    seed : float
        Seed grid edge, metres: supervoxels are roughly this size.
    w_color, w_spatial, w_normal : float
        Weights of the colour, spatial and normal terms of the distance D.
    faces : (m, 3) int or None
        Triangles; their edges join voxels as well as the 26-neighbourhood does.

    Returns
    -------
    Supervoxels
        Every vertex labelled; adjacency between supervoxels whose voxels are adjacent.

    Raises
    ------
    InputError
        Shapes that do not match, non-finite values, colours outside [0, 1], face indices
        out of range, non-positive resolutions, negative weights, no vertices.
    """
    v, col, nrm_in, f = _check_inputs(
        vertices,
        colors,
        normals,
        faces,
        voxel,
        seed,
        {"w_color": w_color, "w_spatial": w_spatial, "w_normal": w_normal},
    )
    voxel = max(float(voxel), scan_resolution(v))
    seed = float(seed)

    vox, keys, strides = _voxelise(v, voxel)
    V = len(keys)
    count = np.bincount(vox, minlength=V).astype(np.float64)
    xyz = _group_mean(v, vox, count)
    rgb = _group_mean(col, vox, count)
    _, first = np.unique(vox, return_index=True)
    vnrm = _aligned_normal(nrm_in, vox, nrm_in[first])
    edges = _voxel_edges(keys, strides, vox, f)
    src = np.concatenate([edges[:, 0], edges[:, 1]])
    dst = np.concatenate([edges[:, 1], edges[:, 0]])

    flow = _Flow(xyz, rgb, vnrm, seed, w_color, w_spatial, w_normal)
    origin = v.min(0)
    tree = cKDTree(xyz)
    # PCL's pruning: a seed needs more than 5 % of the voxels a plane through a ball of
    # radius seed/2 would hold within that ball.
    min_voxels = 0.05 * np.pi * (0.5 * seed) ** 2 / voxel**2
    seeds = _grid_seeds(xyz, np.arange(V), origin, seed)
    near = tree.query_ball_point(xyz[seeds], r=0.5 * seed, return_length=True)
    seeds = seeds[near > min_voxels]
    if len(seeds):
        seeds = _shift_to_low_gradient(seeds, edges, src, dst, flow, V)
        flow.add_seeds(seeds)
    n_iter = int(1.8 * seed / voxel)
    flow.grow(src, dst, n_iter)
    _cover_unowned(flow, edges, origin, min_voxels, n_iter)

    # Compact the ids (supervoxels whose voxels were all stolen vanish).
    used, sv_of_voxel = np.unique(flow.owner, return_inverse=True)
    sv_of_voxel = sv_of_voxel.ravel()
    labels = sv_of_voxel[vox].astype(np.int64)
    S = len(used)
    sv_edges = _unique_pairs(sv_of_voxel[edges], S)
    sizes = np.bincount(labels, minlength=S)
    mean_n = _aligned_normal(nrm_in, labels, flow.cn[used])
    # Sign of the line: the majority of the vertex normals (the mesh winding, if any).
    raw = _group_mean(nrm_in, labels, np.ones(S))
    mean_n[np.einsum("ij,ij->i", mean_n, raw) < 0] *= -1.0
    return Supervoxels(
        labels=labels,
        n=int(S),
        edges=sv_edges.astype(np.int64),
        centroids=_group_mean(v, labels, sizes.astype(np.float64)),
        colors=_group_mean(col, labels, sizes.astype(np.float64)),
        normals=mean_n,
        sizes=sizes.astype(np.int64),
        voxel=float(voxel),
    )


def _shift_to_low_gradient(seeds, edges, src, dst, flow: _Flow, V: int) -> np.ndarray:
    """Move each seed voxel to the voxel of lowest gradient within two adjacency steps.

    The gradient of a voxel is the mean, over its adjacent voxels, of the colour and
    normal terms of D between them (a mean, not a sum: a sum would favour voxels on a
    surface's rim, which have fewer neighbours). Returns sorted unique seed voxels.
    """
    a, b = edges[:, 0], edges[:, 1]
    g = flow.wc * np.linalg.norm(flow.rgb[a] - flow.rgb[b], axis=1) + flow.wn * (
        1.0 - np.abs(np.einsum("ij,ij->i", flow.nrm[a], flow.nrm[b]))
    )
    deg = np.bincount(src, minlength=V)
    grad = np.bincount(src, weights=np.concatenate([g, g]), minlength=V)
    grad = np.where(deg > 0, grad / np.maximum(deg, 1), np.inf)
    adj = sparse.csr_matrix((np.ones(len(src), np.float32), (src, dst)), shape=(V, V)) + sparse.identity(
        V, dtype=np.float32, format="csr"
    )
    reach = (adj[seeds] @ adj).tocsr()
    rows = np.repeat(np.arange(len(seeds)), np.diff(reach.indptr))
    order = np.lexsort((grad[reach.indices], rows))
    first = np.r_[True, rows[order][1:] != rows[order][:-1]]
    return np.unique(reach.indices[order][first])


def _cover_unowned(flow: _Flow, edges, origin, min_voxels: float, n_iter: int) -> None:
    """Give every voxel left unowned after the growth an owner (module docstring, 5).

    The growth only stops once no unowned voxel touches an owned one, so what is left are
    whole connected pieces of the voxel graph that no seed reached.
    """
    un = flow.owner < 0
    if not un.any():
        return
    ui = np.flatnonzero(un)
    local = np.full(len(un), -1, dtype=np.int64)
    local[ui] = np.arange(len(ui))
    inner = edges[un[edges[:, 0]] & un[edges[:, 1]]]
    graph = sparse.coo_matrix((np.ones(len(inner)), (local[inner[:, 0]], local[inner[:, 1]])), shape=(len(ui), len(ui)))
    n_comp, comp = csgraph.connected_components(graph, directed=False)
    own = np.ones(n_comp, bool)  # pieces that become supervoxels of their own
    owned = np.flatnonzero(~un)
    if len(owned):
        d, j = cKDTree(flow.xyz[owned]).query(flow.xyz[ui])
        order = np.lexsort((d, comp))
        nearest = order[np.r_[True, comp[order][1:] != comp[order][:-1]]]  # one per piece
        join = (np.bincount(comp, minlength=n_comp) <= min_voxels) & (d[nearest] <= 0.5 * flow.seed)
        joined = join[comp]
        flow.owner[ui[joined]] = flow.owner[owned[j[nearest]]][comp[joined]]
        own = ~join
    rest = ui[own[comp]]
    if len(rest) == 0:
        return
    seeds = _grid_seeds(flow.xyz, rest, origin, flow.seed)
    # A piece the grid missed (its cells' nearest voxels lie in other pieces) still gets
    # one seed: its first voxel.
    has_seed = np.zeros(n_comp, bool)
    has_seed[comp[local[seeds]]] = True
    rest_comp = comp[local[rest]]
    lacking = ~has_seed[rest_comp]
    _, first_of = np.unique(rest_comp[lacking], return_index=True)
    flow.add_seeds(np.unique(np.concatenate([seeds, rest[lacking][first_of]])))
    inner = inner[own[comp[local[inner[:, 0]]]]]
    flow.grow(np.concatenate([inner[:, 0], inner[:, 1]]), np.concatenate([inner[:, 1], inner[:, 0]]), n_iter)


# ----------------------------------------------------------------------------- tests
def _sheet(origin, u, v, nu, nv, step):
    from test_supervoxels import sheet

    return sheet(origin, u, v, nu, nv, step)


def _box_on_floor():
    from test_supervoxels import box_on_floor

    v, f, c, _ = box_on_floor()
    return v, f, c


def _bench_room(n_triangles):
    from headless.bench import room_scan

    s = room_scan(n_triangles)
    return s.vertices, s.faces, s.colors.astype(np.float64)


def _changing_room(name):
    from scenes import changing_room

    s = changing_room()[name]
    return s.vertices, s.faces, s.colors


def _textured_room():
    """Floor, two walls and two boxes at 3 cm with per-vertex colour noise."""
    from scenes import merge

    X, Y, Z = np.eye(3)
    s = 0.03
    parts = [
        _sheet((0, 0, 0), X, Y, 101, 81, s),
        _sheet((0, 0, 0), Y, Z, 81, 61, s),
        _sheet((0, 0, 0), Z, X, 61, 101, s),
    ]
    for bx, by, h in ((1.0, 1.0, 0.51), (2.0, 1.5, 0.3)):
        n = int(round(h / s)) + 1
        parts += [
            _sheet((bx, by, s), Z, Y, n, n, s),
            _sheet((bx + h, by, s), Y, Z, n, n, s),
            _sheet((bx, by, s), X, Z, n, n, s),
            _sheet((bx, by + h, s), Z, X, n, n, s),
            _sheet((bx, by, s + h), X, Y, n, n, s),
        ]
    v, f, part = merge(parts)
    rng = np.random.default_rng(7)
    c = np.clip(0.5 + 0.3 * (part[:, None] >= 3) * [0.6, -0.5, -0.5] + rng.normal(0, 0.05, (len(v), 3)), 0, 1)
    return v, f, c


def _fragments():
    """A plane with random colours, far strays and a speck above it (every cover path)."""
    v, f = _sheet((0, 0, 0), *np.eye(3)[:2], 101, 101, 0.01)
    far = np.array([[5, 5, 5], [5.004, 5, 5], [-3, 0, 1]])
    speck = np.array([[0.5, 0.5, 0.03], [0.505, 0.5, 0.03]])
    allv = np.vstack([v, far, speck])
    c = np.random.default_rng(5).uniform(0, 1, (len(allv), 3))
    return allv, f, c


def _clusters():
    """A sparse cloud of small blobs and loose points, no faces: most seeds are pruned
    and whole pieces are left to the cover step (joined, or seeded on the grid)."""
    rng = np.random.default_rng(3)
    centres = rng.uniform(0, 2, (60, 3))
    blobs = [c + rng.normal(0, 0.02 + 0.03 * (k % 3), (int(rng.integers(3, 400)), 3)) for k, c in enumerate(centres)]
    v = np.vstack(blobs + [rng.uniform(0, 2, (300, 3))])
    c = rng.uniform(0, 1, (len(v), 3))
    return v, None, c


def _random_plane():
    rng = np.random.default_rng(0)
    v = np.c_[rng.uniform(0, 2, (30000, 2)), 0.3 + rng.normal(0, 0.002, 30000)]
    c = np.clip(0.5 + rng.normal(0, 0.1, (len(v), 3)), 0, 1)
    return v, None, c


def _delaunay():
    from scipy.spatial import Delaunay

    dense = np.stack(np.meshgrid(np.arange(101) * 0.01, np.arange(101) * 0.01), -1)
    coarse = np.stack(np.meshgrid(1.05 + np.arange(20) * 0.05, np.arange(21) * 0.05), -1)
    p2 = np.vstack([dense.reshape(-1, 2), coarse.reshape(-1, 2)])
    return np.c_[p2, np.zeros(len(p2))], Delaunay(p2).simplices, np.full((len(p2), 3), 0.5)


def _flat_grid():
    """A uniform grey grid on the grid's own origin: symmetric, so offers tie exactly."""
    v, f = _sheet((0, 0, 0), *np.eye(3)[:2], 121, 121, 0.01)
    return v, f, np.full((len(v), 3), 0.5)


# name: (scene builder, keyword arguments of vccs besides vertices, colours, faces)
CASES = {
    "box-on-floor mesh": (_box_on_floor, {}),
    "box-on-floor cloud, PCA normals": (lambda: (_box_on_floor()[0], None, _box_on_floor()[2]), {}),
    "changing room reference": (lambda: _changing_room("reference"), {"pipeline": True}),
    "changing room rescan": (lambda: _changing_room("rescan"), {"pipeline": True}),
    "bench room 100k triangles": (lambda: _bench_room(100_000), {"pipeline": True}),
    "bench room, seed 0.2 voxel 0.03": (lambda: _bench_room(100_000), {"seed": 0.2, "voxel": 0.03}),
    "bench room, seed 0.05": (lambda: _bench_room(60_000), {"seed": 0.05}),
    "textured room": (_textured_room, {}),
    "textured room, weights": (_textured_room, {"w_color": 1.0, "w_spatial": 0.1, "w_normal": 0.5}),
    "fragments": (_fragments, {}),
    "clusters": (_clusters, {}),
    "clusters, seed 0.3": (_clusters, {"seed": 0.3}),
    "random plane": (_random_plane, {}),
    "random plane, seed 0.4": (_random_plane, {"seed": 0.4}),
    "delaunay, sparse part": (_delaunay, {}),
    "flat grid, ties": (_flat_grid, {}),
    "flat grid, ties, seed 0.2": (_flat_grid, {"seed": 0.2}),
}


def _inputs(name):
    build, kw = CASES[name]
    out = build()
    v, f, c = out[0], out[1], out[2]
    kw = dict(kw)
    if kw.pop("pipeline", False):
        kw["normals"] = vertex_normals(v, f)  # as the pipeline calls it
    return dict(vertices=v, colors=c, faces=f, **kw)


def _assert_same(new, old):
    assert new.n == old.n
    assert np.array_equal(new.labels, old.labels)
    assert new.labels.dtype == old.labels.dtype
    assert np.array_equal(new.edges, old.edges)
    assert np.array_equal(new.sizes, old.sizes)
    for field in ("centroids", "colors", "normals"):
        assert np.array_equal(getattr(new, field), getattr(old, field)), field
    assert new.voxel == old.voxel


@pytest.mark.parametrize("name", list(CASES))
def test_same_supervoxels_as_the_frozen_flow(name):
    kw = _inputs(name)
    _assert_same(fast.vccs(**kw), vccs(**kw))


def test_float32_inputs_same_as_the_frozen_flow():
    v, f, c = _changing_room("rescan")
    kw = dict(vertices=v.astype(np.float32), colors=c.astype(np.float32), faces=f)
    _assert_same(fast.vccs(**kw), vccs(**kw))


@pytest.mark.parametrize("n_iter", [0, 1, 3, 50])
@pytest.mark.parametrize("graph_seed", [0, 1, 2])
def test_flow_state_same_as_the_frozen_flow(n_iter, graph_seed):
    # A random geometric graph, a few seeds (some pieces unreachable): owner, distance
    # and centroids after the growth match, whatever the iteration budget.
    rng = np.random.default_rng(graph_seed)
    k = 3000
    xyz = rng.uniform(0, 1, (k, 3)) * [1, 1, 0.05]
    rgb = rng.uniform(0, 1, (k, 3))
    nrm = rng.normal(size=(k, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    pairs = cKDTree(xyz).query_pairs(0.03, output_type="ndarray")
    src = np.r_[pairs[:, 0], pairs[:, 1]]
    dst = np.r_[pairs[:, 1], pairs[:, 0]]
    seeds = np.unique(rng.choice(k, 40, replace=False))
    flows = []
    for cls in (fast._Flow, _Flow):
        flow = cls(xyz, rgb, nrm, 0.1, 0.2, 0.4, 1.0)
        flow.add_seeds(seeds)
        flow.grow(src, dst, n_iter)
        flows.append(flow)
    new, old = flows
    assert np.array_equal(new.owner, old.owner)
    assert np.array_equal(new.dist, old.dist)
    for a in ("cx", "cc", "cn"):
        assert np.array_equal(getattr(new, a), getattr(old, a)), a
