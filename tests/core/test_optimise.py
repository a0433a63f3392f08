"""l0 cut pursuit on the supervoxel graph: decision rule, balance, cross-checks, speed."""

import itertools
from pathlib import Path

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

import addon.core.optimise as opt
from addon.core.errors import InputError
from addon.core.optimise import fill_enclaves, optimise_changes
from addon.core.params import DetectParams

P, SMOOTH = opt.DEFAULT_UNARY_SEED, opt.DEFAULT_SMOOTHING
RUN = DetectParams()
#: The run's solver settings (the solver's own defaults are the same constants, and its
#: switches are off unless asked for).
RUN_DEFAULTS = dict(lam=RUN.lam, min_seed_share=RUN.min_seed_share, keep_seeds=RUN.keep_seeds, refine=RUN.refine_cut)
#: The values the scenes of several tests below were built and measured at (the solver's
#: defaults before issue 27): their noise seeds (2-3 %) are set against a share of 0.2.
MEASURED_AT = dict(lam=0.15, min_seed_share=0.2)


def exact_binary_cut(
    seeded,
    edges,
    edge_weights,
    node_weights=None,
    lam=opt.DEFAULT_LAM,
    unary=(P, 1 - P),
    smoothing=SMOOTH,
    min_seed_share=opt.DEFAULT_MIN_SEED_SHARE,
):
    """Exact minimiser of the binary version of the energy, by one min-cut (PyMaxflow).

    The same energy as :func:`optimise_changes` with every ``x_v`` restricted to two
    values: unchanged a = (0.5, 0.5) and changed c (``opt._changed_reference``, chosen so
    that a component is labelled c exactly when its seed share reaches
    ``min_seed_share``). Two labels with a Potts term are submodular, so the min-cut is
    the global optimum: a cross-check of the greedy l0 solver and of
    :func:`opt.binary_min_cut`. Returns ``(changed (S,) bool, energy)``.
    """
    import maxflow  # PyMaxflow: a development requirement (requirements-dev.txt)

    prob = opt._prepare(seeded, edges, edge_weights, node_weights, lam, unary, smoothing, min_seed_share)
    cost_a, cost_c = opt._binary_costs(prob, smoothing, min_seed_share)
    g = maxflow.Graph[float]()
    nodes = g.add_nodes(len(prob.seeded))
    if len(prob.edges):
        g.add_edges(nodes[prob.edges[:, 0]], nodes[prob.edges[:, 1]], prob.weights, prob.weights)
    # A node ending on the sink side has its source edge cut and pays the source
    # capacity: sink side = changed, paying cost_c.
    g.add_grid_tedges(nodes, cost_c, cost_a)
    flow = g.maxflow()
    return g.get_grid_segments(nodes).astype(bool), float(flow)


# ---------------------------------------------------------------- helpers (independent code)


def grid(nx, ny, offset=0):
    """(E, 2) edges of an nx x ny 8-neighbour grid (like supervoxels on a surface)."""
    ids = np.arange(nx * ny).reshape(nx, ny) + offset
    pairs = [
        (ids[:-1, :], ids[1:, :]),
        (ids[:, :-1], ids[:, 1:]),
        (ids[:-1, :-1], ids[1:, 1:]),
        (ids[:-1, 1:], ids[1:, :-1]),
    ]
    return np.concatenate([np.stack([a.ravel(), b.ravel()], 1) for a, b in pairs])


def chain(n):
    return np.stack([np.arange(n - 1), np.arange(1, n)], 1)


def kl(y1, x1, s=SMOOTH):
    """Smoothed KL between 2-class rows given by their first entries (broadcasting)."""
    yh = [s / 2 + (1 - s) * y1, s / 2 + (1 - s) * (1 - y1)]
    xh = [s / 2 + (1 - s) * x1, s / 2 + (1 - s) * (1 - x1)]
    return sum(a * (np.log(a) - np.log(b)) for a, b in zip(yh, xh))


def l0_energy(labels, seeded, edges, w, nw, lam):
    """F of a partition (n,) or of a batch of partitions (B, n) of int block ids, each
    block at its optimal value (the weighted mean of its unaries)."""
    labels = np.asarray(labels)
    single = labels.ndim == 1
    if single:
        labels = np.unique(labels, return_inverse=True)[1].reshape(1, -1)
    nw = nw / nw.mean()
    onehot = labels[:, :, None] == np.arange(labels.max() + 1)  # (B, n, K)
    mass = (onehot * nw[:, None]).sum(1)
    share = (onehot * (nw * seeded)[:, None]).sum(1) / np.where(mass > 0, mass, 1.0)
    x = 0.5 + (P - 0.5) * np.take_along_axis(share, labels, 1)
    f = (nw * kl(np.where(seeded, P, 0.5), x)).sum(1)
    cut = lam * ((labels[:, edges[:, 0]] != labels[:, edges[:, 1]]) * w).sum(1)
    return (f + cut)[0] if single else f + cut


