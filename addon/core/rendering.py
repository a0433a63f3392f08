"""Exact depth and colour renders of a scan from posed pinhole cameras.

Two backends share one interface:

* ``"embree"`` (:class:`addon.core.raycast.EmbreeRenderer`): ray casting with the
  ``embreex`` package; no Blender needed, and it returns the hit triangle per pixel.
* ``"cycles"`` (:class:`addon.blender.render_cycles.CyclesRenderer`): Blender's Cycles
  on the CPU through ``bpy``. The core never imports the Blender bridge: importing
  :mod:`addon.blender.render_cycles` registers the backend with :func:`register_backend`
  (the add-on, ``headless/`` and the tests do so where ``bpy`` exists).

Both follow the conventions of :mod:`addon.core.scan`: OpenCV camera-to-world poses,
integer pixel coordinates at pixel centres, depth = camera-space z in metres with NaN
where no surface is hit. A renderer is built once per scan (building the acceleration
structure is the expensive part) and then renders every pose of a run::

    with make_renderer("embree", scan, intrinsics) as renderer:
        for pose in scan.frames.poses:
            view = renderer.render(pose)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Protocol

import numpy as np

from .errors import InputError
from .geometry import is_rigid
from .scan import Intrinsics, Scan

BACKENDS = ("embree", "cycles")

# Backends provided from outside the core (by the Blender bridge), by name.
_REGISTERED: dict[str, Callable[..., "Renderer"]] = {}


def register_backend(name: str, factory: Callable[..., "Renderer"]) -> None:
    """Make ``make_renderer(name, scan, intrinsics)`` call ``factory(scan, intrinsics)``."""
    if name not in BACKENDS:
        raise ValueError(f"unknown renderer backend {name!r}")
    _REGISTERED[name] = factory


@dataclass
class RenderedView:
    """One rendered view.

    Attributes
    ----------
    depth : (H, W) float32
        Camera-space z in metres; NaN where nothing is hit.
    color : (H, W, 3) uint8
        RGB of the vertex colours, unlit, in the colour space they are stored in
        (``round(scan.colors * 255)`` on a flat-coloured face); 0 where nothing is hit.
    tri_id : (H, W) int32 or None
        Index into ``scan.faces`` of the triangle seen at each pixel, -1 where nothing is
        hit (both backends provide it; the pipeline maps pixels to vertices with it).
    """

    depth: np.ndarray
    color: np.ndarray
    tri_id: Optional[np.ndarray] = None

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool: pixels where a surface was hit."""
        return np.isfinite(self.depth)


class Renderer(Protocol):
    """A renderer bound to one scan and one set of intrinsics.

    Implementations subclass this protocol explicitly, which gives them the
    context-manager methods below (``with`` closes the renderer).
    """

    name: str

    def __init__(self, scan: Scan, intrinsics: Intrinsics): ...

    def render(self, pose_c2w: np.ndarray) -> RenderedView:
        """Render the scan from the (4, 4) OpenCV camera-to-world pose ``pose_c2w``."""
        ...

    def close(self) -> None:
        """Free what the renderer holds (scene data, temporary files)."""
        ...

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def check_scan(scan: Scan) -> None:
    """Raise :class:`InputError` unless ``scan`` is a mesh a renderer can draw.

    Checks: at least one triangle, finite vertices, face indices inside the vertex
    array, one colour per vertex.
    """
    where = scan.path or scan.id
    if len(scan.faces) == 0:
        raise InputError(where, "the mesh has no faces to render")
    if not np.isfinite(scan.vertices).all():
        raise InputError(where, "the mesh has non-finite vertex coordinates")
    if scan.faces.min() < 0 or scan.faces.max() >= scan.n_vertices:
        raise InputError(where, f"a face index is outside the {scan.n_vertices} vertices")
    if len(scan.colors) != scan.n_vertices:
        raise InputError(where, f"{len(scan.colors)} colours for {scan.n_vertices} vertices")


def check_intrinsics(intr: Intrinsics) -> None:
    """Raise :class:`InputError` unless ``intr`` describes a usable pinhole camera."""
    if intr.width < 1 or intr.height < 1:
        raise InputError(None, f"image size {intr.width}x{intr.height} is empty")
    values = np.array([intr.fx, intr.fy, intr.cx, intr.cy], dtype=np.float64)
    if not np.isfinite(values).all() or intr.fx <= 0 or intr.fy <= 0:
        raise InputError(None, f"focal lengths must be finite and positive, got fx={intr.fx}, fy={intr.fy}")


def check_pose(pose_c2w: np.ndarray) -> np.ndarray:
    """The pose as a (4, 4) float64 array; :class:`InputError` unless it is rigid."""
    pose = np.asarray(pose_c2w, dtype=np.float64)
    if not is_rigid(pose):
        raise InputError(None, "a camera pose is not a rigid 4x4 camera-to-world transform")
    return pose


def colors_to_uint8(colors: np.ndarray) -> np.ndarray:
    """Colours in [0, 1] (any shape) to uint8, rounding to the nearest level."""
    return np.round(np.clip(colors, 0.0, 1.0) * 255.0).astype(np.uint8)


def make_renderer(backend: str, scan: Scan, intrinsics: Intrinsics) -> Renderer:
    """Build the renderer called ``backend`` (one of :data:`BACKENDS`) for ``scan``.

    Raises :class:`InputError` for an unknown backend, or when the package the backend
    needs (``embreex``, or ``bpy`` for a backend that the Blender bridge registers) is
    not installed.
    """
    if backend == "embree":
        try:
            from .raycast import EmbreeRenderer
        except ImportError as e:
            if e.name is None or not e.name.startswith("embreex"):
                raise
            raise InputError(
                None, "the embree renderer needs the 'embreex' package (pip install --no-deps embreex)"
            ) from e
        return EmbreeRenderer(scan, intrinsics)
    if backend in _REGISTERED:
        return _REGISTERED[backend](scan, intrinsics)
    if backend == "cycles":
        raise InputError(
            None, "the cycles renderer needs Blender's 'bpy' module (run inside Blender or pip install bpy)"
        )
    raise InputError(None, f"unknown renderer {backend!r} (choose from {', '.join(BACKENDS)})")
