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
   result does not depend on the order of the seeds. Of equal offers, the one along the
   voxel's last incoming edge wins (edges sorted by voxel pair, forward then reversed).
   Each iteration re-scores only the voxels whose offers can have changed and recomputes
   only the centroids that can have moved (:class:`_Flow`), which gives, bit for bit,
   the result of scoring every edge every iteration (the implementation before issue 28,
   kept in tests/core/test_supervoxels_equivalence.py).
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
from .params import default

# The 13 offsets of one half of the 26-neighbourhood (the other half is their negatives).
_HALF_26 = np.array(
    [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1) if (dx, dy, dz) > (0, 0, 0)],
    dtype=np.int64,
)

# At most this many vertices are queried for the resolution estimate (it is a median).
_RES_SAMPLE = 20000

#: Voxel edge and seed resolution, metres (the run's ``sv_voxel`` and ``sv_seed``).
SV_VOXEL = default("sv_voxel")
SV_SEED = default("sv_seed")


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
    # Distances do not depend on the tree's layout: build the quickest.
    d, _ = cKDTree(v, balanced_tree=False, compact_nodes=False).query(sample, k=5)
    return float(np.median(d[:, 4]))


def _voxelise(v: np.ndarray, voxel: float):
    """Voxel of each vertex.

    Returns
    -------
    vox : (n,) int64 voxel index per vertex, in [0, V)
    keys : (V,) int64 sorted linear grid keys of the occupied voxels
    strides : (3,) int64 key step per +1 along x, y, z
    first : (V,) int64 lowest index of a vertex in each voxel
    """
    ijk = np.floor((v - v.min(0)) / voxel).astype(np.int64) + 1  # +1: room for offset -1
    dims = ijk.max(0) + 2
    strides = np.array([dims[1] * dims[2], dims[2], 1], dtype=np.int64)
    key = ijk[:, 0] * strides[0] + ijk[:, 1] * strides[1] + ijk[:, 2]
    perm = np.argsort(key)
    sk = key[perm]
    head = np.r_[True, sk[1:] != sk[:-1]]
    vox = np.empty(len(key), dtype=np.int64)
    vox[perm] = np.cumsum(head) - 1
    return vox, sk[head], strides, np.minimum.reduceat(perm, np.flatnonzero(head))