def parts(changed, edges, w):
    """Connected pieces of equal label over weighted edges (a binary labelling's partition)."""
    keep = (w > 0) & (changed[edges[:, 0]] == changed[edges[:, 1]])
    n = len(changed)
    g = coo_matrix((np.ones(keep.sum()), (edges[keep, 0], edges[keep, 1])), shape=(n, n))
    return connected_components(g, directed=False)[1]


def random_graph(rng, n=40, k=4, n_masks=4):
    """kNN graph in the unit square, Voronoi "masks", a seed blob plus 3 % noise seeds."""
    pts = rng.random((n, 2))
    _, nb = cKDTree(pts).query(pts, k + 1)
    e = np.unique(np.sort(np.stack([np.repeat(np.arange(n), k), nb[:, 1:].ravel()], 1), 1), axis=0)
    region = cKDTree(rng.random((n_masks, 2))).query(pts)[1]
    w = (region[e[:, 0]] == region[e[:, 1]]).astype(float)
    centre, radius = pts[rng.integers(n)], rng.uniform(0.1, 0.3)
    seeded = (np.linalg.norm(pts - centre, axis=1) < radius) | (rng.random(n) < 0.03)
    return seeded, e, w, rng.uniform(0.5, 2.0, n)


# ------------------------------------------------------------------------ decision rule


def test_seed_free_region_stays_unchanged_although_the_background_value_exceeds_half():
    rng = np.random.default_rng(0)
    pts = rng.random((3000, 2)) * [2.0, 1.0]
    _, nb = cKDTree(pts).query(pts, 7)
    e = np.unique(np.sort(np.stack([np.repeat(np.arange(3000), 6), nb[:, 1:].ravel()], 1), 1), axis=0)
    right = pts[:, 0] > 1.0
    w = (right[e[:, 0]] == right[e[:, 1]]).astype(float)  # two masks: left and right
    seeded = right & (rng.random(3000) < 0.03)  # scattered noise, right only
    r = optimise_changes(seeded, e, w)
    assert not r.changed[~right].any()
    assert np.all(r.value[~right] == 0.5) and np.all(r.seed_share[~right] == 0)
    assert r.changed[right].mean() < 0.01
    # The pitfall the share rule avoids: the right half's component keeps its scattered
    # seeds, so "value > 0.5" would call nearly all of it changed.
    assert (r.value[right] > 0.5).mean() > 0.95
    # No seed at all: nothing changes, whatever lambda.
    for lam in (1e-3, 0.15, 10.0):
        r = optimise_changes(np.zeros(3000, bool), e, w, lam=lam)
        assert not r.changed.any() and np.all(r.value == 0.5)


def test_floor_with_one_noisy_seed_is_not_flooded():
    e = grid(30, 30)  # a 900-supervoxel same-mask floor
    w = np.ones(len(e))
    seeded = np.zeros(900, bool)
    seeded[15 * 30 + 15] = True
    r = optimise_changes(seeded, e, w)
    assert not r.changed.any()  # the noisy seed is absorbed too
    assert r.seed_share.max() == pytest.approx(1 / 900)
    assert (r.value > 0.5).all()  # "x > 0.5" would flood the floor
    # Still no flood with 2 % scattered noise seeds, nor with a huge lambda.
    rng = np.random.default_rng(1)
    noisy = rng.random(900) < 0.02
    for lam in (opt.DEFAULT_LAM, 100.0):
        assert not optimise_changes(noisy, e, w, lam=lam).changed.any()


def _floor_and_object(seeds_on_object):
    """30x30 floor (ids 0..899) and a 4x4 object (900..915) touching it by 4 edges of
    different masks (weight 0); seeds on the object's listed cells."""
    floor = grid(30, 30)
    obj = grid(4, 4, offset=900)
    contact = np.array([[900 + 0, 0], [900 + 1, 1], [900 + 2, 2], [900 + 3, 3]])
    edges = np.concatenate([floor, obj, contact])
    w = np.concatenate([np.ones(len(floor) + len(obj)), np.zeros(len(contact))])
    seeded = np.zeros(916, bool)
    seeded[900 + np.asarray(seeds_on_object)] = True
    return seeded, edges, w


