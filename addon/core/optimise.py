"""Propagate the seeds of change along same-mask edges: l0 cut pursuit (paper §3.3, eq. 1-3).

The energy over a piecewise-constant labelling ``x`` (one distribution over
{changed, unchanged} per supervoxel) is

    F(x) = sum_v w_v KL_s(y_v, x_v) + lam * sum_{(u,v) in E} e_uv [x_u != x_v]

with ``y_v = (0.8, 0.2)`` for a supervoxel holding seed points and ``(0.5, 0.5)``
otherwise, ``KL_s`` the smoothed Kullback-Leibler divergence of ``pycut_pursuit``, ``w_v``
the node weights and ``e_uv`` the edge weights (1 on same-mask edges for the paper's
method). ``pycut_pursuit.cp_d0_dist`` minimises it greedily and returns a partition of
the supervoxels into components; with KL fidelity each component's value is the
node-weighted mean of its members' ``y``, i.e. ``0.5 + 0.3 * share`` where ``share`` is
the component's node-weighted share of seeded supervoxels.

How "changed" is decided (DESIGN.md §7): a component is changed when its seed share is
at least ``min_seed_share`` (``DEFAULT_MIN_SEED_SHARE``). The plain rule ``value > 0.5`` is wrong twice
over: the big background component keeps a handful of seeds the solver did not split off
(value 0.504 .. 0.508) and would be all "changed"; and one noisy seed that the solver
leaves inside a floor-sized same-mask region would flood the floor. With the share rule
the solver's partition says *which* supervoxels belong together and the seeds say
*whether* that group changed: one seed can complete a run of up to 1/share supervoxels
(5 at 0.2, 10 at 0.1), never a floor of hundreds; a floor only floods if that share of it
is seeded.

Scale of ``lam``: node weights (e.g. points per supervoxel) are divided by their mean, so
scaling them all (a denser scan) changes nothing and ``lam`` is measured against the
fidelity of one average supervoxel; each connected component of the weighted graph is
solved on its own, so unrelated parts of the scene (a bigger room, more supervoxels
elsewhere) do not change the result for an object. Landmarks with the default unary and
smoothing, measured at lam 0.15 and share 0.2 (the solver's defaults until issue 27): an
isolated seed supervoxel pays 0.19 for joining a large unseeded component;
a seeded and an unseeded supervoxel pay 0.10 for merging; a seed patch of n supervoxels
with seed share t pays about ``n * 0.036`` (t = 0.25) .. ``n * 0.050`` (t = 0.5) for staying
in one component with the rest of its region. So with ``lam = 0.15`` a lone seed with two
or more same-mask edges goes with its region (whose share decides: noise on a floor is
removed, a small object completed), while a seed patch is completed over its region only
if ``0.15 * (boundary edges)`` exceeds that mixing cost: small objects (tens of
supervoxels) are completed, large ones keep their seeded part. Larger ``lam`` completes
larger objects but also lets a few same-mask edges that bleed from an object onto the
floor pull the object's seeds into the floor's component, where they are lost. Measured
on a synthetic 40 x 40 floor with objects of 36, 100 and 225 supervoxels (30 % or 60 %
seeded, 20 runs): lam = 0.15 completed 20 of the 60 objects (14 when 5 % of the
object-floor edges bleed) and lost none (3 lost at 10 % bleeding); lam = 0.2 completed
27 but lost 7 at 5 %; lam = 0.1 never completed nor lost one. The cut depends on the
supervoxel size through the boundary length in edges, so ``lam`` goes with the VCCS seed
resolution (0.1 m). The defaults now are the run's (``DetectParams`` names these constants:
one definition): ``lam`` 0.3, ``min_seed_share`` 0.1, tuned on reconstructed scans
where seeds are kept (``keep_seeds``) and masks follow rounded creases (DESIGN.md §4);
with them ``sam-depth``'s AP@0.25 on the tuning seed rose (57.6 -> 62.6), so no floor
was flooded there.

``pycut_pursuit`` 0.1.4 facts this module relies on (checked against its source and by
tests): Y is D x V, Fortran order; the graph is a forward star listing each undirected
edge once (listing both directions doubles its weight); component ids are uint16 and the
library calls ``exit()`` past 65535 components, so one connected component may hold at
most 65534 supervoxels (a larger one -- about 650 m² of floor and walls in one same-mask
region -- is cut into pieces along a breadth-first order, see :func:`_split_large`); its
k-means initialisation compares cross-entropies with the
centroid first, which ties exactly on the uniform (0.5, 0.5) row and then lets a seed
centroid swallow every unseeded supervoxel (a chain of 10 with one seed in the middle was
never split, even at lam = 0.001): unseeded rows are offset by 1e-6 to break that tie (the
decision uses the exact seed share, so nothing else moves). With unequal node weights its
3 default k-means++ draws still often all miss the seeds and the component is never split
(on 300 random 7-node graphs, 15 ended > 10 % above the exhaustive l0 optimum); 10 draws
leave 1 of 300 (289 exactly optimal).

Rare seeds: on a real room the first split problem is the whole floor-and-walls region
with a few per cent of seeded supervoxels, and the draws behave like uniform picks of the
initial centres: on a 1862-supervoxel region with 2.5 % seeds, 10 draws never split the
seeds off (even at lam = 0.001: the object was lost), 30 did. Raising the draws until a
miss is unlikely costs seconds on big scans (3000 draws x 20k supervoxels), so instead the
split problems are capped at ``_MAX_SPLIT_SIZE`` supervoxels (``max_split_size``): seeds
cluster in space, so the chunk holding an object's seeds has a far higher seed share, and
100 draws per chunk cost about as much as 100 draws over the region once. The artificial
cuts between chunks are undone by cut pursuit's merge step (measured on that region: the
same partition as with 30+ whole-region draws; chunks of 1000 failed again).

Objects the greedy split misses (``refine``): cut pursuit splits a component by moving
each supervoxel towards the side its own unary prefers. An unseeded supervoxel (0.5)
always prefers the *unchanged* side of a component whose value is above 0.5, so a large
object with a modest seed share (a bed moved 14 cm in its own plane: 148 of its 591
supervoxels seeded, along its leading and trailing sides) is split into "its seeds" and
"the rest of it, with the floor", although "the bed against the floor" has the lower
energy whenever few same-mask edges hold the bed to the floor (4 did, on the tuning seed).
The greedy step never proposes that partition. The refinement proposes it: every
component the solver left unchanged though it holds seeds gets one exact two-label
min-cut of the same energy restricted to two values (the binary model of
:func:`_binary_costs`, cross-checked against PyMaxflow in ``tests/core/test_optimise.py``,
whose "changed" value is set so that a group is changed exactly when its seed
share reaches ``min_seed_share``). The parts it labels changed become components of their
own; a seed-free or changed component is never touched, and a floor of noise seeds stays
unchanged (its share is below the threshold, so the binary model keeps it whole).

Floods (``trim_share``): the opposite failure. An added cabinet (101 of its 105
supervoxels seeded) whose depth masks bleed over the floor and two walls through 19
same-mask edges ends up in one component of 785 supervoxels with seed share 0.13, above
``min_seed_share`` = 0.1, so the whole floor was "changed" (sensor tier, seed 2: one
object of 8862 vertices, the cabinet's IoU 0.10). Near ``min_seed_share`` the "changed"
value is barely above 0.5, so an unseeded supervoxel pays almost nothing to be called
changed, and the energy cannot tell a flood from an object completed by its masks. The
trim asks again with a stricter threshold: every changed component whose seed share is
below ``trim_share`` gets one exact two-label min-cut of the binary model set at
``trim_share`` (an unseeded supervoxel then pays ``KL(0.5 || c)`` to stay changed, with c
= 0.62 against 0.56 at ``min_seed_share`` 0.1). The side it labels unchanged leaves the
component (each connected part a component of its own, decided by its own share). A flood
is held to the object by a contact line of few edges and leaves (the cabinet: 680 flooded
supervoxels down to 1); the unseeded part of one object is held by the many same-mask
edges inside it and stays (a bed moved in its own plane, 18 % of it seeded along two
sides, stays whole). The rule has a limit: at ``trim_share`` = 0.3 the same bed in the
other scan (25 % seeded, in one region with the floor) loses most of itself, so the
default is 0.2 (tests, DESIGN.md §8).

Enclosed regions (:func:`fill_enclaves`): the solver gives each component one value, the
mean of its members' unary, so an unseeded region of an object joins that object's seeds
only if the cut edges it saves outweigh the dilution of their value. A chair whose legs
and back were seeded but whose seat was not (the rescan's seat lies where the depth
comparison sees no change) keeps its seat as a component of its own at 0.5, although
every edge leaving the seat goes to the changed chair: nothing in the graph ties it to
the unchanged rest of the scene. Such a region is filled after the solve when the masks
hold it to its enclosure (at least ``ENCLAVE_HELD_SHARE`` of the edges enclosing it lie
in one mask) and it is small (at most ``ENCLAVE_MAX_SUPERVOXELS``): the background of a
room is one connected region of thousands of supervoxels, but changed supervoxels can
cut large parts of a scan off from it (with neither test, a region of 2871 supervoxels was
filled in one benchmark pair), so the size is capped (DESIGN.md §8: 60 supervoxels,
about 0.6 m² at the 10 cm VCCS seed resolution, chosen on the tuning seeds; 30 gained
less AP@0.25, 100 lost an object on one of them).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .errors import InputError
from .params import default

#: Potts weight of a same-mask edge, in units of one average supervoxel's fidelity
#: (the run's ``lam``: taken from :class:`~.params.DetectParams`, like the others below).
DEFAULT_LAM = default("lam")
#: Smoothing of the KL loss (``loss`` argument of cp_d0_dist, 0 < s < 1).
DEFAULT_SMOOTHING = 0.01
#: A component is changed when at least this node-weighted share of it is seeded (the
#: run's ``min_seed_share``).
DEFAULT_MIN_SEED_SHARE = default("min_seed_share")
#: P(changed) of a seeded supervoxel (the paper's 0.8; the run's ``unary_seed``).
DEFAULT_UNARY_SEED = default("unary_seed")
#: Largest connected component cp_d0_dist can take (uint16 component ids).
MAX_COMPONENT_SIZE = 65534
#: Offset of the unseeded row away from the exact 0.5 tie (see the module docstring).
_TIE_BREAK = 1e-6
#: k-means++ draws per split problem (library default 3) and the largest split problem
#: (library default: the whole component). See "Rare seeds" in the module docstring.
_KMPP_INITS = 100
_MAX_SPLIT_SIZE = 256
#: Largest unchanged region (supervoxels) that :func:`fill_enclaves` fills (the run's
#: ``enclave_max_supervoxels``).
ENCLAVE_MAX_SUPERVOXELS = default("enclave_max_supervoxels")
#: Share of a region's enclosing edges the masks must hold for it to be filled.
ENCLAVE_HELD_SHARE = 0.5


@dataclass(frozen=True)
class OptimisationResult:
    """Outcome of :func:`optimise_changes`.

    Attributes
    ----------
    changed : (S,) bool
        Supervoxel labelled changed.
    value : (S,) float64
        P(changed) of the supervoxel's component: the node-weighted mean of its members'
        unary, ``0.5 + (p - 0.5) * seed_share`` (the solver's component value).
    component : (S,) int64
        Component id, 0 .. n_components-1; supervoxels without a weighted edge are
        components of their own.
    seed_share : (S,) float64 in [0, 1]
        Node-weighted share of seeded supervoxels in the supervoxel's component.
    split_regions : tuple of int
        Sizes (supervoxels) of the connected regions too large for the solver that were
        cut into pieces of at most ``MAX_COMPONENT_SIZE`` (empty when none was).
    enclosed : (S,) bool or None
        Supervoxels :func:`fill_enclaves` added to ``changed`` (None: not run).
    """

    changed: np.ndarray
    value: np.ndarray
    component: np.ndarray
    seed_share: np.ndarray
    split_regions: tuple = ()
    enclosed: Optional[np.ndarray] = None


@dataclass(frozen=True)
class _Problem:
    seeded: np.ndarray  # (S,) bool
    edges: np.ndarray  # (E', 2) int64, i < j, unique, weight > 0
    weights: np.ndarray  # (E',) float64, lam * edge weight
    node_w: np.ndarray  # (S,) float64, mean 1
    p: float  # P(changed) of a seeded supervoxel


def _prepare(seeded, edges, edge_weights, node_weights, lam, unary, smoothing, min_seed_share) -> _Problem:
    """Validate and normalise the inputs shared by both solvers."""
    seeded = np.asarray(seeded)
    if seeded.ndim != 1 or seeded.dtype != bool:
        raise ValueError(f"seeded must be a (S,) bool array, got {seeded.dtype} {seeded.shape}")
    S = len(seeded)
    edges = np.asarray(edges)
    if edges.ndim != 2 or edges.shape[1] != 2:
        raise ValueError(f"edges must be (E, 2), got {edges.shape}")
    edges = edges.astype(np.int64, copy=False)
    edge_weights = np.asarray(edge_weights, dtype=np.float64)
    if edge_weights.shape != (len(edges),):
        raise ValueError(f"edge_weights must be ({len(edges)},), got {edge_weights.shape}")
    if len(edges) and (edges.min() < 0 or edges.max() >= S):
        raise ValueError(f"edges index supervoxels outside [0, {S})")
    if not np.all(np.isfinite(edge_weights)) or (edge_weights < 0).any():
        raise ValueError("edge_weights must be finite and >= 0")
    if node_weights is None:
        node_w = np.ones(S)
    else:
        node_w = np.asarray(node_weights, dtype=np.float64)
        if node_w.shape != (S,):
            raise ValueError(f"node_weights must be ({S},), got {node_w.shape}")
        if not np.all(np.isfinite(node_w)) or (node_w <= 0).any():
            raise ValueError("node_weights must be finite and > 0")
        node_w = node_w / node_w.mean()
    # User-facing parameters (they come from the CLI / UI): InputError, one clear line.
    if not (np.isfinite(lam) and lam > 0):
        raise InputError(None, f"lambda (Potts weight) must be positive, got {lam}")
    p, q = (float(u) for u in unary)
    if not (0.5 < p < 1.0 and abs(p + q - 1.0) < 1e-9):
        raise InputError(None, f"unary must be (p, 1 - p) with 0.5 < p < 1, got {tuple(unary)}")
    if not 0.0 < smoothing < 1.0:
        raise InputError(None, f"KL smoothing must lie in (0, 1), got {smoothing}")
    if not 0.0 < min_seed_share <= 1.0:
        raise InputError(None, f"min seed share must lie in (0, 1], got {min_seed_share}")

    keep = (edge_weights > 0) & (edges[:, 0] != edges[:, 1])
    e = np.sort(edges[keep], axis=1)
    w = lam * edge_weights[keep]
    # One undirected edge per pair: (i, j) and (j, i) listed by the caller are the same
    # edge, and the solver would count it twice. Keep the largest weight.
    order = np.lexsort((-w, e[:, 1], e[:, 0]))
    e, w = e[order], w[order]
    first = np.r_[True, (e[1:] != e[:-1]).any(axis=1)] if len(e) else np.zeros(0, bool)
    return _Problem(seeded, e[first], w[first], node_w, p)


def _split_large(graph, cc: np.ndarray, limit: int):
    """Cut every connected component larger than ``limit`` into pieces of at most ``limit``.

    A piece is a run of a breadth-first order started at a pseudo-peripheral node (the
    last node of a first breadth-first pass), so pieces are bands of the region, cut
    across it on the shortest boundary a level structure offers; the edges between
    pieces are dropped, i.e. the pieces' boundaries become component boundaries (a change
    straddling one is decided on each side by its own seed share). A band may fall apart
    into several connected parts; those are components of their own.

    Returns
    -------
    (graph, cc, sizes of the regions that were cut); graph and cc unchanged when none was.
    """
    from scipy.sparse.csgraph import breadth_first_order

    sizes = np.bincount(cc)
    big = np.flatnonzero(sizes > limit)
    if not len(big):
        return graph, cc, ()
    piece = np.zeros(len(cc), dtype=np.int64)  # (S,) piece id inside its region
    csr = graph.tocsr()
    for b in big:
        start = int(np.flatnonzero(cc == b)[0])
        far = int(breadth_first_order(csr, start, directed=False, return_predecessors=False)[-1])
        order = breadth_first_order(csr, far, directed=False, return_predecessors=False)
        n_pieces = -(-len(order) // limit)
        piece[order] = np.arange(len(order)) * n_pieces // len(order) + 1
    coo = graph.tocoo()
    keep = piece[coo.row] == piece[coo.col]
    graph = coo_matrix((coo.data[keep], (coo.row[keep], coo.col[keep])), shape=graph.shape)
    _, cc = connected_components(graph, directed=False)
    return graph, cc, tuple(int(sizes[b]) for b in big)


def _components_summary(
    component: np.ndarray, prob: _Problem, min_seed_share: float, split_regions: tuple = (), keep_seeds: bool = False
) -> OptimisationResult:
    n = int(component.max()) + 1 if len(component) else 0
    mass = np.bincount(component, weights=prob.node_w, minlength=n)
    seed_mass = np.bincount(component, weights=prob.node_w * prob.seeded, minlength=n)
    share = (seed_mass / mass)[component]
    # Tolerance: a share of exactly min_seed_share (e.g. 1 seed in 10) must not fall on
    # either side by rounding of the weight sums.
    changed = share >= min_seed_share - 1e-12
    value = 0.5 + (prob.p - 0.5) * share
    if keep_seeds:  # propagation adds to the seeds, never takes them away
        changed = changed | prob.seeded
        value = np.where(prob.seeded, np.maximum(value, prob.p), value)
    return OptimisationResult(changed, value, component.astype(np.int64), share, split_regions)


def optimise_changes(
    seeded: np.ndarray,
    edges: np.ndarray,
    edge_weights: np.ndarray,
    node_weights: Optional[np.ndarray] = None,
    lam: float = DEFAULT_LAM,
    unary: Sequence[float] = (DEFAULT_UNARY_SEED, 1 - DEFAULT_UNARY_SEED),
    smoothing: float = DEFAULT_SMOOTHING,
    min_seed_share: float = DEFAULT_MIN_SEED_SHARE,
    keep_seeds: bool = False,
    refine: bool = False,
    trim_share: float = 0.0,
    log=None,
) -> OptimisationResult:
    """Label supervoxels changed / unchanged by l0 cut pursuit with KL fidelity.

    The numbers default to the run's (:class:`~.params.DetectParams` names the same
    constants); the switches ``keep_seeds``, ``refine`` and ``trim_share`` are off here,
    the bare solver, and a run turns them on (its ``keep_seeds``, ``refine_cut``,
    ``trim_share``).

    Parameters
    ----------
    seeded : (S,) bool
        Supervoxel holds seed points (initial detections).
    edges : (E, 2) int
        Supervoxel adjacency; each pair once (a pair listed in both orientations is one
        edge; the larger weight is kept).
    edge_weights : (E,) float >= 0
        Per-edge factor; the solver's Potts weight is ``lam * edge_weights``. For the
        paper's method pass ``same_mask_edges(...).astype(float)``; for the photo
        baseline ``photo_weights(...)``. Edges of weight 0 are not given to the solver.
    node_weights : (S,) float > 0, optional
        E.g. points per supervoxel; divided by their mean (see module docstring).
        Default: all 1.
    lam : float > 0
        Potts weight, in units of one average supervoxel's fidelity.
    unary : (p, 1 - p)
        P(changed), P(unchanged) of a seeded supervoxel (unseeded: 0.5, 0.5).
    smoothing : float in (0, 1)
        KL smoothing ``s`` of cp_d0_dist.
    min_seed_share : float in (0, 1]
        Decision rule: a component is changed when at least this node-weighted share of it
        is seeded. A seed-free component is never changed.
    keep_seeds : bool
        Seeded supervoxels stay changed whatever their component's share (their value is
        then at least ``p``): the masks decide only which *unseeded* supervoxels join the
        seeds. Without it, a seeded object whose masks bleed into a large region is
        absorbed by it and lost (see "Real reconstructions" below).
    refine : bool
        After cut pursuit, every component it left unchanged although it holds seeds gets
        one exact two-label min-cut of its own (:func:`binary_min_cut` on the binary
        model of :func:`_binary_costs`); the parts it labels changed become components of their
        own. See "Objects the greedy split misses" in the module docstring.
    trim_share : float in [0, 1)
        Every changed component whose seed share is below it gets one exact two-label
        min-cut at this threshold and loses the side labelled unchanged (a flood through
        bleeding masks). See "Floods" in the module docstring. At or below
        ``min_seed_share`` (0 included) no changed component is below it: off.
    log : callable(str), optional
        Told when a connected region is too large for the solver and is cut into pieces.

    Returns
    -------
    OptimisationResult
        20k supervoxels / 100k edges: ~0.1 s.
    """
    from pycut_pursuit.cp_d0_dist import cp_d0_dist  # compiled extension: import on use

    prob = _prepare(seeded, edges, edge_weights, node_weights, lam, unary, smoothing, min_seed_share)
    S = len(prob.seeded)
    component = np.empty(S, dtype=np.int64)
    if S == 0:
        return _components_summary(component, prob, min_seed_share, keep_seeds=keep_seeds)

    graph = coo_matrix((np.ones(len(prob.edges)), (prob.edges[:, 0], prob.edges[:, 1])), shape=(S, S))
    _, cc = connected_components(graph, directed=False)
    graph, cc, split = _split_large(graph, cc, MAX_COMPONENT_SIZE)
    if split:
        # Only the edges inside pieces are left for the solver.
        inside = cc[prob.edges[:, 0]] == cc[prob.edges[:, 1]]
        prob = dataclasses.replace(prob, edges=prob.edges[inside], weights=prob.weights[inside])
        if log is not None:
            log(
                f"optimise: {len(split)} same-mask region(s) of {', '.join(map(str, split))} "
                f"supervoxels exceed the solver's {MAX_COMPONENT_SIZE}; cut into pieces "
                f"of at most {MAX_COMPONENT_SIZE}"
            )
    n_cc = int(cc.max()) + 1
    sizes = np.bincount(cc, minlength=n_cc)

    # Renumber supervoxels so that each connected component is a contiguous block; then
    # every block's forward star is a slice of one global forward star.
    perm = np.argsort(cc, kind="stable")  # new index -> old index
    rank = np.empty(S, dtype=np.int64)
    rank[perm] = np.arange(S)  # old index -> new index
    src, dst = rank[prob.edges[:, 0]], rank[prob.edges[:, 1]]
    swap = src > dst  # source = smaller new index
    src, dst = np.where(swap, dst, src), np.where(swap, src, dst)
    order = np.argsort(src, kind="stable")
    src, dst, w = src[order], dst[order], prob.weights[order]
    first_edge = np.searchsorted(src, np.arange(S + 1))
    block_start = np.r_[0, np.cumsum(sizes)]

    y0 = np.where(prob.seeded[perm], prob.p, 0.5 - _TIE_BREAK)
    y = np.asfortranarray(np.stack([y0, 1.0 - y0]))
    node_w = prob.node_w[perm]
    comp_new = np.empty(S, dtype=np.int64)
    next_id = 0
    for b in range(n_cc):
        lo, hi = block_start[b], block_start[b + 1]
        seeds_in_block = int(prob.seeded[perm[lo:hi]].sum())
        if hi - lo == 1 or seeds_in_block == 0:
            # A lone supervoxel, or a region with no seed: the optimum is one constant
            # component (nothing to split off), and it is unchanged.
            comp_new[lo:hi] = next_id
            next_id += 1
            continue
        e_lo, e_hi = first_edge[lo], first_edge[hi]
        comp, _ = cp_d0_dist(
            smoothing,
            y[:, lo:hi],
            (first_edge[lo : hi + 1] - e_lo).astype(np.uint32),
            (dst[e_lo:e_hi] - lo).astype(np.uint32),
            w[e_lo:e_hi],
            vert_weights=np.ascontiguousarray(node_w[lo:hi]),
            verbose=False,
            # One thread and no balanced split: the same partition on any machine.
            max_num_threads=1,
            balance_parallel_split=False,
            kmpp_init_num=_KMPP_INITS,
            max_split_size=_MAX_SPLIT_SIZE,
        )
        comp_new[lo:hi] = comp.astype(np.int64) + next_id
        next_id += int(comp.max()) + 1
    component[perm] = comp_new
    if refine:
        component = _refine_by_binary_cut(component, prob, smoothing, min_seed_share)
    component = _trim_floods(component, prob, smoothing, min_seed_share, trim_share)
    return _components_summary(component, prob, min_seed_share, split, keep_seeds=keep_seeds)


def _component_shares(component: np.ndarray, prob: _Problem):
    """Per component: node-weighted seed share, seed mass and supervoxel count; (n,) each."""
    n = int(component.max()) + 1
    mass = np.bincount(component, weights=prob.node_w, minlength=n)
    seed_mass = np.bincount(component, weights=prob.node_w * prob.seeded, minlength=n)
    return seed_mass / mass, seed_mass, np.bincount(component, minlength=n)


def _cut_components(
    component: np.ndarray, prob: _Problem, todo: np.ndarray, cost_a: np.ndarray, cost_c: np.ndarray, moving_side: bool
) -> np.ndarray:
    """One exact two-label min-cut (:func:`binary_min_cut`) inside each component of
    ``todo``, on the edges inside it. The supervoxels the cut puts on ``moving_side``
    (True: changed) leave their component, each connected part of them a component of
    its own; a cut that puts all or none of a component there changes nothing.
    Returns the new (S,) component ids."""
    n = int(component.max()) + 1
    size = np.bincount(component, minlength=n)
    e = prob.edges
    inside = component[e[:, 0]] == component[e[:, 1]]
    e, w = e[inside], prob.weights[inside]
    # Group nodes and inside edges by component once; each todo component is a slice.
    node_order = np.argsort(component, kind="stable")
    node_start = np.r_[0, np.cumsum(size)]
    edge_order = np.argsort(component[e[:, 0]], kind="stable")
    edge_start = np.r_[0, np.cumsum(np.bincount(component[e[:, 0]], minlength=n))]
    out = component.copy()
    next_id = n
    for c in todo:
        nodes = node_order[node_start[c] : node_start[c + 1]]  # sorted (stable argsort)
        sel = edge_order[edge_start[c] : edge_start[c + 1]]
        ec = np.searchsorted(nodes, e[sel])  # local node indices
        moving = binary_min_cut(cost_a[nodes], cost_c[nodes], ec, w[sel]) == moving_side
        if moving.all() or not moving.any():
            continue
        both = moving[ec].all(axis=1)
        g = coo_matrix((np.ones(int(both.sum())), (ec[both, 0], ec[both, 1])), shape=(len(nodes), len(nodes)))
        _, parts = connected_components(g, directed=False)
        ids, parts = np.unique(parts[moving], return_inverse=True)
        out[nodes[moving]] = parts + next_id
        next_id += len(ids)
    return out


def _refine_by_binary_cut(component: np.ndarray, prob: _Problem, smoothing: float, min_seed_share: float) -> np.ndarray:
    """Give every component the greedy solver left unchanged, though seeded, one exact
    two-label min-cut of its own (see "Objects the greedy split misses" in the module
    docstring). Returns the new (S,) component ids: each connected part the cut labels
    changed becomes a component of its own; everything else keeps its component.
    """
    share, seed_mass, size = _component_shares(component, prob)
    todo = np.flatnonzero((seed_mass > 0) & (share < min_seed_share - 1e-12) & (size > 1))
    if not len(todo):
        return component
    cost_a, cost_c = _binary_costs(prob, smoothing, min_seed_share)
    return _cut_components(component, prob, todo, cost_a, cost_c, moving_side=True)


def _trim_floods(
    component: np.ndarray, prob: _Problem, smoothing: float, min_seed_share: float, trim_share: float
) -> np.ndarray:
    """Cut the flood off every changed component whose seed share is below
    ``trim_share`` (see "Floods" in the module docstring): one exact two-label min-cut of
    the binary model set at ``trim_share``; the supervoxels it labels unchanged leave,
    each connected part of them a component of its own. Returns the new (S,) ids."""
    if not 0.0 <= trim_share < 1.0:
        raise InputError(None, f"trim share must lie in [0, 1), got {trim_share}")
    if trim_share <= min_seed_share:  # every changed component is above it: nothing to do
        return component
    share, _, size = _component_shares(component, prob)
    todo = np.flatnonzero((share >= min_seed_share - 1e-12) & (share < trim_share) & (size > 1))
    if not len(todo):
        return component
    cost_a, cost_c = _binary_costs(prob, smoothing, trim_share)
    return _cut_components(component, prob, todo, cost_a, cost_c, moving_side=False)


def binary_min_cut(
    cost_a: np.ndarray, cost_c: np.ndarray, edges: np.ndarray, weights: np.ndarray, scale: float = 1e4
) -> np.ndarray:
    """Exact minimiser of a two-label energy with a Potts term, by one s-t min-cut.

    ``E(x) = sum_v [x_v ? cost_c : cost_a]_v + sum_(u,v) weights_uv [x_u != x_v]``.
    Solved with scipy's maximum flow (Dinic), which takes integer capacities: costs and
    weights are rounded to ``1 / scale`` (one ten-thousandth of an average supervoxel's
    fidelity by default), so ties closer than that may fall either way.

    Parameters
    ----------
    cost_a, cost_c : (n,) float >= 0
        Cost of each node taking label a (False) or c (True).
    edges : (E, 2) int
        Node pairs, indices into [0, n); each undirected edge once.
    weights : (E,) float >= 0
        Potts weight of each edge.

    Returns
    -------
    (n,) bool: True where the optimal labelling is c.
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import breadth_first_order, maximum_flow

    n = len(cost_a)
    # Only the difference of the two terminal costs matters for the cut.
    d = np.rint((np.asarray(cost_c, float) - np.asarray(cost_a, float)) * scale).astype(np.int64)
    wi = np.rint(np.asarray(weights, float) * scale).astype(np.int64)
    src, snk = n, n + 1
    to_c = d < 0  # node prefers c: a source -> node edge
    nodes = np.arange(n)
    rows = np.r_[edges[:, 0], edges[:, 1], np.full(int(to_c.sum()), src), nodes[~to_c]]
    cols = np.r_[edges[:, 1], edges[:, 0], nodes[to_c], np.full(int((~to_c).sum()), snk)]
    caps = np.r_[wi, wi, -d[to_c], d[~to_c]]
    keep = caps > 0
    if caps.max(initial=0) >= 2**31:
        raise ValueError("binary_min_cut: a capacity overflows int32; lower the scale")
    graph = csr_matrix((caps[keep].astype(np.int32), (rows[keep], cols[keep])), shape=(n + 2, n + 2))
    graph.sum_duplicates()
    flow = maximum_flow(graph, src, snk, method="dinic").flow
    residual = (graph - flow).tocsr()
    residual.data[residual.data < 0] = 0
    residual.eliminate_zeros()
    reach = breadth_first_order(residual, src, directed=True, return_predecessors=False)
    # The source side is label c: a node that prefers c and ends on the sink side has its
    # source edge cut and pays cost_a - cost_c; one that prefers a pays on its sink edge.
    is_c = np.zeros(n + 2, dtype=bool)
    is_c[reach] = True
    return is_c[:n]


