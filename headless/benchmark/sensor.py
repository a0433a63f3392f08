"""The benchmark's realistic tier: every scan reconstructed from simulated depth frames.

``headless/benchmark/rooms.py`` builds the rooms, their changes and the trajectories and
ray casts the *exact* state. With ``realism="sensor"`` each scan is instead made the way a
real 3RScan scan is made:

1. **A depth camera along the scan's own path.** The trajectory's key poses plus the
   poses halfway between them (the sweep), the phone held sideways (a 90° roll on every
   pose, so the stored images look turned, as in 3RScan). Depth ``DEPTH_INTR`` (224x172)
   and colour ``COLOR_INTR`` (960x540) share the pose, with their own intrinsics. Each
   depth pixel is ray cast against the true room state, then degraded
   (``SensorModel``): axial noise ``sigma(z, theta) = 1.2 mm + 1.9 mm/m^2 (z - 0.4 m)^2 +
   0.1 mm/sqrt(z) * theta^2 / (pi/2 - theta)^2`` (Nguyen, Izadi, Lovell 2012, the
   structured-light/ToF depth noise model), inverse-depth quantisation (steps of
   ``quant * z^2``), storage in whole millimetres, and missing returns in coherent blobs:
   at grazing angles, on dark or shiny materials, beyond ~4 m, and at depth edges (mixed
   pixels a real sensor filters out).
2. **Tracking error.** The poses the reconstruction uses (and that are written) are the
   true ones with a slow random-walk drift and a small per-frame jitter, so surfaces seen
   from distant frames disagree by millimetres, as in real fused scans.
3. **TSDF fusion** (``TSDF``): voxel-hashed in blocks of 4^3 voxels of ``voxel`` m; every
   frame updates the blocks around its points, each voxel centre projected into the
   depth image (projective signed distance, truncated at ``trunc``), running weighted
   average. **Marching cubes** (``skimage.measure.marching_cubes``) on cubes whose eight
   corners were observed; components under ``MIN_COMPONENT_FACES`` dropped. What the
   camera never saw stays a hole; behind a removed object the rescan holds only what the
   sensor saw there.
4. **Colour from the frames**: each vertex averages the colour pixels it projects to in
   the frames where it is visible (depth test against that frame's sensor depth),
   weighted by view angle and distance.
5. **Decimation** to real densities: some scans keep the dense marching-cubes mesh
   (~1.5 cm edges), others are vertex-clustered to 3-5 cm cells (3-6 cm edges).
6. **Ground truth transferred from the source instances**: each reconstructed vertex takes
   the ``objectId`` of the nearest point of the true state's surface within
   ``GT_RADIUS``, else 0 (unlabelled).

The frames written are the simulated sensor's (noisy, holed depth; colour from the true
state under the scan's lighting). Everything is deterministic for a seed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from addon.core.geometry import transform_points
from addon.core.scan import Intrinsics

#: Colour camera (3RScan: 960x540) and depth camera (3RScan: 224x172), same pose.
COLOR_INTR = Intrinsics(fx=756.0, fy=756.0, cx=479.5, cy=269.5, width=960, height=540)
DEPTH_INTR = Intrinsics(fx=177.0, fy=177.0, cx=111.5, cy=85.5, width=224, height=172)
#: TSDF voxel and truncation (metres).
VOXEL, TRUNC = 0.02, 0.06
BLOCK = 4
#: A reconstructed vertex takes the id of the true surface within this distance (metres).
GT_RADIUS = 0.05
#: Connected pieces of the reconstruction with fewer faces are dropped (sensor speckle).
MIN_COMPONENT_FACES = 60
#: Things whose surfaces return little or no depth (glass, screens, glazed ceramics).
SHINY_LABELS = ("window", "monitor", "vase")
SENSOR_NAME = "simulated hand-held RGB-D (sensor tier)"


@dataclass(frozen=True)
class SensorModel:
    """The depth camera's error model (metres, radians)."""

    sigma0: float = 0.0012        # axial noise at 0.4 m
    sigma2: float = 0.0019        # growth per m^2 of (z - 0.4 m)
    sigma_angle: float = 0.0001   # angle term's scale (times 1/sqrt(z))
    quant: float = 0.0015         # inverse-depth step: depth steps of quant * z^2
    min_range: float = 0.25
    max_range: float = 4.0        # half the returns are lost here, none beyond +0.5 m
    range_ramp: float = 0.5
    grazing: tuple = (0.12, 0.35)  # |cos incidence|: no return below, all above
    dark: tuple = (0.06, 0.25)     # albedo luminance: no return below, all above
    shiny_keep: float = 0.15       # share of returns kept on shiny things off-normal
    edge_jump: float = 0.04        # relative depth jump that marks a mixed pixel
    blob: int = 6                  # dropout blobs are about this many pixels across
    drift_m: float = 0.0006        # random-walk tracking drift per frame
    drift_deg: float = 0.02
    jitter_m: float = 0.0015       # independent per-frame pose error
    jitter_deg: float = 0.05

    def sigma(self, z: np.ndarray, cos_inc: np.ndarray) -> np.ndarray:
        theta = np.arccos(np.clip(cos_inc, 0.0, 1.0))
        ang = theta ** 2 / np.maximum(math.pi / 2 - theta, 0.05) ** 2
        return self.sigma0 + self.sigma2 * (z - 0.4) ** 2 + self.sigma_angle / np.sqrt(np.maximum(z, 0.1)) * ang


