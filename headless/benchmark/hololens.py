"""The benchmark's real-sensor tier: pairs made from a real RGB-D sequence (issue 24, item 1).

``../shared/data/hololens-000`` holds 373 frames of one room captured with a Microsoft
HoloLens (540x360 colour, registered uint16-mm depth with ~22 % of the pixels missing,
tracked camera->world poses; see its README). Nothing in the room changes, so every
change a detector lists between two reconstructions of it is a false alarm.
``generate_hololens(root, pairs, seed)`` writes, in the 3RScan layout and ground-truth
contract of the other tiers (``headless/benchmark/rooms.py``, ``evaluate.py``):

* **pair 0, no change**: the reference fused from one part of the frames, the rescan from
  the other. Its ground truth is empty: every detection on it is a false change.
* **pairs 1.., changed**: synthetic objects (boxes, cylinders, flat boards and mats, and
  the furniture ``rooms.py`` builds; 5 cm to 1 m, some low or flat) rendered into the
  *real* depth and colour frames with a z-test, then fused exactly as the untouched
  frames are. Added: in the rescan part's frames only; removed: in the reference part's
  only; moved: in both, at two poses.

How
---
1. **A gravity-aligned frame.** The tracker's world has gravity along no chosen axis, the
   project wants +Z up (DESIGN.md §2). Up is first the direction most perpendicular
   to the cameras' x axes (a held camera barely rolls), then refined by the dominant
   horizontal plane of the back-projected depth (RANSAC, then least squares); the floor is
   the lowest strong peak of the heights along it (``gravity_frame``). ``to_stored``
   rotates up onto +Z with the floor at z = 0. Every
   pose and vertex is written in that frame; both scans share it, so the published
   rescan->reference transform is the identity (the same tracker session: any residual
   disagreement is real tracking error).
2. **Two parts of the sequence.** Frames alternate between the parts in chunks of
   ``CHUNK`` = 8 consecutive frames (about 65 cm of walking): reference = chunks 0, 2, 4 ..,
   rescan = chunks 1, 3, 5 ... Halves (frames 0-185 / 186-372) would each see only ~45 %
   of what the other sees (the walk goes through the room once); alternating single frames
   would give two near-identical reconstructions (neighbouring frames, same tracking
   error). Chunks of 8 give two captures from distinct frames and viewpoints that each
   cover ~80 % of the other (10 cm voxels seen), like a rescan that walks the same room.
   Each seed takes its own chunk length (6-11), boundaries and order (``seed_split``), so
   every seed's no-change pair is its own pair of captures.
3. **Fusion** with the sensor tier's own ``TSDF`` (voxel ``VOXEL`` = 2 cm, truncation
   ``TRUNC`` = 6 cm: HoloLens depth noise measured on the floor here is ~4 mm at 2 m and
   ~2 cm at 4 m, within the band, so no change was needed), its marching cubes,
   ``drop_small_components``, ``color_vertices`` and, as in the sensor tier, half the scans
   vertex-clustered to 3-5 cm cells (``decimate``). Each part's voxel grid is shifted by
   its own random sub-voxel offset, so the two scans do not share a lattice (two real
   captures would not). ``_TSDF`` is ``TSDF`` with a faster but bit-identical block search
   (the truncation band reaches exactly the 3x3x3 blocks around a point's block) and the
   option to re-fuse only chosen blocks: a changed scan re-fuses just the blocks some
   changed pixel can affect, in the same frame order, so its volume equals a full fusion
   of its frames bit for bit (tested) at a fraction of the cost.
4. **Objects on real surfaces.** Support levels are peaks of the height histogram of the
   horizontal vertices (normal within 18° of +Z) of both parts' untouched meshes: the
   floor and table tops. A spot must be seen by both parts (a vertex of each within 2 cm),
   its whole footprint supported in both (a horizontal vertex at the level within 3 cm of
   every footprint sample), nothing of either reconstruction inside the object's box
   (grown 3 cm), clear of the other objects, and the object must be in view in at least
   ``MIN_VIEWS`` frames of each part (probe points in the image, 0.4-5 m away, not behind
   the measured depth).
5. **Rendering into the real frames** (``insert_objects``): each frame's pixels are ray cast
   (embree) against the objects at the depth intrinsics. An object pixel is written where
   the object is nearer than the measured depth or, where the measurement is missing,
   nearer than the untouched reconstruction of both parts along that ray (so an object
   behind a wall is not written through the wall's holes). Depth: camera z plus axial
   noise ``NOISE_SIGMA0 + NOISE_SIGMA2 * z^2`` (the floor residuals of this sequence),
   spatially correlated over ~2 px as the registered HoloLens depth is, stored in mm; no
   return at grazing angles, on dark albedo (the sensor tier's ramp), at the object's
   outline (1 px each side of a depth jump, as the real frames show), and in the real
   frame's thin reprojection-lattice holes (missing pixels a 3x3 opening removes). Each
   frame renders the objects from its pose perturbed by an independent ~2.5 mm / 0.05°
   error, so fused with the tracked poses they are as inconsistent across frames as the
   real surfaces (whose per-frame offsets against the other part's reconstruction vary by
   ~4 mm). Colour: Lambert-shaded albedo times the frame's exposure (its mean luminance
   over the sequence's), plus a little noise. An object written into fewer than
   ``MIN_PIXELS`` depth pixels of a scan that holds it is placed again (``replan``).
6. **Ground truth**: a vertex takes an object's id when that object's true surface is
   within ``GT_RADIUS`` (5 cm, the sensor tier's) and nearer than the untouched
   reconstruction of the same frames (the room's own surface there), else 0. Moves are
   ``rigid`` records (same id, ``transform`` old->new, column-major), removals ``removed``.

The frames each scan was fused from are written as its ``sequence/`` (real colour and
depth with the objects in). ``benchmark_truth.json`` records the parts, frame numbers, the
stored frame, every object (kind, size, poses, written pixels, vertices) and mesh figures.
Everything is deterministic for a seed (``default_rng([seed, pair, scan, STREAM])``).
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Callable, Optional

import numpy as np

from addon.core.errors import InputError
from addon.core.geometry import transform_points
from addon.core.scan import Intrinsics

from . import rooms as S
from .sensor import (
    BLOCK,
    GT_RADIUS,
    MIN_COMPONENT_FACES,
    TRUNC,
    TSDF,
    VOXEL,
    SensorModel,
    color_vertices,
    decimate,
    drop_small_components,
    surface_samples,
    vertex_normals,
)

log = logging.getLogger(__name__)

#: The sequence (read-only, MIT licence; see its README).
DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "hololens-000"
SENSOR_NAME = "Microsoft HoloLens (real frames, hololens-000)"
#: Written into benchmark_truth.json; a set made by another version is made again.
GENERATOR = "scan-changes hololens v2"
REALISM = "hololens"
#: Frames alternate between reference and rescan in chunks of this many (the default of
#: ``split_parts``); each seed takes its own length, CHUNK_MIN .. CHUNK_MIN + CHUNK_CHOICES - 1.
CHUNK = 8
CHUNK_MIN, CHUNK_CHOICES = 6, 6
#: Default number of pairs: one without change and five changed ones.
DEFAULT_PAIRS = 6
#: Random streams: default_rng([seed, pair, scan, STREAM]).
STREAM = 3 << 20
#: Axial depth noise of the inserted objects (metres): sigma(z) = SIGMA0 + SIGMA2 * z^2.
NOISE_SIGMA0, NOISE_SIGMA2 = 0.0015, 0.001
#: Per-frame rigid error the objects are rendered with (metres and degrees per axis): the
#: real frames' median depth offsets against the other part's reconstruction vary by
#: 3.8 mm (std over frames) here; 2.5 mm and 0.05 degrees give about that along the view.
JITTER_M, JITTER_DEG = 0.0025, 0.05
#: Albedo luminance below which an inserted surface returns no depth, above which all
#: (``sensor.SensorModel.dark``).
DARK = SensorModel().dark
#: An object must be in view in at least this many frames of each part.
MIN_VIEWS = 6
#: ... and written into at least this many depth pixels of each scan that holds it.
MIN_PIXELS = 300
#: Inserted colours: shaded albedo times this (the real frames are dim: mean luminance ~0.32).
LIGHT_GAIN = 0.75
#: A support level holds at least this many horizontal vertices (about 0.1 m^2 at 2 cm).
MIN_LEVEL_VERTICES = 250


# =========================================================================== the sequence


@dataclass
class Sequence:
    """The real frames, posed in the stored (gravity-aligned, +Z up, floor at z = 0) frame.

    color (k, H, W, 3) uint8 RGB; depth (k, H, W) uint16 mm (0 = no measurement);
    poses (k, 4, 4) camera->stored-frame, OpenCV axes; intr: colour = depth intrinsics;
    names (k,) source frame numbers; to_stored (4, 4) tracker world -> stored frame.
    """

    color: np.ndarray
    depth: np.ndarray
    poses: np.ndarray
    intr: Intrinsics
    names: list
    to_stored: np.ndarray

    def metres(self, i: int) -> np.ndarray:
        """(H, W) float32 depth of frame ``i`` in metres (0 = none), as fused."""
        return self.depth[i].astype(np.float32) / np.float32(1000.0)


def load_sequence(data=DATA, frames=None) -> Sequence:
    """Read the sequence (``frames``: indices into its frames in file order, default all)
    and estimate the stored frame (:func:`gravity_frame`)."""
    import cv2

    data = Path(data)
    if not (data / "poses.txt").is_file():
        raise InputError(data, "is not the hololens-000 sequence (no poses.txt)")
    K = np.loadtxt(data / "K.txt")
    poses = np.loadtxt(data / "poses.txt").reshape(-1, 4, 4)
    images = sorted((data / "images").glob("*.jpg"))
    depths = sorted((data / "depth").glob("*.png"))
    if not (len(images) == len(depths) == len(poses)):
        raise InputError(data, f"{len(images)} images, {len(depths)} depth images and {len(poses)} poses")
    idx = np.arange(len(poses)) if frames is None else np.asarray(frames, int)
    color = np.stack([cv2.imread(str(images[i]), cv2.IMREAD_COLOR)[:, :, ::-1] for i in idx])
    depth = np.stack([cv2.imread(str(depths[i]), cv2.IMREAD_UNCHANGED) for i in idx]).astype(np.uint16)
    H, W = depth.shape[1:]
    intr = Intrinsics(fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]), width=W, height=H)
    poses = poses[idx]
    G = gravity_frame(poses, depth, intr)
    return Sequence(color, depth, np.einsum("ij,kjl->kil", G, poses), intr, [images[i].stem for i in idx], G)


def _backproject(depth_mm: np.ndarray, intr: Intrinsics, pose: np.ndarray, step: int = 1) -> np.ndarray:
    """(n, 3) world points of the valid pixels of a (H, W) mm depth image, every ``step``-th."""
    d = depth_mm[::step, ::step].astype(np.float64) / 1000.0
    vv, uu = np.nonzero(d > 0)
    z = d[vv, uu]
    cam = np.stack([(uu * step - intr.cx) / intr.fx * z, (vv * step - intr.cy) / intr.fy * z, z], 1)
    return transform_points(pose, cam)


def _rotation_onto_z(n: np.ndarray) -> np.ndarray:
    """(3, 3) the smallest rotation taking unit ``n`` onto +Z."""
    n = n / np.linalg.norm(n)
    axis = np.cross(n, [0.0, 0.0, 1.0])
    s, c = np.linalg.norm(axis), float(n[2])
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    return S._axis_angle(axis, math.atan2(s, c))


def gravity_frame(poses: np.ndarray, depth: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(4, 4) rigid map from the tracker's world to a frame with +Z up and the floor at z = 0.

    1. Up from the cameras: a hand-held or head-worn camera barely rolls, so its x axis is
       nearly horizontal: up is the direction most perpendicular to all x axes (the least
       eigenvector of their scatter), signed like the mean camera up (-y). (The mean camera
       up alone tilts by the mean pitch when the headings do not cancel.)
    2. Refined by the dominant horizontal plane: RANSAC (fixed seed, 300 draws of three
       back-projected depth points, every 4th pixel of every 3rd frame) over planes within
       15° of that up, scored by points within 2 cm; then least squares on its inliers.
    3. The floor: the lowest height-histogram peak (2 cm bins) along the refined up holding
       at least a quarter of the highest one; its height is the median of the points within
       2.5 cm of it, which becomes z = 0."""
    x = poses[:, :3, 0]
    w, vec = np.linalg.eigh(x.T @ x)
    up = vec[:, 0]
    if up @ -poses[:, :3, 1].mean(0) < 0:
        up = -up
    pts = np.concatenate([_backproject(depth[i], intr, poses[i], step=4) for i in range(0, len(poses), 3)])
    rng = np.random.default_rng(0)
    best, n = -1, up
    for _ in range(300):
        a, b, c = pts[rng.choice(len(pts), 3, replace=False)]
        m = np.cross(b - a, c - a)
        if np.linalg.norm(m) < 1e-9:
            continue
        m /= np.linalg.norm(m)
        if abs(m @ up) < math.cos(math.radians(15)):
            continue
        score = int(np.sum(np.abs((pts - a) @ m) < 0.02))
        if score > best:
            best, n, anchor = score, (m if m @ up > 0 else -m), a
    if best > 0:
        inl = pts[np.abs((pts - anchor) @ n) < 0.02]
        centre = inl.mean(0)
        _, _, vt = np.linalg.svd(inl - centre, full_matrices=False)
        n = vt[2] if vt[2] @ up > 0 else -vt[2]
    h = pts @ n
    hist, edges = np.histogram(h, bins=np.arange(h.min(), h.max() + 0.02, 0.02))
    strong = np.nonzero(hist >= 0.25 * hist.max())[0]
    floor = (edges[strong[0]] + edges[strong[0] + 1]) / 2
    level = float(np.median(h[np.abs(h - floor) < 0.025]))
    G = np.eye(4)
    G[:3, :3] = _rotation_onto_z(n)
    G[2, 3] = -level
    return G


