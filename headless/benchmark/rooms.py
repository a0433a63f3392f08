"""Synthetic changing rooms written in the 3RScan layout: the benchmark's generator.

``generate_benchmark(root, pairs, seed)`` builds indoor rooms (floor, walls with a door,
a window and a curtain, furniture built from parts, small objects standing on others),
changes each room for every rescan (2-5 objects added, removed or moved, a third of the
moves small; a door opened or a curtain drawn as changes that are *not* objects), scans
each state the way a hand-held sensor does, and writes everything as 3RScan does
(DESIGN.md §2). ``headless/synth.py`` is its command line. No bpy.

How a scan is simulated
-----------------------
* The room state (every part in the room frame = the reference scan's frame, metres,
  +Z up) is one triangle mesh of ~2-3 cm triangles with per-vertex albedo from procedural
  textures (wood planks, tiles, wallpaper, fabric noise) and an object id per vertex.
* A trajectory of 26-40 camera poses at 1.3-1.7 m looks down into the room (or, for a
  rescan, into part of it). Every pixel of every pose (320x240) and of a pose midway
  between consecutive poses is ray cast with embreex against the true state; only
  triangles some ray hits survive, so surfaces hidden from a standing sensor (under
  tables, the floor under a sofa, many table legs) are missing, as in real scans.
* The same casts give the captured frames: colour = the shaded vertex colours
  interpolated at the hit (jpg), depth = camera z (uint16 mm pgm).
* Each scan gets its own lighting (point lights, ambient level, colour temperature,
  exposure), vertex noise (~2 mm along the normal) and a smooth low-frequency warp
  (wavelengths 3-7 m, 5-15 mm), so even unchanged surfaces differ between scans.
* A rescan is stored in its own frame: ``p_stored = A^-1 p_reference`` for a random
  rigid ``A`` (any yaw, metres of translation, a few hundredths of a degree of tilt);
  the published ``transform`` in ``3RScan.json`` is ``E @ A`` where ``E`` is a
  registration error of ~1 cm and ~0.2° about the room centre, on purpose.

What is written (``ROOT``)
--------------------------
``3RScan.json`` (reference entries with ``scans``: ``reference`` = rescan id,
``transform`` 16 floats column-major rescan->reference, ``rigid`` with
``instance_reference``/``instance_rescan``/``symmetry``/``transform`` (the object's
motion old->new in the reference frame, column-major), ``removed``, ``nonrigid``;
``ambiguity`` (empty) on the reference entry); per scan ``ROOT/<id>/mesh.refined.v2.obj`` (``v x y z r g b``),
``labels.instances.annotated.v2.ply`` (same vertex order; ``objectId``, ``globalId``,
``NYU40``), ``semseg.v2.json`` (``segGroups`` with ``id``/``objectId``/``label``/
``segments``/``obb``) and ``sequence/`` (``_info.txt`` in the real format,
``frame-NNNNNN.color.jpg``, ``.depth.pgm``, ``.pose.txt`` camera->world in the scan's
own frame). ``benchmark_truth.json`` holds what tests need beyond that (the true
rescan->reference transforms, the registration error applied, every object motion,
nonrigid states, visible vertex counts, noise levels); the evaluator never reads it.

The sensor tier (``realism="sensor"``, ``synth.py --realism sensor``) keeps the same rooms,
changes, trajectories, transforms and random draws, and replaces each written scan by one
reconstructed from simulated sensor frames (``headless/benchmark/sensor.py``): portrait
960x540 colour and 224x172 depth frames with separate intrinsics, the sensor's structured
errors (range, incidence and material depth bias, flying pixels, multipath, a loop-closure
warp of 1-4 cm, per-session exposure and white balance), a TSDF mesh with holes where the
sensor never looked, half the scans decimated to 3-5 cm, ids transferred from the true
instances (0 where no true surface is within 5 cm). Its own draws come from
``default_rng([seed, room, scan, SENSOR_STREAM])``; ``benchmark_truth.json`` gains
``realism``, ``no_change_pairs`` and a ``sensor`` record per scan (mesh sizes, surface
error, missing share, loop-closure warp, exposure gain, white balance).

The sensor tier also writes **one pair without any change** per seed, after the changed
ones: the last room's reference state scanned again along another full-room loop (another
start, direction and inset; its own lighting, frame, registration error, sensor noise,
warp and exposure; draws from ``default_rng([seed, room, NOCHANGE_STREAM])``). It is the
last rescan in ``3RScan.json`` (no ``rigid``/``removed``/``nonrigid``), its truth record
has ``"no_change": true`` and no changes, and rescan vertices of things the reference's
reconstruction never saw are written unlabelled, so its ground truth is empty. Every
detection on it is false (``evaluate.list_metrics``' no-change figures). ``pairs`` counts
the changed pairs: ``--pairs 12 --realism sensor`` writes 13 rescans.

Instance ids are consistent within a room: the same physical object has the same
``objectId`` in the reference and in every rescan; an added object gets a fresh id.
Everything is deterministic for a seed (numpy ``default_rng([seed, room, rescan])``).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from addon.core.errors import InputError
from addon.core.geometry import look_at, pixel_rays, transform_points
from addon.core.scan import Intrinsics

log = logging.getLogger(__name__)

ROOM_HEIGHT = 2.6
#: Triangle edge lengths (metres) of room structure, furniture and small objects.
STRUCTURE_SPACING, FURNITURE_SPACING, SMALL_SPACING = 0.03, 0.025, 0.015
#: The captured frames' camera (colour and depth share it, as after 3RScan's calibration).
INTRINSICS = Intrinsics(fx=288.0, fy=288.0, cx=159.5, cy=119.5, width=320, height=240)
#: A changed object must keep at least this many vertices in every scan that holds it.
MIN_VISIBLE_VERTICES = 150
DEPTH_SHIFT = 1000.0
#: Registration error carried by the published transform (about these sizes).
REG_TRANSLATION_M, REG_ROTATION_DEG = 0.01, 0.2


# =========================================================================== meshes


@dataclass
class Mesh:
    """A triangle mesh with per-vertex albedo and normals.

    Attributes
    ----------
    vertices : (n, 3) float64 metres
    faces : (m, 3) int64
    albedo : (n, 3) float32 in [0, 1]
    normals : (n, 3) float64 unit outward normals
    """

    vertices: np.ndarray
    faces: np.ndarray
    albedo: np.ndarray
    normals: np.ndarray

    @staticmethod
    def concat(parts: list) -> "Mesh":
        offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
        return Mesh(
            np.concatenate([p.vertices for p in parts]),
            np.concatenate([p.faces + o for p, o in zip(parts, offsets)]),
            np.concatenate([p.albedo for p in parts]),
            np.concatenate([p.normals for p in parts]),
        )

    def transformed(self, T: np.ndarray) -> "Mesh":
        """The mesh moved by the 4x4 rigid ``T``."""
        return replace(
            self, vertices=transform_points(T, self.vertices), normals=self.normals @ np.asarray(T)[:3, :3].T
        )

    def painted(self, texture: Callable) -> "Mesh":
        """The mesh with albedo ``texture(vertices, normals) -> (n, 3)``."""
        return replace(self, albedo=np.clip(texture(self.vertices, self.normals), 0, 1).astype(np.float32))

    def welded(self, tol: float = 1e-4) -> "Mesh":
        """Coincident vertices (within ``tol`` m) merged, degenerate triangles dropped.

        The primitives below emit each face as its own grid, so box edges and the poles
        of revolved profiles would otherwise carry duplicate vertices. The first
        occurrence's order, albedo and normal are kept.
        """
        keys = np.round(self.vertices / tol).astype(np.int64)
        _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        inverse = inverse.reshape(-1)
        order = np.argsort(first)  # new index -> unique row, in first-occurrence order
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        keep = first[order]
        faces = rank[inverse][self.faces]
        good = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
        return Mesh(self.vertices[keep], faces[good], self.albedo[keep], self.normals[keep])


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _grid(origin, u, v, spacing: float, drop: Optional[Callable] = None) -> Mesh:
    """The planar patch ``origin + s u + t v`` (s, t in [0, 1]) in cells of ~``spacing``.

    Faces wind so their normal is ``u x v``. ``drop(s, t) -> bool`` removes the cells
    whose centres it flags (holes such as a doorway).
    """
    origin, u, v = (np.asarray(a, dtype=np.float64) for a in (origin, u, v))
    nu = max(1, int(math.ceil(np.linalg.norm(u) / spacing)))
    nv = max(1, int(math.ceil(np.linalg.norm(v) / spacing)))
    s, t = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    P = origin + s[..., None] * u + t[..., None] * v
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    keep = np.ones(a.shape, bool)
    if drop is not None:
        sc, tc = np.meshgrid((np.arange(nu) + 0.5) / nu, (np.arange(nv) + 0.5) / nv, indexing="ij")
        keep = ~drop(sc, tc)
    a, b, c, d = a[keep], b[keep], c[keep], d[keep]
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    n = np.broadcast_to(_unit(np.cross(u, v)), (P.size // 3, 3)).copy()
    return Mesh(P.reshape(-1, 3), faces.astype(np.int64), np.zeros((P.size // 3, 3), np.float32), n)


def _box(lo, hi, spacing: float, skip=()) -> Mesh:
    """An axis-aligned box from corner ``lo`` to ``hi``; ``skip`` names faces to omit
    ("-z" for a bottom resting on something, "+z" ...)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    size, parts = hi - lo, []
    for k in range(3):
        i, j = (k + 1) % 3, (k + 2) % 3
        for sign in (-1, 1):
            if ("-" if sign < 0 else "+") + "xyz"[k] in skip:
                continue
            origin = lo.copy()
            if sign > 0:
                origin[k] = hi[k]
            u, v = np.zeros(3), np.zeros(3)
            u[i], v[j] = size[i], size[j]
            parts.append(_grid(origin, *((u, v) if sign > 0 else (v, u)), spacing))
    return Mesh.concat(parts)


def _lathe(profile, spacing: float, bump: Optional[Callable] = None) -> Mesh:
    """A surface of revolution about +z.

    Parameters
    ----------
    profile : (k, 2) polyline of (radius, z), ordered so the outside lies to its right
        (e.g. bottom centre -> bottom rim -> up the side -> top rim -> top centre).
    bump : optional ``bump(theta, z) -> radial scale`` for irregular shapes (foliage).
    """
    profile = np.asarray(profile, dtype=np.float64)
    pts = [profile[:1]]
    for p, q in zip(profile[:-1], profile[1:]):
        n = max(1, int(math.ceil(np.linalg.norm(q - p) / spacing)))
        pts.append(p + (q - p) * (np.arange(1, n + 1) / n)[:, None])
    prof = np.concatenate(pts)
    n_theta = max(8, int(math.ceil(2 * math.pi * prof[:, 0].max() / spacing)))
    theta = np.arange(n_theta) * (2 * math.pi / n_theta)
    r, z = prof[:, 0][:, None], prof[:, 1][:, None]
    if bump is not None:
        r = r * bump(theta[None, :], z)
    else:
        r = np.broadcast_to(r, (len(prof), n_theta))
    P = np.stack([r * np.cos(theta), r * np.sin(theta), np.broadcast_to(z, r.shape)], -1)
    tangent = np.gradient(prof, axis=0)
    nr, nz = tangent[:, 1], -tangent[:, 0]  # the profile's right-hand normal
    N = np.stack(
        [nr[:, None] * np.cos(theta), nr[:, None] * np.sin(theta), np.broadcast_to(nz[:, None], (len(prof), n_theta))],
        -1,
    )
    N = N / np.maximum(np.linalg.norm(N, axis=-1, keepdims=True), 1e-12)
    idx = np.arange(len(prof) * n_theta).reshape(len(prof), n_theta)
    a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    c, d = np.roll(idx[1:], -1, axis=1), idx[1:]
    faces = np.concatenate([np.stack([a, c, d], -1).reshape(-1, 3), np.stack([a, b, c], -1).reshape(-1, 3)])
    n = P.size // 3
    return Mesh(P.reshape(-1, 3), faces.astype(np.int64), np.zeros((n, 3), np.float32), N.reshape(-1, 3))


def _cylinder(radius: float, z0: float, z1: float, spacing: float, top=True) -> Mesh:
    """An open-bottomed cylinder about +z (with a lid unless ``top`` is False)."""
    return _lathe([(radius, z0), (radius, z1)] + ([(0.0, z1)] if top else []), spacing)


# =========================================================================== textures


def _noise(rng: np.random.Generator, scale: float, n: int = 6) -> Callable:
    """A smooth random field of unit variance with features of ~``scale`` metres."""
    k = _unit(rng.normal(size=(n, 3))) * (2 * math.pi / scale) * rng.uniform(0.7, 1.4, (n, 1))
    phase = rng.uniform(0, 2 * math.pi, n)
    return lambda p: np.sin(p @ k.T + phase).sum(1) * math.sqrt(2.0 / n)


