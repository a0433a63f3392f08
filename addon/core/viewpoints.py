"""Viewpoints that cover a room when a scan comes without poses.

Eyes stand on a ring inside the room's footprint at several heights (knee to head) and
look across the room, slightly down, so low parts such as table legs get seen too (the
paper's stated limitation of hand-held poses).
"""
from __future__ import annotations

import numpy as np

from .geometry import look_at
from .scan import Intrinsics


def default_intrinsics(width: int = 320, height: int = 240, hfov_deg: float = 70.0) -> Intrinsics:
    """A pinhole camera with horizontal field of view ``hfov_deg`` (centred principal point)."""
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    return Intrinsics(f, f, (width - 1) / 2, (height - 1) / 2, width, height)


def coverage_poses(vertices: np.ndarray, heights=(0.5, 1.0, 1.5), n_around: int = 12,
                   ring: float = 0.35) -> np.ndarray:
    """Camera-to-world poses looking into the room from a ring of eye positions.

    Parameters
    ----------
    vertices : (n, 3) the room's vertices (metres, +Z up; the floor is near min z)
    heights : eye heights above the floor, metres
    n_around : eyes per height on the ring
    ring : ring radius as a fraction of the footprint's half extents

    Returns
    -------
    (len(heights) * n_around, 4, 4) float64 poses (OpenCV axes).
    """
    lo, hi = np.percentile(vertices, 1, axis=0), np.percentile(vertices, 99, axis=0)
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    poses = []
    for k, h in enumerate(heights):
        z = lo[2] + h
        for i in range(n_around):
            a = 2 * np.pi * (i + 0.5 * k) / n_around
            eye = np.array([centre[0] + ring * half[0] * np.cos(a),
                            centre[1] + ring * half[1] * np.sin(a), z])
            # Look across the room to the far side, aiming lower from higher eyes.
            target = np.array([centre[0] - 0.9 * half[0] * np.cos(a),
                               centre[1] - 0.9 * half[1] * np.sin(a), lo[2] + 0.4 * h])
            poses.append(look_at(eye, target))
    return np.stack(poses)