def split_parts(n: int, chunk: int = CHUNK, phase: int = 0, swap: bool = False) -> tuple:
    """(reference frame indices, rescan frame indices) of an ``n``-frame sequence: chunks of
    ``chunk`` consecutive frames, alternating (see the module docstring). The chunk
    boundaries are shifted by ``phase`` frames and ``swap`` exchanges the parts, so each
    seed's two captures are made of different frames."""
    k = np.arange(n)
    first = ((k + phase) // chunk) % 2 == int(swap)
    return k[first], k[~first]


def seed_split(seed: int) -> tuple:
    """(chunk, phase, swap) of :func:`split_parts` for ``seed``: its own chunk length
    (6-11 frames, a different one for each of six consecutive seeds), boundaries and order.
    Two seeds with different chunk lengths share about half their reference frames, as two
    unrelated splits would, so each seed's no-change pair is its own pair of captures (one
    sequence cannot give disjoint ones)."""
    rng = np.random.default_rng([seed, STREAM, 2])
    chunk = CHUNK_MIN + seed % CHUNK_CHOICES
    return chunk, int(rng.integers(0, chunk)), bool(rng.integers(0, 2))


# =========================================================================== fusion


class _TSDF(TSDF):
    """``sensor.TSDF`` with the same arithmetic and results, a faster block search, and
    re-fusion restricted to chosen blocks.

    Block keys are ``(bx * nby + by) * nbz + bz`` (int64, sorted unique arrays)."""

    def __init__(self, lo, hi, voxel: float = VOXEL, trunc: float = TRUNC, max_weight: float = 64.0):
        super().__init__(lo, hi, voxel, trunc, max_weight)
        # The parent reaches the blocks of {-a, 0, a}^3 around each occupied voxel centre,
        # a = trunc + voxel. With a within half a voxel of the block size those are exactly
        # the 3x3x3 blocks around the voxel's block (centres lie half a voxel off the block
        # boundaries), so dilating the occupied blocks gives the same set.
        if abs(self.trunc + self.voxel - BLOCK * self.voxel) >= 0.5 * self.voxel:
            raise ValueError("the fast block search needs trunc + voxel = one block")
        self._nb = np.array([[dx, dy, dz] for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)])

    def point_blocks(self, depth: np.ndarray, intr: Intrinsics, pose: np.ndarray, pixels=None) -> np.ndarray:
        """(p,) int32 key of the block holding each pixel's point in the block grid padded by
        one block on every side (-1: no measurement, or beyond the parent's reach), for the
        flat pixel indices ``pixels`` (default all)."""
        H, W = depth.shape
        pixels = np.arange(H * W) if pixels is None else np.asarray(pixels, np.int64)
        out = np.full(len(pixels), -1, np.int32)
        vv, uu = pixels // W, pixels % W
        z = depth[vv, uu].astype(np.float64)
        ok = np.nonzero(z > 0)[0]
        if not len(ok):
            return out
        vv, uu, z = vv[ok], uu[ok], z[ok]
        cam = np.stack([(uu - intr.cx) / intr.fx * z, (vv - intr.cy) / intr.fy * z, z], 1)
        q = np.floor((transform_points(pose, cam) - self.lo) / self.voxel).astype(np.int64)
        inside = np.all((q >= -BLOCK) & (q < np.array(self.shape) + BLOCK), 1)
        qb = np.floor_divide(q[inside], BLOCK) + 1
        span = self.nblocks + 2
        out[ok[inside]] = (qb[:, 0] * span[1] + qb[:, 1]) * span[2] + qb[:, 2]
        return out

    def dilate(self, point_keys: np.ndarray) -> np.ndarray:
        """(k,) sorted keys of the blocks ``TSDF.integrate`` updates given the padded block
        keys of a frame's points (``point_blocks``): the 3x3x3 blocks around each."""
        kk = np.unique(point_keys[point_keys >= 0]).astype(np.int64)
        if not len(kk):
            return np.zeros(0, np.int64)
        span = self.nblocks + 2
        qb = np.stack([kk // (span[1] * span[2]), (kk // span[2]) % span[1], kk % span[2]], 1) - 1
        b = (qb[None] + self._nb[:, None]).reshape(-1, 3)
        b = b[np.all((b >= 0) & (b < self.nblocks), 1)]
        return np.unique((b[:, 0] * self.nblocks[1] + b[:, 1]) * self.nblocks[2] + b[:, 2])

    def touched_blocks(self, depth: np.ndarray, intr: Intrinsics, pose: np.ndarray) -> np.ndarray:
        """(k,) sorted keys of the blocks that ``TSDF.integrate`` updates for this frame."""
        return self.dilate(self.point_blocks(depth, intr, pose))

    def integrate(self, depth, intr, pose, blocks: Optional[np.ndarray] = None) -> None:
        """``TSDF.integrate`` of one (H, W) metre depth image; ``blocks`` (sorted keys), when
        given, replaces the block search (a cached or restricted set)."""
        key = self.touched_blocks(depth, intr, pose) if blocks is None else blocks
        if len(key):
            self._fuse_blocks(key, depth, intr, pose)

    def _voxel_projection(self, key, intr, pose):
        """Camera coordinates (n, 3) float32 of every voxel centre of blocks ``key`` and
        their flat indices (n,), in the parent's order and arithmetic."""
        bz = key % self.nblocks[2]
        by = (key // self.nblocks[2]) % self.nblocks[1]
        bx = key // (self.nblocks[1] * self.nblocks[2])
        X, Y, Z = self.shape
        inv = np.linalg.inv(pose)
        R, t = inv[:3, :3], inv[:3, 3]
        first = self.lo + (np.stack([bx, by, bz], 1) * BLOCK + 0.5) * self.voxel
        c = (
            (first @ R.T + t).astype(np.float32)[:, None, :]
            + (self._inblock * self.voxel @ R.T).astype(np.float32)[None]
        ).reshape(-1, 3)
        flat = ((((bx * BLOCK) * Y + by * BLOCK) * Z + bz * BLOCK)[:, None] + self._inflat[None]).reshape(-1)
        return c, flat

    @staticmethod
    def _pixels(c, intr, H, W):
        zc = c[:, 2]
        front = zc > 1e-3
        zs = np.where(front, zc, np.float32(1))
        u = np.rint(c[:, 0] / zs * np.float32(intr.fx) + np.float32(intr.cx)).astype(np.int32)
        v = np.rint(c[:, 1] / zs * np.float32(intr.fy) + np.float32(intr.cy)).astype(np.int32)
        inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        return u, v, inside

    def _fuse_blocks(self, key, depth, intr, pose) -> None:
        H, W = depth.shape
        c, flat = self._voxel_projection(key, intr, pose)
        zc = c[:, 2]
        u, v, inside = self._pixels(c, intr, H, W)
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

    def blocks_seeing(self, key, mask: np.ndarray, intr, pose) -> np.ndarray:
        """The keys among ``key`` with a voxel centre that projects onto a True pixel of
        the (H, W) ``mask`` (the blocks a change of those pixels can alter). Blocks whose
        bounding sphere projects clear of the mask's bounding box are skipped first."""
        if not len(key) or not mask.any():
            return np.zeros(0, np.int64)
        H, W = mask.shape
        vs, us = np.nonzero(mask)
        bz = key % self.nblocks[2]
        by = (key // self.nblocks[2]) % self.nblocks[1]
        bx = key // (self.nblocks[1] * self.nblocks[2])
        centre = self.lo + (np.stack([bx, by, bz], 1) * BLOCK + BLOCK / 2) * self.voxel
        inv = np.linalg.inv(pose)
        c = centre @ inv[:3, :3].T + inv[:3, 3]
        rad = BLOCK * self.voxel * math.sqrt(3) / 2 + 1e-3
        z = c[:, 2]
        near = z <= rad + 0.05  # the sphere reaches the camera plane: keep
        zs = np.where(near, 1.0, z - rad)
        u, v = (
            c[:, 0] / np.where(near, 1.0, z) * intr.fx + intr.cx,
            c[:, 1] / np.where(near, 1.0, z) * intr.fy + intr.cy,
        )
        r_px = rad / zs * max(intr.fx, intr.fy) * 1.5 + 2
        cand = near | (
            (u + r_px >= us.min()) & (u - r_px <= us.max()) & (v + r_px >= vs.min()) & (v - r_px <= vs.max())
        )
        key = key[cand]
        if not len(key):
            return key
        c, _ = self._voxel_projection(key, intr, pose)
        u, v, inside = self._pixels(c, intr, H, W)
        hit = np.zeros(len(c), bool)
        hit[inside] = mask[v[inside], u[inside]]
        return key[hit.reshape(len(key), -1).any(1)]

    def reset_blocks(self, key) -> None:
        """Set the blocks ``key`` to never observed."""
        bz = key % self.nblocks[2]
        by = (key // self.nblocks[2]) % self.nblocks[1]
        bx = key // (self.nblocks[1] * self.nblocks[2])
        X, Y, Z = self.shape
        flat = ((((bx * BLOCK) * Y + by * BLOCK) * Z + bz * BLOCK)[:, None] + self._inflat[None]).reshape(-1)
        self.tsdf.reshape(-1)[flat] = 1.0
        self.weight.reshape(-1)[flat] = 0.0

    def copy(self) -> "_TSDF":
        out = object.__new__(_TSDF)
        out.__dict__.update(self.__dict__)
        out.tsdf, out.weight = self.tsdf.copy(), self.weight.copy()
        return out


@dataclass
class Fusion:
    """One part's untouched fusion: the volume, each frame's touched blocks (sorted keys)
    and each frame's per-pixel padded block keys ((H*W,) int32, ``_TSDF.point_blocks``)."""

    volume: _TSDF
    blocks: list
    pixel_blocks: list


def volume_bounds(seq: Sequence, margin: float = 0.3) -> tuple:
    """(lo (3,), hi (3,)) metres: the 0.2-99.8 percentiles of the back-projected depth
    (every 4th pixel of every 3rd frame) grown by ``margin``, the floor's band included."""
    pts = np.concatenate(
        [_backproject(seq.depth[i], seq.intr, seq.poses[i], step=4) for i in range(0, len(seq.poses), 3)]
    )
    lo, hi = np.percentile(pts, 0.2, axis=0) - margin, np.percentile(pts, 99.8, axis=0) + margin
    lo[2] = min(lo[2], -margin)
    return lo, hi


def fuse_part(seq: Sequence, frames, lo, hi, offset) -> Fusion:
    """Fuse the untouched ``frames`` (indices into ``seq``) into a volume over ``lo``..``hi``
    shifted by ``offset`` (3,) metres (the part's own lattice)."""
    vol = _TSDF(np.asarray(lo) + offset, np.asarray(hi) + offset)
    blocks, pixel_blocks = [], []
    for i in frames:
        d = seq.metres(i)
        pk = vol.point_blocks(d, seq.intr, seq.poses[i])
        key = vol.dilate(pk)
        vol.integrate(d, seq.intr, seq.poses[i], blocks=key)
        blocks.append(key)
        pixel_blocks.append(pk)
    return Fusion(vol, blocks, pixel_blocks)


def refuse_part(base: Fusion, seq: Sequence, frames, depth_mm: dict) -> _TSDF:
    """The volume a full fusion of ``frames`` would give with frames ``depth_mm`` {index in
    ``frames``: (H, W) uint16 mm} replaced, computed by re-fusing only the blocks a
    replaced pixel can alter: those whose touched status changes and those touched with a
    voxel projecting onto a changed pixel. Every other voxel sees the same depths in
    the same order, so the result equals the full fusion bit for bit."""
    vol = base.volume
    new_blocks, affected = list(base.blocks), []
    for j, mm in depth_mm.items():
        i = frames[j]
        changed = mm != seq.depth[i]
        if not changed.any():
            continue
        new = mm.astype(np.float32) / np.float32(1000.0)
        pk = base.pixel_blocks[j].copy()
        pix = np.flatnonzero(changed)
        pk[pix] = vol.point_blocks(new, seq.intr, seq.poses[i], pix)
        kn = vol.dilate(pk)
        ko = base.blocks[j]
        new_blocks[j] = kn
        affected.append(np.setxor1d(ko, kn, assume_unique=True))
        affected.append(vol.blocks_seeing(np.union1d(ko, kn), changed, seq.intr, seq.poses[i]))
    out = vol.copy()
    if not affected:
        return out
    A = np.unique(np.concatenate(affected))
    out.reset_blocks(A)
    for j, i in enumerate(frames):
        key = new_blocks[j]
        key = key[np.isin(key, A, assume_unique=True)]
        if len(key):
            d = depth_mm[j].astype(np.float32) / np.float32(1000.0) if j in depth_mm else seq.metres(i)
            out._fuse_blocks(key, d, seq.intr, seq.poses[i])
    out.updates = len(A)  # blocks re-fused (a cost figure)
    return out


# =========================================================================== objects


#: kind -> (where it may stand, builder(rng) -> (label, nyu40, Mesh, half (2,), height))
def _solid(rng):
    return S.tex_solid(rng.uniform(0.12, 0.9, 3), rng, 0.04)


def _cube(rng):
    e = rng.uniform(0.05, 0.12)
    m = S._box((-e / 2, -e / 2, 0), (e / 2, e / 2, e), 0.01, skip=("-z",)).painted(_solid(rng)).welded()
    return "box", 29, m, np.array([e / 2, e / 2]), e


def _board(rng):  # a tray, a laptop, a board lying flat: low and flat
    w, d, h = rng.uniform(0.3, 0.6), rng.uniform(0.2, 0.45), rng.uniform(0.02, 0.045)
    m = S._box((-w / 2, -d / 2, 0), (w / 2, d / 2, h), S.SMALL_SPACING, skip=("-z",)).painted(_solid(rng)).welded()
    return "board", 40, m, np.array([w / 2, d / 2]), h


def _mat(rng):  # a floor mat: the lowest thing there is
    w, d, h = rng.uniform(0.5, 1.0), rng.uniform(0.4, 0.7), rng.uniform(0.015, 0.03)
    m = S._box((-w / 2, -d / 2, 0), (w / 2, d / 2, h), S.SMALL_SPACING, skip=("-z",)).painted(_solid(rng)).welded()
    return "mat", 40, m, np.array([w / 2, d / 2]), h


def _cylinder(rng):
    r, h = rng.uniform(0.03, 0.12), rng.uniform(0.1, 0.45)
    m = S._cylinder(r, 0.0, h, S.SMALL_SPACING).painted(_solid(rng)).welded()
    return "container", 40, m, np.array([r, r]), h


def _built(fn):
    def build(rng):
        label, nyu, mesh, half, height, _tops, _tall = fn(rng)
        return label, nyu, mesh, np.asarray(half, float), float(height)

    return build


FLOOR, TABLE = "floor", "table"
KINDS = {
    "cube": ((FLOOR, TABLE), _cube),
    "box": ((FLOOR, TABLE), _built(S.build_box)),
    "big box": ((FLOOR,), _built(lambda r: S.build_box(r, True))),
    "books": ((TABLE, FLOOR), _built(S.build_books)),
    "board": ((TABLE, FLOOR), _board),
    "mat": ((FLOOR,), _mat),
    "cylinder": ((FLOOR, TABLE), _cylinder),
    "vase": ((TABLE,), _built(S.build_vase)),
    "pillow": ((FLOOR, TABLE), _built(S.build_pillow)),
    "trash can": ((FLOOR,), _built(S.build_bin)),
    "chair": ((FLOOR,), _built(S.build_chair)),
    "nightstand": ((FLOOR,), _built(lambda r: S.build_cabinet(r, "nightstand"))),
    "monitor": ((TABLE,), _built(S.build_monitor)),
}
LOW = ("board", "mat", "books", "pillow")
SMALL_KINDS = ("cube", "cylinder", "vase", "box")


@dataclass
class Prop:
    """An inserted object: a ``rooms.Thing`` (mesh in its own frame, base at z = 0, +Z up),
    where it may stand, and its poses (4, 4) object->stored frame per scan role."""

    thing: S.Thing
    kind: str
    change: str  # "added" | "removed" | "moved"
    poses: dict  # role ("reference" | "rescan") -> (4, 4)
    levels: dict  # role -> support height (m)


@dataclass
class Scene:
    """What placement knows of the real room, from both parts' untouched meshes
    (vertices (n, 3) m, normals (n, 3))."""

    meshes: dict  # role -> (vertices, faces, normals)
    trees: dict  # role -> cKDTree of all vertices
    flat: dict  # role -> horizontal vertices (k, 3)
    flat_trees: dict  # role -> cKDTree of them in 3D
    levels: list  # support heights (m), floor first
    weights: list  # per level: its horizontal vertices both parts saw
    views: dict  # role -> (poses (k, 4, 4), depth (k, H, W) uint16 mm)
    intr: Intrinsics


def support_levels(flat_z: np.ndarray, floor_band: float = 0.1) -> list:
    """Heights (m) of the horizontal surfaces: the floor (the strongest peak within
    ``floor_band`` of z = 0) then table-like peaks 0.2-1.3 m above it with at least
    ``MIN_LEVEL_VERTICES`` horizontal vertices within 1.5 cm."""
    from scipy.ndimage import maximum_filter1d

    bins = np.arange(-0.2, 1.6, 0.01)
    hist, edges = np.histogram(flat_z, bins=bins)
    centres = (edges[:-1] + edges[1:]) / 2
    near = np.abs(centres) < floor_band
    floor = float(centres[near][np.argmax(hist[near])]) if hist[near].any() else 0.0
    smooth = np.convolve(hist, np.ones(3), "same")
    peak = (smooth == maximum_filter1d(smooth, 9)) & (smooth >= MIN_LEVEL_VERTICES)
    levels = [floor]
    for z in centres[peak]:
        if 0.2 <= z - floor <= 1.3:
            levels.append(float(z))
    return levels


def build_scene(meshes: dict, seq: Sequence, parts: dict) -> Scene:
    from scipy.spatial import cKDTree

    trees, flat, flat_trees, all_flat = {}, {}, {}, []
    for role, (v, f, n) in meshes.items():
        trees[role] = cKDTree(v)
        flat[role] = v[n[:, 2] > 0.95]
        flat_trees[role] = cKDTree(flat[role])
        all_flat.append(flat[role][:, 2])
    levels = support_levels(np.concatenate(all_flat))
    views = {role: (seq.poses[idx], seq.depth[idx]) for role, idx in parts.items()}
    weights = [len(_spots(flat, flat_trees, z)) for z in levels]
    return Scene(meshes, trees, flat, flat_trees, levels, weights, views, seq.intr)


def _spots(flat: dict, flat_trees: dict, level: float) -> np.ndarray:
    """(k, 3) horizontal reference vertices within 1.5 cm of ``level`` that the rescan saw
    too (one of its horizontal vertices within 2 cm): where an object may stand."""
    A = flat["reference"]
    cand = A[np.abs(A[:, 2] - level) < 0.015]
    if not len(cand):
        return cand
    d, _ = flat_trees["rescan"].query(cand, distance_upper_bound=0.02)
    return cand[np.isfinite(d)]


def _local_xy(pose, pts):
    """(n, 2) object-frame x, y of world points (n, 3)."""
    return (pts[:, :2] - pose[:2, 3]) @ pose[:2, :2]


def _footprint(thing: S.Thing, pose, step: float = 0.04) -> np.ndarray:
    """(k, 3) world points sampling the object's footprint rectangle at its base."""
    hx, hy = thing.half
    gx = np.linspace(-hx, hx, max(2, int(math.ceil(2 * hx / step)) + 1))
    gy = np.linspace(-hy, hy, max(2, int(math.ceil(2 * hy / step)) + 1))
    g = np.stack(np.meshgrid(gx, gy), -1).reshape(-1, 2)
    return transform_points(pose, np.column_stack([g, np.zeros(len(g))]))


def views_of(scene: Scene, role: str, thing: S.Thing, pose) -> int:
    """Frames of part ``role`` that see the object: at least two of its probe points (the
    centre at mid-height, the top centre, the top corners) inside the image (10 px
    margin), 0.4-5 m in front, not behind the measured depth (5 cm slack) there."""
    hx, hy, h = float(thing.half[0]), float(thing.half[1]), thing.height
    probes = np.array([[0, 0, h / 2], [0, 0, h], [-hx, -hy, h], [hx, -hy, h], [hx, hy, h], [-hx, hy, h]])
    pw = transform_points(pose, probes)
    poses, depth = scene.views[role]
    intr = scene.intr
    inv = np.linalg.inv(poses)
    c = np.einsum("kij,pj->kpi", inv[:, :3, :3], pw) + inv[:, None, :3, 3]
    z = c[..., 2]
    zs = np.where(z > 0.1, z, 1.0)
    u = np.rint(c[..., 0] / zs * intr.fx + intr.cx).astype(int)
    v = np.rint(c[..., 1] / zs * intr.fy + intr.cy).astype(int)
    ok = (z > 0.4) & (z < 5.0) & (u >= 10) & (u < intr.width - 10) & (v >= 10) & (v < intr.height - 10)
    k = np.nonzero(ok)
    d = np.zeros(z.shape)
    d[k] = depth[k[0], v[k], u[k]] / 1000.0
    ok &= (d == 0) | (d >= z - 0.05)
    return int((ok.sum(1) >= 2).sum())


def place(scene: Scene, thing: S.Thing, level: float, rng, others: list, tries: int = 80):
    """A pose (4, 4) for ``thing`` standing at height ``level`` (see the module docstring),
    or None. ``others``: (thing, pose) already in the same scan."""
    cand = _spots(scene.flat, scene.flat_trees, level)
    if not len(cand):
        return None
    hx, hy, h = float(thing.half[0]), float(thing.half[1]), thing.height
    for _ in range(tries):
        c = cand[rng.integers(len(cand))]
        pose = S._pose(c[0], c[1], level, rng.uniform(-math.pi, math.pi))
        rect = S._rect(thing, pose, 0.05)
        if any(S.rects_overlap(rect, S._rect(t, p, 0.05)) for t, p in others):
            continue
        foot = _footprint(thing, pose)
        ok = True
        for role in ("reference", "rescan"):
            flat = scene.flat[role]
            near = scene.flat_trees[role].query_ball_point(foot, 0.03)
            if np.mean([any(abs(flat[j, 2] - level) < 0.02 for j in js) for js in near]) < 0.95:
                ok = False
                break
            idx = scene.trees[role].query_ball_point([c[0], c[1], level + h / 2], math.hypot(hx, hy, h / 2) + 0.1)
            if idx:
                p = scene.meshes[role][0][idx]
                loc = _local_xy(pose, p)
                inside = (
                    (np.abs(loc[:, 0]) < hx + 0.03)
                    & (np.abs(loc[:, 1]) < hy + 0.03)
                    & (p[:, 2] > level + 0.025)
                    & (p[:, 2] < level + h + 0.03)
                )
                if inside.sum() > 2:
                    ok = False
                    break
        if not ok:
            continue
        if min(views_of(scene, role, thing, pose) for role in ("reference", "rescan")) < MIN_VIEWS:
            continue
        return pose
    return None


def _pick_level(scene: Scene, where: tuple, rng) -> Optional[float]:
    """A support height for a thing that may stand ``where``: the floor (55 % when a
    table is allowed too) or a table level drawn in proportion to its area."""
    w = np.array(scene.weights[1:], float)
    table = TABLE in where and w.sum() > 0
    if FLOOR in where and (not table or rng.random() < 0.55):
        return scene.levels[0]
    if not table:
        return None
    return float(scene.levels[1 + rng.choice(len(w), p=w / w.sum())])


def make_thing(kind: str, tid: int, rng) -> S.Thing:
    label, nyu, mesh, half, height = KINDS[kind][1](rng)
    return S.Thing(tid, label, nyu, mesh, half, height, "small")


def plan_pair(scene: Scene, rng, n_objects: int) -> list:
    """``n_objects`` Props for one changed pair: the first three changes are added, removed
    and moved in a random order, the rest random; kinds mix one low or flat thing, one
    small thing and any others; sizes 5 cm to 1 m."""
    changes = list(rng.permutation(["added", "removed", "moved"]))
    changes += [str(rng.choice(["added", "removed", "moved"])) for _ in range(n_objects - 3)]
    kinds = [str(rng.choice(LOW)), str(rng.choice(SMALL_KINDS))]
    kinds += [str(rng.choice(list(KINDS))) for _ in range(n_objects - 2)]
    kinds = [kinds[i] for i in rng.permutation(n_objects)]
    props, placed = [], {"reference": [], "rescan": []}
    tid = 1
    for change, kind in zip(changes, kinds):
        for attempt in range(6):
            k = kind if attempt < 3 else str(rng.choice(list(KINDS)))
            thing = make_thing(k, tid, rng)
            roles = {"added": ("rescan",), "removed": ("reference",), "moved": ("reference", "rescan")}[change]
            poses, levels = {}, {}
            for role in roles:
                lv = _pick_level(scene, KINDS[k][0], rng)
                if lv is None:
                    break
                others = placed[role]
                if role == "rescan" and "reference" in poses:  # a move goes somewhere else
                    others = others + [(thing, poses["reference"])]
                pose = place(scene, thing, lv, rng, others)
                if pose is None:
                    break
                poses[role], levels[role] = pose, lv
            if len(poses) == len(roles):
                for role in roles:
                    placed[role].append((thing, poses[role]))
                props.append(Prop(thing, k, change, poses, levels))
                tid += 1
                break
            log.info("no place for a %s (%s), retrying", k, change)
    return props


# =========================================================================== rendering


def _object_scene(props: list, role: str):
    """(caster, mesh, ids per face, shaded colours per vertex) of the objects in scan
    ``role``, or None when it holds none."""
    items = [(p.thing, p.poses[role]) for p in props if role in p.poses]
    if not items:
        return None
    parts, fid = [], []
    for t, pose in items:
        parts.append(t.mesh.transformed(pose))
        fid.append(np.full(len(t.mesh.faces), t.id, np.int32))
    mesh = S.Mesh.concat(parts)
    light = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
    shade = mesh.albedo * (0.5 + 0.5 * np.clip(mesh.normals @ light, 0, 1))[:, None].astype(np.float32)
    return S._Caster(mesh.vertices, mesh.faces), mesh, np.concatenate(fid), shade


def _correlated_noise(rng, H: int, W: int) -> np.ndarray:
    """(H, W) float32 unit-variance noise correlated over ~2 px (white at half resolution,
    bilinearly upsampled, renormalised), like the registered HoloLens depth."""
    import cv2

    low = rng.standard_normal((H // 2 + 2, W // 2 + 2)).astype(np.float32)
    up = cv2.resize(low, (W + 4, H + 4), interpolation=cv2.INTER_LINEAR)[2 : H + 2, 2 : W + 2]
    return up / np.float32(0.625)  # the std of that upsampling of unit white noise (measured)


def insert_objects(
    color: np.ndarray,
    depth_mm: np.ndarray,
    poses: np.ndarray,
    intr: Intrinsics,
    objects,
    occluder,
    exposure: np.ndarray,
    rng,
    jitter: tuple = (JITTER_M, JITTER_DEG),
) -> tuple:
    """Render objects into real frames with a z-test (see the module docstring, 5.).

    Parameters
    ----------
    color : (k, H, W, 3) uint8 RGB; depth_mm : (k, H, W) uint16 mm (0 = none); poses
        (k, 4, 4) camera->world; intr: both images' intrinsics
    objects : ``_object_scene`` tuple (caster, mesh, face ids, shaded colours)
    occluder : rooms._Caster of the untouched reconstruction (the z-test where the
        measurement is missing), or None (then missing pixels never occlude)
    exposure : (k,) colour gain per frame
    jitter : (metres, degrees) per axis: each frame renders the objects from its pose
        perturbed by an independent rigid error of this size, so the objects fused with the
        tracked poses are as inconsistent from frame to frame as the real surfaces

    Returns
    -------
    color (k, H, W, 3) uint8, depth (k, H, W) uint16 (copies, only changed frames differ),
    written {object id: (k,) int depth pixels written}, changed (k,) bool.
    """
    from scipy.ndimage import binary_dilation, binary_opening

    caster, mesh, fid, shade = objects
    k, H, W = depth_mm.shape
    color, depth_mm = color.copy(), depth_mm.copy()
    ids = np.unique(fid)
    written = {int(i): np.zeros(k, np.int64) for i in ids}
    changed = np.zeros(k, bool)
    fv = mesh.vertices[mesh.faces]
    fn = np.cross(fv[:, 1] - fv[:, 0], fv[:, 2] - fv[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    # Each object's bounding-box corners (8, 3): only pixels inside their images are cast.
    boxes = []
    for oid in ids:
        vv = np.unique(mesh.faces[fid == oid])
        lo, hi = mesh.vertices[vv].min(0), mesh.vertices[vv].max(0)
        boxes.append(np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]))
    lum = mesh.albedo @ np.array([0.3, 0.59, 0.11], np.float32)
    cross = np.ones((3, 3), bool)
    for i in range(k):
        E = np.eye(4)
        E[:3, :3] = S._axis_angle(rng.normal(size=3), math.radians(rng.normal(0, jitter[1])))
        E[:3, 3] = rng.normal(0, jitter[0], 3)
        P = poses[i] @ E  # where the camera "truly" was, for the objects
        inv = np.linalg.inv(P)
        mask = np.zeros((H, W), bool)
        for corners in boxes:
            c = corners @ inv[:3, :3].T + inv[:3, 3]
            if (c[:, 2] <= 0.05).all():
                continue
            if (c[:, 2] <= 0.05).any():
                mask[:] = True
                break
            u = c[:, 0] / c[:, 2] * intr.fx + intr.cx
            v = c[:, 1] / c[:, 2] * intr.fy + intr.cy
            u0, u1 = max(0, int(math.floor(u.min())) - 1), min(W - 1, int(math.ceil(u.max())) + 1)
            v0, v1 = max(0, int(math.floor(v.min())) - 1), min(H - 1, int(math.ceil(v.max())) + 1)
            if u0 <= u1 and v0 <= v1:
                mask[v0 : v1 + 1, u0 : u1 + 1] = True
        pix = np.flatnonzero(mask)
        if not len(pix):
            continue
        pu, pv = pix % W, pix // W
        rays = np.stack([(pu - intr.cx) / intr.fx, (pv - intr.cy) / intr.fy, np.ones(len(pix))], 1)
        d = rays @ P[:3, :3].T  # camera z = 1 along every ray, so t = depth
        o = np.broadcast_to(P[:3, 3], d.shape)
        r = caster.scene.run(np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32), output=1)
        hit = r["primID"] >= 0
        if not hit.any():
            continue
        pix, d, o, prim = pix[hit], d[hit], o[hit], r["primID"][hit]
        zo, bu, bv = r["tfar"][hit].astype(np.float64), r["u"][hit], r["v"][hit]
        meas = depth_mm[i].reshape(-1)[pix].astype(np.float64) / 1000.0
        occ = np.where(meas > 0, meas, np.inf)
        if occluder is not None and (meas == 0).any():
            q = np.nonzero(meas == 0)[0]
            ro = occluder.scene.run(
                np.ascontiguousarray(o[q], np.float32), np.ascontiguousarray(d[q], np.float32), output=1
            )
            occ[q] = np.where(ro["primID"] >= 0, ro["tfar"], np.inf)
        win = zo < occ
        if not win.any():
            continue
        changed[i] = True
        pix, d, prim, zo, bu, bv = pix[win], d[win], prim[win], zo[win], bu[win], bv[win]
        # The written pixels' bounding rectangle, grown by 2 px, for the image operations.
        wu, wv = pix % W, pix // W
        u0, u1, v0, v1 = max(0, wu.min() - 2), min(W - 1, wu.max() + 2), max(0, wv.min() - 2), min(H - 1, wv.max() + 2)
        h, w = v1 - v0 + 1, u1 - u0 + 1
        loc = (wv - v0) * w + (wu - u0)
        win2 = np.zeros(h * w, bool)
        win2[loc] = True
        win2 = win2.reshape(h, w)
        old = depth_mm[i, v0 : v1 + 1, u0 : u1 + 1].copy()
        # Depth: noisy, in mm, with the real sensor's kinds of missing returns.
        cos = np.abs(np.einsum("ij,ij->i", fn[prim], d / np.linalg.norm(d, axis=1, keepdims=True)))
        noise = _correlated_noise(rng, h, w).reshape(-1)[loc]
        zn = zo + noise * (NOISE_SIGMA0 + NOISE_SIGMA2 * zo**2)
        # No return at grazing incidence (none below |cos| 0.12, all above 0.3), on dark
        # albedo (the sensor tier's ramp: none below luminance 0.06, all above 0.25; the real
        # black chairs and doors here return nothing), nor in the real frame's thin
        # reprojection-lattice holes.
        f = mesh.faces[prim]
        a = lum[f[:, 0]] * (1 - bu - bv) + lum[f[:, 1]] * bu + lum[f[:, 2]] * bv
        dark = np.clip((a - DARK[0]) / (DARK[1] - DARK[0]), 0, 1)
        keep = rng.random(len(pix)) < np.clip((cos - 0.12) / 0.18, 0, 1) * dark
        missing = old == 0
        lattice = missing & ~binary_opening(missing, structure=cross)
        keep &= ~lattice.reshape(-1)[loc]
        new = old.reshape(-1).copy()
        new[loc] = np.where(keep, np.clip(np.round(zn * 1000.0), 1, 65535), 0).astype(np.uint16)
        new = new.reshape(h, w)
        # Outline: a depth jump between an object pixel and its neighbour loses both returns.
        full = np.where(old > 0, old / 1000.0, 0.0).reshape(-1)
        full[loc] = zo
        full = full.reshape(h, w)
        jump = np.zeros((h, w), bool)
        for a, b, wa, wb, sa, sb in (
            (
                full[1:, :],
                full[:-1, :],
                win2[1:, :],
                win2[:-1, :],
                (slice(1, None), slice(None)),
                (slice(None, -1), slice(None)),
            ),
            (
                full[:, 1:],
                full[:, :-1],
                win2[:, 1:],
                win2[:, :-1],
                (slice(None), slice(1, None)),
                (slice(None), slice(None, -1)),
            ),
        ):
            j = (wa != wb) & (np.abs(a - b) > 0.04 * np.maximum(np.maximum(a, b), 0.3))
            jump[sa] |= j
            jump[sb] |= j
        jump &= binary_dilation(win2, structure=cross)
        new[jump] = 0
        depth_mm[i, v0 : v1 + 1, u0 : u1 + 1] = new
        # Colour: shaded albedo at the hit, times the frame's exposure.
        rgb = shade[f[:, 0]] * (1 - bu - bv)[:, None] + shade[f[:, 1]] * bu[:, None] + shade[f[:, 2]] * bv[:, None]
        rgb = rgb * (255.0 * LIGHT_GAIN * exposure[i]) + rng.normal(0, 2.0, (len(pix), 3))
        color[i].reshape(-1, 3)[pix] = np.clip(np.round(rgb), 0, 255).astype(np.uint8)
        wrote = new.reshape(-1)[loc] > 0
        for oid in ids:
            written[int(oid)][i] = int(np.sum(wrote & (fid[prim] == oid)))
    return color, depth_mm, written, changed


# =========================================================================== reconstruction


@dataclass
class Built:
    """A reconstructed scan: vertices (n, 3) m, faces (m, 3), colors (n, 3) float32,
    ids (n,) int32, the frames it was fused from (color (k, H, W, 3) uint8 RGB, depth
    (k, H, W) uint16 mm, poses (k, 4, 4)), stats dict."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    ids: np.ndarray
    color: np.ndarray
    depth: np.ndarray
    poses: np.ndarray
    stats: dict


def mesh_volume(vol: _TSDF):
    """Marching cubes and speckle removal as the sensor tier: (vertices, faces, normals)."""
    v, f = vol.mesh()
    v, f, _ = drop_small_components(v, f)
    return v, f, vertex_normals(v, f)


@dataclass
class Coloured:
    """A dense reconstruction and its colours: vertices (n, 3), faces (m, 3), normals
    (n, 3), colors (n, 3) float32, hits (n,) frames that coloured each vertex."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    hits: np.ndarray


def colour_mesh(v, f, n, color, depth_mm, poses, intr) -> Coloured:
    """``sensor.color_vertices`` over all frames (depth as fused: mm / 1000, float32)."""
    depth_m = depth_mm.astype(np.float32) / np.float32(1000.0)
    col, hits = color_vertices(v, n, color, depth_m, poses, color_intr=intr, depth_intr=intr)
    return Coloured(v, f, n, col, hits)


#: ``color_vertices``' visibility tolerance (metres, plus 2 % of the depth).
COLOR_TOL = 0.04


def recolour(
    base: Coloured, v, f, n, color, depth_mm, poses, intr, old_color, old_depth_mm, changed_frames
) -> Coloured:
    """``colour_mesh`` of a changed reconstruction, recomputing only the vertices whose
    colour can differ from the untouched one's (``base``, fused from the same frames before
    the objects went in); the others keep their colour.

    A vertex keeps its colour when it is a vertex of ``base`` (same position and normal,
    bit for bit) and in no changed frame does it project onto a changed pixel (depth or
    colour) where the old or the new depth would let ``color_vertices`` see it. Such a
    vertex gets the same contribution from every frame (``color_vertices`` is per vertex
    but for the mean colour of the unseen vertices, recomputed here). Candidates per
    changed frame are the vertices near that frame's changed points (old and new)."""
    from scipy.spatial import cKDTree

    key0 = np.ascontiguousarray(base.vertices).view(np.dtype((np.void, 24))).ravel()
    key = np.ascontiguousarray(v).view(np.dtype((np.void, 24))).ravel()
    order = np.argsort(key0, kind="stable")
    pos = np.minimum(np.searchsorted(key0[order], key), len(key0) - 1)
    match = order[pos]
    ok = (key0[match] == key) & np.all(base.normals[match] == n, axis=1)
    redo = ~ok
    tree = cKDTree(v)
    H, W = depth_mm.shape[1:]
    for j in changed_frames:
        M = (depth_mm[j] != old_depth_mm[j]) | np.any(color[j] != old_color[j], axis=2)
        if not M.any():
            continue
        pix = np.flatnonzero(M)
        pts = []
        for dm in (old_depth_mm[j], depth_mm[j]):
            z = dm.reshape(-1)[pix].astype(np.float64) / 1000.0
            s = z > 0
            uu, vv = pix[s] % W, pix[s] // W
            cam = np.stack([(uu - intr.cx) / intr.fx * z[s], (vv - intr.cy) / intr.fy * z[s], z[s]], 1)
            pts.append(transform_points(poses[j], cam))
        pts = np.concatenate(pts)
        if not len(pts):
            continue
        zmax = float(np.max((pts - poses[j][:3, 3]) @ poses[j][:3, 2]))  # camera depth
        r = 1.3 * (COLOR_TOL + 0.02 * (zmax + COLOR_TOL) / 0.98) + 0.03
        lo, hi = pts.min(0) - r, pts.max(0) + r
        cand = np.asarray(tree.query_ball_point((lo + hi) / 2, float(np.linalg.norm(hi - lo)) / 2), np.int64)
        if not len(cand):
            continue
        cand = cand[ok[cand] & ~redo[cand] & np.all((v[cand] >= lo) & (v[cand] <= hi), 1)]
        inv = np.linalg.inv(poses[j])
        c = v[cand] @ inv[:3, :3].T + inv[:3, 3]
        z = c[:, 2]
        zs = np.where(z > 0.1, z, 1.0)
        ud = np.round(c[:, 0] / zs * intr.fx + intr.cx).astype(np.int64)
        vd = np.round(c[:, 1] / zs * intr.fy + intr.cy).astype(np.int64)
        inside = (z > 0.1) & (ud >= 0) & (ud < W) & (vd >= 0) & (vd < H)
        cand, z, ud, vd = cand[inside], z[inside], ud[inside], vd[inside]
        hit = M[vd, ud]
        tol = COLOR_TOL + 0.02 * z
        seen = np.zeros(len(cand), bool)
        for dm in (old_depth_mm[j], depth_mm[j]):
            d = dm[vd, ud].astype(np.float32) / np.float32(1000.0)
            seen |= (d > 0) & (np.abs(d - z) < tol + 1e-4)
        redo[cand[hit & seen]] = True
    col = base.colors[match].copy()
    hits = base.hits[match].copy()
    if redo.any():
        cs, hs = color_vertices(
            v[redo],
            n[redo],
            color,
            depth_mm.astype(np.float32) / np.float32(1000.0),
            poses,
            color_intr=intr,
            depth_intr=intr,
        )
        col[redo], hits[redo] = cs, hs
    seen = hits > 0
    col[~seen] = col[seen].mean(0) if seen.any() else 0.5
    log.info("recoloured %d of %d vertices", int(redo.sum()), len(v))
    return Coloured(v, f, n, col, hits)


def label_vertices(vertices, props: list, role: str, room_mesh) -> np.ndarray:
    """(n,) int32 objectId per vertex: an object's id where its true surface is within
    ``GT_RADIUS`` and nearer than ``room_mesh`` (vertices, faces) -- the untouched
    reconstruction of the same frames -- else 0."""
    from scipy.spatial import cKDTree

    ids = np.zeros(len(vertices), np.int32)
    items = [p for p in props if role in p.poses]
    if not items or not len(vertices):
        return ids
    parts = [p.thing.mesh.transformed(p.poses[role]) for p in items]
    pid = np.concatenate([np.full(len(m.vertices), p.thing.id, np.int32) for p, m in zip(items, parts)])
    m = S.Mesh.concat(parts)
    sp, sid, _ = surface_samples(m.vertices, m.faces, pid, spacing=0.01)
    d_obj, near = cKDTree(sp).query(vertices, distance_upper_bound=GT_RADIUS)
    cand = np.nonzero(np.isfinite(d_obj))[0]
    rv, rf = room_mesh
    owner = sid[near[cand]] if len(cand) else np.zeros(0, np.int32)
    for oid in np.unique(owner):
        c = cand[owner == oid]
        # The room's own surface near this object: the untouched reconstruction's faces in
        # the object's neighbourhood, sampled every 5 mm.
        lo, hi = vertices[c].min(0) - 0.1, vertices[c].max(0) + 0.1
        keep = np.all((rv[rf] >= lo) & (rv[rf] <= hi), axis=(1, 2))
        d_room = np.full(len(c), np.inf)
        if keep.any():
            rp, _, _ = surface_samples(rv, rf[keep], np.zeros(len(rv), np.int32), spacing=0.005)
            d_room, _ = cKDTree(rp).query(vertices[c])
        ids[c[d_obj[c] <= d_room]] = oid
    return ids


def build_scan(
    c: Coloured, frames_color, frames_depth, poses, props, role, room_mesh, srng, voxel: float = VOXEL
) -> Built:
    """Decimate (maybe) and label one coloured reconstruction; decimation drawn as in the
    sensor tier: half the scans dense, half clustered to 3-5 cm cells."""
    v, f, col = c.vertices, c.faces, c.colors
    dense = len(v)
    cell = None if srng.random() < 0.5 else float(srng.uniform(0.03, 0.05))
    if cell is not None:
        v, f, col = decimate(v, f, col, cell, offset=srng.uniform(0.2, 0.8, 3) * cell)
        v, f, kept = drop_small_components(v, f, min_faces=max(4, MIN_COMPONENT_FACES // 10))
        col = col[kept]
    ids = label_vertices(v, props, role, room_mesh)
    e = np.linalg.norm(np.diff(v[f][:, [0, 1, 2, 0]], axis=1), axis=2).reshape(-1) if len(f) else np.zeros(1)
    stats = {
        "frames": int(len(poses)),
        "voxel_m": voxel,
        "trunc_m": TRUNC,
        "decimation_cell_m": cell,
        "dense_vertices": int(dense),
        "vertices": int(len(v)),
        "faces": int(len(f)),
        "median_edge_m": float(np.median(e)),
        "uncolored_share": float((c.hits == 0).mean()) if len(c.hits) else 0.0,
        "returns_share": float((frames_depth > 0).mean()),
        "id_vertices": {str(i): int(k) for i, k in zip(*np.unique(ids[ids > 0], return_counts=True))},
    }
    return Built(v, f, col, ids, frames_color, frames_depth, poses, stats)


def write_built(root: Path, scan_id: str, b: Built, props: list, role: str, intr: Intrinsics) -> None:
    """Write a scan in the 3RScan layout with ``rooms.write_scan`` (the stored frame is the
    scan's own frame: ``to_stored`` = identity)."""
    things = {0: S.Thing(0, "unlabelled", 0, None, np.zeros(2), 0.0, "structure")}
    layout = {}
    for p in props:
        if role in p.poses:
            things[p.thing.id] = p.thing
            layout[p.thing.id] = S.Placed(p.poses[role])
    room = SimpleNamespace(things=things)
    S.write_scan(
        root / scan_id,
        scan_id,
        room,
        layout,
        b.vertices,
        b.faces,
        b.colors,
        b.ids,
        b.poses,
        b.depth.astype(np.float32) / np.float32(1000.0),
        b.color,
        np.eye(4),
        intr=intr,
        depth_intr=intr,
        sensor_name=SENSOR_NAME,
    )


# =========================================================================== the benchmark set


def render_pair(seq: Sequence, parts: dict, props: list, occluder, exposure, srng: dict) -> dict:
    """role -> ``insert_objects`` result (color, depth, written, changed) for that part's
    frames (the untouched frames, nothing written, when the scan holds no object)."""
    out = {}
    for role, idx in parts.items():
        objs = _object_scene(props, role)
        if objs is None:
            out[role] = (seq.color[idx], seq.depth[idx], {}, np.zeros(len(idx), bool))
        else:
            out[role] = insert_objects(
                seq.color[idx], seq.depth[idx], seq.poses[idx], seq.intr, objs, occluder, exposure[idx], srng[role]
            )
    return out


def replan(scene: Scene, rng, props: list, ids: set) -> list:
    """``props`` with the objects ``ids`` placed anew (same kind and change; dropped when
    no place is found)."""
    keep = [p for p in props if p.thing.id not in ids]
    for p in props:
        if p.thing.id not in ids:
            continue
        poses, levels = {}, {}
        for role in p.poses:
            others = [(q.thing, q.poses[role]) for q in keep if role in q.poses]
            if role == "rescan" and "reference" in poses:
                others.append((p.thing, poses["reference"]))
            lv = _pick_level(scene, KINDS[p.kind][0], rng)
            pose = None if lv is None else place(scene, p.thing, lv, rng, others)
            if pose is None:
                break
            poses[role], levels[role] = pose, lv
        if len(poses) == len(p.poses):
            keep.append(Prop(p.thing, p.kind, p.change, poses, levels))
    return sorted(keep, key=lambda q: q.thing.id)


def _exposure(color: np.ndarray) -> np.ndarray:
    """(k,) each frame's mean luminance over the sequence's mean (auto-exposure)."""
    lum = color[:, ::8, ::8].astype(np.float64) @ np.array([0.3, 0.59, 0.11])
    m = lum.mean(axis=(1, 2))
    return m / m.mean()


def generate_hololens(
    root,
    pairs: int = DEFAULT_PAIRS,
    seed: int = 1,
    data=DATA,
    frames=None,
    chunk: Optional[int] = None,
    progress: Optional[Callable] = None,
) -> dict:
    """Write ``pairs`` pairs under ``root`` (pair 0 without change, the others changed; see
    the module docstring) and return the benchmark truth (also ``root/benchmark_truth.json``).

    ``frames`` (indices into the sequence, default all 373) and ``chunk`` (default the
    seed's own, ``seed_split``) choose the frames and the parts; ``progress(done, total)`` is called after each pair."""
    import cv2  # noqa: F401  (fail early when OpenCV is missing)

    root = Path(root)
    if pairs < 1:
        raise InputError(None, "--pairs must be at least 1")
    if (root / "3RScan.json").exists() and not (root / "benchmark_truth.json").exists():
        raise InputError(root, "holds a 3RScan.json that this generator did not write; refusing to overwrite it")
    root.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    seq = load_sequence(data, frames)
    seed_chunk, phase, swap = seed_split(seed)
    chunk = seed_chunk if chunk is None else chunk
    ref_idx, resc_idx = split_parts(len(seq.poses), chunk, phase, swap)
    parts = {"reference": ref_idx, "rescan": resc_idx}
    lo, hi = volume_bounds(seq)
    grid_rng = np.random.default_rng([seed, STREAM])
    offsets = {role: grid_rng.uniform(0, VOXEL, 3) for role in parts}
    base, base_col = {}, {}
    for role, idx in parts.items():
        base[role] = fuse_part(seq, idx, lo, hi, offsets[role])
        base_col[role] = colour_mesh(
            *mesh_volume(base[role].volume), seq.color[idx], seq.depth[idx], seq.poses[idx], seq.intr
        )
    base_mesh = {role: (c.vertices, c.faces, c.normals) for role, c in base_col.items()}
    scene = build_scene(base_mesh, seq, parts)
    occluder = S._Caster(*_concat_meshes([base_mesh[r][:2] for r in parts]))
    exposure = _exposure(seq.color)
    id_rng = np.random.default_rng([seed, STREAM, 1])
    log.info(
        "base fusion and scene in %.1f s; support levels %s",
        time.perf_counter() - t_start,
        [round(z, 3) for z in scene.levels],
    )

    entries = []
    truth = {
        "generator": GENERATOR,
        "seed": int(seed),
        "pairs": int(pairs),
        "realism": REALISM,
        "source": {
            "data": "hololens-000 (DeepVideoMVS sample data, MIT)",
            "frames": len(seq.poses),
            "chunk": int(chunk),
            "phase": phase,
            "swap": swap,
        },
        "matrices": "row-major nested lists; transforms map rescan (own frame) -> reference",
        "to_stored": seq.to_stored.tolist(),
        "support_levels": scene.levels,
        "parts": {role: [seq.names[i] for i in idx] for role, idx in parts.items()},
        "scans": {},
    }
    for k in range(pairs):
        clock = time.perf_counter()
        prng = np.random.default_rng([seed, k, STREAM])
        srng = {role: np.random.default_rng([seed, k, r, STREAM]) for r, role in enumerate(parts, 1)}
        props = [] if k == 0 else plan_pair(scene, prng, int(prng.integers(3, 6)))
        for attempt in range(4):
            frames_in = render_pair(seq, parts, props, occluder, exposure, srng)
            thin = {p.thing.id for p in props for role in p.poses if frames_in[role][2][p.thing.id].sum() < MIN_PIXELS}
            if not thin:
                break
            # Hidden behind another object or the room more than the views promised: place
            # those objects again (the last time, leave them out) and render again.
            log.info("pair %d: objects %s barely seen, placing them again", k, sorted(thin))
            props = replan(scene, prng, props, thin) if attempt < 2 else [p for p in props if p.thing.id not in thin]
        built, written = {}, {}
        for role, idx in parts.items():
            color, depth, written[role], changed = frames_in[role]
            coloured = base_col[role]
            if changed.any():
                t0 = time.perf_counter()
                js = np.nonzero(changed)[0]
                vol = refuse_part(base[role], seq, idx, {j: depth[j] for j in js})
                t1 = time.perf_counter()
                v, f, n = mesh_volume(vol)
                t2 = time.perf_counter()
                coloured = recolour(
                    base_col[role], v, f, n, color, depth, seq.poses[idx], seq.intr, seq.color[idx], seq.depth[idx], js
                )
                log.info(
                    "%s: refuse %.1f s, mesh %.1f s, colour %.1f s", role, t1 - t0, t2 - t1, time.perf_counter() - t2
                )
            built[role] = build_scan(
                coloured, color, depth, seq.poses[idx], props, role, base_mesh[role][:2], srng[role]
            )
        ref_id, resc_id = S._uuid(id_rng), S._uuid(id_rng)
        write_built(root, ref_id, built["reference"], props, "reference", seq.intr)
        write_built(root, resc_id, built["rescan"], props, "rescan", seq.intr)
        rigid = [
            {
                "instance_reference": p.thing.id,
                "instance_rescan": p.thing.id,
                "symmetry": 0,
                "transform": S._colmajor(p.poses["rescan"] @ np.linalg.inv(p.poses["reference"])),
            }
            for p in props
            if p.change == "moved"
        ]
        entries.append(
            {
                "reference": ref_id,
                "type": "validation",
                "ambiguity": [],
                "scans": [
                    {
                        "reference": resc_id,
                        "transform": S._colmajor(np.eye(4)),
                        "rigid": rigid,
                        "removed": [p.thing.id for p in props if p.change == "removed"],
                        "nonrigid": [],
                    }
                ],
            }
        )
        objects = []
        for p in props:
            objects.append(
                {
                    "id": p.thing.id,
                    "kind": p.kind,
                    "label": p.thing.label,
                    "type": p.change,
                    "size_m": [2 * float(p.thing.half[0]), 2 * float(p.thing.half[1]), p.thing.height],
                    "poses": {r: T.tolist() for r, T in p.poses.items()},
                    "support_z": p.levels,
                    "depth_pixels": {r: int(written[r][p.thing.id].sum()) for r in p.poses},
                    "frames_seen": {r: int((written[r][p.thing.id] > 0).sum()) for r in p.poses},
                    "vertices": {
                        r: built[r].stats["id_vertices"].get(str(p.thing.id), 0) for r in ("reference", "rescan")
                    },
                }
            )
        for role, sid in (("reference", ref_id), ("rescan", resc_id)):
            st = dict(built[role].stats)
            st.pop("id_vertices")
            rec = {"role": role, "pair": k, "frames": [seq.names[i] for i in parts[role]], "sensor": st}
            if role == "rescan":
                rec.update(
                    {"reference": ref_id, "no_change": k == 0, "changes": objects, "true_transform": np.eye(4).tolist()}
                )
            truth["scans"][sid] = rec
        log.info("pair %d (%d objects) in %.1f s", k, len(props), time.perf_counter() - clock)
        if progress:
            progress(k + 1, pairs)
    with open(root / "3RScan.json", "w") as fh:
        json.dump(entries, fh, indent=1)
    with open(root / "benchmark_truth.json", "w") as fh:
        json.dump(truth, fh, indent=1)
    return truth


def _concat_meshes(meshes):
    vs, fs, off = [], [], 0
    for v, f in meshes:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def main(argv=None) -> int:
    import argparse
    import sys

    ap = argparse.ArgumentParser(description="Write the hololens benchmark tier (real frames).")
    ap.add_argument("--out", required=True)
    ap.add_argument("--pairs", type=int, default=DEFAULT_PAIRS)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--data", default=str(DATA))
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    t0 = time.perf_counter()
    try:
        truth = generate_hololens(
            a.out,
            a.pairs,
            a.seed,
            a.data,
            progress=lambda d, n: print(
                f"pair {d}/{n} written ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True
            ),
        )
    except InputError as e:
        print(f"hololens.py: {e}", file=sys.stderr)
        return 2
    n = sum(len(s.get("changes", [])) for s in truth["scans"].values())
    print(f"wrote {a.pairs} pairs ({n} object changes) to {a.out} in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
