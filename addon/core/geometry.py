"""Small geometric helpers: rigid transforms, projection and back-projection.

All poses are camera-to-world 4x4 matrices in OpenCV axes (see :mod:`addon.core.scan`).
"""

from __future__ import annotations

import numpy as np

from .scan import Intrinsics


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply the 4x4 transform ``T`` to (n, 3) points; returns (n, 3) float64."""
    T = np.asarray(T, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


def rigidity_error(T: np.ndarray) -> float:
    """How far the 4x4 ``T`` is from a rigid motion: max |R^T R - I|, |det R - 1|, bottom row."""
    T = np.asarray(T, dtype=np.float64)
    R = T[:3, :3]
    return float(max(np.abs(R.T @ R - np.eye(3)).max(), abs(np.linalg.det(R) - 1.0), np.abs(T[3] - [0, 0, 0, 1]).max()))


def is_rigid(T: np.ndarray, tol: float = 1e-3) -> bool:
    """True when the 4x4 ``T`` is finite and a rotation plus translation within ``tol``."""
    T = np.asarray(T, dtype=np.float64)
    return T.shape == (4, 4) and bool(np.isfinite(T).all()) and rigidity_error(T) <= tol


def pixel_rays(intr: Intrinsics) -> np.ndarray:
    """(H, W, 3) float64 camera-space ray directions with z = 1, for every pixel centre."""
    u = np.arange(intr.width, dtype=np.float64)
    v = np.arange(intr.height, dtype=np.float64)
    uu, vv = np.meshgrid(u, v)
    return np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones_like(uu)], -1)


def backproject(depth: np.ndarray, intr: Intrinsics, pose: np.ndarray) -> np.ndarray:
    """World points of every pixel of a depth image.

    Parameters
    ----------
    depth : (H, W) float
        Camera z in metres; NaN where nothing was hit.
    intr : Intrinsics
    pose : (4, 4) camera-to-world

    Returns
    -------
    (H, W, 3) float64 world points (NaN where ``depth`` is NaN).
    """
    cam = pixel_rays(intr) * np.asarray(depth, dtype=np.float64)[..., None]
    pose = np.asarray(pose, dtype=np.float64)
    return cam @ pose[:3, :3].T + pose[:3, 3]


def project(points: np.ndarray, intr: Intrinsics, pose: np.ndarray):
    """Project world points into a camera.

    Parameters
    ----------
    points : (n, 3) world points
    intr : Intrinsics
    pose : (4, 4) camera-to-world

    Returns
    -------
    uv : (n, 2) float64 pixel coordinates (integer = pixel centre)
    z : (n,) float64 camera depth (points behind the camera have z <= 0)
    """
    pose = np.asarray(pose, dtype=np.float64)
    R, t = pose[:3, :3], pose[:3, 3]
    cam = (np.asarray(points, dtype=np.float64) - t) @ R  # = R^T (p - t)
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([intr.fx * cam[:, 0] / z + intr.cx, intr.fy * cam[:, 1] / z + intr.cy], 1)
    return uv, z


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) camera-to-world OpenCV pose at ``eye`` looking at ``target`` (+Z up)."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight up or down: pick any x
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T
