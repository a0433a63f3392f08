"""VCCS supervoxels (Papon, Abramov, Schoeler, Woergoetter, CVPR 2013) on scan vertices.

The algorithm, as in PCL's ``SupervoxelClustering`` but vectorised over voxels:

1. **Voxelise** the vertices on a grid of edge ``voxel``: each occupied voxel carries the
   mean position and colour of its vertices and the mean of their normals (signs aligned
   first, so normals of either sign average to the surface's line).
2. **Adjacency**: voxels touching in the 26-neighbourhood; with faces, also the voxels of
   the two ends of every mesh edge (a long edge bridges a gap a coarse scan leaves
   between voxels; it never joins surfaces the mesh itself does not join).
3. **Seeds**: one per occupied cell of a grid of edge ``seed``: the voxel nearest the
   cell centre. A seed with too few voxels within ``seed / 2`` is noise and is dropped
   (PCL's rule: fewer than 5 % of the voxels a plane through that ball would hold).
   Each surviving seed then moves to the voxel of lowest gradient (mean colour + normal
   distance to its adjacent voxels) within two adjacency steps, off edges and texture
   boundaries. The move is kept that short on purpose: over a longer range a seed on a
   small, curved object would slide onto the flat floor beside it, and the object would
   lose its own supervoxel.
4. **Flow-constrained clustering**: every supervoxel grows through the adjacency graph
   one layer per iteration, for ``int(1.8 * seed / voxel)`` iterations (PCL's depth).
   A voxel joins (or is stolen by) the adjacent supervoxel of smallest distance

       D = w_normal * (1 - |n_c . n_v|) + w_color * |c_c - c_v| + w_spatial * |x_c - x_v| / seed

   when D is below the distance it holds; this is PCL's normalisation (colours in
   [0, 1], i.e. PCL's RGB / 255; distances are not squared, unlike the paper's formula).
   The centroids (mean voxel position, colour and normal) are recomputed after every
   iteration. All supervoxels step at once (PCL steps them one after the other): the
   result does not depend on the order of the seeds.
5. Voxels still unowned are dealt with so that **every vertex gets a supervoxel**: the
   growth first continues until no unowned voxel touches an owned one (only needed where
   seeds were pruned); unowned pieces smaller than the seed-pruning threshold then join the
   supervoxel of the nearest owned voxel when it is within ``seed / 2`` (scan noise),
   and the rest are seeded on the grid without pruning and grown as their own supervoxels.

**Voxel finer than the scan.** At 0.008 m (the paper's value) a scan sampled every 2 cm
puts at most one vertex in a voxel, and most voxels then have no 26-neighbour: the
adjacency graph falls apart and every vertex would become its own supervoxel. The voxel
actually used is therefore ``max(voxel, scan_resolution(vertices))``, the median distance
from a vertex to its 4th-nearest neighbour (the grid spacing for a regularly sampled
surface), and is returned as :attr:`Supervoxels.voxel`. Mesh edges (when faces are given)
keep the graph connected where the sampling is sparser than that median.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from .errors import InputError
from .normals import check_faces, check_vertices, vertex_normals

# The 13 offsets of one half of the 26-neighbourhood (the other half is their negatives).
_HALF_26 = np.array([(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
                     if (dx, dy, dz) > (0, 0, 0)], dtype=np.int64)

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


def _voxel_edges(keys: np.ndarray, strides: np.ndarray, vox: np.ndarray,
                 faces: np.ndarray) -> np.ndarray:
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
    sums = np.stack([np.bincount(group, weights=values[:, j], minlength=G)
                     for j in range(values.shape[1])], 1)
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
        raise InputError(None, "colours must be finite and in [0, 1] "
                               f"(got range {np.nanmin(c):.3g} .. {np.nanmax(c):.3g})")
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


def vccs(vertices, colors, normals=None, voxel: float = 0.008, seed: float = 0.1,
         w_color: float = 0.2, w_spatial: float = 0.4, w_normal: float = 1.0,
         faces=None) -> Supervoxels:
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
    v, col, nrm_in, f = _check_inputs(vertices, colors, normals, faces, voxel, seed,
                                      {"w_color": w_color, "w_spatial": w_spatial,
                                       "w_normal": w_normal})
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
    min_voxels = 0.05 * np.pi * (0.5 * seed) ** 2 / voxel ** 2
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
    return Supervoxels(labels=labels, n=int(S), edges=sv_edges.astype(np.int64),
                       centroids=_group_mean(v, labels, sizes.astype(np.float64)),
                       colors=_group_mean(col, labels, sizes.astype(np.float64)),
                       normals=mean_n, sizes=sizes.astype(np.int64), voxel=float(voxel))


def _shift_to_low_gradient(seeds, edges, src, dst, flow: _Flow, V: int) -> np.ndarray:
    """Move each seed voxel to the voxel of lowest gradient within two adjacency steps.

    The gradient of a voxel is the mean, over its adjacent voxels, of the colour and
    normal terms of D between them (a mean, not a sum: a sum would favour voxels on a
    surface's rim, which have fewer neighbours). Returns sorted unique seed voxels.
    """
    a, b = edges[:, 0], edges[:, 1]
    g = flow.wc * np.linalg.norm(flow.rgb[a] - flow.rgb[b], axis=1) \
        + flow.wn * (1.0 - np.abs(np.einsum("ij,ij->i", flow.nrm[a], flow.nrm[b])))
    deg = np.bincount(src, minlength=V)
    grad = np.bincount(src, weights=np.concatenate([g, g]), minlength=V)
    grad = np.where(deg > 0, grad / np.maximum(deg, 1), np.inf)
    adj = sparse.csr_matrix((np.ones(len(src), np.float32), (src, dst)), shape=(V, V)) \
        + sparse.identity(V, dtype=np.float32, format="csr")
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
    graph = sparse.coo_matrix((np.ones(len(inner)), (local[inner[:, 0]], local[inner[:, 1]])),
                              shape=(len(ui), len(ui)))
    n_comp, comp = csgraph.connected_components(graph, directed=False)
    own = np.ones(n_comp, bool)  # pieces that become supervoxels of their own
    owned = np.flatnonzero(~un)
    if len(owned):
        d, j = cKDTree(flow.xyz[owned]).query(flow.xyz[ui])
        order = np.lexsort((d, comp))
        nearest = order[np.r_[True, comp[order][1:] != comp[order][:-1]]]  # one per piece
        join = (np.bincount(comp, minlength=n_comp) <= min_voxels) \
            & (d[nearest] <= 0.5 * flow.seed)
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
    flow.grow(np.concatenate([inner[:, 0], inner[:, 1]]),
              np.concatenate([inner[:, 1], inner[:, 0]]), n_iter)