def _unique_pairs(e: np.ndarray, V: int) -> np.ndarray:
    """Unique unordered pairs of the (E, 2) int64 ``e`` (entries in [0, V)) without
    self-pairs, as (E', 2) int64 rows with a < b, sorted."""
    e = e[e[:, 0] != e[:, 1]]
    code = np.unique(np.minimum(e[:, 0], e[:, 1]) * V + np.maximum(e[:, 0], e[:, 1]))
    return np.stack([code // V, code % V], 1)


def _voxel_edges(keys: np.ndarray, strides: np.ndarray, vox: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Undirected voxel adjacency: 26-neighbourhood plus mesh edges; (E, 2) int64, a < b,
    sorted (by a, then b)."""
    V = len(keys)
    offsets = _HALF_26 @ strides  # increasing (lexicographic offsets), all > 0
    pos = np.empty((V, len(offsets)), dtype=np.int64)
    keys_end = np.r_[keys, -1]  # keys_end[V]: matches no key
    # One search per (dx, dy); the dz = -1, 0, +1 neighbours are then the keys just
    # before, at and after the insertion point.
    pos[:, 0] = np.arange(1, V + 1)  # (0, 0, +1): the next key
    for j, (dx, dy) in zip((1, 4, 7, 10), ((0, 1), (1, -1), (1, 0), (1, 1))):
        p = np.searchsorted(keys, keys + dx * strides[0] + dy * strides[1])
        pos[:, j] = p - 1
        pos[:, j + 1] = p
        pos[:, j + 2] = p + (keys_end[p] == keys + (offsets[j + 1]))
    np.clip(pos, 0, V, out=pos)
    hit = keys_end[pos] == (keys[:, None] + offsets)
    # Row by row, in increasing offset: already sorted by (a, b), each pair once.
    a, j = np.nonzero(hit)
    code = a * V + pos[a, j]
    if len(faces):
        fv = vox[faces]
        e = np.concatenate([fv[:, [0, 1]], fv[:, [1, 2]], fv[:, [2, 0]]])
        lo, hi = np.minimum(e[:, 0], e[:, 1]), np.maximum(e[:, 0], e[:, 1])
        # Mesh edges between 26-neighbours are there already; add the longer ones.
        far = (lo != hi) & ~np.isin(keys[hi] - keys[lo], offsets)
        extra = np.unique(lo[far] * V + hi[far])
        code = np.insert(code, np.searchsorted(code, extra), extra)
    return np.stack([code // V, code % V], 1)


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


def _grid_seeds(xyz: np.ndarray, cand: np.ndarray, origin: np.ndarray, seed: float, tree: cKDTree = None) -> np.ndarray:
    """The voxel among ``cand`` nearest the centre of each seed-grid cell ``cand`` occupies.

    xyz : (V, 3) voxel centroids; cand : (k,) int64 indices into it; origin : (3,)
    grid corner; seed : cell edge (metres); tree : ``cKDTree(xyz[cand])`` if already
    built. Returns sorted unique int64 voxel indices.
    """
    ijk = np.floor((xyz[cand] - origin) / seed).astype(np.int64)
    low = ijk.min(0)
    ijk -= low
    dims = ijk.max(0) + 1
    key = np.unique((ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2])
    cells = np.stack([key // (dims[1] * dims[2]), key // dims[2] % dims[1], key % dims[2]], 1)
    tree = cKDTree(xyz[cand]) if tree is None else tree
    _, j = tree.query(origin + (cells + low + 0.5) * seed)
    return np.unique(cand[j])


def _ranges(ptr: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Entry indices of the CSR rows ``rows`` (int64) with row pointers ``ptr``, row by
    row: the concatenation of ``arange(ptr[r], ptr[r + 1])``."""
    start = ptr[rows]
    length = ptr[rows + 1] - start
    return np.repeat(start - (np.cumsum(length) - length), length) + np.arange(int(length.sum()))


def _stable_order(key: np.ndarray, V: int):
    """Stable argsort of ``key`` (k,) int64 in [0, V) and the (V + 1,) int64 pointers of
    its groups (CSR rows)."""
    ptr = np.zeros(V + 1, dtype=np.int64)
    np.cumsum(np.bincount(key, minlength=V), out=ptr[1:])
    return np.argsort(key, kind="stable"), ptr


class _Flow:
    """State of the flow-constrained clustering over V voxels (see the module docstring).

    owner : (V,) int64 supervoxel per voxel, -1 while unowned
    dist : (V,) float64 distance D at which the owner took the voxel
    cx, cc, cn : (S, 3) centroid position, colour and unit normal per supervoxel

    The clustering is defined by scoring every edge against the centroids every
    iteration (module docstring, 4); :meth:`grow` gets the same result by re-scoring, each
    iteration, only the voxels whose offers can have changed since the last (those whose
    owner changed, that touch a voxel whose owner changed, or that touch a voxel of another
    supervoxel whose centroid moved), each supervoxel offering once per voxel, and by
    recomputing only the centroids that can move. Every other voxel would be offered what
    it did not take before; see tests/core/test_supervoxels_equivalence.py.
    """

    def __init__(self, xyz, rgb, nrm, seed, w_color, w_spatial, w_normal):
        self.xyz, self.rgb, self.nrm = xyz, rgb, nrm
        self.seed, self.wc, self.ws, self.wn = seed, w_color, w_spatial, w_normal
        self.owner = np.full(len(xyz), -1, dtype=np.int64)
        self.dist = np.full(len(xyz), np.inf)
        self.cx = np.zeros((0, 3))
        self.cc = np.zeros((0, 3))
        self.cn = np.zeros((0, 3))
        # Contiguous columns, for the per-supervoxel sums.
        self._cols = [np.ascontiguousarray(a[:, j]) for a in (xyz, rgb, nrm) for j in range(3)]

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
        take = np.take
        dn = 1.0 - np.abs(np.einsum("ij,ij->i", take(self.cn, s, 0), take(self.nrm, v, 0)))
        dc = np.linalg.norm(take(self.cc, s, 0) - take(self.rgb, v, 0), axis=1)
        ds = np.linalg.norm(take(self.cx, s, 0) - take(self.xyz, v, 0), axis=1)
        return self.wn * dn + self.wc * dc + (self.ws / self.seed) * ds

    def grow(self, src: np.ndarray, dst: np.ndarray, n_iter: int) -> None:
        """Expand along the directed voxel edges ``src -> dst`` for ``n_iter`` layers,
        then on until no unowned voxel touches an owned one.

        Every iteration, each voxel takes the adjacent supervoxel (other than its own)
        of smallest D when that D is below the one it holds; of equal offers, the one
        along the last of its incoming edges in ``src -> dst`` order wins.
        """
        V, S = len(self.owner), len(self.cx)
        # Edge ids by target voxel (each target's edges in their order), and for each
        # source voxel the ids of its edges.
        order, in_ptr = _stable_order(dst, V)
        e_src, e_dst = src[order], dst[order]
        del order
        out_edge, out_ptr = _stable_order(e_src, V)
        mean_in = len(e_src) / max(1, np.count_nonzero(np.diff(in_ptr)))
        # Offer edges: an owned source in another supervoxel than the target's.
        own = self.owner[e_src]
        offer = (own >= 0) & (own != self.owner[e_dst])
        del own
        x = np.flatnonzero(offer)  # this iteration's offers, by target voxel in edge order
        it = 0
        redo = None  # supervoxels whose centroid to recompute (None: all)
        while True:
            if len(x) == 0:
                # Frontier voxels are always re-scored, so there is none left; the
                # growth would go on only to recompute centroids that no longer move.
                if it >= n_iter or not offer.any():
                    return
                won = x
            else:
                v = e_dst[x]
                if it >= n_iter and not (self.owner[v] < 0).any():
                    return
                s = self.owner[e_src[x]]
                # One score per (voxel, supervoxel); the last of its edges breaks ties.
                key = v * S + s
                o = np.argsort(key, kind="stable")  # v is sorted: nearly sorted keys
                ko = key[o]
                head = np.flatnonzero(np.r_[True, ko[1:] != ko[:-1]])
                last = o[np.r_[head[1:], len(o)] - 1]
                s, v = s[last], v[last]
                d = self.distance(s, v)
                head = np.flatnonzero(np.r_[True, v[1:] != v[:-1]])  # one run per voxel
                best = np.minimum.reduceat(d, head)
                tied = d == np.repeat(best, np.diff(np.r_[head, len(v)]))
                pick = np.maximum.reduceat(np.where(tied, np.arange(len(v)), -1), head)
                take = best < self.dist[v[head]]
                won = v[head[take]]
                moved = np.zeros(S + 1, bool)  # [-1]: unowned
                moved[self.owner[won]] = True  # the losers
                self.owner[won] = s[pick[take]]
                self.dist[won] = best[take]
                moved[self.owner[won]] = True
                redo = None if redo is None else redo | moved[:-1]
                # The winners' edges, in and out, are the only offers that can change.
                e = np.concatenate([_ranges(in_ptr, won), out_edge[_ranges(out_ptr, won)]])
                own = self.owner[e_src[e]]
                offer[e] = (own >= 0) & (own != self.owner[e_dst[e]])
            redo = self._update_centroids(redo)
            it += 1
            if len(won) == 0 and not redo.any():
                return  # a fixed point: every further iteration would be this one
            # Next: the winners and their out-neighbours, and every voxel offered to by
            # a supervoxel whose centroid moved (through its members' edges when few
            # moved, else through all offers).
            act = np.zeros(V, bool)
            act[won] = True
            act[e_dst[out_edge[_ranges(out_ptr, won)]]] = True
            x = None
            if redo.sum() * 8 < S:
                members = np.flatnonzero(np.r_[False, redo][self.owner + 1])
                e = out_edge[_ranges(out_ptr, members)]
                act[e_dst[e[offer[e]]]] = True
            else:
                x = np.flatnonzero(offer)
                act[e_dst[x[redo[self.owner[e_src[x]]]]]] = True
            rows = np.flatnonzero(act)
            if x is None and len(rows) * mean_in * 4 < len(e_src):
                x = _ranges(in_ptr, rows)
                x = x[offer[x]]
            else:
                x = np.flatnonzero(offer) if x is None else x
                x = x[act[e_dst[x]]]

    def _update_centroids(self, redo=None) -> np.ndarray:
        """Recompute the centroids of the supervoxels flagged in ``redo`` ((S,) bool;
        None: all), as the means of their voxels; returns (S,) bool, the supervoxels
        whose centroid (position, colour or normal) changed, bit for bit.

        A supervoxel neither flagged here nor changed the last time keeps its voxels and
        its centroid, so recomputing it would give it back unchanged (the normal's sign
        alignment is against the same reference): flagging what changed last is enough.
        """
        S = len(self.cx)
        if redo is None:
            redo = np.ones(S, bool)
        owned = np.flatnonzero(np.r_[False, redo][self.owner + 1])
        grp = self.owner[owned]
        count = np.bincount(grp, minlength=S).astype(np.float64)
        live = redo & (count > 0)  # an emptied supervoxel keeps its (now unused) centroid
        old = np.hstack([self.cx, self.cc, self.cn])
        sums = [np.bincount(grp, weights=np.take(c, owned), minlength=S) for c in self._cols[:6]]
        mean = np.stack(sums, 1) / np.maximum(count, 1)[:, None]
        self.cx[live] = mean[live, :3]
        self.cc[live] = mean[live, 3:]
        # As _aligned_normal(nrm[owned], grp, cn), column by column.
        flip = np.einsum("ij,ij->i", np.take(self.nrm, owned, 0), np.take(self.cn, grp, 0)) < 0
        sign = np.where(flip, -1.0, 1.0)
        acc = np.stack([np.bincount(grp, weights=np.take(c, owned) * sign, minlength=S) for c in self._cols[6:]], 1)
        length = np.linalg.norm(acc, axis=1)
        ok = redo & (length > 1e-12)  # a vanishing sum keeps its normal
        self.cn[ok] = acc[ok] / length[ok, None]
        return (np.hstack([self.cx, self.cc, self.cn]) != old).any(1)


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
    voxel: float = SV_VOXEL,
    seed: float = SV_SEED,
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

    vox, keys, strides, first = _voxelise(v, voxel)
    V = len(keys)
    count = np.bincount(vox, minlength=V).astype(np.float64)
    xyz = _group_mean(v, vox, count)
    rgb = _group_mean(col, vox, count)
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
    seeds = _grid_seeds(xyz, np.arange(V), origin, seed, tree)
    near = tree.query_ball_point(xyz[seeds], r=0.5 * seed, return_length=True)
    seeds = seeds[near > min_voxels]
    if len(seeds):
        seeds = _shift_to_low_gradient(seeds, edges, src, dst, flow, V)
        flow.add_seeds(seeds)
    n_iter = int(1.8 * seed / voxel)
    flow.grow(src, dst, n_iter)
    _cover_unowned(flow, edges, origin, min_voxels, n_iter)

    # Compact the ids (supervoxels whose voxels were all stolen vanish).
    present = np.bincount(flow.owner + 1, minlength=len(flow.cx) + 1) > 0
    used = np.flatnonzero(present) - 1
    sv_of_voxel = (np.cumsum(present) - 1)[flow.owner + 1]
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
    take = np.take
    g = flow.wc * np.linalg.norm(take(flow.rgb, a, 0) - take(flow.rgb, b, 0), axis=1) + flow.wn * (
        1.0 - np.abs(np.einsum("ij,ij->i", take(flow.nrm, a, 0), take(flow.nrm, b, 0)))
    )
    deg = np.bincount(src, minlength=V)
    grad = np.bincount(src, weights=np.concatenate([g, g]), minlength=V)
    grad = np.where(deg > 0, grad / np.maximum(deg, 1), np.inf)
    adj = sparse.csr_matrix((np.ones(len(src), np.float32), (src, dst)), shape=(V, V)) + sparse.identity(
        V, dtype=np.float32, format="csr"
    )
    reach = (adj[seeds] @ adj).tocsr()  # each row holds its seed: never empty
    g = grad[reach.indices]
    head = reach.indptr[:-1]
    low = np.repeat(np.minimum.reduceat(g, head), np.diff(reach.indptr))
    # The first voxel of lowest gradient in each row's stored order.
    pick = np.minimum.reduceat(np.where(g == low, np.arange(len(g)), len(g)), head)
    return np.unique(reach.indices[pick])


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
