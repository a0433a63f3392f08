"""Value types shared by every stage: camera intrinsics, posed frames, and a scan.

Conventions (binding across the code base):

* Units are metres, +Z is up.
* Poses are 4x4 float64 **camera-to-world** matrices in OpenCV axes
  (x right, y down, z forward).
* Images are indexed ``[row, col]``. We follow OpenCV: pixel ``(u, v)`` = ``(col, row)``
  has its centre at integer coordinates, where ``u = fx*x/z + cx``, ``v = fy*y/z + cy``.
* A rendered depth image is float32 camera-space z in metres; pixels where nothing was
  hit hold ``NaN`` (test validity with ``np.isfinite``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Optional, Sequence

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of ``width`` x ``height`` pixels (OpenCV model)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The same camera resampled to ``width`` x ``height`` pixels."""
        sx, sy = width / self.width, height / self.height
        # Pixel centres are integer coordinates: scale about the image corner at -0.5.
        return Intrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=int(width),
            height=int(height),
        )


@dataclass
class Frames:
    """A posed image sequence.

    Attributes
    ----------
    intrinsics : Intrinsics
        Intrinsics of the colour images (and of renders made from these poses unless
        a caller picks others).
    poses : (n, 4, 4) float64
        Camera-to-world, OpenCV axes, in the frame of the scan that owns them.
    color_paths : list of str or None
        One colour image path per pose, where captured images exist.
    depth_paths : list of str or None
        One depth image path per pose (uint16 millimetres, ``depth_shift`` per metre).
    depth_intrinsics : Intrinsics or None
        Intrinsics of the captured depth images, when they differ from the colour ones.
    depth_shift : float
        Depth image units per metre (3RScan: 1000).
    names : list of str
        A stable name per frame (e.g. ``frame-000012``), for outputs and caches.
    """

    intrinsics: Intrinsics
    poses: np.ndarray
    color_paths: Optional[list] = None
    depth_paths: Optional[list] = None
    depth_intrinsics: Optional[Intrinsics] = None
    depth_shift: float = 1000.0
    names: list = field(default_factory=list)

    def __post_init__(self):
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if not self.names:
            self.names = [f"frame-{i:06d}" for i in range(len(self.poses))]

    def __len__(self) -> int:
        return len(self.poses)

    def transformed(self, T: np.ndarray) -> "Frames":
        """The same frames with poses mapped by the 4x4 rigid transform ``T`` (T @ pose)."""
        return replace(self, poses=np.einsum("ij,njk->nik", np.asarray(T, float), self.poses))

    def subset(self, index: Sequence[int]) -> "Frames":
        """The frames at ``index`` (in that order)."""
        index = list(index)
        pick = lambda xs: None if xs is None else [xs[i] for i in index]  # noqa: E731
        return replace(
            self,
            poses=self.poses[index],
            color_paths=pick(self.color_paths),
            depth_paths=pick(self.depth_paths),
            names=[self.names[i] for i in index],
        )


@dataclass
class Scan:
    """A coloured triangle mesh with optional posed frames.

    Attributes
    ----------
    id : str
        The scan's id (3RScan scan id, or the mesh file's stem).
    vertices : (n, 3) float64
        Vertex positions in metres, **in the file's vertex order** (every output that
        names vertices uses these indices).
    faces : (m, 3) int64
        Triangles as vertex indices (polygons are fan-triangulated on load).
    colors : (n, 3) float32
        Vertex colours in [0, 1] (grey 0.5 when the file has none).
    frames : Frames or None
        Posed frames in the same coordinate frame as ``vertices``.
    path : str or None
        The mesh file it was read from.
    """

    id: str
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    frames: Optional[Frames] = None
    path: Optional[str] = None

    def __post_init__(self):
        self.vertices = np.asarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3)
        self.colors = np.asarray(self.colors, dtype=np.float32).reshape(-1, 3)

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    def transformed(self, T: np.ndarray) -> "Scan":
        """A copy with vertices and frame poses mapped by the 4x4 rigid transform ``T``."""
        from .geometry import transform_points

        return replace(
            self,
            vertices=transform_points(T, self.vertices),
            frames=None if self.frames is None else self.frames.transformed(T),
        )