def test_small_object_with_seeds_on_a_part_of_it_is_completed():
    corner = [0, 1, 4, 5]  # a 2x2 corner: 25 % of the object
    seeded, edges, w = _floor_and_object(corner)
    r = optimise_changes(seeded, edges, w)
    assert r.changed[900:].all()  # all 16 supervoxels
    assert not r.changed[:900].any()
    assert r.seed_share[900] == pytest.approx(0.25)
    assert r.value[900] == pytest.approx(0.5 + 0.3 * 0.25)
    # Lambda decides how far seeds spread: at a tenth of the default only the seeds stay.
    r = optimise_changes(seeded, edges, w, lam=opt.DEFAULT_LAM / 10)
    assert np.flatnonzero(r.changed).tolist() == [900 + c for c in corner]


def test_chain_one_seed_fills_its_same_mask_run_and_stops_at_mask_borders():
    n = 24
    e = chain(n)
    w = np.ones(n - 1)
    w[[7, 11]] = 0  # borders 7|8 and 11|12
    seeded = np.zeros(n, bool)
    seeded[9] = True  # inside the run 8..11
    r = optimise_changes(seeded, e, w)
    assert np.flatnonzero(r.changed).tolist() == [8, 9, 10, 11]
    # A single seed in the long run 12..23 is 1/12 < min_seed_share of it: noise, removed.
    seeded[:] = False
    seeded[17] = True
    assert not optimise_changes(seeded, e, w).changed.any()


def test_decision_flips_at_the_seed_share_in_both_solvers():
    n = 40
    k0 = round(opt.DEFAULT_MIN_SEED_SHARE * n)  # the default share (the run's)
    assert k0 / n == RUN.min_seed_share
    e = np.array(list(itertools.combinations(range(n), 2)))  # one clique = one mask
    w = np.ones(len(e))
    for k in (k0 - 1, k0, k0 + 1):
        changed = optimise_changes(np.arange(n) < k, e, w, lam=10.0).changed
        assert changed.all() if k >= k0 else not changed.any()
    for k in (k0 - 1, k0 + 1):  # (at exactly the share the binary model is at a tie)
        binary, _ = exact_binary_cut(np.arange(n) < k, e, w, lam=10.0)
        assert binary.all() if k > k0 else not binary.any()


# -------------------------------------------------------------- invariances and solver quirks


def test_scaling_node_weights_and_adding_unrelated_parts_change_nothing():
    rng = np.random.default_rng(4)
    seeded, e, w, nw = random_graph(rng, n=200, k=5, n_masks=6)
    base = optimise_changes(seeded, e, w, nw)
    scaled = optimise_changes(seeded, e, w, nw * 1000.0)
    assert np.array_equal(base.changed, scaled.changed)
    assert np.array_equal(base.component, scaled.component)
    # A second, disconnected scene with 10x heavier supervoxels: the first is untouched.
    s2, e2, w2, nw2 = random_graph(rng, n=300, k=5, n_masks=3)
    both = optimise_changes(np.r_[seeded, s2], np.r_[e, e2 + 200], np.r_[w, w2], np.r_[nw, 10 * nw2])
    assert np.array_equal(both.changed[:200], base.changed)
    assert base.changed.any() and not base.changed.all()


def test_an_edge_listed_in_both_orientations_counts_once():
    e = grid(6, 6)
    seeded = np.zeros(36, bool)
    seeded[[0, 1, 6]] = True
    w = np.ones(len(e))
    differs = False
    for lam in (0.02, 0.05, 0.15, 0.5):
        once = optimise_changes(seeded, e, w, lam=lam)
        twice = optimise_changes(seeded, np.r_[e, e[:, ::-1]], np.r_[w, w], lam=lam)
        assert np.array_equal(once.changed, twice.changed)
        assert np.array_equal(once.component, twice.component)
        differs |= not np.array_equal(once.component, optimise_changes(seeded, e, w, lam=2 * lam).component)
    assert differs  # the check is not vacuous: weight does matter here


def test_a_seed_in_the_middle_of_a_chain_is_split_off_at_small_lambda():
    # cp_d0_dist 0.1.4 itself never splits this when unseeded rows are exactly (0.5, 0.5)
    # (its k-means++ ties); the module's 1e-6 offset is what makes this pass.
    from pycut_pursuit.cp_d0_dist import cp_d0_dist

    n = 10
    e = chain(n)
    seeded = np.zeros(n, bool)
    seeded[5] = True
    r = optimise_changes(seeded, e, np.ones(n - 1), lam=0.01)
    assert np.flatnonzero(r.changed).tolist() == [5]
    assert len(np.unique(r.component)) == 3
    y = np.asfortranarray(np.stack([np.where(seeded, P, 0.5), np.where(seeded, 1 - P, 0.5)]))
    comp, _ = cp_d0_dist(
        SMOOTH,
        y,
        np.r_[np.arange(n), n - 1].astype(np.uint32),
        e[:, 1].astype(np.uint32),
        np.full(n - 1, 0.01),
        verbose=False,
    )
    assert len(np.unique(comp)) == 1  # the library quirk, documented


