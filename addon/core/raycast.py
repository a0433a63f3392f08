"""Ray casting with Embree (the ``embreex`` package): exact depth, colour and triangle ids.

:class:`RayCaster` answers "which triangle does each ray hit first, and where" for a
triangle mesh; :class:`EmbreeRenderer` uses it to render a scan from posed pinhole
cameras (one ray through every pixel centre).

Embree works in float32. To keep that precision where the geometry is, vertices and ray
origins are shifted by the centre of the mesh's bounding box before they reach Embree
(3RScan-style coordinates are small, but georeferenced scans need not be).
"""

from __future__ import annotations

import numpy as np
from embreex import mesh_construction, rtcore_scene

from .geometry import pixel_rays
from .rendering import RenderedView, Renderer, check_intrinsics, check_pose, check_scan, colors_to_uint8
from .scan import Intrinsics, Scan


class RayCaster:
    """Closest-hit ray queries against one triangle mesh.

    Parameters
    ----------
    vertices : (n, 3) float
        Vertex positions in metres.
    faces : (m, 3) int
        Triangles as vertex indices; ``tri_id`` values returned index these rows.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        vertices = np.asarray(vertices, dtype=np.float64)
        self.offset = 0.5 * (vertices.min(0) + vertices.max(0))  # (3,) float64
        # robust=True: watertight traversal, so rays through shared edges cannot slip
        # between two triangles.
        self._scene = rtcore_scene.EmbreeScene(robust=True)
        mesh_construction.TriangleMesh(
            self._scene,
            np.ascontiguousarray(vertices - self.offset, dtype=np.float32),
            np.ascontiguousarray(faces, dtype=np.int32),
        )

    def cast_rays(self, origins: np.ndarray, directions: np.ndarray):
        """First hit of every ray ``origins[i] + t * directions[i]``, ``t > 0``.

        Parameters
        ----------
        origins : (k, 3) float
            Ray origins in metres (world frame of the mesh).
        directions : (k, 3) float or (1, 3)
            Ray directions; they need not be unit length (``t`` is then in units of
            their length). One row is used for every ray.

        Returns
        -------
        t : (k,) float64
            Ray parameter of the hit; ``inf`` where the ray hits nothing.
        tri_id : (k,) int32
            Index of the face hit; -1 where the ray hits nothing.
        u, v : (k,) float64
            Barycentric coordinates of the hit: the point is
            ``(1 - u - v) * V[f[0]] + u * V[f[1]] + v * V[f[2]]`` (0 where missed).
        """
        origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        t, tri_id, u, v = self._run(origins - self.offset, directions)
        missed = tri_id < 0
        t = np.where(missed, np.inf, t.astype(np.float64))
        u = np.where(missed, 0.0, u.astype(np.float64))
        v = np.where(missed, 0.0, v.astype(np.float64))
        return t, tri_id, u, v

    def _run(self, origins_local: np.ndarray, directions: np.ndarray):
        """Raw Embree query: origins already shifted by ``offset``; float32 results.

        Returns (t, tri_id, u, v) with t, u, v unspecified where ``tri_id`` is -1.
        """
        hit = self._scene.run(
            np.ascontiguousarray(origins_local, dtype=np.float32),
            np.ascontiguousarray(directions, dtype=np.float32).reshape(-1, 3),
            output=1,
        )
        return hit["tfar"], hit["primID"], hit["u"], hit["v"]


class EmbreeRenderer(Renderer):
    """Render a scan with Embree: one ray from the camera centre through each pixel centre.

    Depth is exact to float32 ray precision (about 1e-6 relative); colour is the
    barycentric interpolation of the vertex colours at the hit, as stored (no lighting).
    """

    name = "embree"

    def __init__(self, scan: Scan, intrinsics: Intrinsics):
        check_scan(scan)
        check_intrinsics(intrinsics)
        self.scan = scan
        self.intrinsics = intrinsics
        self._caster = RayCaster(scan.vertices, scan.faces)
        # Camera-space rays with z = 1, so the ray parameter of a hit *is* its depth.
        self._rays_cam = pixel_rays(intrinsics).reshape(-1, 3).astype(np.float32)  # (H*W, 3)
        # Per-face colour terms for c = c0 + u (c1 - c0) + v (c2 - c0): three (m, 3) gathers
        # per render instead of one (k, 3, 3) gather and a weighted sum.
        corner = np.asarray(scan.colors, dtype=np.float32)[scan.faces]  # (m, 3, 3)
        self._c0 = corner[:, 0]
        self._dc1 = corner[:, 1] - corner[:, 0]
        self._dc2 = corner[:, 2] - corner[:, 0]

    def cast_rays(self, origins: np.ndarray, directions: np.ndarray):
        """:meth:`RayCaster.cast_rays` against this renderer's scan."""
        return self._caster.cast_rays(origins, directions)

    def render(self, pose_c2w: np.ndarray) -> RenderedView:
        pose = check_pose(pose_c2w)
        h, w = self.intrinsics.height, self.intrinsics.width
        directions = self._rays_cam @ pose[:3, :3].T.astype(np.float32)
        origins = np.broadcast_to((pose[:3, 3] - self._caster.offset).astype(np.float32), directions.shape)
        t, tri_id, u, v = self._caster._run(origins, directions)
        hit = tri_id >= 0

        depth = np.where(hit, t, np.float32(np.nan))
        f = tri_id[hit]
        uh, vh = u[hit, None], v[hit, None]
        color = np.zeros((h * w, 3), dtype=np.uint8)
        color[hit] = colors_to_uint8(self._c0[f] + uh * self._dc1[f] + vh * self._dc2[f])
        return RenderedView(depth=depth.reshape(h, w), color=color.reshape(h, w, 3), tri_id=tri_id.reshape(h, w))

    def close(self) -> None:
        # The Embree scene is freed with the object; nothing else is held.
        self._caster = None
