"""Benchmarks of the pipeline's stages on this machine.

Usage::

    python headless/bench.py render [--triangles 200000] [--poses 20]

``render``: builds a deterministic room-like mesh in memory (a box room with furniture,
about ``--triangles`` triangles), renders ``--poses`` poses at 320x240 and 640x480 with
every available backend and prints a markdown table of the first-frame time and the
median time per pose after the first.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

if __package__ in (None, ""):  # run as a script: make the repo root importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from addon.core.errors import InputError  # noqa: E402
from addon.core.geometry import look_at  # noqa: E402
from addon.core.rendering import BACKENDS, make_renderer  # noqa: E402
from addon.core.scan import Intrinsics, Scan  # noqa: E402

# The room: 5 x 4 m floor, 2.6 m high, corner at the origin.
ROOM = np.array([5.0, 4.0, 2.6])

# (name, box min, box max, RGB): furniture standing in the room.
FURNITURE = [
    ("table_top", (1.8, 1.4, 0.72), (3.0, 2.2, 0.76), (0.55, 0.35, 0.20)),
    ("table_leg_0", (1.85, 1.45, 0.0), (1.9, 1.5, 0.72), (0.30, 0.20, 0.10)),
    ("table_leg_1", (2.9, 1.45, 0.0), (2.95, 1.5, 0.72), (0.30, 0.20, 0.10)),
    ("table_leg_2", (1.85, 2.1, 0.0), (1.9, 2.15, 0.72), (0.30, 0.20, 0.10)),
    ("table_leg_3", (2.9, 2.1, 0.0), (2.95, 2.15, 0.72), (0.30, 0.20, 0.10)),
    ("cabinet", (0.1, 3.3, 0.0), (1.1, 3.9, 1.8), (0.85, 0.85, 0.80)),
    ("box", (3.8, 0.4, 0.0), (4.3, 0.9, 0.45), (0.20, 0.45, 0.75)),
    ("chair_seat", (2.2, 0.9, 0.42), (2.6, 1.3, 0.46), (0.70, 0.15, 0.15)),
]
ROOM_COLORS = [(0.60, 0.60, 0.58), (0.92, 0.90, 0.85), (0.80, 0.78, 0.70),
               (0.75, 0.80, 0.85), (0.82, 0.75, 0.72), (0.78, 0.82, 0.74)]


def _grid(origin, axis_a, axis_b, n_a: int, n_b: int):
    """A planar grid of n_a x n_b quads (2 triangles each) spanning origin + [0,1]^2 axes.

    Returns (vertices (k, 3) float64, faces (2 n_a n_b, 3) int64), faces wound so their
    normal is axis_a x axis_b.
    """
    a = np.linspace(0.0, 1.0, n_a + 1)
    b = np.linspace(0.0, 1.0, n_b + 1)
    aa, bb = np.meshgrid(a, b, indexing="ij")
    verts = (np.asarray(origin, float) + aa[..., None] * np.asarray(axis_a, float)
             + bb[..., None] * np.asarray(axis_b, float)).reshape(-1, 3)
    idx = np.arange((n_a + 1) * (n_b + 1)).reshape(n_a + 1, n_b + 1)
    q0, q1, q2, q3 = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([q0, q1, q2], -1).reshape(-1, 3),
                            np.stack([q0, q2, q3], -1).reshape(-1, 3)])
    return verts, faces


def _box(lo, hi, density: float, inward: bool = False):
    """The six faces of an axis-aligned box as grids of about ``density`` quads per metre.

    Returns a list of (vertices, faces) pairs, one per face (floor/bottom first), with
    normals pointing out of the box (into it when ``inward``).
    """
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    size = hi - lo
    ex, ey, ez = np.diag(size)
    n = lambda length: max(1, int(round(length * density)))  # noqa: E731
    sides = [  # (origin, axis a, axis b): outward normal = a x b
        (lo, ey, ex), (lo + ez, ex, ey),                   # bottom, top
        (lo, ex, ez), (lo + ey, ez, ex),                   # y = lo, y = hi
        (lo, ez, ey), (lo + ex, ey, ez),                   # x = lo, x = hi
    ]
    parts = []
    for origin, a, b in sides:
        if inward:
            a, b = b, a
        parts.append(_grid(origin, a, b, n(np.linalg.norm(a)), n(np.linalg.norm(b))))
    return parts


def room_scan(n_triangles: int = 200_000) -> Scan:
    """A deterministic room-like scan of about ``n_triangles`` triangles.

    A 5 x 4 x 2.6 m box room seen from inside (each of its six surfaces a different flat
    colour) with a table, a cabinet, a box and a chair seat; every part is a finely
    gridded box with one flat colour and its own vertices.
    """
    boxes = [((0, 0, 0), ROOM, True, ROOM_COLORS)]
    boxes += [(lo, hi, False, [rgb] * 6) for _, lo, hi, rgb in FURNITURE]

    def areas():
        total = 0.0
        for lo, hi, _, _ in boxes:
            s = np.asarray(hi, float) - np.asarray(lo, float)
            total += 2 * (s[0] * s[1] + s[1] * s[2] + s[0] * s[2])
        return total

    # Two triangles per quad: density^2 * area * 2 = n_triangles.
    density = float(np.sqrt(n_triangles / (2.0 * areas())))
    verts, faces, colors, base = [], [], [], 0
    for lo, hi, inward, rgbs in boxes:
        for (v, f), rgb in zip(_box(lo, hi, density, inward), rgbs):
            verts.append(v)
            faces.append(f + base)
            colors.append(np.tile(np.asarray(rgb, np.float32), (len(v), 1)))
            base += len(v)
    return Scan(id=f"room{n_triangles}", vertices=np.concatenate(verts),
                faces=np.concatenate(faces), colors=np.concatenate(colors))


def room_poses(n: int) -> np.ndarray:
    """(n, 4, 4) camera-to-world poses at eye heights 0.5-1.7 m around the room."""
    rng = np.random.default_rng(0)
    poses = []
    for i in range(n):
        angle = 2 * np.pi * i / n
        eye = np.array([2.5 + 1.6 * np.cos(angle), 2.0 + 1.2 * np.sin(angle),
                        rng.uniform(0.5, 1.7)])
        target = np.array([2.4, 1.8, 0.6]) + rng.uniform(-0.5, 0.5, 3)
        poses.append(look_at(eye, target))
    return np.stack(poses)


def bench_render(args) -> int:
    scan = room_scan(args.triangles)
    poses = room_poses(args.poses)
    print(f"mesh: {len(scan.faces)} triangles, {scan.n_vertices} vertices; "
          f"{len(poses)} poses", file=sys.stderr)
    rows = []
    for backend in BACKENDS:
        for w, h in ((320, 240), (640, 480)):
            intr = Intrinsics(fx=0.8 * w, fy=0.8 * w, cx=w / 2 - 0.5, cy=h / 2 - 0.5,
                              width=w, height=h)
            t0 = time.perf_counter()
            try:
                renderer = make_renderer(backend, scan, intr)
            except InputError as e:  # the backend's package is missing here
                print(f"{backend}: skipped ({e})", file=sys.stderr)
                break
            setup = time.perf_counter() - t0
            with renderer:
                times = []
                for pose in poses:
                    t0 = time.perf_counter()
                    renderer.render(pose)
                    times.append(time.perf_counter() - t0)
            rest = float(np.median(times[1:])) if len(times) > 1 else float("nan")
            rows.append((backend, f"{w}x{h}", 1e3 * setup, 1e3 * times[0], 1e3 * rest))
    print("| backend | resolution | setup (ms) | first frame (ms) "
          "| per pose after the first, median (ms) |")
    print("|---|---|---:|---:|---:|")
    for backend, res, setup, first, rest in rows:
        print(f"| {backend} | {res} | {setup:.0f} | {first:.0f} | {rest:.1f} |")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("render", help="time the depth/colour renderers")
    p.add_argument("--triangles", type=int, default=200_000, help="mesh size (default 200000)")
    p.add_argument("--poses", type=int, default=20, help="poses per resolution (default 20)")
    p.set_defaults(run=bench_render)
    args = parser.parse_args(argv)
    if getattr(args, "triangles", 1) < 12 or getattr(args, "poses", 1) < 1:
        parser.error("--triangles must be >= 12 and --poses >= 1")
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