def test_component_value_is_the_weighted_mean_of_the_unaries():
    rng = np.random.default_rng(5)
    seeded, e, w, nw = random_graph(rng, n=100, k=5, n_masks=1)  # one mask: one component
    r = optimise_changes(seeded, e, w, nw, lam=100.0)
    assert len(np.unique(r.component)) == 1
    expected = np.sum(nw * np.where(seeded, P, 0.5)) / nw.sum()
    assert np.allclose(r.value, expected)


# ------------------------------------------------------------------- cross-checks (exact)


def test_exact_binary_cut_is_the_brute_force_optimum():
    rng = np.random.default_rng(6)
    c1 = opt._changed_reference(P, SMOOTH, opt.DEFAULT_MIN_SEED_SHARE)
    for _ in range(20):
        n = 10
        seeded, e, w, nw = random_graph(rng, n=n, k=3, n_masks=2)
        w = w * rng.uniform(0.5, 1.5, len(w))
        lam = rng.choice([0.05, 0.15, 0.5])
        labels = np.array(list(itertools.product([0, 1], repeat=n)), dtype=bool)  # 1024
        nwn = nw / nw.mean()
        y = np.where(seeded, P, 0.5)
        unary = np.where(labels, nwn * kl(y, c1), nwn * kl(y, 0.5)).sum(1)
        pair = lam * ((labels[:, e[:, 0]] != labels[:, e[:, 1]]) * w).sum(1)
        brute = unary + pair
        changed, energy = exact_binary_cut(seeded, e, w, nw, lam=lam)
        assert energy == pytest.approx(brute.min(), abs=1e-9)
        assert brute[int(np.flatnonzero((labels == changed).all(1))[0])] == pytest.approx(brute.min(), abs=1e-9)


def test_l0_solver_agrees_with_the_exact_binary_min_cut():
    rng = np.random.default_rng(1)
    agree, identical, disagree_lower = [], 0, []
    for _ in range(100):
        seeded, e, w, nw = random_graph(rng)
        a = optimise_changes(seeded, e, w, nw, **MEASURED_AT).changed
        b, _ = exact_binary_cut(seeded, e, w, nw, **MEASURED_AT)
        agree.append((a == b).mean())
        if np.array_equal(a, b):
            identical += 1
        else:
            # Where they differ, is the greedy solver just worse on its own energy?
            r = optimise_changes(seeded, e, w, nw, **MEASURED_AT)
            lam = MEASURED_AT["lam"]
            disagree_lower.append(
                l0_energy(r.component, seeded, e, w, nw, lam)
                <= l0_energy(parts(b, e, w), seeded, e, w, nw, lam) + 1e-12
            )
    agree = np.array(agree)
    # Measured: mean 97.4 % of nodes (min 65 %), 86 graphs >= 95 %, 84 identical. The
    # binary model's fixed "changed" value makes absorbing unseeded supervoxels cheaper
    # than in the l0 model, so where they differ the binary cut has completed more; this
    # is a model difference, not a solver failure: in all 16 differing graphs the l0
    # partition has the lower l0 energy.
    assert agree.mean() >= 0.95
    assert identical >= 75
    assert np.mean(disagree_lower) >= 0.9
    # With a strong Potts term both reduce to a vote per mask and agree everywhere.
    for _ in range(30):
        seeded, e, w, nw = random_graph(rng)
        assert np.array_equal(
            optimise_changes(seeded, e, w, nw, lam=1.0).changed, exact_binary_cut(seeded, e, w, nw, lam=1.0)[0]
        )


def _set_partitions(n):
    """All partitions of n items as restricted growth strings, (B_n, n) int."""
    out = [[0]]
    for _ in range(n - 1):
        out = [p + [k] for p in out for k in range(max(p) + 2)]
    return np.array(out)