def _ramp(x, lo, hi):
    return np.clip((x - lo) / (hi - lo), 0.0, 1.0)


def _axis_angle(axis, angle: float) -> np.ndarray:
    a = np.asarray(axis, float)
    a = a / max(np.linalg.norm(a), 1e-12)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def sensor_poses(eyes, targets, rng) -> np.ndarray:
    """(2n-1, 4, 4) true camera->world poses of the sweep: the key poses and the ones
    halfway between, with a small hand roll plus the 90° roll of a phone held sideways."""
    from .rooms import poses_from

    eyes, targets = np.asarray(eyes, float), np.asarray(targets, float)
    n = len(eyes)
    t = np.arange(2 * n - 1) / 2.0
    e = np.stack([np.interp(t, np.arange(n), eyes[:, j]) for j in range(3)], 1)
    g = np.stack([np.interp(t, np.arange(n), targets[:, j]) for j in range(3)], 1)
    roll = math.pi / 2 + np.cumsum(rng.normal(0, np.radians(0.8), len(t)))
    return poses_from(e, g, roll)


def tracked_poses(poses: np.ndarray, model: SensorModel, rng) -> np.ndarray:
    """The poses a tracker would estimate: the first one exact, then a random-walk drift
    plus independent jitter (right-multiplied, i.e. in the camera's frame)."""
    out = np.empty_like(poses)
    drift = np.eye(4)
    for i, P in enumerate(poses):
        if i:
            step = np.eye(4)
            step[:3, :3] = _axis_angle(rng.normal(size=3), np.radians(rng.normal(0, model.drift_deg)))
            step[:3, 3] = rng.normal(0, model.drift_m, 3)
            drift = drift @ step
        jit = np.eye(4)
        jit[:3, :3] = _axis_angle(rng.normal(size=3), np.radians(rng.normal(0, model.jitter_deg)))
        jit[:3, 3] = rng.normal(0, model.jitter_m, 3)
        out[i] = P @ drift @ jit if i else P
    return out


