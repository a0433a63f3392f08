"""The weights-free default segmenter: colour regions and depth regions.

Colour (``(H, W, 3) uint8`` RGB)
    1. Felzenszwalb-Huttenlocher graph segmentation (``skimage.segmentation.felzenszwalb``)
       on the image scaled so its long side is at most ``work_size`` pixels (the graph
       step dominates the cost: ~60 ms at 320x240 here, ~12 ms at 160x120).
    2. Labels are brought back to full resolution (nearest neighbour), then
       ``refine_passes`` passes move every boundary pixel to the adjacent region whose
       mean colour is nearest to the pixel's own colour (undoes the upsampling steps and
       the rings Felzenszwalb's smoothing leaves straddling edges).
    3. Adjacent regions whose mean CIE-Lab colours differ by less than ``merge_delta_e``
       are merged, in rounds of *mutually closest* pairs with means updated after each
       round, so a chain of gradually changing regions does not collapse into one (the
       floor must not swallow a similar-looking object, DESIGN.md §7). This removes
       the thin strips Felzenszwalb leaves along edges and splits of texture.
    4. The boundary snapping of step 2 once more.

Depth (``(H, W)`` float metres, NaN = nothing seen)
    Regions are surfaces bounded by *depth jumps* and *concave creases*:

    * jump between two neighbouring pixels: the inverse depth ``1/z`` (affine in the
      pixel coordinates on any plane, whatever the intrinsics) departs from its linear
      continuation from **both** sides by more than ``jump`` relative; the farther
      pixel of the pair becomes a boundary. Grazing views of a floor stay one piece.
    * concave crease: the normals (from depth gradients) on either side of a pixel
      differ by more than ``crease_deg`` and the surface folds *towards* the camera
      (``(n_a - n_b) . (X_a - X_b) < 0``, the local-convexity test of Stein et al.,
      CVPR 2014). Objects meet floors, walls and tables in concave creases, while an
      object's own edges are mostly convex, so a box stays one region instead of
      splitting into faces. Convexity is invariant to the assumed focal length, only
      the angle depends on it: pass ``focal_px`` when the intrinsics are known.
      "Either side" is 1, 2 and 4 pixels away (``crease_spans``): a fused
      reconstruction rounds a corner over several centimetres (a 2 cm TSDF), so the
      normals of direct neighbours differ by a few degrees only; the wider spans find
      such creases (a test: a floor-wall corner rounded to 4-12 cm is cut only with
      them). On the sensor tier's tuning seed spans (1, 3), (1, 4), (1, 2, 4) and
      (1, 2, 3, 4, 6) gave the same R@0.25 (85.7 against 80.4 for ``sam-depth`` with
      span 1 alone).

    Then 4-connected components (``cv2.connectedComponentsWithStats``) of the remaining
    pixels, regions under ``min_region`` pixels are dropped, and boundary / dropped
    pixels join the neighbouring region of the most similar depth when the step is
    smaller than ``jump`` (up to ``fill_passes`` pixels deep); others stay -1.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ..core.errors import InputError
from .base import COLOR, Segmenter, image_kind, relabel_consecutive, valid_depth

# The four axis-aligned neighbour offsets (dy, dx).
_NEIGHBOURS = ((-1, 0), (1, 0), (0, -1), (0, 1))


def _shifted(a: np.ndarray, dy: int, dx: int, fill) -> np.ndarray:
    """``out[y, x] = a[y + dy, x + dx]``, ``fill`` outside the image (first two axes)."""
    out = np.full_like(a, fill)
    H, W = a.shape[:2]
    ys, yd = slice(max(dy, 0), H + min(dy, 0)), slice(max(-dy, 0), H + min(-dy, 0))
    xs, xd = slice(max(dx, 0), W + min(dx, 0)), slice(max(-dx, 0), W + min(-dx, 0))
    out[yd, xd] = a[ys, xs]
    return out


# --------------------------------------------------------------------------- colour
def _region_stats(labels: np.ndarray, values: np.ndarray, n: int):
    """Per-region pixel counts (n,) and channel sums (n, C) of ``values`` (H, W, C)."""
    flat = labels.ravel()
    counts = np.bincount(flat, minlength=n).astype(np.float64)
    sums = np.stack([np.bincount(flat, values[..., c].ravel(), minlength=n) for c in range(values.shape[2])], axis=1)
    return counts, sums


def _adjacent_pairs(labels: np.ndarray, n: int) -> np.ndarray:
    """(m, 2) int64 unique pairs ``a < b`` of 4-adjacent region ids."""
    a = np.concatenate([labels[:, :-1].ravel(), labels[:-1, :].ravel()]).astype(np.int64)
    b = np.concatenate([labels[:, 1:].ravel(), labels[1:, :].ravel()]).astype(np.int64)
    diff = a != b
    lo, hi = np.minimum(a[diff], b[diff]), np.maximum(a[diff], b[diff])
    key = np.unique(lo * n + hi)
    return np.stack([key // n, key % n], axis=1)


def _merge_similar(labels: np.ndarray, lab: np.ndarray, max_delta: float) -> np.ndarray:
    """Merge adjacent regions with mean Lab distance < ``max_delta`` (mutual-nearest rounds).

    ``labels`` (H, W) int, ids 0..n-1; ``lab`` (H, W, 3) float32 CIE-Lab. Returns (H, W) ids.
    """
    n = int(labels.max()) + 1
    counts, sums = _region_stats(labels, lab, n)
    pairs = _adjacent_pairs(labels, n)
    root = np.arange(n)
    while len(pairs):
        mean = sums / np.maximum(counts, 1.0)[:, None]
        d = np.linalg.norm(mean[pairs[:, 0]] - mean[pairs[:, 1]], axis=1)
        # Each region's closest neighbour: sort (region, distance) and take the first.
        node = np.concatenate([pairs[:, 0], pairs[:, 1]])
        other = np.concatenate([pairs[:, 1], pairs[:, 0]])
        order = np.lexsort((np.concatenate([d, d]), node))
        first = np.ones(len(order), dtype=bool)
        first[1:] = node[order][1:] != node[order][:-1]
        best = np.full(n, -1)
        best[node[order][first]] = other[order][first]
        a, b = pairs[:, 0], pairs[:, 1]
        go = (best[a] == b) & (best[b] == a) & (d < max_delta)
        if not go.any():
            break
        # Mutual pairs form a matching: each region merges with at most one other.
        a, b = a[go], b[go]
        counts[a] += counts[b]
        sums[a] += sums[b]
        counts[b] = 0.0
        sums[b] = 0.0
        step = np.arange(n)
        step[b] = a
        root = step[root]
        p = step[pairs]
        p = p[p[:, 0] != p[:, 1]]
        p.sort(axis=1)
        pairs = np.unique(p, axis=0)
    return root[labels]


def _refine_boundaries(labels: np.ndarray, lab: np.ndarray, passes: int) -> np.ndarray:
    """Move boundary pixels to the 4-adjacent region whose mean Lab colour is nearest."""
    for _ in range(passes):
        n = int(labels.max()) + 1
        counts, sums = _region_stats(labels, lab, n)
        mean = sums / np.maximum(counts, 1.0)[:, None]
        nb = np.stack([_shifted(labels, dy, dx, -1) for dy, dx in _NEIGHBOURS])
        nb = np.where(nb < 0, labels[None], nb)  # outside the image: no candidate
        ys, xs = np.nonzero((nb != labels[None]).any(axis=0))
        if len(ys) == 0:
            break
        cand = np.concatenate([labels[ys, xs][None], nb[:, ys, xs]])  # (5, k)
        cost = ((mean[cand] - lab[ys, xs][None]) ** 2).sum(axis=-1)
        labels = labels.copy()
        labels[ys, xs] = cand[cost.argmin(axis=0), np.arange(len(ys))]
    return labels


def color_regions(
    rgb: np.ndarray,
    scale: float = 200.0,
    sigma: float = 0.8,
    min_size: int = 30,
    merge_delta_e: float = 10.0,
    work_size: int = 160,
    refine_passes: int = 2,
) -> np.ndarray:
    """Colour regions of an ``(H, W, 3) uint8`` RGB image; ``(H, W) int32`` ids 0..K-1.

    ``scale``, ``sigma`` and ``min_size`` are Felzenszwalb's (at the working
    resolution, long side ``work_size`` px); ``merge_delta_e`` is in CIE-Lab units.
    """
    from skimage.segmentation import felzenszwalb

    H, W = rgb.shape[:2]
    s = min(1.0, work_size / max(H, W))
    small = (
        rgb if s == 1.0 else cv2.resize(rgb, (max(2, round(W * s)), max(2, round(H * s))), interpolation=cv2.INTER_AREA)
    )
    labels = felzenszwalb(small, scale=scale, sigma=sigma, min_size=min_size).astype(np.int32)
    if s != 1.0:
        labels = cv2.resize(labels, (W, H), interpolation=cv2.INTER_NEAREST)
    lab = cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)
    # Snap first: Felzenszwalb's smoothing leaves rings that straddle an edge (half object,
    # half background); their mixed mean would block merging the object's pieces.
    labels = _refine_boundaries(relabel_consecutive(labels), lab, refine_passes)
    labels = _merge_similar(relabel_consecutive(labels), lab, merge_delta_e)
    labels = _refine_boundaries(relabel_consecutive(labels), lab, refine_passes)
    return relabel_consecutive(labels)


# ---------------------------------------------------------------------------- depth
def _derivative(X: np.ndarray, ok: np.ndarray, axis: int) -> np.ndarray:
    """Central difference of camera points X (3, H, W) along image ``axis`` (0 = rows,
    1 = columns); one-sided where a neighbour has no depth or lies outside the image, so
    creases are found up to the border. NaN where neither side exists."""
    Xt, okt = np.moveaxis(X, axis + 1, 1), np.moveaxis(ok, axis, 0)
    fwd = np.zeros_like(Xt)
    fwd[:, :-1] = Xt[:, 1:] - Xt[:, :-1]
    f_ok = np.zeros_like(okt)
    f_ok[:-1] = okt[1:] & okt[:-1]
    bwd = np.zeros_like(Xt)
    bwd[:, 1:] = fwd[:, :-1]
    b_ok = np.zeros_like(okt)
    b_ok[1:] = f_ok[:-1]
    d = fwd * f_ok + bwd * b_ok  # both: the central difference; one: one-sided
    d[:, ~(f_ok | b_ok)] = np.nan
    return np.moveaxis(d, 1, axis + 1)


def _normals(X: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """(3, H, W) unit normals facing the camera from camera points X (3, H, W); NaN unknown."""
    a, b = _derivative(X, ok, 1), _derivative(X, ok, 0)
    n = np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])
    with np.errstate(invalid="ignore", divide="ignore"):
        towards = np.where((n * X).sum(axis=0) > 0, -1.0, 1.0)  # n . X < 0: faces the camera
        n *= towards / np.sqrt((n * n).sum(axis=0))
    return n


def _concave_creases(X: np.ndarray, n: np.ndarray, max_cos: float, spans=(1,)) -> np.ndarray:
    """(H, W) bool: pixels whose two neighbours ``s`` pixels away along x or along y (for
    each ``s`` in ``spans``) lie on surfaces folding towards the camera by more than the
    crease angle. X, n: (3, H, W). A span above 1 finds creases that a fused
    reconstruction has rounded over several pixels."""
    out = np.zeros(X.shape[1:], dtype=bool)
    for s in spans:
        for axis in (1, 2):
            if X.shape[axis] <= 2 * s:
                continue
            a, b, c = [slice(None)] * 3, [slice(None)] * 3, [slice(None)] * 3
            a[axis], b[axis], c[axis] = slice(None, -2 * s), slice(2 * s, None), slice(s, -s)
            na, nb, Xa, Xb = n[tuple(a)], n[tuple(b)], X[tuple(a)], X[tuple(b)]
            with np.errstate(invalid="ignore"):
                bent = (na * nb).sum(axis=0) < max_cos
                concave = ((na - nb) * (Xa - Xb)).sum(axis=0) < 0
            out[tuple(c[1:])] |= bent & concave  # NaN compares False: unknown normals never cut
    return out


def _jump_far_side(w: np.ndarray, ok: np.ndarray, jump: float) -> np.ndarray:
    """(H, W) bool: the farther pixel of every neighbour pair across a depth jump.

    ``w`` is inverse depth (0 where invalid). A pair (p, q) is a jump when the step
    w[q] - w[p] differs from the step continued from each side (w[p] - w[p-1] and
    w[q+1] - w[q]; 0 where that pixel is missing) by more than ``jump`` * max(w)."""
    far = np.zeros(w.shape, dtype=bool)
    for axis in (0, 1):
        wt, okt, ft = (np.moveaxis(a, axis, 0) for a in (w, ok, far))
        d = wt[1:] - wt[:-1]  # step p -> q, p = row i, q = row i+1
        prev = np.zeros_like(d)
        nxt = np.zeros_like(d)
        both_prev = okt[1:-1] & okt[:-2]
        prev[1:] = np.where(both_prev, wt[1:-1] - wt[:-2], 0.0)
        both_next = okt[2:] & okt[1:-1]
        nxt[:-1] = np.where(both_next, wt[2:] - wt[1:-1], 0.0)
        tol = jump * np.maximum(wt[1:], wt[:-1])
        is_jump = okt[1:] & okt[:-1] & (np.abs(d - prev) > tol) & (np.abs(d - nxt) > tol)
        # Smaller inverse depth = farther: q (row i+1) is far when d < 0.
        ft[1:] |= is_jump & (d < 0)
        ft[:-1] |= is_jump & (d > 0)
    return far


def _fill_from_neighbours(labels: np.ndarray, z: np.ndarray, ok: np.ndarray, jump: float, passes: int) -> np.ndarray:
    """Give unlabelled (0) valid pixels the label of the 4-neighbour of most similar depth,
    when the relative step is below ``jump``; repeated ``passes`` times (one pixel deeper
    each time)."""
    zf = np.where(ok, z, np.inf)
    for _ in range(passes):
        todo = ok & (labels == 0)
        if not todo.any():
            break
        best_lab = np.zeros_like(labels)
        best_rel = np.full(z.shape, np.inf)
        for dy, dx in _NEIGHBOURS:
            nl = _shifted(labels, dy, dx, 0)
            with np.errstate(invalid="ignore"):
                rel = np.abs(_shifted(zf, dy, dx, np.inf) - zf) / zf
            better = todo & (nl > 0) & (rel < jump) & (rel < best_rel)
            best_lab[better] = nl[better]
            best_rel[better] = rel[better]
        grow = best_lab > 0
        if not grow.any():
            break
        labels = np.where(grow, best_lab, labels)
    return labels


def depth_regions(
    depth: np.ndarray,
    jump: float = 0.03,
    crease_deg: float = 35.0,
    min_region: int = 20,
    focal_px: float | None = None,
    fill_passes: int = 8,
    crease_spans=(1, 2, 4),
) -> np.ndarray:
    """Surface regions of an ``(H, W)`` depth image (metres, NaN = none).

    Returns ``(H, W) int32`` ids 0..K-1, -1 where there is no depth or no region.
    ``focal_px`` is the focal length in pixels (None: 0.8 x width, about a 64 degree
    horizontal field of view); the principal point is taken at the image centre.
    """
    z = np.asarray(depth, dtype=np.float64)
    ok = valid_depth(z)
    H, W = z.shape
    f = float(focal_px) if focal_px else 0.8 * W
    zn = np.where(ok, z, np.nan).astype(np.float32)
    u = ((np.arange(W) - (W - 1) / 2.0) / f).astype(np.float32)
    v = ((np.arange(H) - (H - 1) / 2.0) / f).astype(np.float32)
    X = np.stack([zn * u[None, :], zn * v[:, None], zn])  # (3, H, W) camera points
    w = np.where(ok, 1.0 / np.where(ok, z, 1.0), 0.0)

    barrier = ~ok | _jump_far_side(w, ok, jump)
    barrier |= _concave_creases(
        X, _normals(X, ok), math.cos(math.radians(crease_deg)), spans=tuple(int(k) for k in crease_spans)
    )
    _, labels, stats, _ = cv2.connectedComponentsWithStats((~barrier).astype(np.uint8), connectivity=4)
    small = stats[:, cv2.CC_STAT_AREA] < min_region
    small[0] = True  # component 0 is the barrier itself
    labels[small[labels]] = 0
    labels = _fill_from_neighbours(labels, z, ok, jump, fill_passes)
    return relabel_consecutive(labels - 1)


class DefaultSegmenter(Segmenter):
    """Weights-free masks: :func:`color_regions` for colour, :func:`depth_regions` for depth.

    Parameters
    ----------
    color : dict, optional
        Overrides for :func:`color_regions` (``scale``, ``sigma``, ``min_size``,
        ``merge_delta_e``, ``work_size``, ``refine_passes``).
    depth : dict, optional
        Overrides for :func:`depth_regions` (``jump``, ``crease_deg``, ``min_region``,
        ``focal_px``, ``fill_passes``).
    """

    name = "default"
    _COLOR = {"scale": 200.0, "sigma": 0.8, "min_size": 30, "merge_delta_e": 10.0, "work_size": 160, "refine_passes": 2}
    _DEPTH = {
        "jump": 0.03,
        "crease_deg": 35.0,
        "min_region": 20,
        "focal_px": None,
        "fill_passes": 8,
        "crease_spans": (1, 2, 4),
    }

    def __init__(self, color: dict | None = None, depth: dict | None = None):
        for given, known, what in ((color, self._COLOR, "color"), (depth, self._DEPTH, "depth")):
            unknown = set(given or ()) - set(known)
            if unknown:
                raise InputError(
                    None,
                    f"unknown {what} option(s) for the default segmenter: "
                    f"{', '.join(sorted(unknown))}; known: {', '.join(known)}",
                )
        self._color = {**self._COLOR, **(color or {})}
        self._depth = {**self._DEPTH, **(depth or {})}

    @property
    def params(self) -> dict:
        return {"color": dict(self._color), "depth": dict(self._depth)}

    def segment(self, image: np.ndarray) -> np.ndarray:
        if image_kind(image) == COLOR:
            return color_regions(image, **self._color)
        return depth_regions(image, **self._depth)