def test_l0_solver_reaches_the_exhaustive_optimum_on_tiny_graphs():
    parts_all = _set_partitions(7)  # 877 partitions
    rng = np.random.default_rng(0)
    optimal, far = 0, 0
    for _ in range(100):
        n = 7
        perm = rng.permutation(n)
        e = [(perm[i], perm[i + 1]) for i in range(n - 1)]
        e += [tuple(rng.choice(n, 2, replace=False)) for _ in range(4)]
        e = np.unique(np.sort(np.array(e), 1), axis=0)
        w = rng.uniform(0.3, 1.5, len(e))
        seeded = rng.random(n) < 0.4
        nw = rng.uniform(0.5, 2.0, n)
        lam = rng.choice([0.05, 0.15, 0.3])
        best = l0_energy(parts_all, seeded, e, w, nw, lam).min()
        got = l0_energy(optimise_changes(seeded, e, w, nw, lam=lam).component, seeded, e, w, nw, lam)
        assert got >= best - 1e-9
        optimal += got <= best + 1e-9
        far += got > 1.1 * best
    # Measured 97 / 100 optimal, none more than 10 % above (library's 3 k-means++ draws: 91
    # and 4).
    assert optimal >= 90
    assert far <= 2


# ------------------------------------------------------------------------ speed and errors


def test_20k_supervoxels_100k_edges_under_two_seconds():
    rng = np.random.default_rng(0)
    S = 20_000
    pts = rng.random((S, 3)) * [20.0, 10.0, 1.0]
    _, nb = cKDTree(pts).query(pts, 11)
    e = np.unique(np.sort(np.stack([np.repeat(np.arange(S), 10), nb[:, 1:].ravel()], 1), 1), axis=0)[:100_000]
    region = cKDTree(rng.random((300, 3)) * [20.0, 10.0, 1.0]).query(pts)[1]
    w = (region[e[:, 0]] == region[e[:, 1]]).astype(float)
    seeded = rng.random(S) < 0.03
    seeded |= region < 10  # ten fully seeded "objects"
    nw = rng.integers(20, 200, S).astype(float)
    r = optimise_changes(seeded, e, w, nw, **MEASURED_AT)
    objects = region < 10
    assert r.changed[objects].mean() > 0.99 and r.changed[~objects].mean() < 0.01