def _hash01(*ints) -> np.ndarray:
    """A deterministic pseudo-random value in [0, 1) per integer tuple (per tile, plank...)."""
    x = np.zeros(np.broadcast(*ints).shape)
    for i, a in enumerate(ints):
        x = x + np.asarray(a, dtype=np.float64) * (12.9898, 78.233, 37.719)[i % 3]
    return np.modf(np.abs(np.sin(x) * 43758.5453))[0]


def tex_solid(rgb, rng, variation: float = 0.05, scale: float = 0.3) -> Callable:
    """A plain colour with a soft mottle (paint, fabric, plastic)."""
    rgb, f = np.asarray(rgb, float), _noise(rng, scale)
    return lambda p, n: rgb * (1 + variation * f(p))[:, None]


def tex_wood(rgb, rng, along=(1, 0, 0), across=(0, 1, 0), plank: float = 0.14, length: float = 1.2) -> Callable:
    """Wood planks running ``along``, ``plank`` m wide, staggered joints, grain stripes."""
    rgb, along, across = np.asarray(rgb, float), _unit(along), _unit(across)
    f, salt = _noise(rng, 0.6), rng.uniform(0, 100)

    def tex(p, n):
        a, c = p @ along, p @ across
        row = np.floor(c / plank)
        col = np.floor(a / length + _hash01(row, salt))
        board = 0.82 + 0.3 * _hash01(row, col, salt)
        grain = 1 + 0.07 * np.sin(2 * math.pi * (c / 0.045) + 2.5 * f(p))
        return rgb * (board * grain)[:, None]

    return tex


def tex_tiles(c1, c2, grout, size: float, u=(1, 0, 0), v=(0, 1, 0), gap: float = 0.02) -> Callable:
    """Square tiles of ``size`` m alternating ``c1``/``c2`` with slight variation, grout lines."""
    c1, c2, grout, u, v = (np.asarray(a, float) for a in (c1, c2, grout, u, v))

    def tex(p, n):
        a, b = p @ u / size, p @ v / size
        i, j = np.floor(a), np.floor(b)
        col = np.where(((i + j) % 2 == 0)[:, None], c1, c2) * (0.93 + 0.14 * _hash01(i, j))[:, None]
        g = gap / size
        is_grout = (a - i < g) | (b - j < g)
        return np.where(is_grout[:, None], grout, col)

    return tex


def tex_wallpaper(c1, c2, tangent, stripe: float, baseboard=(0.92, 0.92, 0.9)) -> Callable:
    """Vertical stripes with a diamond motif along ``tangent``; a baseboard at the floor."""
    c1, c2, tangent, baseboard = (np.asarray(a, float) for a in (c1, c2, tangent, baseboard))

    def tex(p, n):
        s, z = p @ tangent, p[:, 2]
        band = np.floor(s / stripe) % 2 == 0
        motif = np.abs(np.sin(math.pi * s / stripe)) * np.abs(np.sin(math.pi * z / stripe)) > 0.75
        col = np.where((band & ~motif)[:, None], c1, np.where(motif[:, None], c2 * 0.8, c2))
        return np.where((z < 0.09)[:, None], baseboard, col)

    return tex


def tex_paint(rgb, rng, baseboard=(0.35, 0.3, 0.25)) -> Callable:
    """Painted wall: a plain mottled colour with a wooden baseboard."""
    base, board = tex_solid(rgb, rng, 0.04, 0.8), np.asarray(baseboard, float)
    return lambda p, n: np.where((p[:, 2] < 0.09)[:, None], board, base(p, n))


def tex_stripes(c1, c2, axis: int, width: float) -> Callable:
    """Two-colour stripes across local ``axis`` (a rug, a cardboard tape, a duvet)."""
    c1, c2 = np.asarray(c1, float), np.asarray(c2, float)
    return lambda p, n: np.where((np.floor(p[:, axis] / width) % 2 == 0)[:, None], c1, c2)


def tex_picture(rng) -> Callable:
    """A colourful picture: a few smooth colour blobs in a dark frame."""
    cols = rng.uniform(0.1, 0.95, (3, 3))
    fields = [_noise(rng, rng.uniform(0.1, 0.3)) for _ in range(3)]

    def tex(p, n):
        w = np.stack([np.exp(1.5 * f(p)) for f in fields], 1)
        return (w / w.sum(1, keepdims=True)) @ cols

    return tex


WOODS = [(0.55, 0.38, 0.22), (0.70, 0.55, 0.38), (0.40, 0.27, 0.17), (0.80, 0.68, 0.50)]
PAINTS = [(0.88, 0.87, 0.83), (0.30, 0.31, 0.33), (0.75, 0.78, 0.80), (0.62, 0.55, 0.48)]
FABRICS = [
    (0.25, 0.35, 0.55),
    (0.58, 0.20, 0.20),
    (0.35, 0.48, 0.35),
    (0.70, 0.64, 0.54),
    (0.45, 0.45, 0.48),
    (0.80, 0.60, 0.25),
]
WALLS = [(0.86, 0.84, 0.78), (0.78, 0.83, 0.86), (0.88, 0.80, 0.70), (0.74, 0.80, 0.72)]


def _pick(rng, palette):
    return np.asarray(palette[int(rng.integers(len(palette)))], float) * rng.uniform(0.9, 1.1)


# =========================================================================== things


@dataclass
class Thing:
    """One object or piece of structure, built in its own frame (base at z = 0).

    Attributes
    ----------
    id : int
        The instance id (``objectId``), consistent across the scans of a room.
    label : str
        3RScan-style semantic label.
    nyu40 : int
        NYU40 class id (written as ``NYU40`` and ``globalId``).
    mesh : Mesh
        The geometry in the thing's frame: footprint centred on the origin, base at z = 0,
        front towards +y (so a thing against a wall has its back at -y).
    half : (2,) float
        Footprint half extents (x, y) in metres about the local origin.
    height : float
        Metres.
    kind : {"structure", "furniture", "small", "door", "curtain"}
        Structure never moves; doors and curtains change shape (``variant``) and go to
        ``nonrigid``; furniture stands on the floor; small things stand on others.
    tops : list of (x0, x1, y0, y1, z)
        Rectangles in the local frame where small things can stand.
    tall : bool
        Tall furniture (wardrobes, shelves) stays against a wall.
    variant : callable or None
        ``variant(state) -> Mesh`` for doors (opening angle, rad) and curtains (drawn
        fraction of their width).
    """

    id: int
    label: str
    nyu40: int
    mesh: Mesh
    half: np.ndarray
    height: float
    kind: str
    tops: list = field(default_factory=list)
    tall: bool = False
    variant: Optional[Callable] = None


