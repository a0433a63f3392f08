"""Where a scan's own cameras looked: "never seen" is not "empty".

A render-and-compare seed claims that one scan has free space where the other has a
surface: an *added* seed (a rescan surface in front of the reference's) says the
reference was empty there; a *removed* seed (a reference surface in front of the
rescan's) says the rescan is empty there. A fused reconstruction has no surface wherever
its trajectory never looked (behind and under objects, outside a partial rescan), and
rendering it from the other scan's poses sees *through* such a hole to whatever lies
behind: a hole read as free space.

So a claim stands only where the empty scan's own cameras looked through the point: a
camera of that scan projects the point inside its image, in front of the surface it
observed along that ray by more than ``margin``. The observed surface is the scan's own
captured depth frame where it has them (what the sensor measured), else a render of the
scan's mesh from its own pose (what it reconstructed from there). Where the scan has no
poses at all, nothing is known about its coverage and claims are not filtered (the
caller says so in its log).
"""

from __future__ import annotations

from typing import Callable, Optional

import numpy as np
from scipy.ndimage import minimum_filter

from .errors import InputError
from .params import default
from .scan import Frames, Intrinsics, Scan

#: Frames used at the most (evenly spaced along the sequence): enough to cover a room.
MAX_FRAMES = 120
#: Free space this far (metres) in front of a view's surface counts as seen free (the run's
#: ``seen_margin``).
SEEN_MARGIN = default("seen_margin")


def read_depth_frame(path: str, shift: float) -> np.ndarray:
    """A captured depth image (uint16 units, ``shift`` per metre) as float32 metres, NaN = none."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2:
        raise InputError(path, "cannot read this depth image (expected a one-channel 16-bit image)")
    depth = img.astype(np.float32) / float(shift)
    depth[img == 0] = np.nan
    return depth


def frame_depths(frames: Frames, render: Optional[Callable] = None, max_frames: int = MAX_FRAMES):
    """Per used frame: (pose (4, 4), intrinsics, observed depth (H, W) metres, NaN = none).

    Parameters
    ----------
    frames : Frames
        The scan's own posed frames (poses in the frame the points will be given in).
    render : callable(pose) -> (Intrinsics, (H, W) depth), optional
        Renders the scan's own mesh from one of its poses; used when the frames carry
        no depth images.
    max_frames : int
        Frames used at the most, evenly spaced.

    Yields
    ------
    (pose, intrinsics, depth) tuples; nothing when neither depth images nor ``render``
    are available.
    """
    n = len(frames)
    if n == 0:
        return
    idx = np.unique(np.linspace(0, n - 1, min(max_frames, n)).round().astype(int))
    for i in idx:
        pose = frames.poses[i]
        if frames.depth_paths is not None:
            intr = frames.depth_intrinsics or frames.intrinsics
            depth = read_depth_frame(frames.depth_paths[i], frames.depth_shift)
            if depth.shape != (intr.height, intr.width):
                raise InputError(
                    frames.depth_paths[i],
                    f"the depth image is {depth.shape[1]}x{depth.shape[0]}, expected {intr.width}x{intr.height}",
                )
        elif render is not None:
            intr, depth = render(pose)
        else:
            return
        yield pose, intr, depth


def seen_free(points: np.ndarray, views, margin: float = SEEN_MARGIN, near: float = 0.1) -> np.ndarray:
    """How many of a scan's views looked through each point (saw free space there).

    Parameters
    ----------
    points : (k, 3) float
        Query points in metres (the frame of the views' poses).
    views : iterable of (pose (4, 4) camera-to-world OpenCV, Intrinsics, depth (H, W))
        The scan's own observations (:func:`frame_depths`); depth in metres, NaN = none.
    margin : float
        A point counts as seen free by a view when it lies at least this far in front of
        the surface the view observed at its pixel (metres). The observed depth is the
        minimum over the pixel's 3x3 neighbourhood, so a point just beside a nearer
        surface's silhouette is not called free.
    near : float
        Points closer to a camera than this (metres) are not judged by it.

    Returns
    -------
    (k,) int32
        Number of views that saw free space at each point.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    count = np.zeros(len(points), dtype=np.int32)
    if not len(points):
        return count
    for pose, intr, depth in views:
        intr: Intrinsics
        w2c = np.linalg.inv(np.asarray(pose, dtype=np.float64))
        cam = points @ w2c[:3, :3].T + w2c[:3, 3]
        z = cam[:, 2]
        front = z > near
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.rint(intr.fx * cam[:, 0] / z + intr.cx)
            v = np.rint(intr.fy * cam[:, 1] / z + intr.cy)
        inside = front & (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
        if not inside.any():
            continue
        d = np.asarray(depth, dtype=np.float32)
        valid = np.isfinite(d) & (d > 0)
        # Conservative observed depth: the nearest surface around the pixel; a pixel
        # without a measurement is never free space.
        nearest = minimum_filter(np.where(valid, d, np.inf), size=3, mode="nearest")
        nearest[~valid] = -np.inf
        k = np.flatnonzero(inside)
        obs = nearest[v[k].astype(np.int64), u[k].astype(np.int64)]
        count[k[z[k] < obs - margin]] += 1
    return count


def seen_free_by_own_views(
    scan: Scan, points: np.ndarray, renderer: str, margin: float = SEEN_MARGIN
) -> Optional[np.ndarray]:
    """(k,) int32: how many of ``scan``'s own views saw free space at ``points`` ((k, 3)
    metres, the scan's frame), or None when the scan has no poses. The views are its
    captured depth frames where it has them, else renders of its mesh (with ``renderer``,
    at 160 px wide) from its own poses."""
    frames = scan.frames
    if frames is None or not len(frames):
        return None
    if not len(points):
        return np.zeros(0, dtype=np.int32)
    if frames.depth_paths is not None:
        return seen_free(points, frame_depths(frames), margin=margin)
    from .rendering import make_renderer

    src = frames.intrinsics
    small = src.scaled(160, max(8, int(round(160 * src.height / src.width))))
    with make_renderer(renderer, scan, small) as render:
        views = frame_depths(frames, render=lambda pose: (small, render.render(pose).depth))
        return seen_free(points, views, margin=margin)


def unseen_seeds(
    seed: np.ndarray, vertices: np.ndarray, other: Scan, renderer: str, margin: float = SEEN_MARGIN
) -> Optional[np.ndarray]:
    """The seeds whose claim the other scan cannot back: (m,) int vertex indices of the
    ``seed`` vertices ((n,) bool over ``vertices`` (n, 3) metres) at which no view of
    ``other``'s own (:func:`seen_free_by_own_views`) saw free space; None when ``other``
    has no poses (its coverage is unknown: nothing is dropped)."""
    cand = np.flatnonzero(seed)
    free = seen_free_by_own_views(other, vertices[cand], renderer, margin)
    return None if free is None else cand[free == 0]