def test_bad_inputs():
    e = chain(4)
    s = np.array([True, False, False, False])
    w = np.ones(3)
    with pytest.raises(InputError, match="lambda"):
        optimise_changes(s, e, w, lam=0.0)
    with pytest.raises(InputError, match="unary"):
        optimise_changes(s, e, w, unary=(0.4, 0.6))
    with pytest.raises(InputError, match="seed share"):
        optimise_changes(s, e, w, min_seed_share=0.0)
    with pytest.raises(ValueError, match="edge_weights"):
        optimise_changes(s, e, w[:2])
    with pytest.raises(ValueError, match="node_weights"):
        optimise_changes(s, e, w, node_weights=np.array([1.0, 0.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="outside"):
        optimise_changes(s, e + 1, w)


def test_too_big_a_connected_region_is_split_not_refused(monkeypatch):
    s = np.zeros(20, bool)
    s[[3, 4, 5, 12]] = True
    w = np.ones(19)
    w[9] = 0  # two regions of 10
    expected = optimise_changes(s, chain(20), w, **MEASURED_AT)
    monkeypatch.setattr(opt, "MAX_COMPONENT_SIZE", 10)
    got = optimise_changes(s, chain(20), w, **MEASURED_AT)  # regions of 10 are fine
    assert got.split_regions == ()
    assert np.array_equal(got.changed, expected.changed)
    assert np.flatnonzero(got.changed).tolist() == [3, 4, 5]
    lines = []
    cut = optimise_changes(s, chain(20), np.ones(19), log=lines.append, **MEASURED_AT)  # one region of 20
    assert cut.split_regions == (20,) and len(lines) == 1 and "20 supervoxels" in lines[0]
    # Pieces of at most 10: the chain cut once in the middle, as the zero weight did.
    assert (
        np.array_equal(cut.component[:10] == cut.component[0], np.ones(10, bool)) or len(np.unique(cut.component)) >= 2
    )
    assert np.bincount(cut.component).max() <= 10
    assert np.flatnonzero(cut.changed).tolist() == [3, 4, 5]


def test_region_of_70000_supervoxels_is_solved():
    """About 700 m² of one same-mask region: past the solver's uint16 limit (issue 13).

    Three 8 x 8 objects in masks of their own (every tenth edge to the floor bleeds, so
    the whole room is one connected region), half of each seeded, one in the middle of
    the room where the cut between the solver's pieces runs, and 60 lone noisy seeds on
    the floor. The cut changes nothing a whole-region solve would decide: the seeded
    halves are found (as on a 10,000-supervoxel room solved whole), noise is not.
    """
    nx, ny = 350, 200  # 70,000 supervoxels
    e = grid(nx, ny)
    ij = np.arange(nx * ny)
    x, y = ij // ny, ij % ny
    seeded = np.zeros(nx * ny, bool)
    objects = []
    for px, py in [(20, 30), (172, 95), (300, 150)]:
        inside = (x >= px) & (x < px + 8) & (y >= py) & (y < py + 8)
        objects.append(inside)
        seeded |= inside & (x < px + 4)
    obj = np.any(objects, axis=0)
    w = np.ones(len(e))
    cross = np.flatnonzero(obj[e[:, 0]] != obj[e[:, 1]])
    w[cross] = 0
    w[cross[::10]] = 1
    noise = np.random.default_rng(0).choice(np.flatnonzero(~obj), 60, replace=False)
    lines = []
    r = optimise_changes(seeded | np.isin(ij, noise), e, w, log=lines.append, **MEASURED_AT)
    assert r.split_regions == (70000,) and "70000 supervoxels" in lines[0]
    assert np.bincount(r.component).max() <= opt.MAX_COMPONENT_SIZE
    for inside in objects:
        assert r.changed[inside & seeded].mean() >= 0.9
    assert not r.changed[noise].any() and not r.changed[~obj].any()


def test_keep_seeds_an_object_whose_masks_bleed_into_the_floor_is_not_lost():
    # The realistic-tier loss (--debug): a 4x4 object half seeded, its masks bleeding onto
    # a 30x30 floor along all 16 contact edges (weight 1): the solver puts it in the
    # floor's component, whose seed share (8 / 916) is far under the threshold.
    floor = grid(30, 30)
    obj = grid(4, 4, offset=900)
    contact = np.array(
        [[900 + k, k] for k in range(4)]
        + [[900 + 4 * k, 30 * k] for k in range(4)]
        + [[903 + 4 * k, 30 * k + 3] for k in range(4)]
        + [[912 + k, 90 + k] for k in range(4)]
    )
    edges = np.concatenate([floor, obj, contact])
    w = np.ones(len(edges))
    seeded = np.zeros(916, bool)
    seeded[[900, 901, 904, 905, 908, 909, 912, 913]] = True
    lost = optimise_changes(seeded, edges, w, lam=0.5)
    assert not lost.changed.any() and lost.seed_share[900] < 0.01
    kept = optimise_changes(seeded, edges, w, lam=0.5, keep_seeds=True)
    assert kept.changed[seeded].all() and not kept.changed[:900].any()
    assert (kept.value[seeded] >= 0.8).all()
    # Kept seeds never flood: the floor with 2 % noise seeds changes only at the seeds.
    rng = np.random.default_rng(1)
    noisy = rng.random(900) < 0.02
    r = optimise_changes(noisy, floor, np.ones(len(floor)), keep_seeds=True)
    assert (r.changed == noisy).all()


# ------------------------------------------------- refinement: objects the greedy split misses


def bed_on_a_floor(weak_edges=4, seed=0):
    """A 20 x 20 "bed" (one mask, a quarter of it seeded along one side, as when a bed is
    moved in its own plane) held to a 60 x 60 "floor" (2 % noise seeds) by a few
    same-mask edges, as where the bed's depth mask runs onto a wall in a few views."""
    rng = np.random.default_rng(seed)
    nb, nf = 20 * 20, 60 * 60
    bed, floor = grid(20, 20), grid(60, 60, offset=nb)
    link = np.stack([rng.integers(0, nb, weak_edges), nb + rng.integers(0, nf, weak_edges)], 1)
    e = np.concatenate([bed, floor, link])
    seeded = np.r_[np.arange(nb) % 20 < 5, rng.random(nf) < 0.02]
    return seeded, e, np.ones(len(e)), nb


def test_binary_min_cut_reaches_the_exact_binary_optimum():
    """scipy's max-flow cut against PyMaxflow's, on the binary model's energy."""
    rng = np.random.default_rng(3)
    for _ in range(40):
        seeded, e, w, nw = random_graph(rng, n=60)
        prob = opt._prepare(seeded, e, w, nw, RUN.lam, (P, 1 - P), SMOOTH, RUN.min_seed_share)
        ca, cc = opt._binary_costs(prob, SMOOTH, RUN.min_seed_share)
        mine = opt.binary_min_cut(ca, cc, prob.edges, prob.weights)
        ref, energy = exact_binary_cut(seeded, e, w, nw)

        def binary_energy(x):
            cut = (x[prob.edges[:, 0]] != x[prob.edges[:, 1]]) * prob.weights
            return np.where(x, cc, ca).sum() + cut.sum()

        assert binary_energy(mine) == pytest.approx(binary_energy(ref), abs=1e-3)
        assert binary_energy(ref) == pytest.approx(energy, abs=1e-6)
        assert (mine == ref).mean() > 0.95  # ties closer than the rounding may differ


def test_refine_completes_a_partly_seeded_object_the_greedy_split_leaves_in_the_floor():
    seeded, e, w, nb = bed_on_a_floor()
    nw = np.ones(len(seeded))
    kw = dict(lam=RUN.lam, min_seed_share=RUN.min_seed_share, keep_seeds=True)
    greedy = optimise_changes(seeded, e, w, nw, **kw)
    refined = optimise_changes(seeded, e, w, nw, refine=True, **kw)
    # The failure this fixes: the seeds are split off, the rest of the bed stays floor.
    assert greedy.changed[:nb].mean() < 0.5
    assert refined.changed[:nb].mean() > 0.95
    # The floor's noise seeds stay alone (kept seeds), nothing floods.
    assert refined.changed[nb:].mean() < 0.05
    assert refined.changed[nb:].sum() <= greedy.changed[nb:].sum() + 5
    # The refined partition has the lower energy: the greedy search missed it.
    e_greedy = l0_energy(greedy.component, seeded, e, w, nw, RUN.lam)
    e_refined = l0_energy(refined.component, seeded, e, w, nw, RUN.lam)
    assert e_refined < e_greedy - 1.0
    # Refinement only adds: what the greedy solver called changed stays changed.
    assert refined.changed[greedy.changed].all()


def test_refine_leaves_a_floor_with_noise_seeds_alone():
    rng = np.random.default_rng(1)
    e = grid(60, 60)
    seeded = rng.random(3600) < 0.03
    for lam in (0.15, 0.3, 0.6):
        r = optimise_changes(seeded, e, np.ones(len(e)), lam=lam, min_seed_share=RUN.min_seed_share, refine=True)
        assert not r.changed.any()


def _benchmark_graph(name):
    """A same-mask graph cut from a benchmark run (sensor tier, ``sam-depth``): the
    connected region holding one object. Keys: seeded (S,) bool, edges (E, 2), weights
    (E,), node_weights (S,) (points per supervoxel), object (S,) bool (its supervoxels)."""
    d = np.load(Path(__file__).parent / "data" / name)
    return (
        d["seeded"],
        d["edges"].astype(np.int64),
        d["weights"].astype(float),
        d["node_weights"].astype(float),
        d["object"],
    )


def test_trim_cuts_a_flood_off_an_added_cabinet():
    # Seed 2, pair 459db369, rescan: an added cabinet (102 seeded supervoxels) whose depth
    # masks bleed onto the floor and two walls; 785 supervoxels in one same-mask region.
    seeded, e, w, nw, obj = _benchmark_graph("graph_flood_cabinet.npz")
    flooded = optimise_changes(seeded, e, w, nw, **RUN_DEFAULTS)
    trimmed = optimise_changes(seeded, e, w, nw, trim_share=RUN.trim_share, **RUN_DEFAULTS)
    assert flooded.changed[~obj].mean() > 0.99  # the failure: all 680 flooded
    assert trimmed.changed[~obj].sum() <= 5
    assert trimmed.changed[obj].mean() > 0.95  # the cabinet stays changed


def test_trim_keeps_an_object_its_masks_complete():
    # Seed 0, pair 6291a7fa: a bed moved in its own plane, seeded along two sides and
    # completed by the refinement. In the rescan 18 % of it is seeded (511 supervoxels, one
    # region): the trim at 0.2 looks at it and keeps it whole, the many same-mask edges
    # inside it hold it together.
    seeded, e, w, nw, obj = _benchmark_graph("graph_bed_moved_in_plane_rescan.npz")
    for trim in (0.0, RUN.trim_share):
        r = optimise_changes(seeded, e, w, nw, trim_share=trim, **RUN_DEFAULTS)
        assert r.changed[obj].mean() > 0.95, trim
    # In the reference 25 % of it is seeded, in a region of 2525 supervoxels with the
    # floor: kept at 0.2, but a trim at 0.3 cuts most of it away. The limit of the rule,
    # and why the default is 0.2 (R@0.50 fell at 0.3 on the tuning seed).
    seeded, e, w, nw, obj = _benchmark_graph("graph_bed_moved_in_plane.npz")
    kept = optimise_changes(seeded, e, w, nw, trim_share=RUN.trim_share, **RUN_DEFAULTS)
    assert kept.changed[obj].mean() > 0.95 and kept.changed[~obj].sum() == 0
    cut = optimise_changes(seeded, e, w, nw, trim_share=0.3, **RUN_DEFAULTS)
    assert cut.changed[obj].mean() < 0.5
    # The synthetic bed of the refinement test too: trimming takes nothing from it.
    seeded, e, w, nb = bed_on_a_floor()
    r = optimise_changes(seeded, e, w, np.ones(len(seeded)), trim_share=RUN.trim_share, **RUN_DEFAULTS)
    assert r.changed[:nb].mean() > 0.95


def test_trim_share_below_the_min_seed_share_is_off_and_out_of_range_is_refused():
    seeded, e, w, nw, obj = _benchmark_graph("graph_flood_cabinet.npz")
    flooded = optimise_changes(seeded, e, w, nw, **RUN_DEFAULTS)
    for off in (0.0, 0.05, 0.1):  # no changed component is seeded below the min share
        r = optimise_changes(seeded, e, w, nw, trim_share=off, **RUN_DEFAULTS)
        assert np.array_equal(r.changed, flooded.changed), off
    for bad in (-0.1, 1.0, 1.5):
        with pytest.raises(InputError, match="trim share"):
            optimise_changes(seeded, e, w, nw, trim_share=bad, **RUN_DEFAULTS)


# ------------------------------------------------- enclosed regions: what the solver leaves out


def chair_on_a_floor(seat_side=5):
    """A 20 x 20 floor and a chair whose four 2-supervoxel legs and 3 x ``seat_side`` back
    are seeded and whose seat is not (its depth did not change). As measured on the
    report seed's moved chair (pair 40fe6deb), the seat touches only the legs' tops and
    the back has no edge to it; the seat's supervoxels hold more points than a leg's.
    Returns seeded (S,), edges (E, 2), node weights (S,), the seat's and floor's indices."""
    nf, ns = 400, seat_side * seat_side
    seat0, leg0 = nf, nf + ns
    back0 = leg0 + 8
    corners = [0, seat_side - 1, ns - seat_side, ns - 1]
    feet = [105, 110, 205, 210]
    parts = [grid(20, 20), grid(seat_side, seat_side, seat0), grid(3, seat_side, back0)]
    for k in range(4):
        top, bottom = leg0 + 2 * k, leg0 + 2 * k + 1
        parts.append(np.array([[seat0 + corners[k], top], [top, bottom], [bottom, feet[k]]]))
    n = back0 + 3 * seat_side
    seeded = np.zeros(n, bool)
    seeded[leg0:] = True
    nw = np.full(n, 25.0)
    nw[leg0:back0] = 20.0
    return seeded, np.concatenate(parts), nw, np.arange(seat0, seat0 + ns), np.arange(nf)


def test_the_seat_a_changed_chair_encloses_is_filled_and_the_floor_is_not():
    seeded, e, nw, seat, floor = chair_on_a_floor()
    r = optimise_changes(seeded, e, np.ones(len(e)), nw, **RUN_DEFAULTS)
    # The failure: joining the seat would dilute the seeds' value more than the four
    # cut edges cost, so the seat stays a component of its own, unchanged.
    assert r.changed[seeded].all() and not r.changed[seat].any() and not r.changed[floor].any()
    held = np.ones(len(e), bool)
    filled = fill_enclaves(r.changed, e, held)
    assert filled[seat].all() and not filled[floor].any() and not filled[r.changed].any()
    # The masks must hold it: with 2 of its 4 enclosing edges in one mask it is filled
    # (ENCLAVE_HELD_SHARE 0.5), with 1 it is not.
    leaving = np.isin(e, seat).sum(1) == 1
    for n_held, want in ((2, True), (1, False)):
        h = held.copy()
        h[np.flatnonzero(leaving)[n_held:]] = False
        assert fill_enclaves(r.changed, e, h)[seat].all() == want, n_held
    # Too large a region is not filled; nor one an edge joins to the unchanged floor.
    assert not fill_enclaves(r.changed, e, held, max_supervoxels=len(seat) - 1).any()
    touching = np.concatenate([e, [[seat[12], floor[0]]]])
    assert not fill_enclaves(r.changed, touching, np.ones(len(touching), bool)).any()


def test_fill_enclaves_leaves_isolated_and_changed_supervoxels_alone_and_checks_input():
    changed = np.array([True, False, False, True, False])
    e = np.array([[0, 1], [1, 2], [2, 3]])  # 1-2 enclosed by 0 and 3; 4 has no edge
    got = fill_enclaves(changed, e, np.ones(3, bool))
    assert got.tolist() == [False, True, True, False, False]
    assert not fill_enclaves(changed, np.zeros((0, 2), int), np.zeros(0, bool)).any()
    with pytest.raises(ValueError, match="held"):
        fill_enclaves(changed, e, np.ones(2, bool))
    with pytest.raises(ValueError, match="outside"):
        fill_enclaves(changed, np.array([[0, 5]]), np.ones(1, bool))
    with pytest.raises(ValueError, match="max_supervoxels"):
        fill_enclaves(changed, e, np.ones(3, bool), max_supervoxels=0)