@dataclass
class Placed:
    """Where a thing is in one room state: ``pose`` (4x4 thing->room), the thing it
    stands on (``parent``), and a shape ``state`` for doors and curtains."""

    pose: np.ndarray
    parent: Optional[int] = None
    state: Optional[float] = None


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def _pose(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    T = _rot_z(yaw)
    T[:3, 3] = (x, y, z)
    return T


def _axis_angle(axis, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` rad about ``axis`` (Rodrigues)."""
    k = _unit(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _yaw_of(T: np.ndarray) -> float:
    return math.atan2(T[1, 0], T[0, 0])


def _weld(parts: list) -> Mesh:
    return Mesh.concat(parts).welded()


# ---------------------------------------------------------------- furniture builders
# Each returns (label, nyu40, mesh, half, height, tops, tall). Sizes are drawn from
# ranges typical of real furniture so vertex counts and occlusions are realistic.


def build_table(rng, kind: str = "table"):
    sp = FURNITURE_SPACING
    if kind == "desk":
        w, d, h = rng.uniform(1.0, 1.5), rng.uniform(0.6, 0.75), rng.uniform(0.72, 0.76)
    elif kind == "coffee table":
        w, d, h = rng.uniform(0.8, 1.2), rng.uniform(0.45, 0.65), rng.uniform(0.40, 0.48)
    else:
        w, d, h = rng.uniform(1.0, 1.6), rng.uniform(0.7, 0.95), rng.uniform(0.72, 0.77)
    th, leg, inset = 0.035, rng.uniform(0.04, 0.06), 0.04
    wood = tex_wood(_pick(rng, WOODS), rng, plank=rng.uniform(0.1, 0.2))
    legs_col = tex_solid(_pick(rng, WOODS + PAINTS[1:2]), rng)
    parts = [_box((-w / 2, -d / 2, h - th), (w / 2, d / 2, h), sp).painted(wood)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            cx, cy = sx * (w / 2 - inset - leg / 2), sy * (d / 2 - inset - leg / 2)
            parts.append(
                _box(
                    (cx - leg / 2, cy - leg / 2, 0), (cx + leg / 2, cy + leg / 2, h - th), sp, skip=("-z", "+z")
                ).painted(legs_col)
            )
    tops = [(-w / 2 + 0.03, w / 2 - 0.03, -d / 2 + 0.03, d / 2 - 0.03, h)]
    nyu = {"desk": 14, "coffee table": 7, "table": 7}[kind]
    return kind, nyu, _weld(parts), np.array([w / 2, d / 2]), h, tops, False


def build_chair(rng):
    sp = FURNITURE_SPACING
    s, hs, th, leg = rng.uniform(0.42, 0.5), rng.uniform(0.44, 0.48), 0.04, 0.035
    back = rng.uniform(0.35, 0.5)
    seat_col = tex_solid(_pick(rng, FABRICS + WOODS), rng, 0.08, 0.1)
    frame_col = tex_solid(_pick(rng, PAINTS + WOODS), rng)
    parts = [_box((-s / 2, -s / 2, hs - th), (s / 2, s / 2, hs), sp).painted(seat_col)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            cx, cy = sx * (s / 2 - leg / 2 - 0.01), sy * (s / 2 - leg / 2 - 0.01)
            top = hs + back if sy < 0 else hs - th
            parts.append(
                _box((cx - leg / 2, cy - leg / 2, 0), (cx + leg / 2, cy + leg / 2, top), sp, skip=("-z",)).painted(
                    frame_col
                )
            )
    parts.append(
        _box((-s / 2 + leg, -s / 2, hs + back * 0.45), (s / 2 - leg, -s / 2 + 0.03, hs + back), sp).painted(seat_col)
    )
    return "chair", 5, _weld(parts), np.array([s / 2, s / 2]), hs + back, [], False


def build_sofa(rng):
    sp = FURNITURE_SPACING
    w, d = rng.uniform(1.6, 2.2), rng.uniform(0.8, 0.95)
    arm, backd, seat_z = 0.16, 0.2, 0.42
    fab = tex_solid(_pick(rng, FABRICS), rng, 0.07, 0.08)
    fab2 = tex_solid(_pick(rng, FABRICS), rng, 0.07, 0.08)
    feet = tex_solid((0.15, 0.12, 0.1), rng)
    parts = [_box((-w / 2, -d / 2, 0.08), (w / 2, d / 2, seat_z), sp, skip=("-z",)).painted(fab)]
    n_cush = 2 if w < 1.9 else 3
    cw = (w - 2 * arm) / n_cush
    for i in range(n_cush):
        x0 = -w / 2 + arm + i * cw
        parts.append(
            _box(
                (x0 + 0.005, -d / 2 + backd, seat_z), (x0 + cw - 0.005, d / 2 - 0.02, seat_z + 0.12), sp, skip=("-z",)
            ).painted(fab2)
        )
    parts.append(_box((-w / 2, -d / 2, seat_z), (w / 2, -d / 2 + backd, 0.85), sp, skip=("-z",)).painted(fab))
    for sx in (-1, 1):
        x0 = -w / 2 if sx < 0 else w / 2 - arm
        parts.append(_box((x0, -d / 2 + backd, seat_z), (x0 + arm, d / 2, 0.62), sp, skip=("-z",)).painted(fab))
    for sx in (-1, 1):
        for sy in (-1, 1):
            cx, cy = sx * (w / 2 - 0.06), sy * (d / 2 - 0.06)
            parts.append(
                _box((cx - 0.03, cy - 0.03, 0), (cx + 0.03, cy + 0.03, 0.08), sp, skip=("-z", "+z")).painted(feet)
            )
    tops = [(-w / 2 + arm + 0.02, w / 2 - arm - 0.02, -d / 2 + backd + 0.02, d / 2 - 0.05, seat_z + 0.12)]
    return "sofa", 6, _weld(parts), np.array([w / 2, d / 2]), 0.85, tops, False


def build_bed(rng):
    sp = FURNITURE_SPACING
    w, L = rng.uniform(1.4, 1.8), rng.uniform(1.95, 2.1)
    frame = tex_wood(_pick(rng, WOODS), rng, plank=0.2)
    duvet = tex_stripes(_pick(rng, FABRICS), _pick(rng, FABRICS), 0, rng.uniform(0.08, 0.2))
    parts = [
        _box((-w / 2, -L / 2, 0.05), (w / 2, L / 2, 0.32), sp, skip=("-z",)).painted(frame),
        _box((-w / 2 + 0.03, -L / 2 + 0.07, 0.32), (w / 2 - 0.03, L / 2 - 0.02, 0.55), sp, skip=("-z",)).painted(duvet),
        _box((-w / 2, -L / 2, 0.05), (w / 2, -L / 2 + 0.06, 1.0), sp, skip=("-z",)).painted(frame),
    ]
    for sx in (-1, 1):
        for sy in (-1, 1):
            cx, cy = sx * (w / 2 - 0.05), sy * (L / 2 - 0.05)
            parts.append(
                _box((cx - 0.03, cy - 0.03, 0), (cx + 0.03, cy + 0.03, 0.05), sp, skip=("-z", "+z")).painted(frame)
            )
    tops = [(-w / 2 + 0.06, w / 2 - 0.06, -L / 2 + 0.1, L / 2 - 0.05, 0.55)]
    return "bed", 4, _weld(parts), np.array([w / 2, L / 2]), 1.0, tops, False


def build_cabinet(rng, kind: str = "cabinet"):
    sp = FURNITURE_SPACING
    if kind == "nightstand":
        w, d, h = rng.uniform(0.4, 0.55), rng.uniform(0.35, 0.45), rng.uniform(0.5, 0.6)
    elif kind == "wardrobe":
        w, d, h = rng.uniform(0.9, 1.4), rng.uniform(0.55, 0.62), rng.uniform(1.8, 2.0)
    else:
        w, d, h = rng.uniform(0.6, 1.0), rng.uniform(0.4, 0.5), rng.uniform(0.8, 1.0)
    body = _pick(rng, PAINTS + WOODS)
    n_doors = 1 if w < 0.6 else 2
    base = tex_solid(body, rng, 0.03)

    def front(p, n):  # door seams and a darker plinth on the front face
        col = base(p, n)
        seam = np.zeros(len(p), bool)
        for k in range(1, n_doors):
            seam |= np.abs(p[:, 0] - (-w / 2 + k * w / n_doors)) < 0.012
        seam |= p[:, 2] < 0.06
        return np.where(seam[:, None], col * 0.55, col)

    parts = [
        _box((-w / 2, -d / 2, 0), (w / 2, d / 2, h), sp, skip=("-z", "+y")).painted(base),
        _grid((-w / 2, d / 2, 0), (0, 0, h), (w, 0, 0), sp).painted(front),
    ]
    handle = tex_solid((0.7, 0.7, 0.72), rng)
    for k in range(n_doors):
        hx = -w / 2 + (k + 0.5) * w / n_doors + (0.12 if k == 0 and n_doors == 2 else -0.12 if n_doors == 2 else 0)
        hz = min(h - 0.15, 1.0)
        parts.append(
            _box(
                (hx - 0.01, d / 2, hz - 0.06), (hx + 0.01, d / 2 + 0.025, hz + 0.06), SMALL_SPACING, skip=("-y",)
            ).painted(handle)
        )
    tops = [] if kind == "wardrobe" else [(-w / 2 + 0.02, w / 2 - 0.02, -d / 2 + 0.02, d / 2 - 0.02, h)]
    nyu = {"nightstand": 32, "wardrobe": 39, "cabinet": 3}[kind]
    return kind, nyu, _weld(parts), np.array([w / 2, d / 2]), h, tops, kind == "wardrobe"


def build_shelf(rng):
    sp = FURNITURE_SPACING
    w, d, h = rng.uniform(0.8, 1.2), rng.uniform(0.3, 0.38), rng.uniform(1.4, 1.9)
    th, n_boards = 0.02, int(rng.integers(4, 6))
    wood = tex_wood(_pick(rng, WOODS), rng, along=(0, 0, 1), across=(1, 0, 0), plank=0.3)
    parts = [
        _box((-w / 2, -d / 2, 0), (-w / 2 + th, d / 2, h), sp, skip=("-z",)).painted(wood),
        _box((w / 2 - th, -d / 2, 0), (w / 2, d / 2, h), sp, skip=("-z",)).painted(wood),
        _grid((-w / 2, -d / 2 + 0.005, 0), (0, 0, h), (w, 0, 0), sp).painted(wood),
    ]
    zs = np.linspace(0.05, h - th, n_boards)
    for z in zs:
        parts.append(_box((-w / 2 + th, -d / 2, z), (w / 2 - th, d / 2, z + th), sp).painted(wood))
    # Books: colourful clutter on every board but the top one (part of the shelf).
    for z0, z1 in zip(zs[:-1], zs[1:]):
        x = -w / 2 + th + 0.01
        while x < w / 2 - th - 0.06:
            bw, bh = rng.uniform(0.02, 0.06), min(rng.uniform(0.15, 0.28), z1 - z0 - 0.03)
            if rng.random() < 0.75:
                bd = rng.uniform(0.15, d - 0.04)
                parts.append(
                    _box(
                        (x, -d / 2 + 0.01, z0 + th),
                        (x + bw, -d / 2 + 0.01 + bd, z0 + th + bh),
                        SMALL_SPACING,
                        skip=("-z",),
                    ).painted(tex_solid(rng.uniform(0.1, 0.9, 3), rng))
                )
            x += bw + 0.003
    tops = [(-w / 2 + 0.03, w / 2 - 0.03, -d / 2 + 0.03, d / 2 - 0.03, h)]
    return "shelf", 15, _weld(parts), np.array([w / 2, d / 2]), h, tops, True


def build_lamp(rng, kind: str = "lamp"):
    sp = SMALL_SPACING
    if kind == "table lamp":
        base_r, pole_h, shade_r0, shade_r1, shade_h = 0.07, rng.uniform(0.2, 0.3), 0.07, 0.12, 0.15
    else:
        base_r, pole_h, shade_r0, shade_r1, shade_h = 0.15, rng.uniform(1.3, 1.6), 0.12, 0.2, 0.28
    metal = tex_solid(_pick(rng, PAINTS), rng)
    shade = tex_solid(_pick(rng, [(0.95, 0.92, 0.8), (0.85, 0.75, 0.6), (0.3, 0.35, 0.4)]), rng, 0.02)
    top = pole_h + shade_h * 0.6
    parts = [
        _cylinder(base_r, 0.0, 0.025, sp).painted(metal),
        _cylinder(0.013, 0.025, pole_h, sp, top=False).painted(metal),
        _lathe([(shade_r1, top - shade_h), (shade_r0, top), (0.0, top)], sp).painted(shade),
    ]
    nyu = 35
    return kind, nyu, _weld(parts), np.array([shade_r1, shade_r1]), top, [], False


def build_bin(rng):
    sp = SMALL_SPACING
    r, h = rng.uniform(0.12, 0.18), rng.uniform(0.3, 0.42)
    col = tex_solid(_pick(rng, PAINTS + FABRICS), rng, 0.03)
    mesh = _lathe(
        [(0.0, 0.0), (r * 0.85, 0.0), (r, h), (r - 0.008, h), (r * 0.85 - 0.008, 0.015), (0.0, 0.015)], sp
    ).painted(col)
    return "trash can", 40, mesh.welded(), np.array([r, r]), h, [], False


def build_plant(rng):
    sp = SMALL_SPACING
    r, hp = rng.uniform(0.12, 0.2), rng.uniform(0.22, 0.35)
    fr, fh = rng.uniform(0.25, 0.4), rng.uniform(0.4, 0.9)
    pot = tex_solid(_pick(rng, [(0.7, 0.38, 0.25), (0.9, 0.9, 0.88), (0.2, 0.2, 0.22)]), rng, 0.03)
    green = np.array([0.22, 0.45, 0.18]) * rng.uniform(0.8, 1.2)
    leaf = tex_solid(green, rng, 0.25, 0.06)
    k1, k2, ph = int(rng.integers(4, 8)), int(rng.integers(3, 6)), rng.uniform(0, 6.28)
    bump = lambda th, z: 1 + 0.18 * np.sin(k1 * th + ph) * np.cos(k2 * 2 * math.pi * z / fh)  # noqa: E731
    ang = np.linspace(-math.pi / 2, math.pi / 2, 12)
    prof = np.stack([fr * np.cos(ang), hp + fh / 2 + fh / 2 * np.sin(ang)], 1)
    prof[0, 0] = prof[-1, 0] = 0.0
    parts = [
        _lathe([(0.0, 0.0), (r * 0.75, 0.0), (r, hp), (0.0, hp)], sp).painted(pot),
        _lathe(prof, sp * 1.5, bump).painted(leaf),
    ]
    return "plant", 40, _weld(parts), np.array([max(r, fr * 0.8)] * 2), hp + fh, [], False


# ---------------------------------------------------------------- small things


def build_monitor(rng):
    sp = SMALL_SPACING
    w, hgt = rng.uniform(0.48, 0.62), rng.uniform(0.3, 0.38)
    dark, screen = tex_solid((0.08, 0.08, 0.09), rng, 0.02), tex_solid((0.14, 0.16, 0.2), rng, 0.1)
    z0 = 0.1
    parts = [
        _box((-0.11, -0.09, 0), (0.11, 0.09, 0.012), sp, skip=("-z",)).painted(dark),
        _box((-0.025, -0.05, 0.012), (0.025, -0.02, z0 + 0.1), sp, skip=("-z",)).painted(dark),
        _box((-w / 2, -0.02, z0), (w / 2, 0.01, z0 + hgt), sp, skip=("+y",)).painted(dark),
        _grid((-w / 2, 0.01, z0), (0, 0, hgt), (w, 0, 0), sp).painted(screen),
    ]
    return "monitor", 40, _weld(parts), np.array([w / 2, 0.09]), z0 + hgt, [], False


def build_pillow(rng):
    w, d, h = rng.uniform(0.4, 0.6), rng.uniform(0.3, 0.4), rng.uniform(0.1, 0.15)
    mesh = _box((-w / 2, -d / 2, 0), (w / 2, d / 2, h), SMALL_SPACING, skip=("-z",))
    mesh = mesh.painted(tex_solid(_pick(rng, FABRICS + [(0.92, 0.92, 0.9)]), rng, 0.06, 0.05)).welded()
    # Puff the top: pillows are rounded, so nudge vertices up towards the middle.
    v = mesh.vertices.copy()
    v[:, 2] += (
        0.35 * h * np.clip(1 - (2 * v[:, 0] / w) ** 2, 0, 1) * np.clip(1 - (2 * v[:, 1] / d) ** 2, 0, 1) * (v[:, 2] / h)
    )
    return "pillow", 18, replace(mesh, vertices=v), np.array([w / 2, d / 2]), 1.35 * h, [], False


def build_box(rng, big: bool = False):
    lo, hi = (0.35, 0.6) if big else (0.2, 0.4)
    w, d, h = rng.uniform(lo, hi), rng.uniform(lo, hi), rng.uniform(lo * 0.8, hi)
    card = np.array([0.66, 0.5, 0.32]) * rng.uniform(0.85, 1.1)
    tape = tex_stripes(card, (0.85, 0.8, 0.65), 0, w / 3)
    mesh = _box((-w / 2, -d / 2, 0), (w / 2, d / 2, h), SMALL_SPACING, skip=("-z",))
    base = tex_solid(card, rng, 0.05)

    def tex(p, n):  # a tape strip over the middle of the lid
        on_tape = (np.abs(p[:, 0]) < 0.03) & (p[:, 2] > h - 1e-6)
        return np.where(on_tape[:, None], tape(p, n), base(p, n))

    return (
        "box",
        29,
        mesh.painted(tex).welded(),
        np.array([w / 2, d / 2]),
        h,
        [(-w / 2 + 0.02, w / 2 - 0.02, -d / 2 + 0.02, d / 2 - 0.02, h)] if big else [],
        False,
    )


def build_vase(rng):
    r, h = rng.uniform(0.05, 0.09), rng.uniform(0.18, 0.32)
    col = tex_solid(rng.uniform(0.1, 0.9, 3), rng, 0.05)
    mesh = _lathe(
        [
            (0.0, 0.0),
            (r, 0.0),
            (r * 1.3, h * 0.4),
            (r * 0.6, h * 0.85),
            (r * 0.75, h),
            (r * 0.6, h),
            (r * 0.5, h * 0.8),
            (0.0, h * 0.8),
        ],
        SMALL_SPACING,
    ).painted(col)
    return "vase", 40, mesh.welded(), np.array([r * 1.3] * 2), h, [], False


def build_books(rng):
    parts, z, w, d = [], 0.0, rng.uniform(0.18, 0.26), rng.uniform(0.14, 0.2)
    for _ in range(int(rng.integers(2, 5))):
        t = rng.uniform(0.025, 0.05)
        jitter = rng.uniform(-0.015, 0.015, 2)
        parts.append(
            _box(
                (-w / 2 + jitter[0], -d / 2 + jitter[1], z),
                (w / 2 + jitter[0], d / 2 + jitter[1], z + t),
                SMALL_SPACING,
                skip=("-z",),
            ).painted(tex_solid(rng.uniform(0.1, 0.9, 3), rng, 0.04))
        )
        z += t
    return "books", 23, _weld(parts), np.array([w / 2 + 0.015, d / 2 + 0.015]), z, [], False


FURNITURE = {
    "table": lambda r: build_table(r, "table"),
    "desk": lambda r: build_table(r, "desk"),
    "coffee table": lambda r: build_table(r, "coffee table"),
    "chair": build_chair,
    "sofa": build_sofa,
    "bed": build_bed,
    "cabinet": lambda r: build_cabinet(r, "cabinet"),
    "nightstand": lambda r: build_cabinet(r, "nightstand"),
    "wardrobe": lambda r: build_cabinet(r, "wardrobe"),
    "shelf": build_shelf,
    "lamp": build_lamp,
    "trash can": build_bin,
    "plant": build_plant,
    "big box": lambda r: build_box(r, True),
}
SMALL = {
    "monitor": build_monitor,
    "pillow": build_pillow,
    "box": build_box,
    "vase": build_vase,
    "books": build_books,
    "table lamp": lambda r: build_lamp(r, "table lamp"),
}
#: What may stand on what (small thing -> support labels).
SUPPORTS = {
    "monitor": ("desk", "table"),
    "pillow": ("bed", "sofa"),
    "box": ("cabinet", "shelf", "table", "desk", "nightstand", "box", "coffee table"),
    "vase": ("table", "coffee table", "cabinet", "shelf", "nightstand"),
    "books": ("table", "desk", "coffee table", "nightstand", "cabinet"),
    "table lamp": ("nightstand", "desk", "cabinet"),
}


# =========================================================================== the room


@dataclass
class Room:
    """A room and its reference state.

    Attributes
    ----------
    index : int
    kind : str ("office", "bedroom", "living room")
    size : (2,) float
        Floor extents (x, y) in metres; the floor spans [0, W] x [0, D], walls rise to
        ``ROOM_HEIGHT``.
    things : dict id -> Thing
    layout : dict id -> Placed
        The reference state.
    keepouts : list of ((cx, cy, yaw, hx, hy), max_height)
        Floor rectangles that things taller than ``max_height`` must not overlap (door
        swing, curtain, window).
    door, curtain : int or None
        Ids of the nonrigid things.
    next_id : int
        The next free instance id (added objects take fresh ids).
    """

    index: int
    kind: str
    size: np.ndarray
    things: dict
    layout: dict
    keepouts: list
    door: Optional[int] = None
    curtain: Optional[int] = None
    next_id: int = 1

    def new_thing(self, built, kind: str) -> Thing:
        label, nyu, mesh, half, height, tops, tall = built
        t = Thing(self.next_id, label, nyu, mesh, np.asarray(half, float), float(height), kind, tops, tall)
        self.things[t.id] = t
        self.next_id += 1
        return t


# Walls: index -> (origin of the wall's inner face, tangent, inward normal); the
# wall's frame has its back (-y) against the wall, so yaw maps local +y to inward.
def _walls(W: float, D: float):
    return [
        ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0), 0.0),
        ((W, 0.0), (0.0, 1.0), (-1.0, 0.0), math.pi / 2),
        ((W, D), (-1.0, 0.0), (0.0, -1.0), math.pi),
        ((0.0, D), (0.0, -1.0), (1.0, 0.0), -math.pi / 2),
    ]


def _wall_length(W, D, k):
    return W if k % 2 == 0 else D


def _wall_pose(W, D, k, s, offset, z=0.0, yaw_jitter=0.0):
    """Pose of a thing whose local origin sits ``s`` m along wall ``k`` and ``offset`` m
    into the room, local +y pointing into the room."""
    (ox, oy), (tx, ty), (nx, ny), yaw = _walls(W, D)[k]
    return _pose(ox + tx * s + nx * offset, oy + ty * s + ny * offset, z, yaw + yaw_jitter)


def _rect(thing: Thing, pose: np.ndarray, grow: float = 0.0):
    """The footprint of ``thing`` at ``pose`` as (cx, cy, yaw, hx, hy), grown by ``grow``."""
    c = pose[:2, 3]
    return (float(c[0]), float(c[1]), _yaw_of(pose), float(thing.half[0] + grow), float(thing.half[1] + grow))


def _corners(r) -> np.ndarray:
    cx, cy, yaw, hx, hy = r
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return local @ np.array([[c, s], [-s, c]]) + (cx, cy)


def rects_overlap(a, b) -> bool:
    """Whether two oriented rectangles (cx, cy, yaw, hx, hy) overlap (separating axes)."""
    ca, cb = _corners(a), _corners(b)
    for r in (a, b):
        for ang in (r[2], r[2] + math.pi / 2):
            axis = np.array([math.cos(ang), math.sin(ang)])
            pa, pb = ca @ axis, cb @ axis
            if pa.max() <= pb.min() or pb.max() <= pa.min():
                return False
    return True


def _rect_inside(inner, outer) -> bool:
    """Whether rectangle ``inner`` lies within ``outer`` (both (cx, cy, yaw, hx, hy))."""
    cx, cy, yaw, hx, hy = outer
    c, s = math.cos(yaw), math.sin(yaw)
    local = (_corners(inner) - (cx, cy)) @ np.array([[c, -s], [s, c]])
    return bool((np.abs(local[:, 0]) <= hx + 1e-9).all() and (np.abs(local[:, 1]) <= hy + 1e-9).all())


def _top_rects(thing: Thing, pose: np.ndarray):
    """The support rectangles of ``thing`` at ``pose`` as ((cx, cy, yaw, hx, hy), z)."""
    out = []
    for x0, x1, y0, y1, z in thing.tops:
        c = transform_points(pose, [[(x0 + x1) / 2, (y0 + y1) / 2, z]])[0]
        out.append(((c[0], c[1], _yaw_of(pose), (x1 - x0) / 2, (y1 - y0) / 2), c[2]))
    return out


def _descendants(layout: dict, tid: int) -> list:
    out, frontier = [], [tid]
    while frontier:
        kids = [k for k, p in layout.items() if p.parent in frontier]
        out += kids
        frontier = kids
    return out


def floor_free(room: Room, layout: dict, thing: Thing, pose: np.ndarray, ignore=(), margin=0.05) -> bool:
    """Whether ``thing`` can stand on the floor at ``pose``: inside the room, clear of
    every other floor-standing thing (except ``ignore``) and of the keep-out zones."""
    r = _rect(thing, pose)
    W, D = room.size
    cs = _corners(r)
    if cs[:, 0].min() < 0.01 or cs[:, 1].min() < 0.01 or cs[:, 0].max() > W - 0.01 or cs[:, 1].max() > D - 0.01:
        return False
    grown = _rect(thing, pose, margin)
    for oid, p in layout.items():
        other = room.things[oid]
        if oid == thing.id or oid in ignore or p.parent is not None or other.kind not in ("furniture",):
            continue
        if rects_overlap(grown, _rect(other, p.pose)):
            return False
    return not any(thing.height > h and rects_overlap(r, k) for k, h in room.keepouts)


def top_free(room: Room, layout: dict, thing: Thing, pose: np.ndarray, parent: int, ignore=()) -> bool:
    """Whether ``thing`` at ``pose`` fits on a support rectangle of ``parent`` without
    touching the other things standing there."""
    r = _rect(thing, pose)
    sup = room.things[parent]
    if not any(_rect_inside(r, tr) and abs(z - pose[2, 3]) < 1e-6 for tr, z in _top_rects(sup, layout[parent].pose)):
        return False
    grown = _rect(thing, pose, 0.02)
    for oid, p in layout.items():
        if (
            oid != thing.id
            and oid not in ignore
            and p.parent == parent
            and rects_overlap(grown, _rect(room.things[oid], p.pose))
        ):
            return False
    return True


def _sample_on_top(room, layout, thing, parent, rng, tries=25):
    """A free pose for ``thing`` on one of ``parent``'s support rectangles, or None."""
    tops = _top_rects(room.things[parent], layout[parent].pose)
    for _ in range(tries):
        (cx, cy, yaw, hx, hy), z = tops[int(rng.integers(len(tops)))]
        lx, ly = rng.uniform(-1, 1, 2) * (hx, hy)
        c, s = math.cos(yaw), math.sin(yaw)
        x, y = cx + c * lx - s * ly, cy + s * lx + c * ly
        # Monitors face the room like their desk; other small things turn freely.
        ryaw = yaw + (rng.normal(0, 0.15) if thing.label == "monitor" else rng.uniform(-math.pi, math.pi))
        pose = _pose(x, y, z, ryaw)
        if top_free(room, layout, thing, pose, parent):
            return pose
    return None


def _sample_floor(room, layout, thing, rng, region=None, tries=60, against_wall=None):
    """A free floor pose for ``thing`` (against a wall for tall things), optionally with
    its centre inside ``region`` = (x0, x1, y0, y1)."""
    W, D = room.size
    wall = thing.tall if against_wall is None else against_wall
    for _ in range(tries):
        if wall:
            k = int(rng.integers(4))
            L = _wall_length(W, D, k)
            if L < 2 * thing.half[0] + 0.1:
                continue
            s = rng.uniform(thing.half[0] + 0.02, L - thing.half[0] - 0.02)
            pose = _wall_pose(W, D, k, s, thing.half[1] + 0.02, yaw_jitter=rng.normal(0, 0.02))
        else:
            x, y = rng.uniform(0.3, W - 0.3), rng.uniform(0.3, D - 0.3)
            yaw = rng.integers(4) * math.pi / 2 + rng.normal(0, 0.2)
            pose = _pose(x, y, 0.0, yaw)
        if region is not None and not _in_region(pose[:2, 3], region):
            continue
        if floor_free(room, layout, thing, pose):
            return pose
    return None


def _in_region(xy, region, shrink: float = 0.0) -> bool:
    x0, x1, y0, y1 = region
    return x0 + shrink <= xy[0] <= x1 - shrink and y0 + shrink <= xy[1] <= y1 - shrink


# ---------------------------------------------------------------- structure


def _build_structure(room: Room, rng) -> None:
    """Floor, four walls (one with a doorway and a short dark corridor behind it), a
    window with a curtain, a door, pictures; fills ``room.keepouts``."""
    W, D = room.size
    H, sp = ROOM_HEIGHT, STRUCTURE_SPACING
    if rng.random() < 0.55:
        along = (1, 0, 0) if rng.random() < 0.5 else (0, 1, 0)
        floor_tex = tex_wood(
            _pick(rng, WOODS),
            rng,
            along=along,
            across=(along[1], along[0], 0),
            plank=rng.uniform(0.12, 0.2),
            length=rng.uniform(0.9, 1.5),
        )
    else:
        c1 = _pick(rng, [(0.85, 0.83, 0.78), (0.6, 0.6, 0.62), (0.75, 0.6, 0.45)])
        floor_tex = tex_tiles(c1, c1 * rng.uniform(0.75, 0.9), c1 * 0.55, rng.uniform(0.3, 0.5))
    floor = _grid((0, 0, 0), (W, 0, 0), (0, D, 0), sp).painted(floor_tex)
    _add_static(room, ("floor", 2, floor))

    k_door, k_win = [int(k) for k in rng.permutation(4)[:2]]
    door_w, door_h = rng.uniform(0.78, 0.86), 2.05
    L_door = _wall_length(W, D, k_door)
    s_door = rng.uniform(0.25, L_door - door_w - 0.25)
    paper = rng.random() < 0.5
    wall_col, wall_col2 = _pick(rng, WALLS), _pick(rng, WALLS + PAINTS)
    stripe = rng.uniform(0.08, 0.16)
    for k, ((ox, oy), (tx, ty), _, _) in enumerate(_walls(W, D)):
        L = _wall_length(W, D, k)
        tangent = np.array([tx, ty, 0.0])
        tex = tex_wallpaper(wall_col, wall_col2, tangent, stripe) if paper else tex_paint(wall_col, rng)
        drop = None
        if k == k_door:  # the doorway: cells whose centre is in [s_door, s_door + w] x [0, h]
            # (s runs up the wall, t along it)
            drop = lambda s, t, L=L: (t * L > s_door) & (t * L < s_door + door_w) & (s * H < door_h)  # noqa: E731
        wall = _grid((ox, oy, 0), (0, 0, H), tuple(tangent * L), sp, drop)
        # u x v = z x t points into the room for every wall (t runs counter-clockwise).
        _add_static(room, ("wall", 1, wall.painted(tex)))

    # A dark corridor behind the doorway, seen when the door is open.
    dark = tex_solid((0.22, 0.2, 0.18), rng, 0.1)
    corr = Mesh.concat(
        [
            _grid((-0.1, -1.2, 0), (door_w + 0.2, 0, 0), (0, 1.2, 0), sp),  # floor
            _grid((-0.1, -1.2, 0), (0, 1.2, 0), (0, 0, door_h), sp),  # left
            _grid((door_w + 0.1, -1.2, 0), (0, 0, door_h), (0, 1.2, 0), sp),  # right
            _grid((-0.1, -1.2, 0), (0, 0, door_h), (door_w + 0.2, 0, 0), sp),  # back
            _grid((-0.1, -1.2, door_h), (0, 1.2, 0), (door_w + 0.2, 0, 0), sp),
        ]
    ).painted(dark)
    corridor = _add_static(room, ("wall", 1, corr.welded()))
    room.layout[corridor.id] = Placed(_wall_pose(W, D, k_door, s_door, 0.0))

    # The door: a panel hinged at the doorway's start, state = opening angle (rad).
    door_col = tex_wood(_pick(rng, WOODS + PAINTS), rng, along=(0, 0, 1), across=(1, 0, 0), plank=0.3)
    handle = tex_solid((0.75, 0.75, 0.7), rng)
    panel = Mesh.concat(
        [
            _box((0, 0, 0), (door_w, 0.04, door_h), sp).painted(door_col),
            _box((door_w - 0.12, 0.04, 1.0), (door_w - 0.06, 0.07, 1.04), SMALL_SPACING, skip=("-y",)).painted(handle),
        ]
    ).welded()

    def door_variant(angle, panel=panel):
        return panel.transformed(_rot_z(float(angle)))

    door = room.new_thing(("door", 8, panel, (door_w / 2, 0.02), door_h, [], False), "door")
    door.variant = door_variant
    room.door = door.id
    opened = rng.random() < 0.3
    room.layout[door.id] = Placed(_wall_pose(W, D, k_door, s_door, 0.0), state=rng.uniform(0.5, 1.4) if opened else 0.0)
    swing = _wall_pose(W, D, k_door, s_door + door_w / 2, door_w / 2 + 0.05)
    room.keepouts.append(((swing[0, 3], swing[1, 3], _yaw_of(swing), door_w / 2 + 0.1, door_w / 2 + 0.1), 0.0))

    # Window with frame and a curtain beside it, state = drawn fraction of its width.
    L_win = _wall_length(W, D, k_win)
    win_w = min(rng.uniform(1.0, 1.5), L_win - 1.6)
    s_win = rng.uniform(0.7, L_win - win_w - 0.7)
    frame_col = tex_solid((0.93, 0.93, 0.92), rng, 0.02)
    glass = tex_solid((0.82, 0.88, 0.95), rng, 0.05, 0.5)

    def pane(p, n):  # glass inside a 6 cm white frame
        inner = (p[:, 0] > 0.06) & (p[:, 0] < win_w - 0.06) & (p[:, 2] > 0.96) & (p[:, 2] < 2.04)
        return np.where(inner[:, None], glass(p, n), frame_col(p, n))

    win = Mesh.concat(
        [
            _box((0, 0, 0.9), (win_w, 0.05, 2.1), sp, skip=("+y",)).painted(frame_col),
            _grid((0, 0.05, 0.9), (0, 0, 1.2), (win_w, 0, 0), sp).painted(pane),
            _box((-0.05, 0.0, 0.86), (win_w + 0.05, 0.2, 0.9), sp).painted(frame_col),
        ]
    ).welded()
    window = _add_static(room, ("window", 9, win))
    room.layout[window.id] = Placed(_wall_pose(W, D, k_win, s_win, 0.0))
    room.keepouts.append((_rect_from(W, D, k_win, s_win, win_w, 0.45), 0.85))

    cur_w = win_w * 0.6 + 0.2
    cur_col = _pick(rng, FABRICS)
    cur_tex = tex_solid(cur_col, rng, 0.06, 0.1)
    lam, amp = rng.uniform(0.12, 0.2), rng.uniform(0.03, 0.05)

    def curtain_variant(frac, cur_w=cur_w):
        # Drawing a curtain compresses its folds: the same cloth over less width.
        frac = float(frac)
        m = _grid((0, 0, 0.2), (0, 0, 2.3), (cur_w * frac, 0, 0), STRUCTURE_SPACING)
        v = m.vertices.copy()
        x_nat = v[:, 0] / frac
        v[:, 1] = 0.12 + amp / math.sqrt(frac) * (0.5 + 0.5 * np.sin(2 * math.pi * x_nat / lam))
        m = replace(m, vertices=v)
        return m.painted(lambda p, n: cur_tex(np.stack([x_nat, p[:, 1], p[:, 2]], 1), n))

    cur = room.new_thing(("curtain", 16, curtain_variant(1.0), (cur_w / 2, 0.1), 2.5, [], False), "curtain")
    cur.variant = curtain_variant
    room.curtain = cur.id
    room.layout[cur.id] = Placed(_wall_pose(W, D, k_win, s_win - 0.2, 0.0), state=rng.uniform(0.35, 1.0))
    room.keepouts.append((_rect_from(W, D, k_win, s_win - 0.2, cur_w, 0.3), 0.0))

    # Pictures on the walls without door or window.
    for k in range(4):
        if k in (k_door, k_win) or rng.random() < 0.35:
            continue
        L = _wall_length(W, D, k)
        pw, ph = rng.uniform(0.35, 0.8), rng.uniform(0.3, 0.6)
        frame = tex_solid((0.15, 0.12, 0.1), rng)
        pic = Mesh.concat(
            [
                _box((-pw / 2, 0, 0), (pw / 2, 0.025, ph), SMALL_SPACING, skip=("-y", "+y")).painted(frame),
                _grid((-pw / 2, 0.025, 0), (0, 0, ph), (pw, 0, 0), SMALL_SPACING).painted(tex_picture(rng)),
            ]
        ).welded()
        p = _add_static(room, ("picture", 11, pic))
        room.layout[p.id] = Placed(_wall_pose(W, D, k, rng.uniform(pw, L - pw), 0.0, z=rng.uniform(1.2, 1.7)))


def _rect_from(W, D, k, s, width, depth):
    """The floor rectangle in front of wall ``k`` from ``s`` to ``s + width``, ``depth`` deep."""
    p = _wall_pose(W, D, k, s + width / 2, depth / 2)
    return (p[0, 3], p[1, 3], _yaw_of(p), width / 2, depth / 2)


def _add_static(room: Room, built3) -> Thing:
    label, nyu, mesh = built3
    t = room.new_thing((label, nyu, mesh, (0.0, 0.0), 0.0, [], False), "structure")
    room.layout[t.id] = Placed(np.eye(4))
    return t


ROOM_KINDS = {
    "office": [
        ("desk", "wall", ["monitor", "books"]),
        ("desk", "wall", ["monitor"]),
        ("chair", "front", []),
        ("chair", "front", []),
        ("shelf", "wall", []),
        ("cabinet", "wall", ["box", "vase"]),
        ("trash can", "free", []),
        ("plant", "wall", []),
        ("table", "free", ["books", "box"]),
        ("chair", "free", []),
        ("big box", "free", ["box"]),
    ],
    "bedroom": [
        ("bed", "wall", ["pillow", "pillow"]),
        ("nightstand", "wall", ["table lamp"]),
        ("wardrobe", "wall", []),
        ("desk", "wall", ["books", "monitor"]),
        ("chair", "front", []),
        ("plant", "wall", []),
        ("trash can", "free", []),
        ("cabinet", "wall", ["box"]),
        ("lamp", "wall", []),
    ],
    "living room": [
        ("sofa", "wall", ["pillow"]),
        ("coffee table", "free", ["vase", "books"]),
        ("chair", "free", []),
        ("chair", "free", []),
        ("shelf", "wall", []),
        ("cabinet", "wall", ["box", "table lamp"]),
        ("lamp", "wall", []),
        ("plant", "free", []),
        ("table", "free", ["box"]),
        ("chair", "front", []),
        ("trash can", "free", []),
    ],
}


def build_room(index: int, rng: np.random.Generator) -> Room:
    """Room ``index``: its kind cycles through office, bedroom, living room."""
    kind = list(ROOM_KINDS)[index % len(ROOM_KINDS)]
    size = np.array([rng.uniform(4.2, 6.0), rng.uniform(3.6, 4.8)])
    room = Room(index, kind, size, {}, {}, [])
    _build_structure(room, rng)
    chairless = []  # desks and tables still without a chair in front
    for label, where, kids in ROOM_KINDS[kind]:
        thing = room.new_thing(FURNITURE[label](rng), "furniture")
        pose = None
        if where == "front" and chairless:
            # A chair in front of a desk/table, facing it.
            ref = room.layout[chairless[0]].pose
            reft = room.things[chairless.pop(0)]
            for _ in range(10):
                lx = rng.uniform(-0.5, 0.5) * reft.half[0]
                cand = ref @ _pose(lx, reft.half[1] + thing.half[1] + 0.08, 0, math.pi + rng.normal(0, 0.2))
                cand[2, 3] = 0.0
                if floor_free(room, room.layout, thing, cand):
                    pose = cand
                    break
        if pose is None:
            pose = _sample_floor(room, room.layout, thing, rng, against_wall=(where == "wall") or thing.tall)
        if pose is None:  # no space left: drop it
            del room.things[thing.id]
            continue
        room.layout[thing.id] = Placed(pose)
        if label in ("desk", "table"):
            chairless.append(thing.id)
        for kid in kids:
            small = room.new_thing(SMALL[kid](rng), "small")
            kpose = _sample_on_top(room, room.layout, small, thing.id, rng)
            if kpose is None:
                del room.things[small.id]
                continue
            room.layout[small.id] = Placed(kpose, parent=thing.id)
    return room


# =========================================================================== changes


@dataclass
class Change:
    """One object-level change of a rescan (what 3RScan.json records).

    ``motion`` is the object's rigid motion old -> new in the reference frame (4x4) for
    ``moved``; ``shift_m`` is how far its footprint centre moved and ``turn_deg`` how
    much it turned; ``carried_by`` names the moved/removed thing it stood on, if it went
    along; ``small`` marks moves under 20 cm or turns in place.
    """

    type: str
    id: int
    label: str
    motion: Optional[np.ndarray] = None
    small: bool = False
    carried_by: Optional[int] = None
    shift_m: float = 0.0
    turn_deg: float = 0.0

    def to_json(self) -> dict:
        d = {"type": self.type, "id": self.id, "label": self.label, "small": self.small, "carried_by": self.carried_by}
        if self.motion is not None:
            d.update(motion=self.motion.tolist(), shift_m=self.shift_m, turn_deg=self.turn_deg)
        return d


def _movable(room: Room, layout: dict, region, ref_visible: dict, changed: set) -> list:
    out = []
    for tid, p in layout.items():
        t = room.things[tid]
        if t.kind not in ("furniture", "small") or tid in changed or changed & set(_descendants(layout, tid)):
            continue
        if ref_visible.get(tid, 0) < MIN_VISIBLE_VERTICES or not _in_region(p.pose[:2, 3], region, 0.3):
            continue
        out.append(tid)
    return out


def _try_move(room, layout, tid, small: bool, region, rng):
    """A new pose for ``tid`` (and the support it then stands on), or None."""
    t, p = room.things[tid], layout[tid]
    carried = set(_descendants(layout, tid))
    for _ in range(40):
        if small:
            # Under 20 cm (and under ~60 % of its size, so old and new places overlap),
            # or a turn in place about its centre.
            limit = min(0.2, 1.2 * float(t.half.min()))
            step = rng.uniform(0.05, max(0.06, limit)) if rng.random() < 0.7 else 0.0
            turn = rng.uniform(0.35, 1.5) * rng.choice([-1, 1]) if step == 0.0 or rng.random() < 0.4 else 0.0
            ang = rng.uniform(0, 2 * math.pi)
            new = p.pose @ _rot_z(turn)
            new[:2, 3] += step * np.array([math.cos(ang), math.sin(ang)])
            parent = p.parent
        elif p.parent is None:
            new = _sample_floor(room, layout, t, rng, region=region, tries=8)
            parent = None
            if new is None or np.linalg.norm(new[:2, 3] - p.pose[:2, 3]) < 0.6:
                continue
        else:
            supports = [
                k
                for k, q in layout.items()
                if k != p.parent
                and k not in carried
                and k != tid
                and room.things[k].tops
                and room.things[k].label in SUPPORTS.get(t.label, ())
                and _in_region(q.pose[:2, 3], region)
            ]
            if not supports:
                return None
            parent = supports[int(rng.integers(len(supports)))]
            new = _sample_on_top(room, layout, t, parent, rng, tries=5)
            if new is None:
                continue
        ok = (
            top_free(room, layout, t, new, parent, ignore={tid})
            if parent is not None
            else floor_free(room, layout, t, new, ignore={tid} | carried)
        )
        if ok and (small or parent is not None or _in_region(new[:2, 3], region)):
            return new, parent
    return None


def plan_changes(room: Room, region, ref_visible: dict, rng: np.random.Generator, small_first: bool = True):
    """Draw a rescan's changes: 2-5 of added / removed / moved objects inside ``region``
    (x0, x1, y0, y1) and a door or curtain change (or both).

    Moves alternate small (under 20 cm or a turn in place) and large, starting small
    when ``small_first``: alternating the start between rescans makes about half of the
    benchmark's moves small, and at least a third of any rescan's moves when it has two
    or more.

    Returns
    -------
    layout : dict id -> Placed, the rescan's room state
    changes : list of Change (things carried along by a moved or removed support
        are listed too)
    nonrigid : list of dict (id, label, reference state, rescan state)
    """
    layout = {k: replace(v, pose=v.pose.copy()) for k, v in room.layout.items()}
    n = int(rng.integers(2, 6))
    kinds = list(rng.choice(["added", "removed", "moved"], n, p=[0.3, 0.3, 0.4]))
    changes, changed, n_moves = [], set(), 0
    for kind in kinds:
        if kind == "added":
            _add_new(room, layout, region, rng, changes, changed)
            continue
        cands = _movable(room, layout, region, ref_visible, changed)
        if not cands:
            continue
        # Things on surfaces are weighted up: they are the typical small changes.
        w = np.array([2.0 if room.things[c].kind == "small" else 1.0 for c in cands])
        order = rng.choice(len(cands), len(cands), replace=False, p=w / w.sum())
        for i in order:
            tid = cands[int(i)]
            kids = _descendants(layout, tid)
            if kind == "removed":
                for k in [tid] + kids:
                    changes.append(
                        Change("removed", k, room.things[k].label, carried_by=None if k == tid else layout[k].parent)
                    )
                    del layout[k]
                changed.update([tid] + kids)
                break
            small = (n_moves % 2 == 0) == small_first
            got = _try_move(room, layout, tid, small, region, rng)
            if got is None:
                continue
            new, parent = got
            M = new @ np.linalg.inv(layout[tid].pose)
            turn = abs(math.degrees(math.remainder(_yaw_of(M), 2 * math.pi)))
            for k in [tid] + kids:
                carried = None if k == tid else layout[k].parent
                old = layout[k].pose
                layout[k] = Placed(M @ old, parent if k == tid else layout[k].parent, layout[k].state)
                changes.append(
                    Change(
                        "moved",
                        k,
                        room.things[k].label,
                        motion=M,
                        small=small,
                        carried_by=carried,
                        shift_m=float(np.linalg.norm(layout[k].pose[:3, 3] - old[:3, 3])),
                        turn_deg=turn,
                    )
                )
            changed.update([tid] + kids)
            n_moves += 1
            break
    nonrigid = []
    opts = [t for t in (room.door, room.curtain) if t is not None]
    for i, tid in enumerate(opts):
        if rng.random() < 0.55 or (i == len(opts) - 1 and not nonrigid):
            old = layout[tid].state
            if tid == room.door:
                new = 0.0 if old > 0.1 else rng.uniform(0.6, 1.5)
            else:
                new = float(np.clip(old + rng.choice([-1, 1]) * rng.uniform(0.3, 0.5), 0.3, 1.0))
                if abs(new - old) < 0.2:
                    new = 1.3 - old
            layout[tid] = replace(layout[tid], state=new)
            nonrigid.append(
                {"id": tid, "label": room.things[tid].label, "state_reference": float(old), "state_rescan": float(new)}
            )
    return layout, changes, nonrigid


def _add_new(room, layout, region, rng, changes, changed) -> None:
    """Bring a new thing into the rescan: on the floor or on a support inside ``region``."""
    supports = [
        k
        for k, q in layout.items()
        if room.things[k].tops and k not in changed and _in_region(q.pose[:2, 3], region, 0.2)
    ]
    for _ in range(6):
        if supports and rng.random() < 0.5:
            label = list(SMALL)[int(rng.integers(len(SMALL)))]
            ok = [k for k in supports if room.things[k].label in SUPPORTS[label]]
            if not ok:
                continue
            thing = room.new_thing(SMALL[label](rng), "small")
            parent = ok[int(rng.integers(len(ok)))]
            pose = _sample_on_top(room, layout, thing, parent, rng)
        else:
            label = ["chair", "trash can", "plant", "big box", "cabinet", "lamp", "nightstand"][int(rng.integers(7))]
            thing = room.new_thing(FURNITURE[label](rng), "furniture")
            parent = None
            pose = _sample_floor(room, layout, thing, rng, region=region)
        if pose is not None:
            layout[thing.id] = Placed(pose, parent)
            changes.append(Change("added", thing.id, thing.label))
            changed.add(thing.id)
            return
        del room.things[thing.id]


# =========================================================================== scanning


@dataclass
class Lighting:
    """A scan's illumination: a smooth multiplicative gain and a colour temperature.

    ``irradiance = ambient + sum_k power_k * max(0, n . l_k) / (1 + (d_k / 2 m)^2)``;
    colour = albedo * irradiance * tint * exposure, clipped to [0, 1].
    """

    lights: np.ndarray  # (k, 3) positions, metres
    power: np.ndarray  # (k,)
    ambient: float
    tint: np.ndarray  # (3,) RGB multipliers (colour temperature)
    exposure: float

    @staticmethod
    def random(room: Room, rng, warm: float = 0.0) -> "Lighting":
        W, D = room.size
        k = int(rng.integers(2, 4))
        lights = np.column_stack(
            [rng.uniform(0.5, W - 0.5, k), rng.uniform(0.5, D - 0.5, k), np.full(k, ROOM_HEIGHT - 0.1)]
        )
        tint = np.array([1.0 + 0.08 * warm, 1.0, 1.0 - 0.1 * warm])
        return Lighting(
            lights, rng.uniform(0.35, 0.6, k), float(rng.uniform(0.45, 0.6)), tint, float(rng.uniform(0.9, 1.1))
        )

    def shade(self, albedo, points, normals) -> np.ndarray:
        """(n, 3) float32 colours of (n, 3) ``albedo`` at ``points`` with ``normals``."""
        irr = np.full(len(points), self.ambient)
        for L, P in zip(self.lights, self.power):
            d = L - points
            dist = np.linalg.norm(d, axis=1)
            lam = np.clip(np.einsum("ij,ij->i", normals, d) / np.maximum(dist, 1e-9), 0, None)
            irr += P * lam / (1 + (dist / 2.0) ** 2)
        return np.clip(albedo * irr[:, None] * self.tint * self.exposure, 0, 1).astype(np.float32)

    def to_json(self) -> dict:
        return {
            "lights": self.lights.tolist(),
            "power": self.power.tolist(),
            "ambient": self.ambient,
            "tint": self.tint.tolist(),
            "exposure": self.exposure,
        }


def assemble(room: Room, layout: dict):
    """The room state as one mesh.

    Returns
    -------
    mesh : Mesh in the room frame
    ids : (n,) int32 instance id per vertex
    """
    parts, ids = [], []
    for tid in sorted(layout):
        t, p = room.things[tid], layout[tid]
        m = t.variant(p.state) if t.variant is not None else t.mesh
        parts.append(m.transformed(p.pose))
        ids.append(np.full(len(m.vertices), tid, np.int32))
    return Mesh.concat(parts), np.concatenate(ids)


def trajectory(region, n: int, rng, open_side: Optional[np.ndarray] = None, inset: float = 1.0) -> tuple:
    """Eye and target points of a hand-held sweep looking down into ``region``.

    Eyes stay at 1.3-1.7 m and look at points 0.25-0.8 m high, so the pitch is ~15-35°
    down. Without ``open_side`` (a full scan) they walk a loop inset ``inset`` (~1 m) from
    the region's borders and the view sweeps across the room. With ``open_side`` (unit 2D
    vector pointing from the region to the rest of the room: a partial rescan) they walk
    back and forth near that side and look away from it, so the rest of the room is
    seen only at the edges of some views.

    Returns
    -------
    eyes, targets : (n, 3) float64 metres
    """
    x0, x1, y0, y1 = region
    c = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    half = np.array([(x1 - x0) / 2, (y1 - y0) / 2])
    ph1, ph2 = rng.uniform(0, 2 * math.pi, 2)
    z = 1.5 + 0.15 * np.sin(2 * math.pi * np.arange(n) / n * 2 + ph1) + rng.normal(0, 0.02, n)
    if open_side is None:
        a, b = np.maximum(0.35, half - inset)
        theta = rng.uniform(0, 2 * math.pi) + 2 * math.pi * (np.arange(n) + rng.uniform(-0.2, 0.2, n)) / n
        eyes = np.column_stack([c[0] + a * np.cos(theta), c[1] + b * np.sin(theta), z])
        look = theta + math.pi + np.radians(65) * np.sin(3 * theta + ph2)
        ta, tb = half * 0.55
        targets = np.column_stack([c[0] + ta * np.cos(look), c[1] + tb * np.sin(look), rng.uniform(0.25, 0.8, n)])
    else:
        o = np.asarray(open_side, float)
        side = np.array([-o[1], o[0]])
        depth_half, side_half = abs(o @ half), abs(side @ half)
        # Two passes along the open side (there and back), 0.6-1.4 m inside it.
        u = np.concatenate([np.linspace(-1, 1, n - n // 2), np.linspace(1, -1, n // 2)])
        u = u * max(0.2, side_half - 0.9) + rng.normal(0, 0.05, n)
        inset = 1.0 + 0.4 * np.sin(2 * math.pi * np.arange(n) / n * 3 + ph2)
        eyes2 = c + o * (depth_half - inset)[:, None] + side * u[:, None]
        eyes = np.column_stack([eyes2, z])
        look = np.radians(55) * np.sin(2 * math.pi * np.arange(n) / n * 4 + ph1)  # sweep left-right
        fwd = -o[None, :] * np.cos(look)[:, None] + side[None, :] * np.sin(look)[:, None]
        dist = rng.uniform(1.4, 2.6, n)
        t2 = eyes2 + fwd * dist[:, None]
        t2 = np.clip(t2, (x0 + 0.3, y0 + 0.3), (x1 - 0.3, y1 - 0.3))
        targets = np.column_stack([t2, rng.uniform(0.25, 0.8, n)])
    horiz = targets[:, :2] - eyes[:, :2]
    dist = np.linalg.norm(horiz, axis=1, keepdims=True)
    short = dist[:, 0] < 1.2  # too close to look down at a sane angle: push it out
    targets[short, :2] = eyes[short, :2] + horiz[short] / np.maximum(dist[short], 1e-6) * 1.2
    return eyes, targets


def poses_from(eyes, targets, roll) -> np.ndarray:
    """(n, 4, 4) camera->world OpenCV poses looking from ``eyes`` at ``targets`` with a
    ``roll`` (rad) about the optical axis."""
    out = []
    for e, t, r in zip(eyes, targets, roll):
        P = look_at(e, t)
        P[:3, :3] = P[:3, :3] @ _axis_angle((0, 0, 1), r)
        out.append(P)
    return np.array(out)


class _Caster:
    """Embree ray casting against a static triangle mesh (float32 inside)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(self.scene, np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(faces, np.int32))

    def view(self, pose: np.ndarray, intr: Intrinsics):
        """Cast every pixel of ``intr`` from camera->world ``pose``.

        Returns
        -------
        prim : (H*W,) int32 triangle per pixel (-1 = miss)
        depth : (H*W,) float32 camera z in metres (NaN = miss)
        u, v : (H*W,) float32 barycentric weights of the hit's 2nd and 3rd corners
        """
        d = pixel_rays(intr).reshape(-1, 3) @ pose[:3, :3].T  # camera z = 1, so t = depth
        o = np.broadcast_to(pose[:3, 3], d.shape)
        r = self.scene.run(np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32), output=1)
        prim = r["primID"]
        depth = np.where(prim >= 0, r["tfar"], np.nan).astype(np.float32)
        return prim, depth, r["u"], r["v"]


@dataclass
class SimScan:
    """A simulated scan in the room frame (before noise and the scan's own frame).

    vertices (n, 3), faces (m, 3), colors (n, 3) float32, normals (n, 3), ids (n,) int32,
    poses (k, 4, 4), depth (k, H, W) float32 metres (NaN = none), color (k, H, W, 3) uint8.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    ids: np.ndarray
    poses: np.ndarray
    depth: np.ndarray
    color: np.ndarray


def simulate_scan(
    room: Room, layout: dict, eyes, targets, lighting: Lighting, rng, intr: Intrinsics = INTRINSICS
) -> SimScan:
    """Scan the room state ``layout`` along the trajectory (see the module docstring)."""
    mesh, ids = assemble(room, layout)
    colors = lighting.shade(mesh.albedo, mesh.vertices, mesh.normals)
    caster = _Caster(mesh.vertices, mesh.faces)
    roll = rng.normal(0, np.radians(2.5), len(eyes))
    poses = poses_from(eyes, targets, roll)
    # Poses halfway between captured ones stand for the continuous sweep of the sensor.
    mid = poses_from((eyes[:-1] + eyes[1:]) / 2, (targets[:-1] + targets[1:]) / 2, (roll[:-1] + roll[1:]) / 2)
    seen = np.zeros(len(mesh.faces), bool)
    depth = np.empty((len(poses), intr.height, intr.width), np.float32)
    color = np.empty((len(poses), intr.height, intr.width, 3), np.uint8)
    for i, pose in enumerate(np.concatenate([poses, mid])):
        prim, dep, u, v = caster.view(pose, intr)
        hit = prim >= 0
        seen[prim[hit]] = True
        if i < len(poses):
            f = mesh.faces[np.where(hit, prim, 0)]
            w = np.stack([1 - u - v, u, v], 1)[:, :, None]
            rgb = (colors[f] * w).sum(1)
            rgb = np.where(hit[:, None], rgb + rng.normal(0, 0.01, rgb.shape), 0.0)
            depth[i] = dep.reshape(intr.height, intr.width)
            color[i] = np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8).reshape(intr.height, intr.width, 3)
    faces = mesh.faces[seen]
    used = np.unique(faces)
    remap = np.full(len(mesh.vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    return SimScan(mesh.vertices[used], remap[faces], colors[used], mesh.normals[used], ids[used], poses, depth, color)


def random_warp(rng, amplitude: float) -> Callable:
    """A smooth displacement field: three plane waves of 3-7 m wavelength whose
    amplitudes add up to about ``amplitude`` metres. ``warp(points) -> (n, 3)``."""
    k = _unit(rng.normal(size=(3, 3))) * (2 * math.pi / rng.uniform(3.0, 7.0, (3, 1)))
    dirs = _unit(rng.normal(size=(3, 3))) * (amplitude / 3 * rng.uniform(0.7, 1.3, (3, 1)))
    phase = rng.uniform(0, 2 * math.pi, 3)
    return lambda p: np.sin(p @ k.T + phase) @ dirs


def degrade(sim: SimScan, rng, noise: float, warp_amp: float):
    """Vertex noise (``noise`` m along the normal, a third of it isotropically), a smooth
    warp and colour noise. Returns (vertices (n, 3), colors (n, 3))."""
    v = sim.vertices + random_warp(rng, warp_amp)(sim.vertices)
    v = v + sim.normals * rng.normal(0, noise, (len(v), 1)) + rng.normal(0, noise / 3, v.shape)
    c = np.clip(sim.colors + rng.normal(0, 0.01, sim.colors.shape), 0, 1).astype(np.float32)
    return v, c


def random_rigid(rng, max_translation: float = 2.0) -> np.ndarray:
    """A rescan's own frame relative to the reference: any yaw, up to ``max_translation``
    m sideways, a tiny tilt (sensors level themselves with gravity)."""
    T = _pose(
        *rng.uniform(-max_translation, max_translation, 2), rng.uniform(-0.1, 0.1), rng.uniform(-math.pi, math.pi)
    )
    T[:3, :3] = _axis_angle((*rng.normal(size=2), 0.0), np.radians(rng.uniform(0, 0.05))) @ T[:3, :3]
    return T


def registration_error(rng, pivot) -> tuple:
    """A rigid error of ~``REG_TRANSLATION_M`` and ~``REG_ROTATION_DEG`` about ``pivot``.

    Returns (E (4, 4), rotation_deg, translation_m)."""
    angle = abs(rng.normal(REG_ROTATION_DEG, 0.04))
    trans = abs(rng.normal(REG_TRANSLATION_M, 0.002))
    R = _axis_angle(rng.normal(size=3), np.radians(angle))
    t = _unit(rng.normal(size=3)) * trans
    E = np.eye(4)
    E[:3, :3] = R
    E[:3, 3] = pivot - R @ pivot + t
    return E, float(angle), float(trans)


# =========================================================================== writing


def _uuid(rng) -> str:
    h = "".join(f"{x:08x}" for x in rng.integers(0, 1 << 32, 4, dtype=np.uint64))
    return f"{h[:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:32]}"


def _colmajor(T) -> list:
    return [float(x) for x in np.asarray(T, float).T.reshape(-1)]


def _instance_colors(ids: np.ndarray) -> np.ndarray:
    return np.stack([_hash01(ids, 1), _hash01(ids, 2), _hash01(ids, 3)], 1) * 0.8 + 0.2


def write_scan(
    folder: Path,
    scan_id: str,
    room: Room,
    layout: dict,
    vertices,
    faces,
    colors,
    ids,
    poses,
    depth,
    color,
    to_stored: np.ndarray,
    intr: Intrinsics = INTRINSICS,
    depth_intr: Optional[Intrinsics] = None,
    sensor_name: str = "synthetic hand-held RGB-D",
) -> None:
    """Write one scan in the 3RScan layout.

    ``vertices`` and ``poses`` are in the room frame; ``to_stored`` (4x4) maps them into
    the scan's own frame (identity for a reference). ``intr`` is the colour camera's,
    ``depth_intr`` the depth camera's (default: the same).
    """
    depth_intr = depth_intr or intr
    import cv2

    from addon.core.io_mesh import write_obj, write_ply

    folder.mkdir(parents=True, exist_ok=True)
    # Positions rounded to 10 µm (far below the scan noise) so the OBJ stays small and the
    # label PLY holds exactly the same coordinates.
    v = np.round(transform_points(to_stored, vertices), 5)
    write_obj(folder / "mesh.refined.v2.obj", v, faces, colors, decimals=5)
    lut = np.zeros(max(room.things) + 1, np.uint8)
    for tid, t in room.things.items():
        lut[tid] = t.nyu40
    nyu = lut[ids]
    write_ply(
        folder / "labels.instances.annotated.v2.ply",
        v,
        faces,
        _instance_colors(ids),
        {"objectId": ids.astype(np.uint16), "globalId": nyu.astype(np.uint16), "NYU40": nyu},
    )
    groups = []
    present, counts = np.unique(ids, return_counts=True)
    for k, (tid, cnt) in enumerate(zip(present.tolist(), counts.tolist())):
        if tid == 0:  # unlabelled vertices (reconstructed surface far from every instance)
            continue
        t, p = room.things[tid], layout[tid]
        T = to_stored @ p.pose
        if t.kind == "structure":
            pts = v[ids == tid]
            centre, axes, lengths = (pts.min(0) + pts.max(0)) / 2, np.eye(3), pts.max(0) - pts.min(0)
        else:
            centre = transform_points(T, [[0, 0, t.height / 2]])[0]
            axes, lengths = T[:3, :3].T, np.array([2 * t.half[0], 2 * t.half[1], t.height])
        groups.append(
            {
                "id": tid,
                "objectId": tid,
                "label": t.label,
                "index": k,
                "segments": [tid],
                "num_vertices": cnt,
                "obb": {
                    "centroid": [float(x) for x in centre],
                    "axesLengths": [float(x) for x in lengths],
                    "normalizedAxes": [float(x) for x in np.asarray(axes).reshape(-1)],
                },
            }
        )
    with open(folder / "semseg.v2.json", "w") as fh:
        json.dump({"scan_id": scan_id, "sceneId": scan_id, "segGroups": groups}, fh)

    seq = folder / "sequence"
    seq.mkdir(exist_ok=True)

    def K(i):
        return f"{i.fx:g} 0 {i.cx:g} 0 0 {i.fy:g} {i.cy:g} 0 0 0 1 0 0 0 0 1"

    eye16 = "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"
    info = [
        ("m_versionNumber", "4"),
        ("m_sensorName", sensor_name),
        ("m_colorWidth", intr.width),
        ("m_colorHeight", intr.height),
        ("m_depthWidth", depth_intr.width),
        ("m_depthHeight", depth_intr.height),
        ("m_depthShift", f"{DEPTH_SHIFT:g}"),
        ("m_calibrationColorIntrinsic", K(intr)),
        ("m_calibrationColorExtrinsic", eye16),
        ("m_calibrationDepthIntrinsic", K(depth_intr)),
        ("m_calibrationDepthExtrinsic", eye16),
        ("m_frames.size", len(poses)),
    ]
    (seq / "_info.txt").write_text("".join(f"{k} = {val}\n" for k, val in info))
    for i, pose in enumerate(poses):
        name = seq / f"frame-{i:06d}"
        cv2.imwrite(f"{name}.color.jpg", color[i][:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 92])
        mm = np.where(np.isfinite(depth[i]), np.round(depth[i] * DEPTH_SHIFT), 0)
        cv2.imwrite(f"{name}.depth.pgm", np.clip(mm, 0, 65535).astype(np.uint16))
        P = to_stored @ pose
        with open(f"{name}.pose.txt", "w") as fh:
            fh.write("".join(" ".join(f"{x:.9f}" for x in row) + "\n" for row in P))


def _visible_counts(ids: np.ndarray) -> dict:
    u, c = np.unique(ids, return_counts=True)
    return dict(zip(u.tolist(), c.tolist()))


def generate_room(
    root: Path, seed: int, index: int, n_rescans: int, realism: str = "exact", no_change: bool = False
) -> tuple:
    """Generate room ``index`` with its reference and ``n_rescans`` rescans under ``root``.

    ``realism`` "exact" writes the ray-cast surfaces; "sensor" the same rooms, changes and
    trajectories, each scan reconstructed from simulated sensor frames
    (``headless/benchmark/sensor.py``). ``no_change`` (sensor tier only) appends one more
    rescan of the reference's own room state along another full-room path
    (:func:`_no_change_rescan`). Returns (3RScan.json entry, benchmark_truth entries
    {scan_id: ...}).
    """
    rng = np.random.default_rng([seed, index])
    id_rng = np.random.default_rng([seed, index, 1 << 20])
    room = build_room(index, rng)
    W, D = room.size
    full = (0.0, float(W), 0.0, float(D))

    eyes, targets = trajectory(full, int(rng.integers(32, 41)), rng)
    light = Lighting.random(room, rng, warm=rng.uniform(-0.3, 0.3))
    ref = simulate_scan(room, room.layout, eyes, targets, light, rng)
    ref_visible = _visible_counts(ref.ids)
    ref_id = _uuid(id_rng)
    noise, warp = float(rng.uniform(0.0015, 0.0025)), float(rng.uniform(0.005, 0.015))
    if realism == "sensor":
        n_v, extra = _write_sensor_scan(
            root,
            ref_id,
            room,
            room.layout,
            eyes,
            targets,
            light,
            np.eye(4),
            np.random.default_rng([seed, index, 0, SENSOR_STREAM]),
        )
        ref_counts = extra["sensor"].pop("id_vertices")
    else:
        v, c = degrade(ref, rng, noise, warp)
        write_scan(
            root / ref_id,
            ref_id,
            room,
            room.layout,
            v,
            ref.faces,
            c,
            ref.ids,
            ref.poses,
            ref.depth,
            ref.color,
            np.eye(4),
        )
        n_v, extra, ref_counts = len(v), {}, ref_visible
    truth = {
        ref_id: {
            "role": "reference",
            "room": index,
            "kind": room.kind,
            "size": room.size.tolist(),
            "n_vertices": n_v,
            "noise_m": noise,
            "warp_m": warp,
            "lighting": light.to_json(),
            **extra,
        }
    }
    entry = {"reference": ref_id, "type": "validation", "ambiguity": [], "scans": []}

    for k in range(n_rescans):
        rrng = np.random.default_rng([seed, index, k + 1])
        # The rescan covers 55-80 % of the room along its long side.
        f, low_end = rrng.uniform(0.55, 0.8), rrng.random() < 0.5
        if W >= D:
            region = (0.0, f * W, 0.0, D) if low_end else ((1 - f) * W, W, 0.0, D)
            open_side = np.array([1.0, 0.0]) if low_end else np.array([-1.0, 0.0])
        else:
            region = (0.0, W, 0.0, f * D) if low_end else (0.0, W, (1 - f) * D, D)
            open_side = np.array([0.0, 1.0]) if low_end else np.array([0.0, -1.0])
        region = tuple(float(x) for x in region)
        eyes, targets = trajectory(region, int(rrng.integers(26, 33)), rrng, open_side)
        # Changes happen where the sensor looks: not in the strip behind the eyes.
        lo, hi = np.array(region[::2]), np.array(region[1::2])
        lo, hi = lo - np.minimum(open_side, 0) * 1.2, hi - np.maximum(open_side, 0) * 1.2
        change_region = (lo[0], hi[0], lo[1], hi[1])
        light = Lighting.random(room, rrng, warm=rrng.choice([-1, 1]) * rrng.uniform(0.6, 1.0))
        for attempt in range(8):
            first_new = room.next_id
            layout, changes, nonrigid = plan_changes(
                room, change_region, ref_visible, rrng, small_first=(index + k) % 2 == 0
            )
            sim = simulate_scan(room, layout, eyes, targets, light, rrng)
            vis = _visible_counts(sim.ids)
            # Every changed object must be seen where the ground truth puts it: in the
            # rescan when added or moved, in the reference when removed or moved.
            bad = [
                ch.id
                for ch in changes
                if (ch.type in ("added", "moved") and vis.get(ch.id, 0) < MIN_VISIBLE_VERTICES)
                or (ch.type in ("removed", "moved") and ref_visible.get(ch.id, 0) < MIN_VISIBLE_VERTICES)
            ]
            n_top = sum(ch.carried_by is None for ch in changes)
            if not bad and 2 <= n_top <= 5:
                break
            log.info("room %d rescan %d: replanning (%s not seen)", index, k, bad)
            if attempt < 7:  # forget the things this plan brought in
                for tid in range(first_new, room.next_id):
                    room.things.pop(tid, None)
                room.next_id = first_new
        resc_id = _uuid(id_rng)
        A = random_rigid(rrng)
        E, err_deg, err_m = registration_error(rrng, np.array([W / 2, D / 2, 1.0]))
        published = E @ A
        noise, warp = float(rrng.uniform(0.0015, 0.0025)), float(rrng.uniform(0.005, 0.015))
        if realism == "sensor":
            n_v, extra = _write_sensor_scan(
                root,
                resc_id,
                room,
                layout,
                eyes,
                targets,
                light,
                np.linalg.inv(A),
                np.random.default_rng([seed, index, k + 1, SENSOR_STREAM]),
            )
            vis = extra["sensor"].pop("id_vertices")
        else:
            v, c = degrade(sim, rrng, noise, warp)
            write_scan(
                root / resc_id,
                resc_id,
                room,
                layout,
                v,
                sim.faces,
                c,
                sim.ids,
                sim.poses,
                sim.depth,
                sim.color,
                np.linalg.inv(A),
            )
            n_v, extra = len(v), {}
        rigid = [
            {"instance_reference": ch.id, "instance_rescan": ch.id, "symmetry": 0, "transform": _colmajor(ch.motion)}
            for ch in changes
            if ch.type == "moved"
        ]
        entry["scans"].append(
            {
                "reference": resc_id,
                "transform": _colmajor(published),
                "rigid": rigid,
                "removed": [ch.id for ch in changes if ch.type == "removed"],
                "nonrigid": [nr["id"] for nr in nonrigid],
            }
        )
        truth[resc_id] = {
            "role": "rescan",
            "room": index,
            "reference": ref_id,
            "region": list(region),
            "change_region": [float(x) for x in change_region],
            "true_transform": A.tolist(),
            "published_transform": published.tolist(),
            "registration_error": {
                "rotation_deg": err_deg,
                "translation_m": err_m,
                "pivot": [W / 2, D / 2, 1.0],
                "transform": E.tolist(),
            },
            "changes": [ch.to_json() for ch in changes],
            "nonrigid": nonrigid,
            "visible_vertices": {
                str(ch.id): {"reference": ref_counts.get(ch.id, 0), "rescan": vis.get(ch.id, 0)} for ch in changes
            },
            "n_vertices": n_v,
            "noise_m": noise,
            "warp_m": warp,
            "lighting": light.to_json(),
            "replans": attempt,
            **extra,
        }
    if no_change:
        if realism != "sensor":
            raise ValueError("the no-change pair is made by the sensor tier only")
        resc_id = _uuid(id_rng)
        scan, rec = _no_change_rescan(root, seed, index, room, resc_id, ref_id, set(ref_counts))
        entry["scans"].append(scan)
        truth[resc_id] = rec
    return entry, truth


#: The no-change rescan's draws: default_rng([seed, room, NOCHANGE_STREAM]) for its path,
#: lighting and frame, and [seed, room, NOCHANGE_STREAM, SENSOR_STREAM] for its sensor;
#: apart from every changed rescan's streams ([seed, room, k + 1], k < 2^20).
NOCHANGE_STREAM = 3 << 20


def _no_change_rescan(root: Path, seed: int, index: int, room: Room, resc_id: str, ref_id: str, ref_ids: set) -> tuple:
    """The sensor tier's unchanged pair: room ``index``'s reference state (``room.layout``)
    scanned again along a different full-room loop (another start, walking direction and
    inset, its own lighting, rigid frame, registration error, sensor noise, drift,
    loop-closure warp and camera exposure), written as ``resc_id``.

    Its ground truth is empty: no ``rigid``/``removed``/``nonrigid`` records, and vertices
    of things the reference's reconstruction never saw (``ref_ids``: ids with vertices
    there) are written unlabelled (0), since the evaluator would call them added. Returns
    (the 3RScan.json scan record, the benchmark_truth record)."""
    W, D = room.size
    full = (0.0, float(W), 0.0, float(D))
    nrng = np.random.default_rng([seed, index, NOCHANGE_STREAM])
    eyes, targets = trajectory(full, int(nrng.integers(32, 41)), nrng, inset=float(nrng.uniform(0.75, 1.25)))
    reverse = bool(nrng.random() < 0.5)
    if reverse:  # walked the other way round
        eyes, targets = eyes[::-1].copy(), targets[::-1].copy()
    light = Lighting.random(room, nrng, warm=nrng.choice([-1, 1]) * nrng.uniform(0.6, 1.0))
    A = random_rigid(nrng)
    E, err_deg, err_m = registration_error(nrng, np.array([W / 2, D / 2, 1.0]))
    published = E @ A
    n_v, extra = _write_sensor_scan(
        root,
        resc_id,
        room,
        room.layout,
        eyes,
        targets,
        light,
        np.linalg.inv(A),
        np.random.default_rng([seed, index, NOCHANGE_STREAM, SENSOR_STREAM]),
        keep_ids=ref_ids,
    )
    extra["sensor"].pop("id_vertices")
    scan = {"reference": resc_id, "transform": _colmajor(published), "rigid": [], "removed": [], "nonrigid": []}
    rec = {
        "role": "rescan",
        "room": index,
        "reference": ref_id,
        "no_change": True,
        "region": list(full),
        "trajectory": {"eyes": eyes.tolist(), "reversed": reverse},
        "true_transform": A.tolist(),
        "published_transform": published.tolist(),
        "registration_error": {
            "rotation_deg": err_deg,
            "translation_m": err_m,
            "pivot": [W / 2, D / 2, 1.0],
            "transform": E.tolist(),
        },
        "changes": [],
        "nonrigid": [],
        "visible_vertices": {},
        "n_vertices": n_v,
        "lighting": light.to_json(),
        **extra,
    }
    return scan, rec


def _room_job(args):
    return generate_room(*args)


#: ``benchmark_truth.json``'s ``generator`` (v2: the sensor tier's structured errors and
#: its no-change pair).
GENERATOR = "scan-changes synth_rooms v2"


#: The sensor tier's random streams: default_rng([seed, room, scan, SENSOR_STREAM]), apart
#: from the exact tier's so both tiers share rooms, changes and trajectories.
SENSOR_STREAM = 2 << 20
REALISMS = ("exact", "sensor")


def _write_sensor_scan(
    root: Path,
    scan_id: str,
    room: Room,
    layout: dict,
    eyes,
    targets,
    light,
    to_stored,
    srng,
    keep_ids: Optional[set] = None,
) -> tuple:
    """Reconstruct one scan with the simulated sensor and write it. Half the scans keep the
    dense mesh, half are decimated to 3-5 cm cells. With ``keep_ids``, vertices of other
    instances are written unlabelled (0; their count goes to the stats as
    ``relabelled_vertices``). Returns (n_vertices, truth extras)."""
    from .sensor import COLOR_INTR, DEPTH_INTR, SENSOR_NAME, reconstruct

    cell = None if srng.random() < 0.5 else float(srng.uniform(0.03, 0.05))
    rec = reconstruct(room, layout, eyes, targets, light, srng, cell=cell)
    if keep_ids is not None:
        drop = ~np.isin(rec.ids, np.array(sorted(keep_ids | {0}), np.int64))
        rec.ids = np.where(drop, 0, rec.ids).astype(np.int32)
        rec.stats["relabelled_vertices"] = int(drop.sum())
    write_scan(
        root / scan_id,
        scan_id,
        room,
        layout,
        rec.vertices,
        rec.faces,
        rec.colors,
        rec.ids,
        rec.poses,
        rec.depth,
        rec.color,
        to_stored,
        intr=COLOR_INTR,
        depth_intr=DEPTH_INTR,
        sensor_name=SENSOR_NAME,
    )
    stats = dict(rec.stats, id_vertices=_visible_counts(rec.ids))
    # Stage timings vary from run to run: logged, never written (the files are deterministic).
    log.info("%s: reconstruction stages %s s", scan_id, stats.pop("seconds"))
    return len(rec.vertices), {"sensor": stats}


def generate_benchmark(
    root,
    pairs: int = 12,
    seed: int = 0,
    rescans_per_room: int = 2,
    jobs: int = 1,
    progress: Optional[Callable] = None,
    realism: str = "exact",
) -> dict:
    """Write ``pairs`` reference/rescan pairs with changes under ``root`` (see the module
    docstring), and with ``realism="sensor"`` one more pair without any change.

    Rooms hold ``rescans_per_room`` changed rescans each (the last room fewer if
    ``pairs`` is not a multiple). The sensor tier adds its no-change pair as the last
    rescan of the last room (the last pair of ``3RScan.json``; its truth record has
    ``"no_change": true``), so ``pairs=12`` writes 12 changed pairs and 1 unchanged, 13
    rescans, and the changed pairs are the same as without it; ``benchmark_truth.json``
    keeps ``"pairs": 12`` and gains ``"no_change_pairs": 1``. ``jobs`` > 1 generates rooms
    in parallel processes; the files do not depend on it. Returns the benchmark truth dict
    (also written to ``root/benchmark_truth.json``).
    """
    root = Path(root)
    if realism not in REALISMS:
        raise InputError(None, f"--realism must be one of {', '.join(REALISMS)}, not {realism!r}")
    if pairs < 1 or rescans_per_room < 1:
        raise InputError(None, "--pairs and --rescans-per-room must be at least 1")
    if (root / "3RScan.json").exists() and not (root / "benchmark_truth.json").exists():
        raise InputError(root, "holds a 3RScan.json that this generator did not write; refusing to overwrite it")
    root.mkdir(parents=True, exist_ok=True)
    counts = [min(rescans_per_room, pairs - i) for i in range(0, pairs, rescans_per_room)]
    # The sensor tier's no-change pair: one more rescan of the last room, after its
    # changed ones (its own random streams: the changed pairs are as without it).
    tasks = [
        (root, int(seed), i, n, realism, realism == "sensor" and i == len(counts) - 1) for i, n in enumerate(counts)
    ]
    if jobs > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(min(jobs, len(tasks))) as pool:
            results = []
            for r in pool.imap(_room_job, tasks):
                results.append(r)
                if progress:
                    progress(len(results), len(tasks))
    else:
        results = []
        for t in tasks:
            results.append(_room_job(t))
            if progress:
                progress(len(results), len(tasks))
    entries = [e for e, _ in results]
    truth = {
        "generator": GENERATOR,
        "seed": int(seed),
        "pairs": int(pairs),
        **({"realism": realism, "no_change_pairs": 1} if realism == "sensor" else {}),
        "matrices": "row-major nested lists; transforms map rescan (own frame) -> reference",
        "scans": {},
    }
    for _, t in results:
        truth["scans"].update(t)
    with open(root / "3RScan.json", "w") as fh:
        json.dump(entries, fh, indent=1)
    with open(root / "benchmark_truth.json", "w") as fh:
        json.dump(truth, fh, indent=1)
    return truth