def _changed_reference(p: float, smoothing: float, min_seed_share: float) -> float:
    """P(changed) ``c1`` of the binary model's "changed" label.

    The binary model labels every supervoxel with one of two fixed values, a = (0.5, 0.5)
    and c; after smoothing, c becomes (0.5 + delta, 0.5 - delta). For a group of
    supervoxels with seed share t held in one label, c is cheaper than a exactly when
    t > g(delta) (the two cross-entropies against the group's mean cross there). delta is
    chosen so that g(delta) = min_seed_share: the binary model then decides such a group
    the way :func:`optimise_changes` decides a component.
    """
    s = smoothing
    beta = (1.0 - s) * (p - 0.5)  # smoothed seeded row: 0.5 + beta

    def g(d):
        return -0.5 * np.log1p(-4 * d * d) / (beta * np.log((1 + 2 * d) / (1 - 2 * d)))

    lo, hi = 1e-9, (1.0 - s) / 2 - 1e-12  # smoothed c stays inside the simplex
    if not g(hi) > min_seed_share:
        raise InputError(None, f"min seed share {min_seed_share} is out of reach of the binary model with unary p={p}")
    for _ in range(100):  # g is increasing in delta
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if g(mid) < min_seed_share else (lo, mid)
    return 0.5 + (0.5 * (lo + hi)) / (1.0 - s)  # un-smooth: c1 = 0.5 + delta / (1 - s)