def _blobs(rng, shape, size: int) -> np.ndarray:
    """(H, W) uniform-ish [0, 1) noise that is coherent over ~``size`` pixels."""
    import cv2

    h, w = shape
    low = rng.random((max(2, h // size + 2), max(2, w // size + 2))).astype(np.float32)
    up = cv2.resize(low, (w + 2 * size, h + 2 * size), interpolation=cv2.INTER_CUBIC)[size:size + h, size:size + w]
    # Re-rank to a uniform distribution so that "drop where blob > keep" drops a share
    # ``1 - keep`` of the pixels.
    r = np.empty(up.size, np.float32)
    r[np.argsort(up, axis=None, kind="stable")] = (np.arange(up.size) + 0.5) / up.size
    return r.reshape(h, w)


def simulate_depth(caster, pose, face_normals, albedo_lum, shiny, faces, model: SensorModel, rng,
                   intr: Intrinsics = DEPTH_INTR):
    """One sensor depth frame from the true ``pose``.

    Parameters
    ----------
    caster : rooms._Caster of the true state; face_normals (m, 3) unit; albedo_lum (n,)
        vertex albedo luminance; shiny (n,) bool per vertex; faces (m, 3).

    Returns
    -------
    depth : (H, W) float32 metres after noise and quantisation, 0 = no return
    exact : (H, W) float32 metres of the true surface along the pixel ray (NaN = miss)
    """
    prim, dep, u, v = caster.view(pose, intr)
    H, W = intr.height, intr.width
    hit = prim >= 0
    p = np.where(hit, prim, 0)
    from addon.core.geometry import pixel_rays

    rays = pixel_rays(intr).reshape(-1, 3) @ pose[:3, :3].T
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    cos_inc = np.abs(np.einsum("ij,ij->i", face_normals[p], rays))
    f = faces[p]
    w = np.stack([1 - u - v, u, v], 1)
    lum = (albedo_lum[f] * w).sum(1)
    shiny_hit = shiny[f].any(1)
    z = np.where(hit, dep, np.nan)
    keep = _ramp(cos_inc, *model.grazing) * _ramp(lum, *model.dark)
    keep *= 1.0 - _ramp(z, model.max_range - model.range_ramp, model.max_range + model.range_ramp)
    keep *= np.where(shiny_hit & (cos_inc < 0.97), model.shiny_keep, 1.0)
    keep = np.where(hit & (z > model.min_range), keep, 0.0)
    drop = _blobs(rng, (H, W), model.blob).reshape(-1) >= keep
    noisy = z + rng.normal(0, 1, z.shape) * model.sigma(np.nan_to_num(z, nan=1.0), cos_inc)
    inv = 1.0 / np.maximum(noisy, 1e-3)
    noisy = 1.0 / np.maximum(np.round(inv / model.quant) * model.quant, 1e-6)
    noisy = np.round(noisy * 1000.0) / 1000.0  # stored in mm
    depth = np.where(drop | ~np.isfinite(noisy), 0.0, noisy).reshape(H, W).astype(np.float32)
    # Mixed pixels at depth discontinuities: a real sensor filters them out. A jump is a
    # change of slope (the step to one neighbour differs from the step to the opposite
    # one), so steep but smooth surfaces such as a floor seen at a grazing angle stay.
    zz = np.where(np.isfinite(z), z, 0.0).reshape(H, W)
    pad = np.pad(zz, 1, mode="edge")
    c = pad[1:-1, 1:-1]
    bend = np.maximum(np.abs(pad[1:-1, 2:] + pad[1:-1, :-2] - 2 * c), np.abs(pad[2:, 1:-1] + pad[:-2, 1:-1] - 2 * c))
    edge = bend > model.edge_jump * np.maximum(zz, 0.3)
    depth[edge] = 0.0
    return depth, z.reshape(H, W).astype(np.float32)


class TSDF:
    """A truncated signed distance volume over ``lo``..``hi`` (metres), updated block-wise.

    ``tsdf`` (X, Y, Z) float32 in [-1, 1] (units of ``trunc``; 1 = free or unseen),
    ``weight`` (X, Y, Z) float32 (0 = never observed).
    """

    def __init__(self, lo, hi, voxel: float = VOXEL, trunc: float = TRUNC, max_weight: float = 64.0):
        self.voxel, self.trunc, self.max_weight = float(voxel), float(trunc), float(max_weight)
        self.lo = np.asarray(lo, float)
        n = np.ceil((np.asarray(hi, float) - self.lo) / voxel / BLOCK).astype(int)
        self.nblocks = n
        self.shape = tuple(int(x) for x in n * BLOCK)
        self.tsdf = np.ones(self.shape, np.float32)
        self.weight = np.zeros(self.shape, np.float32)
        g = np.stack(np.meshgrid(*[np.arange(BLOCK)] * 3, indexing="ij"), -1).reshape(-1, 3)
        self._inblock = g  # (512, 3) voxel offsets inside a block
        self._inflat = (g[:, 0] * self.shape[1] + g[:, 1]) * self.shape[2] + g[:, 2]
        self.updates = 0  # voxel updates so far (a cost figure)
        a = self.trunc + self.voxel
        if a > self.voxel * BLOCK:
            raise ValueError(f"truncation {trunc} m must be at most {BLOCK - 1} voxels")
        self._reach = np.array([[dx, dy, dz] for dx in (-a, 0, a) for dy in (-a, 0, a) for dz in (-a, 0, a)])

    def integrate(self, depth: np.ndarray, intr: Intrinsics, pose: np.ndarray) -> None:
        """Fuse one (H, W) depth image (metres, 0 = none) taken from camera->world ``pose``."""
        H, W = depth.shape
        vv, uu = np.nonzero(depth > 0)
        if len(vv) == 0:
            return
        z = depth[vv, uu].astype(np.float64)
        cam = np.stack([(uu - intr.cx) / intr.fx * z, (vv - intr.cy) / intr.fy * z, z], 1)
        pts = transform_points(pose, cam)
        # Blocks the truncation band around every point reaches. Points are first merged per
        # voxel; then the offsets {-a, 0, a}^3 with a = trunc + voxel <= the block size reach
        # every block within trunc of the point (no block is skipped between two offsets).
        q = np.floor((pts - self.lo) / self.voxel).astype(np.int64)
        q = q[np.all((q >= -BLOCK) & (q < np.array(self.shape) + BLOCK), 1)] + BLOCK
        span = np.array(self.shape, np.int64) + 2 * BLOCK
        qk = np.unique((q[:, 0] * span[1] + q[:, 1]) * span[2] + q[:, 2])
        q = np.stack([qk // (span[1] * span[2]), (qk // span[2]) % span[1], qk % span[2]], 1) - BLOCK
        centres = self.lo + (q + 0.5) * self.voxel
        b = np.floor((centres[None] + self._reach[:, None] - self.lo) / (self.voxel * BLOCK)).astype(np.int64).reshape(-1, 3)
        ok = np.all((b >= 0) & (b < self.nblocks), 1)
        b = b[ok]
        key = np.unique((b[:, 0] * self.nblocks[1] + b[:, 1]) * self.nblocks[2] + b[:, 2])
        bz = key % self.nblocks[2]
        by = (key // self.nblocks[2]) % self.nblocks[1]
        bx = key // (self.nblocks[1] * self.nblocks[2])
        X, Y, Z = self.shape
        inv = np.linalg.inv(pose)
        R, t = inv[:3, :3], inv[:3, 3]
        # Camera coordinates of every voxel centre = block part + in-block part.
        first = self.lo + (np.stack([bx, by, bz], 1) * BLOCK + 0.5) * self.voxel
        c = ((first @ R.T + t).astype(np.float32)[:, None, :]
             + (self._inblock * self.voxel @ R.T).astype(np.float32)[None]).reshape(-1, 3)
        flat = ((((bx * BLOCK) * Y + by * BLOCK) * Z + bz * BLOCK)[:, None] + self._inflat[None]).reshape(-1)
        zc = c[:, 2]
        front = zc > 1e-3
        zs = np.where(front, zc, np.float32(1))
        u = np.rint(c[:, 0] / zs * np.float32(intr.fx) + np.float32(intr.cx)).astype(np.int32)
        v = np.rint(c[:, 1] / zs * np.float32(intr.fy) + np.float32(intr.cy)).astype(np.int32)
        inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        sel = np.nonzero(inside)[0]
        d = depth[v[sel], u[sel]]
        sdf = d - zc[sel]
        upd = (d > 0) & (sdf > -self.trunc)
        sel, t_new = flat[sel[upd]], np.minimum(np.float32(1), sdf[upd] / np.float32(self.trunc))
        tsdf, weight = self.tsdf.reshape(-1), self.weight.reshape(-1)
        w = weight[sel]
        tsdf[sel] = (tsdf[sel] * w + t_new) / (w + 1)
        weight[sel] = np.minimum(w + 1, self.max_weight)
        self.updates += len(sel)

    def mesh(self):
        """Marching cubes on the observed cubes.

        Returns (vertices (n, 3) float64 metres, faces (m, 3) int64), faces wound so their
        normals point out of the surface (towards where the sensor was)."""
        from scipy.ndimage import binary_erosion
        from skimage.measure import marching_cubes

        obs = self.weight > 0
        idx = np.nonzero(obs.any((1, 2)))[0], np.nonzero(obs.any((0, 2)))[0], np.nonzero(obs.any((0, 1)))[0]
        if any(len(i) == 0 for i in idx):
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
        sl = tuple(slice(i[0], i[-1] + 1) for i in idx)
        t, m = self.tsdf[sl], obs[sl].copy()
        if min(t.shape) < 2:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
        # A cube is meshed only where its whole 3x3x3 neighbourhood was observed: an
        # unobserved corner (tsdf 1) next to a voxel behind a surface would otherwise make
        # a second, false surface at the back of the truncation band (whichever corner the
        # mask is checked at).
        m = binary_erosion(m, structure=np.ones((3, 3, 3), bool), border_value=0)
        if not m.any():
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
        verts, faces, _, _ = marching_cubes(t, level=0.0, spacing=(self.voxel,) * 3, mask=m,
                                            gradient_direction="descent", allow_degenerate=False)
        origin = self.lo + (np.array([s.start for s in sl]) + 0.5) * self.voxel
        return verts.astype(np.float64) + origin, faces.astype(np.int64)


def drop_small_components(vertices, faces, min_faces: int = MIN_COMPONENT_FACES):
    """The mesh without connected pieces of fewer than ``min_faces`` faces (unused
    vertices removed; vertex order otherwise kept). Returns (vertices, faces, kept_vertex_index)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(vertices)
    if len(faces) == 0:
        return vertices[:0], faces, np.zeros(0, np.int64)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    size = np.bincount(lab[faces[:, 0]], minlength=lab.max() + 1)
    faces = faces[size[lab[faces[:, 0]]] >= min_faces]
    return _compact(vertices, faces)


def _compact(vertices, faces):
    used = np.unique(faces)
    remap = np.full(len(vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[faces], used


def vertex_normals(vertices, faces) -> np.ndarray:
    """(n, 3) area-weighted unit vertex normals."""
    fn = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def decimate(vertices, faces, colors, cell: float, offset=(0.0, 0.0, 0.0)):
    """Vertex clustering on a ``cell`` m grid shifted by ``offset`` (3,) m: each occupied
    cell becomes one vertex (the mean of its vertices, colour likewise); degenerate and
    duplicate triangles dropped. (A plane lying on a cell boundary comes out doubled where
    noise puts its vertices on both sides: callers shift the grid off the room's planes.)

    Returns (vertices (k, 3), faces (l, 3), colors (k, 3))."""
    keys = np.floor((vertices - np.asarray(offset, float)) / cell).astype(np.int64)
    _, first, inv = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    order = np.argsort(first)  # keep the cells in first-occurrence order: deterministic, local
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    cid = rank[inv]
    k = len(order)
    cnt = np.bincount(cid, minlength=k)[:, None]
    v = np.stack([np.bincount(cid, vertices[:, j], k) for j in range(3)], 1) / cnt
    c = np.stack([np.bincount(cid, colors[:, j], k) for j in range(3)], 1) / cnt
    f = cid[faces]
    good = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[good]
    # One triangle per vertex triple: clustering folds neighbouring triangles (and the two
    # sides of thin parts) onto the same triple, in either orientation; the first is kept.
    _, keep = np.unique(np.sort(f, 1), axis=0, return_index=True)
    f = f[np.sort(keep)]
    v, f, used = _compact(v, f)
    return v, f, c[used].astype(np.float32)


def color_vertices(vertices, normals, colors_frames, depth_frames, poses, color_intr: Intrinsics = COLOR_INTR,
                   depth_intr: Intrinsics = DEPTH_INTR, tol: float = 0.04):
    """(n, 3) float32 vertex colours averaged over the colour frames that see each vertex.

    A vertex is visible in a frame when it projects inside both images and its camera
    depth agrees with that frame's sensor depth within ``tol`` (+2 % of the depth).
    Weights favour frontal, close views. Vertices no frame colours get the mean colour.
    Also returns the number of frames that coloured each vertex."""
    n = len(vertices)
    acc = np.zeros((n, 3))
    wsum = np.zeros(n)
    hits = np.zeros(n, np.int32)
    for img, dep, P in zip(colors_frames, depth_frames, poses):
        inv = np.linalg.inv(P)
        c = vertices @ inv[:3, :3].T + inv[:3, 3]
        z = c[:, 2]
        front = z > 0.1
        zs = np.where(front, z, 1.0)
        ud = np.round(c[:, 0] / zs * depth_intr.fx + depth_intr.cx).astype(np.int64)
        vd = np.round(c[:, 1] / zs * depth_intr.fy + depth_intr.cy).astype(np.int64)
        uc = np.round(c[:, 0] / zs * color_intr.fx + color_intr.cx).astype(np.int64)
        vc = np.round(c[:, 1] / zs * color_intr.fy + color_intr.cy).astype(np.int64)
        ok = (front & (ud >= 0) & (ud < depth_intr.width) & (vd >= 0) & (vd < depth_intr.height)
              & (uc >= 0) & (uc < color_intr.width) & (vc >= 0) & (vc < color_intr.height))
        d = np.zeros(n)
        d[ok] = dep[vd[ok], ud[ok]]
        ok &= (d > 0) & (np.abs(d - z) < tol + 0.02 * z)
        view = -(c / np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-9)) @ inv[:3, :3]  # camera dir, world
        # view is the unit vector from the vertex towards the camera, in world axes.
        cosv = np.einsum("ij,ij->i", normals, view)
        w = np.where(ok, np.clip(cosv, 0.05, 1.0) / np.maximum(z, 0.3) ** 2, 0.0)
        idx = np.nonzero(w > 0)[0]
        acc[idx] += img[vc[idx], uc[idx]].astype(np.float64) / 255.0 * w[idx, None]
        wsum[idx] += w[idx]
        hits[idx] += 1
    out = np.empty((n, 3), np.float32)
    seen = wsum > 0
    out[seen] = acc[seen] / wsum[seen, None]
    out[~seen] = out[seen].mean(0) if seen.any() else 0.5
    return out, hits


def surface_samples(vertices, faces, ids, spacing: float = 0.01):
    """Points on a triangle mesh about ``spacing`` m apart (a barycentric grid on each
    triangle fine enough for its longest edge, the centroid of small ones) with the id of
    their triangle's first vertex. Returns (points (k, 3), ids (k,), area weights (k,) m^2)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    edge = np.max(np.stack([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1),
                            np.linalg.norm(a - c, axis=1)]), 0)
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    pts, pid, pw = [], [], []
    steps = np.clip(np.ceil(edge / spacing).astype(int), 1, 12)
    for s in np.unique(steps):
        sel = np.nonzero(steps == s)[0]
        if s == 1:
            ij = np.array([[1 / 3, 1 / 3]])
        else:  # a barycentric grid (points on shared edges repeat: harmless for nearest queries)
            ij = np.array([(i, j) for i in range(s + 1) for j in range(s + 1 - i)], float) / s
        w0 = 1 - ij.sum(1)
        p = (a[sel, None] * w0[None, :, None] + b[sel, None] * ij[None, :, 0, None] + c[sel, None] * ij[None, :, 1, None])
        pts.append(p.reshape(-1, 3))
        pid.append(np.repeat(ids[faces[sel, 0]], len(ij)))
        pw.append(np.repeat(area[sel] / len(ij), len(ij)))
    return np.concatenate(pts), np.concatenate(pid), np.concatenate(pw)


@dataclass
class Reconstruction:
    """A reconstructed scan in the room frame (tracking drift included).

    vertices (n, 3), faces (m, 3), colors (n, 3) float32, ids (n,) int32, poses (k, 4, 4)
    the *tracked* camera->world poses written with the frames, depth (k, 172, 224) float32
    sensor metres (0 = none), color (k, 540, 960, 3) uint8, stats dict."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    ids: np.ndarray
    poses: np.ndarray
    depth: np.ndarray
    color: np.ndarray
    stats: dict


def reconstruct(room, layout, eyes, targets, lighting, rng, model: SensorModel = SensorModel(),
                voxel: float = VOXEL, cell: Optional[float] = None) -> Reconstruction:
    """Scan the room state ``layout`` with the simulated sensor along the trajectory and
    reconstruct it (see the module docstring). ``cell`` = None keeps the dense mesh, else
    vertex clustering to ``cell`` m."""
    import time

    import cv2
    from scipy.spatial import cKDTree

    from .rooms import ROOM_HEIGHT, _Caster, assemble

    clock, seconds = time.perf_counter(), {}

    def lap(name):
        nonlocal clock
        now = time.perf_counter()
        seconds[name] = round(now - clock, 2)
        clock = now

    mesh, src_ids = assemble(room, layout)
    shaded = lighting.shade(mesh.albedo, mesh.vertices, mesh.normals)
    caster = _Caster(mesh.vertices, mesh.faces)
    fv = mesh.vertices[mesh.faces]
    fn = np.cross(fv[:, 1] - fv[:, 0], fv[:, 2] - fv[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    lum = mesh.albedo @ np.array([0.3, 0.59, 0.11], np.float32)
    shiny_things = np.array([t for t, th in room.things.items() if th.label in SHINY_LABELS] or [-1])
    shiny = np.isin(src_ids, shiny_things)

    true_poses = sensor_poses(eyes, targets, rng)
    poses = tracked_poses(true_poses, model, rng)
    W, D = room.size
    vol = TSDF((-0.3, -0.3, -0.3), (W + 0.3, D + 0.3, ROOM_HEIGHT + 0.3), voxel=voxel, trunc=3 * voxel)
    depths = np.empty((len(poses), DEPTH_INTR.height, DEPTH_INTR.width), np.float32)
    colors = np.empty((len(poses), COLOR_INTR.height, COLOR_INTR.width, 3), np.uint8)
    exact_valid = 0
    half = COLOR_INTR.scaled(COLOR_INTR.width // 2, COLOR_INTR.height // 2)
    for i, (T, P) in enumerate(zip(true_poses, poses)):
        dep, exact = simulate_depth(caster, T, fn, lum, shiny, mesh.faces, model, rng)
        exact_valid += int(np.isfinite(exact).sum())
        depths[i] = dep
        vol.integrate(dep, DEPTH_INTR, P)
        # Colour is cast at half resolution and upsampled: the source's vertex colours
        # (1.5-3 cm apart) hold no finer detail, and it saves three quarters of the rays.
        prim, _, u, v = caster.view(T, half)
        hit = prim >= 0
        f = mesh.faces[np.where(hit, prim, 0)]
        rgb = shaded[f[:, 0]] * (1 - u - v)[:, None] + shaded[f[:, 1]] * u[:, None] + shaded[f[:, 2]] * v[:, None]
        rgb = np.where(hit[:, None], rgb + rng.normal(0, 0.01, rgb.shape).astype(np.float32), 0.0)
        img = np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8).reshape(half.height, half.width, 3)
        colors[i] = cv2.resize(img, (COLOR_INTR.width, COLOR_INTR.height), interpolation=cv2.INTER_LINEAR)
    returns = float((depths > 0).sum() / max(exact_valid, 1))
    lap("frames_and_fusion")

    verts, faces = vol.mesh()
    verts, faces, _ = drop_small_components(verts, faces)
    normals = vertex_normals(verts, faces)
    col, hits = color_vertices(verts, normals, colors, depths, poses)
    dense_n = len(verts)
    lap("mesh_and_colour")
    if cell is not None:
        verts, faces, col = decimate(verts, faces, col, cell, offset=rng.uniform(0.2, 0.8, 3) * cell)
        verts, faces, kept = drop_small_components(verts, faces, min_faces=max(4, MIN_COMPONENT_FACES // 10))
        col = col[kept]

    # Ground truth from the source instances: the nearest true surface within GT_RADIUS.
    sp, sid, sw = surface_samples(mesh.vertices, mesh.faces, src_ids, spacing=0.015)
    tree = cKDTree(sp, balanced_tree=False, compact_nodes=False)
    dist, near = tree.query(verts, distance_upper_bound=GT_RADIUS)
    ids = np.where(np.isfinite(dist), sid[np.minimum(near, len(sid) - 1)], 0).astype(np.int32)
    lap("decimation_and_labels")
    # How the reconstruction differs from the truth: surface error and holes.
    err = dist[np.isfinite(dist)]
    rtree = cKDTree(verts, balanced_tree=False, compact_nodes=False)
    cover = max(GT_RADIUS, 0.75 * (cell or voxel))
    dsrc, _ = rtree.query(sp, distance_upper_bound=cover)
    e = np.linalg.norm(np.diff(verts[faces][:, [0, 1, 2, 0]], axis=1), axis=2).reshape(-1) if len(faces) else np.zeros(1)
    stats = {"frames": int(len(poses)), "voxel_m": voxel, "decimation_cell_m": cell,
             "dense_vertices": int(dense_n), "vertices": int(len(verts)), "faces": int(len(faces)),
             "median_edge_m": float(np.median(e)), "tsdf_updates": int(vol.updates),
             "returns_share": returns,
             "uncolored_share": float((hits == 0).mean()) if len(hits) else 0.0,
             "surface_error_median_m": float(np.median(err)) if len(err) else None,
             "surface_error_p90_m": float(np.percentile(err, 90)) if len(err) else None,
             "unlabelled_share": float((ids == 0).mean()) if len(ids) else 0.0,
             "true_surface_missing_share": float(sw[~np.isfinite(dsrc)].sum() / sw.sum())}
    lap("statistics")
    stats["seconds"] = seconds
    return Reconstruction(verts, faces, col, ids, poses, depths, colors, stats)
