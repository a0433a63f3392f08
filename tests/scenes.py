"""Small analytic scenes for tests: subdivided boxes and planes, and a changing room.

Every builder returns plain arrays so both bpy-free and Blender tests can use them.
"""

from __future__ import annotations

import numpy as np

from addon.core.geometry import look_at
from addon.core.scan import Frames, Intrinsics, Scan


def quad(origin, u, v, spacing):
    """A planar grid spanning ``origin + s*u + t*v`` (s, t in [0, 1]).

    Returns (vertices (k, 3), faces (f, 3)); triangles face along ``u x v``.
    """
    origin, u, v = (np.asarray(a, dtype=np.float64) for a in (origin, u, v))
    nu = max(1, int(np.ceil(np.linalg.norm(u) / spacing)))
    nv = max(1, int(np.ceil(np.linalg.norm(v) / spacing)))
    s, t = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    verts = origin + s.reshape(-1, 1) * u + t.reshape(-1, 1) * v
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return verts, faces


def box(center, size, spacing):
    """An open-bottomed axis-aligned box (five faces); returns vertices, faces, part."""
    c, s = np.asarray(center, float), np.asarray(size, float)
    lo = c - s / 2
    x, y, z = np.diag(s)
    parts = [
        quad(lo + z, x, y, spacing),  # top (+z)
        quad(lo, z, y, spacing),  # -x
        quad(lo + x, y, z, spacing),  # +x
        quad(lo, x, z, spacing),  # -y
        quad(lo + y, z, x, spacing),  # +y
    ]
    return merge(parts)


def merge(parts):
    """Concatenate (vertices, faces) parts; returns vertices, faces, part index per vertex."""
    verts, faces, part = [], [], []
    n = 0
    for k, (v, f) in enumerate(parts):
        verts.append(v)
        faces.append(f + n)
        part.append(np.full(len(v), k))
        n += len(v)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(part)


def two_box_room(rng):
    """The Blender tests' small changing room, as raw arrays.

    Reference: floor + box A (removed, part 1) + box M (moved away, part 2). Rescan: floor +
    box M 1.5 m along +y (part 1) + box B (added, part 2). 10 cm vertex spacing.

    Returns
    -------
    {"reference" | "rescan": (vertices (n, 3), faces (m, 3), colours (n, 3) in [0.2, 0.9],
    part (n,) int)}
    """
    floor = quad((0, 0, 0), (3, 0, 0), (0, 3, 0), 0.1)
    a = box((0.5, 0.5, 0.2), (0.4, 0.4, 0.4), 0.1)[:2]
    m_old = box((2.0, 0.6, 0.25), (0.3, 0.5, 0.5), 0.1)[:2]
    m_new = (m_old[0] + [0.0, 1.5, 0.0], m_old[1])
    b = box((0.7, 2.3, 0.3), (0.5, 0.3, 0.6), 0.1)[:2]
    out = {}
    for name, parts in (("reference", [floor, a, m_old]), ("rescan", [floor, m_new, b])):
        v, f, part = merge(parts)
        out[name] = (v, f, rng.uniform(0.2, 0.9, (len(v), 3)), part)
    return out


def changing_room(spacing=0.03, move=(0.9, -0.5, 0.0), seed=0):
    """A 4 x 4 m room (floor, two walls, a table) with a cabinet that moves.

    Returns
    -------
    dict with ``reference`` and ``rescan`` (Scan, both in the reference frame, the rescan
    carrying frames), ``gt`` = {"reference": idx of the cabinet's old place, "rescan": idx
    of its new place}, and ``intrinsics``.
    """
    rng = np.random.default_rng(seed)
    floor = quad((0, 0, 0), (4, 0, 0), (0, 4, 0), spacing)
    wall1 = quad((0, 4, 0), (4, 0, 0), (0, 0, 2.5), spacing)
    wall2 = quad((0, 0, 0), (0, 4, 0), (0, 0, 2.5), spacing)
    table = box((2.8, 2.8, 0.72), (1.0, 0.6, 0.04), spacing)[:2]
    static = [floor, wall1, wall2, table]
    static_colors = [(0.55, 0.45, 0.35), (0.85, 0.85, 0.8), (0.8, 0.82, 0.85), (0.4, 0.25, 0.15)]
    cab_old = box((1.3, 2.6, 0.35), (0.5, 0.4, 0.7), spacing)[:2]
    cab_new = (cab_old[0] + np.asarray(move, float), cab_old[1])
    scans = {}
    gt = {}
    for name, cab in (("reference", cab_old), ("rescan", cab_new)):
        v, f, part = merge(static + [cab])
        col = np.zeros((len(v), 3))
        for k, c in enumerate(static_colors + [(0.2, 0.4, 0.8)]):
            col[part == k] = c
        col += rng.normal(0, 0.02, col.shape)  # a little texture
        gt[name] = np.flatnonzero(part == len(static))
        scans[name] = Scan(name, v, f, np.clip(col, 0, 1))
    intr = Intrinsics(260.0, 260.0, 159.5, 119.5, 320, 240)
    poses = []
    for a in np.linspace(0, 2 * np.pi, 16, endpoint=False):
        eye = (2.0 + 1.2 * np.cos(a), 2.0 + 1.2 * np.sin(a), 1.5)
        poses.append(look_at(eye, (2.0 - 1.5 * np.cos(a), 2.0 - 1.5 * np.sin(a), 0.3)))
    scans["rescan"].frames = Frames(intr, np.stack(poses))
    return {"reference": scans["reference"], "rescan": scans["rescan"], "gt": gt, "intrinsics": intr}