def _kl_smoothed(y1: np.ndarray, x1: float, s: float) -> np.ndarray:
    """KL_s(y, x) for 2-class rows given by their first entry; (n,) float64."""
    yh = np.stack([s / 2 + (1 - s) * y1, s / 2 + (1 - s) * (1 - y1)])
    xh = np.array([s / 2 + (1 - s) * x1, s / 2 + (1 - s) * (1 - x1)])[:, None]
    return np.sum(yh * (np.log(yh) - np.log(xh)), axis=0)


def _binary_costs(prob: _Problem, smoothing: float, min_seed_share: float):
    """Per supervoxel, the binary model's fidelity as "unchanged" (value 0.5) and as
    "changed" (:func:`_changed_reference`): two (S,) float64 arrays."""
    c1 = _changed_reference(prob.p, smoothing, min_seed_share)
    y1 = np.where(prob.seeded, prob.p, 0.5)
    return (prob.node_w * _kl_smoothed(y1, 0.5, smoothing), prob.node_w * _kl_smoothed(y1, c1, smoothing))


def fill_enclaves(
    changed: np.ndarray,
    edges: np.ndarray,
    held: np.ndarray,
    max_supervoxels: int = ENCLAVE_MAX_SUPERVOXELS,
    min_held_share: float = ENCLAVE_HELD_SHARE,
) -> np.ndarray:
    """Unchanged regions that changed supervoxels enclose and the masks hold to them.

    A region is a connected set of unchanged supervoxels (over every adjacency edge,
    whatever the masks say) that no adjacency edge joins to another unchanged
    supervoxel; it is enclosed when at least one edge leaves it (all of them then go to
    changed supervoxels). It is filled when it holds at most ``max_supervoxels`` and
    at least ``min_held_share`` of its leaving edges are ``held`` (see the module
    docstring, "Enclosed regions").

    Parameters
    ----------
    changed : (S,) bool
        Supervoxels labelled changed.
    edges : (E, 2) int
        Supervoxel adjacency.
    held : (E,) bool
        Edge whose two supervoxels the masks put in one mask.
    max_supervoxels : int >= 1
    min_held_share : float in [0, 1]

    Returns
    -------
    (S,) bool
        The unchanged supervoxels to label changed (False wherever ``changed``).
    """
    changed = np.asarray(changed, dtype=bool)
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    held = np.asarray(held, dtype=bool)
    S = len(changed)
    if held.shape != (len(edges),):
        raise ValueError(f"held must be ({len(edges)},), got {held.shape}")
    if len(edges) and (edges.min() < 0 or edges.max() >= S):
        raise ValueError(f"edges index supervoxels outside [0, {S})")
    if max_supervoxels < 1 or not 0 <= min_held_share <= 1:
        raise ValueError(
            f"max_supervoxels must be >= 1 and min_held_share in [0, 1], got {max_supervoxels} and {min_held_share}"
        )
    out = np.zeros(S, dtype=bool)
    un = ~changed
    a_un, b_un = un[edges[:, 0]], un[edges[:, 1]]
    inner = a_un & b_un
    graph = coo_matrix((np.ones(int(inner.sum())), (edges[inner, 0], edges[inner, 1])), shape=(S, S))
    n, region = connected_components(graph, directed=False)
    leaving = a_un != b_un
    if not leaving.any():
        return out
    inside = np.where(a_un[leaving], edges[leaving, 0], edges[leaving, 1])
    n_leaving = np.bincount(region[inside], minlength=n)
    n_held = np.bincount(region[inside], weights=held[leaving], minlength=n)
    size = np.bincount(region[un], minlength=n)
    fill = (n_leaving > 0) & (size <= max_supervoxels) & (n_held >= min_held_share * n_leaving)
    out[un] = fill[region[un]]
    return out


def with_enclaves(
    opt: OptimisationResult, edges: np.ndarray, agreement: np.ndarray, max_supervoxels: int = ENCLAVE_MAX_SUPERVOXELS
) -> OptimisationResult:
    """``opt`` with the regions :func:`fill_enclaves` finds added to its ``changed`` (and
    recorded in ``enclosed``): what the changed supervoxels enclose and the masks hold to
    them is changed too. ``edges`` (E, 2) supervoxel adjacency; ``agreement`` (E,) in
    [0, 1], the share of views holding each edge in one mask (held: at least half)."""
    enclosed = fill_enclaves(opt.changed, edges, agreement >= 0.5, max_supervoxels=max_supervoxels)
    return dataclasses.replace(opt, changed=opt.changed | enclosed, enclosed=enclosed)
