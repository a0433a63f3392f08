"""Mask labels per supervoxel, same-mask edges, photoconsistency weights."""

import time

import numpy as np
import pytest

from addon.core.graph import (
    mask_agreement,
    mask_edge_weights,
    mask_labels_per_supervoxel,
    photo_weights,
    same_mask_edges,
)


def _image():
    """A 4 x 5 image over 6 vertices in 4 supervoxels (vertex 5 is in none).

    sv_of_vertex: v0,v1 -> sv0; v2 -> sv1; v3 -> sv2; v4 -> sv3 (never seen); v5 -> -1.
    """
    sv_of_vertex = np.array([0, 0, 1, 2, 3, -1], dtype=np.int64)
    pixel_vertex = np.array([[0, 0, 1, 1, -1], [0, 1, 2, 2, 2], [3, 3, 3, 3, 5], [-1, -1, 2, 3, 5]], dtype=np.int64)
    label_map = np.array([[7, 7, 7, 4, 4], [4, 4, 9, 9, -1], [-1, -1, -1, 8, 8], [3, 3, 9, -1, 8]], dtype=np.int32)
    return sv_of_vertex, pixel_vertex, label_map


def test_mode_per_supervoxel_with_ties_unseen_and_unlabelled():
    sv_of_vertex, pixel_vertex, label_map = _image()
    out = mask_labels_per_supervoxel(sv_of_vertex, pixel_vertex, label_map, 4, min_share=0.0)
    # sv0 pixels (v0, v1): labels 7, 7, 7, 4, 4, 4 -> tie 3:3, the smaller label wins.
    # sv1 (v2): 9, 9, -1, 9 -> 9.  sv2 (v3): -1, -1, -1, 8, -1 -> 8 (only labelled count).
    # sv3: never seen -> -1. Pixels of v5 (in no supervoxel) are ignored.
    assert out.tolist() == [4, 9, 8, -1]
    assert out.dtype == np.int64


def test_min_share_drops_a_supervoxel_mostly_outside_every_mask():
    sv_of_vertex, pixel_vertex, label_map = _image()
    # sv2 is seen on 5 pixels, one of them labelled 8: share 0.2.
    out = mask_labels_per_supervoxel(sv_of_vertex, pixel_vertex, label_map, 4, min_share=0.3)
    assert out.tolist() == [4, 9, -1, -1]
    out = mask_labels_per_supervoxel(sv_of_vertex, pixel_vertex, label_map, 4, min_share=0.2)
    assert out.tolist() == [4, 9, 8, -1]


def test_only_unlabelled_pixels_give_minus_one():
    sv_of_vertex, pixel_vertex, _ = _image()
    out = mask_labels_per_supervoxel(sv_of_vertex, pixel_vertex, np.full(pixel_vertex.shape, -1, np.int32), 4)
    assert out.tolist() == [-1, -1, -1, -1]


def test_mask_labels_match_a_naive_count_on_a_random_image():
    rng = np.random.default_rng(3)
    S, V = 50, 400
    sv_of_vertex = rng.integers(-1, S, V)
    pixel_vertex = rng.integers(-1, V, (60, 80))
    label_map = rng.integers(-1, 6, (60, 80)).astype(np.int32)
    got = mask_labels_per_supervoxel(sv_of_vertex, pixel_vertex, label_map, S, min_share=0.3)
    for s in range(S):
        seen = (pixel_vertex >= 0) & (sv_of_vertex[np.maximum(pixel_vertex, 0)] == s)
        labels = label_map[seen]
        labelled = labels[labels >= 0]
        if len(labelled) == 0:
            assert got[s] == -1
            continue
        counts = np.bincount(labelled)
        best = int(np.argmax(counts))  # argmax: the smallest label among ties
        expected = best if counts[best] >= 0.3 * seen.sum() else -1
        assert got[s] == expected, s


def test_bad_images_raise():
    sv_of_vertex, pixel_vertex, label_map = _image()
    with pytest.raises(ValueError, match="same"):
        mask_labels_per_supervoxel(sv_of_vertex, pixel_vertex, label_map[:, :4], 4)
    with pytest.raises(ValueError, match="n_supervoxels"):
        mask_labels_per_supervoxel(sv_of_vertex, pixel_vertex, label_map, 2)
    with pytest.raises(ValueError, match="vertices"):
        mask_labels_per_supervoxel(sv_of_vertex[:4], pixel_vertex, label_map, 4)


def test_same_mask_in_at_least_one_image():
    edges = np.array([[0, 1], [1, 2], [2, 3], [0, 3]])
    images = [
        np.array([5, 5, -1, -1]),  # edge 0 same; -1 == -1 is not a shared mask
        np.array([1, 2, 2, 3]),  # edge 1 same
        np.array([4, 6, 7, 8]),
    ]  # nothing shared
    assert same_mask_edges(edges, images).tolist() == [True, True, False, False]
    same, both = mask_agreement(edges, images)
    assert same.tolist() == [1, 1, 0, 0]
    assert both.tolist() == [3, 2, 2, 2]
    with pytest.raises(ValueError, match="all be"):
        same_mask_edges(edges, [np.arange(4), np.arange(5)])
    # A generator works (one image in memory at a time).
    assert same_mask_edges(edges, (im for im in images)).tolist() == [True, True, False, False]


def test_same_mask_edges_is_fast_and_matches_a_naive_loop():
    rng = np.random.default_rng(0)
    S, E, n_images = 20_000, 100_000, 100
    edges = rng.integers(0, S, (E, 2))
    images = [np.where(rng.random(S) < 0.5, -1, rng.integers(0, 400, S)) for _ in range(n_images)]
    t = time.perf_counter()
    got = same_mask_edges(edges, images)
    elapsed = time.perf_counter() - t
    assert elapsed < 1.0, elapsed
    sub = rng.choice(E, 300, replace=False)
    for k in sub:
        i, j = edges[k]
        expected = any(im[i] >= 0 and im[i] == im[j] for im in images)
        assert got[k] == expected
    # P(shared in one image) = 0.25 / 400, so 1 - (1 - 0.000625)^100 = 6 % of the edges.
    assert 0.05 < got.mean() < 0.07


def test_photo_weights_on_the_0_255_scale():
    colors = np.array([[0.5, 0.5, 0.5], [0.5, 0.5, 0.5 + 1 / 255], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    edges = np.array([[0, 0], [0, 1], [2, 3]])
    w = photo_weights(edges, colors, gamma=2.0)
    assert w[0] == pytest.approx(2.0)  # identical colours: gamma
    assert w[1] == pytest.approx(1.0)  # one grey level: gamma / 2
    assert w[2] == pytest.approx(2.0 / (3 * 255.0**2 + 1))
    with pytest.raises(ValueError, match="0..255"):
        photo_weights(edges, colors * 255, gamma=2.0)
    with pytest.raises(ValueError, match="gamma"):
        photo_weights(edges, colors, gamma=0.0)


def test_concave_edges_cut_where_a_surface_folds_inwards_not_at_convex_edges():
    from addon.core.graph import concave_edges

    # Supervoxels of a box standing on a floor (box occupies x < 0): the floor beside it,
    # the box's side facing +x, the box's top.
    centroids = np.array([[0.1, 0, 0], [0, 0, 0.1], [-0.1, 0, 0.2], [0.2, 0, 0]])
    normals = np.array([[0, 0, 1.0], [1.0, 0, 0], [0, 0, 1.0], [0, 0, 1.0]])
    edges = np.array([[0, 1], [1, 2], [0, 3]])  # floor-side, side-top, floor-floor
    assert concave_edges(edges, centroids, normals, 25.0).tolist() == [True, False, False]
    # A gentler fold than the angle is kept; normals flipped inwards turn concave convex.
    tilted = normals.copy()
    tilted[1] = [np.sin(np.radians(20)), 0, np.cos(np.radians(20))]
    assert not concave_edges(edges, centroids, tilted, 25.0)[0]
    assert concave_edges(edges, centroids, -normals, 25.0).tolist() == [False, True, False]
    with pytest.raises(ValueError, match="centroids and normals"):
        concave_edges(edges, centroids, normals[:3], 25.0)


def test_mask_edge_weights_per_rule():
    """Edge 0: one mask in 1 of 3 views; edge 1: in 2 of 3; edge 2: never seen by both ends."""
    edges = np.array([[0, 1], [1, 2], [2, 3]])
    views = [np.array([0, 0, 0, -1]), np.array([0, 1, 1, -1]), np.array([0, 2, 1, -1])]
    for rule, want in (("any", [1.0, 1.0, 0.0]), ("majority", [0.0, 1.0, 0.0]), ("fraction", [1 / 3, 2 / 3, 0.0])):
        weights, agreement = mask_edge_weights(edges, views, rule)
        assert np.allclose(weights, want), rule
        assert np.allclose(agreement, [1 / 3, 2 / 3, 1.0])  # 1 where no view sees both ends
