"""Benchmarks of the pipeline's stages on this machine.

Usage::

    python headless/bench.py render [--triangles 200000] [--poses 20]
    python headless/bench.py batch [--pairs 4] [--renderer cycles] [--root 3RSCAN_ROOT]
    python headless/bench.py pairing [--objects 20 50 200] [--candidates 2]
    python headless/bench.py large [--vertices 1000000] [--views 40] [--renderers embree]
    python headless/bench.py sam [--models out/random_sam] [--threads N] [--views 40] [--amg-views 4]

``render``: builds a deterministic room-like mesh in memory (a box room with furniture,
about ``--triangles`` triangles), renders ``--poses`` poses at 320x240 and 640x480 with
every available backend and prints a markdown table of the first-frame time and the
median time per pose after the first.

``batch``: writes ``--pairs`` synthetic pairs (``headless/benchmark/rooms.py``, seed 0) or
uses ``--root``, runs them through ``headless/batch.py`` serially and with
``--workers 2`` (each in a fresh output folder, with ``--renderer`` and otherwise the
default parameters) and prints a markdown table of pairs per hour.

``pairing``: moved-object pairing on N x N synthetic objects (:func:`pairing_scene`):
seconds, pairs fitted, and how many of the true moves it pairs.

``large``: one end-to-end detection (check to written outputs) on a pair of about
``--vertices`` vertices per scan with ``--views`` views: seconds per stage and peak memory
per renderer, each in a fresh process.

``--readme FILE`` writes a subcommand's table between its markers in FILE (the blocks
``bench-render``, ``bench-detect``, ``bench-large`` and ``bench-pairing`` live in
``docs/speed.md``, ``bench-sam`` in ``docs/sam.md``).
``sam``: the SAM mask stage. The automatic mask generator before (the version at
``AMG_BEFORE_COMMIT``, read from git) and after the low-resolution filters, on the
tests' tiny models (ms per image for encoding, decoding and the generator's own work);
one bench pair end to end with the tiny SAM2 pair (``--sam-mode seeds`` with
``--views``, ``amg`` with ``--amg-views``); with ``--models``, seconds per image and per pair of the
random-weight SAM ViT-B / MobileSAM / SAM2-tiny exports, AMG and seed-prompted.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

if __package__ in (None, ""):  # run as a script: make the repo root importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from addon.blender import register_renderers
from addon.core.errors import InputError
from addon.core.geometry import look_at
from addon.core.pipeline import timing_keys
from addon.core.rendering import BACKENDS, make_renderer
from addon.core.scan import Intrinsics, Scan
from headless.readme_blocks import write_between_markers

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
ROOM_COLORS = [
    (0.60, 0.60, 0.58),
    (0.92, 0.90, 0.85),
    (0.80, 0.78, 0.70),
    (0.75, 0.80, 0.85),
    (0.82, 0.75, 0.72),
    (0.78, 0.82, 0.74),
]


def _grid(origin, axis_a, axis_b, n_a: int, n_b: int):
    """A planar grid of n_a x n_b quads (2 triangles each) spanning origin + [0,1]^2 axes.

    Returns (vertices (k, 3) float64, faces (2 n_a n_b, 3) int64), faces wound so their
    normal is axis_a x axis_b.
    """
    a = np.linspace(0.0, 1.0, n_a + 1)
    b = np.linspace(0.0, 1.0, n_b + 1)
    aa, bb = np.meshgrid(a, b, indexing="ij")
    verts = (
        np.asarray(origin, float)
        + aa[..., None] * np.asarray(axis_a, float)
        + bb[..., None] * np.asarray(axis_b, float)
    ).reshape(-1, 3)
    idx = np.arange((n_a + 1) * (n_b + 1)).reshape(n_a + 1, n_b + 1)
    q0, q1, q2, q3 = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([q0, q1, q2], -1).reshape(-1, 3), np.stack([q0, q2, q3], -1).reshape(-1, 3)])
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
        (lo, ey, ex),
        (lo + ez, ex, ey),  # bottom, top
        (lo, ex, ez),
        (lo + ey, ez, ex),  # y = lo, y = hi
        (lo, ez, ey),
        (lo + ex, ey, ez),  # x = lo, x = hi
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
    return Scan(
        id=f"room{n_triangles}",
        vertices=np.concatenate(verts),
        faces=np.concatenate(faces),
        colors=np.concatenate(colors),
    )


def room_poses(n: int) -> np.ndarray:
    """(n, 4, 4) camera-to-world poses at eye heights 0.5-1.7 m around the room."""
    rng = np.random.default_rng(0)
    poses = []
    for i in range(n):
        angle = 2 * np.pi * i / n
        eye = np.array([2.5 + 1.6 * np.cos(angle), 2.0 + 1.2 * np.sin(angle), rng.uniform(0.5, 1.7)])
        target = np.array([2.4, 1.8, 0.6]) + rng.uniform(-0.5, 0.5, 3)
        poses.append(look_at(eye, target))
    return np.stack(poses)


def bench_render(args) -> int:
    scan = room_scan(args.triangles)
    poses = room_poses(args.poses)
    print(f"mesh: {len(scan.faces)} triangles, {scan.n_vertices} vertices; {len(poses)} poses", file=sys.stderr)
    rows = []
    for backend in BACKENDS:
        for w, h in ((320, 240), (640, 480)):
            intr = Intrinsics(fx=0.8 * w, fy=0.8 * w, cx=w / 2 - 0.5, cy=h / 2 - 0.5, width=w, height=h)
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
    lines = [
        f"{len(scan.faces):,} triangles, {len(poses)} poses, milliseconds.",
        "",
        "| backend | resolution | setup | first frame | per pose after the first (median) |",
        "|---|---|---:|---:|---:|",
    ]
    lines += [
        f"| {backend} | {res} | {setup:.0f} | {first:.0f} | {rest:.1f} |" for backend, res, setup, first, rest in rows
    ]
    print("\n".join(lines))
    if args.readme:
        write_between_markers(args.readme, "bench-render", "\n".join(lines))
    return 0


def bench_batch(args) -> int:
    """Pairs per hour of ``headless/batch.py`` on this machine: serial and 2 local workers."""
    import json
    import tempfile
    from pathlib import Path

    from addon.core.io_3rscan import list_rescans
    from addon.core.pipeline import DetectParams
    from headless.batch import run_batch

    def log(line):
        print(line, file=sys.stderr, flush=True)

    with tempfile.TemporaryDirectory(prefix="bench-batch-") as tmp:
        if args.root:
            root = Path(args.root)
        else:
            from headless.benchmark.rooms import generate_benchmark

            root = Path(tmp) / "synth"
            t0 = time.perf_counter()
            generate_benchmark(root, pairs=args.pairs, seed=0, jobs=2)
            log(f"generated {args.pairs} synthetic pairs in {time.perf_counter() - t0:.0f} s")
        ids = list_rescans(root)[: args.pairs]
        params = DetectParams(renderer=args.renderer)
        rows, objects = [], []
        for workers in (1, 2):
            out = Path(tmp) / f"out-{workers}"
            t0 = time.perf_counter()
            summary = run_batch(root, ids, params, out, workers=workers, progress=log)
            wall = time.perf_counter() - t0
            t = summary.totals
            rows.append(
                (
                    f"--workers {workers}" if workers > 1 else "serial",
                    t["done"],
                    t["failed"],
                    wall,
                    t["pair_seconds"] / max(t["done"], 1),
                    3600.0 * t["done"] / wall,
                )
            )
            objects.append(
                {
                    i: json.loads((out / i / "changes.json").read_text())["objects"]
                    for i in ids
                    if (out / i / "changes.json").exists()
                }
            )
    print(
        f"{len(ids)} pairs, renderer {args.renderer}, method {params.method}, "
        f"{os.cpu_count()} cores; both runs found the same objects: "
        f"{'yes' if objects[0] == objects[1] else 'NO'}"
    )
    print("| run | pairs done | failed | wall (s) | mean s per pair (in its worker) | pairs per hour |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, done, failed, wall, per_pair, per_hour in rows:
        print(f"| {name} | {done} | {failed} | {wall:.0f} | {per_pair:.1f} | {per_hour:.0f} |")
    return 0


def bench_pair(n_triangles: int, n_views: int):
    """A reference room and a rescan where the box moved 0.8 m, with frames (metres)."""
    from addon.core.scan import Frames, Intrinsics

    ref = room_scan(n_triangles)
    res_vertices = ref.vertices.copy()
    _, lo, hi, _ = FURNITURE[6]
    inside = np.all((ref.vertices >= np.subtract(lo, 1e-6)) & (ref.vertices <= np.add(hi, 1e-6)), axis=1)
    inside &= ref.vertices[:, 2] > 1e-3  # not the floor under it
    res_vertices[inside] += (0.0, 0.8, 0.0)
    intr = Intrinsics(256.0, 256.0, 159.5, 119.5, 320, 240)
    rescan = Scan(
        id="rescan", vertices=res_vertices, faces=ref.faces, colors=ref.colors, frames=Frames(intr, room_poses(n_views))
    )
    return ref, rescan


def _detect_worker(cfg_json: str) -> int:
    """One detection in this fresh process; prints stage seconds and peak memory as JSON."""
    import json
    import resource

    from addon.core.pipeline import Detection, DetectParams

    cfg = json.loads(cfg_json)
    ref, rescan = bench_pair(cfg["triangles"], cfg["views"])
    params = DetectParams(renderer=cfg["renderer"], method=cfg["method"], max_views=cfg["views"])
    t0 = time.perf_counter()
    run = Detection(ref, rescan, params, log=lambda m: print(m, file=sys.stderr, flush=True))
    for _ in run.steps():
        pass
    if cfg.get("write"):  # end to end: the outputs on disk too (the bpy-free report)
        import tempfile

        from addon.core.output_folder import write_outputs

        t1 = time.perf_counter()
        with tempfile.TemporaryDirectory(prefix="bench-large-") as tmp:
            write_outputs(os.path.join(tmp, "out"), run.reference, run.rescan, run.result)
        run.result.timings["write"] = time.perf_counter() - t1
    print(
        json.dumps(
            {
                "timings": run.result.timings,
                "total": time.perf_counter() - t0,
                "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                "vertices": [ref.n_vertices, rescan.n_vertices],
                "objects": len(run.result.objects),
                "types": sorted(o.type for o in run.result.objects),
            }
        )
    )
    return 0


def bench_detect(args) -> int:
    """Seconds per stage and peak memory of one detection per renderer (fresh processes)."""
    import json
    import subprocess

    rows = []
    for renderer in args.renderers.split(","):
        cfg = json.dumps(
            {"triangles": args.triangles, "views": args.views, "renderer": renderer, "method": args.method}
        )
        out = subprocess.run(
            [sys.executable, __file__, "_detect_worker", cfg], capture_output=True, text=True, check=True
        )
        rows.append((renderer, json.loads(out.stdout.strip().splitlines()[-1])))
    stages = timing_keys(("depth", "color"))
    n = rows[0][1]["vertices"]
    lines = [
        f"{args.method}, {n[0]:,} + {n[1]:,} vertices, {args.views} views at 320x240, "
        f"default segmenter; seconds per stage.",
        "",
        "| renderer | " + " | ".join(stages) + " | total s | peak MB |",
        "|---" * (len(stages) + 3) + "|",
    ]
    for renderer, r in rows:
        t = r["timings"]
        lines.append(
            f"| {renderer} | "
            + " | ".join(f"{t.get(s, 0):.1f}" for s in stages)
            + f" | {r['total']:.1f} | {r['peak_mb']:.0f} |"
        )
    print("\n".join(lines))
    if args.readme:
        write_between_markers(args.readme, "bench-detect", "\n".join(lines))
    return 0


# --------------------------------------------------------------------------- pairing


def pairing_scene(n_objects: int, seed: int = 0, moved_share: float = 0.5, spacing: float = 0.03):
    """``n_objects`` detections on each scan, ``moved_share`` of them one object moved.

    Random textured boxes (0.25-1.2 m, six base colours with random colour waves) on a
    grid of 2 m cells (a 200-object floor is 28 x 28 m). A moved object turns by a random
    yaw and travels 0.5-4 m; the others are removed (reference) or added (rescan) boxes of
    their own. The rescan is sampled 25 % coarser with 2 mm noise, as a second capture.

    Returns
    -------
    reference, rescan : Scan (reference frame); objects : list of ChangeObject;
    truth : set of (reference id, rescan id) of the moved objects.
    """
    import trimesh
    from trimesh.remesh import subdivide_to_size

    from addon.core.detection_result import ChangeObject

    rng = np.random.default_rng(seed)
    palette = np.array(
        [(0.55, 0.35, 0.2), (0.5, 0.5, 0.5), (0.2, 0.3, 0.6), (0.7, 0.2, 0.2), (0.3, 0.55, 0.3), (0.8, 0.8, 0.75)]
    )
    side = int(np.ceil(np.sqrt(n_objects)))

    def random_box():
        ext = rng.uniform(0.25, 1.2, 3)
        colour = (palette[rng.integers(len(palette))], rng.uniform(0, 2 * np.pi, 3), rng.uniform(0.15, 0.4, 3))
        return ext, colour

    def pose(cell, yaw):
        T = np.eye(4)
        c, s = np.cos(yaw), np.sin(yaw)
        T[:2, :2] = [[c, -s], [s, c]]
        T[:2, 3] = 2.0 * np.array([cell % side, cell // side]) + rng.uniform(-0.3, 0.3, 2)
        return T

    parts = {"reference": [], "rescan": []}
    objects, truth = [], set()

    def place(scan, box, T):
        ext, (base, phase, period) = box
        mesh = trimesh.creation.box(extents=ext)
        mesh.apply_translation([0, 0, ext[2] / 2])
        edge = spacing if scan == "reference" else 1.25 * spacing
        v, f = subdivide_to_size(mesh.vertices, mesh.faces, max_edge=edge)
        col = np.clip(base + 0.2 * np.sin(2 * np.pi * v / period + phase), 0, 1)
        world = v @ T[:3, :3].T + T[:3, 3]
        if scan == "rescan":
            world = world + rng.normal(0, 0.002, world.shape)
        start = sum(len(p[0]) for p in parts[scan])
        parts[scan].append((world, f + start, col))
        obj = ChangeObject(
            id=len(objects) + 1,
            scan=scan,
            type="removed" if scan == "reference" else "added",
            vertex_indices=np.arange(start, start + len(v)),
            score=0.5,
            bbox_min=world.min(0),
            bbox_max=world.max(0),
            centroid=world.mean(0),
        )
        objects.append(obj)
        return obj

    cells = rng.permutation(side * side)[:n_objects]
    n_moved = int(round(moved_share * n_objects))
    for k, cell in enumerate(cells):
        box = random_box()
        T_old = pose(cell, rng.uniform(0, 2 * np.pi))
        a = place("reference", box, T_old)
        if k < n_moved:
            T_new = T_old.copy()
            yaw = rng.uniform(0, 2 * np.pi)
            R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
            T_new[:2, :2] = R @ T_old[:2, :2]
            T_new[:2, 3] += rng.uniform(0.5, 4.0) * np.array([np.cos(yaw * 3), np.sin(yaw * 3)])
            truth.add((a.id, place("rescan", box, T_new).id))
    for cell in rng.permutation(side * side)[: n_objects - n_moved]:
        place("rescan", random_box(), pose(cell, rng.uniform(0, 2 * np.pi)))
    scans = [
        Scan(
            id=s,
            vertices=np.concatenate([p[0] for p in parts[s]]),
            faces=np.concatenate([p[1] for p in parts[s]]),
            colors=np.concatenate([p[2] for p in parts[s]]).astype(np.float32),
        )
        for s in ("reference", "rescan")
    ]
    return scans[0], scans[1], objects, truth


def bench_pairing(args) -> int:
    """Seconds of ``pair_objects`` on N x N synthetic objects, and how many it pairs right."""
    from addon.core.pairing import pair_objects

    rows = []
    for n in args.objects:
        t0 = time.perf_counter()
        ref, res, objects, truth = pairing_scene(n, seed=args.seed)
        print(
            f"{n} x {n}: scene of {ref.n_vertices:,} + {res.n_vertices:,} vertices in {time.perf_counter() - t0:.0f} s",
            file=sys.stderr,
            flush=True,
        )
        for k in [args.candidates, 0] if n <= args.all_pairs_up_to else [args.candidates]:
            fits = {}
            t0 = time.perf_counter()
            out = pair_objects(ref, res, objects, fits=fits, max_candidates=k)
            seconds = time.perf_counter() - t0
            got = {(o.id, o.match) for o in out if o.scan == "reference" and o.type == "moved"}
            fitted = sum(f.transform is not None for f in fits.values())
            gated = fitted + sum("most similar" in f.reason for f in fits.values())
            rows.append((n, k or "all", gated, fitted, seconds, len(got & truth), len(truth), len(got - truth)))
            print(f"{n} x {n}, candidates {k or 'all'}: {seconds:.1f} s", file=sys.stderr, flush=True)
    lines = [
        "| objects per scan | candidates per object | pairs passing the gates | pairs fitted "
        "| seconds | moves paired right | wrong pairs |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for n, k, gated, fitted, seconds, right, total, wrong in rows:
        lines.append(f"| {n} | {k} | {gated} | {fitted} | {seconds:.1f} | {right} / {total} | {wrong} |")
    print("\n".join(lines))
    if args.readme:
        write_between_markers(args.readme, "bench-pairing", "\n".join(lines))
    return 0


# --------------------------------------------------------------------------- large pair

#: The large table's columns: the pipeline's timed stages (masks: the depth kind's) and
#: writing the outputs.
LARGE_STAGES = [*timing_keys(("depth",)), "write"]


def bench_large(args) -> int:
    """One real-sized pair end to end (about 1M vertices per scan, 40 views), per renderer.

    The room of :func:`room_scan` at ``2 * vertices`` triangles (each grid part has its
    own vertices, so about one vertex per two triangles), the box moved 0.8 m; default
    parameters and segmenter, ``sam-depth``; every renderer in a fresh process, whose
    peak resident memory is the figure reported.
    """
    import json
    import subprocess

    rows = []
    for renderer in args.renderers.split(","):
        cfg = json.dumps(
            {
                "triangles": 2 * args.vertices,
                "views": args.views,
                "renderer": renderer,
                "method": "sam-depth",
                "write": True,
            }
        )
        t0 = time.perf_counter()
        done = subprocess.run([sys.executable, __file__, "_detect_worker", cfg], capture_output=True, text=True)
        if done.returncode != 0:
            raise SystemExit(f"{renderer}: the detection failed:\n{done.stderr[-2000:]}")
        r = json.loads(done.stdout.strip().splitlines()[-1])
        print(f"{renderer}: {time.perf_counter() - t0:.0f} s wall", file=sys.stderr, flush=True)
        rows.append((renderer, r))
    n = rows[0][1]["vertices"]
    lines = [
        f"`headless/bench.py large --vertices {args.vertices} --views {args.views}`: "
        f"{n[0]:,} + {n[1]:,} vertices, {args.views} views at 320x240, sam-depth with "
        f"the default segmenter, outputs written; seconds per stage, peak resident "
        f"memory of the run's process. Found: {', '.join(rows[0][1]['types']) or 'nothing'}.",
        "",
        "| renderer | " + " | ".join(LARGE_STAGES) + " | total s | peak MB |",
        "|---" + "|---:" * (len(LARGE_STAGES) + 2) + "|",
    ]
    for renderer, r in rows:
        t = r["timings"]
        lines.append(
            f"| {renderer} | "
            + " | ".join(f"{t.get(s, 0):.1f}" for s in LARGE_STAGES)
            + f" | {r['total']:.1f} | {r['peak_mb']:.0f} |"
        )
    text = "\n".join(lines)
    print(text)
    if args.readme:
        write_between_markers(args.readme, "bench-large", text)
    return 0


# ----------------------------------------------------------------------------- sam
#: The generator before the low-resolution filters (issue 14), for the before/after table.
AMG_BEFORE_COMMIT = "b358441"
RANDOM_SAM_PAIRS = (
    ("SAM ViT-B", "sam_vit_b"),
    ("MobileSAM (TinyViT)", "mobile_sam"),
    ("SAM2-tiny (Hiera-T)", "sam2_t"),
)


class _TimedPredictor:
    """Wraps a predictor and adds up the seconds spent encoding and decoding."""

    def __init__(self, predictor):
        self.p, self.encode, self.decode = predictor, 0.0, 0.0

    def set_image(self, image):
        t0 = time.perf_counter()
        self.p.set_image(image)
        self.encode += time.perf_counter() - t0

    def predict(self, points):
        t0 = time.perf_counter()
        out = self.p.predict(points)
        self.decode += time.perf_counter() - t0
        return out

    def __getattr__(self, name):  # to_image, low_res_extent
        return getattr(self.p, name)


def _amg_before():
    """The generator module as it was at AMG_BEFORE_COMMIT (read from git), or None."""
    import subprocess
    import types

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        src = subprocess.run(
            ["git", "-C", root, "show", f"{AMG_BEFORE_COMMIT}:addon/segmenters/amg.py"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    mod = types.ModuleType("addon.segmenters._amg_before")
    mod.__package__ = "addon.segmenters"
    sys.modules[mod.__name__] = mod
    exec(compile(src, f"amg.py@{AMG_BEFORE_COMMIT}", "exec"), mod.__dict__)
    return mod


def _tiny_models(folder):
    """The tests' tiny SAM / SAM2 ONNX pairs, written into ``folder``."""
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tests", "core"))
    import tiny_sam_models as T

    return T, {
        "tiny SAM2 (batched)": (
            T.build_sam2_encoder(os.path.join(folder, "e2.onnx")),
            T.build_sam2_decoder(os.path.join(folder, "d2.onnx")),
        ),
        "tiny SAM (1 prompt per call)": (
            T.build_sam_encoder(os.path.join(folder, "e1.onnx")),
            T.build_sam_decoder(os.path.join(folder, "d1.onnx"), official_upscale=False),
        ),
    }


def _timed_amg(generate, seg, image, **kw):
    timed = _TimedPredictor(seg.predictor)
    t0 = time.perf_counter()
    ms = generate(image, timed, seg.amg, **kw)
    total = time.perf_counter() - t0
    return ms, {
        "encode": timed.encode,
        "decode": timed.decode,
        "filter": total - timed.encode - timed.decode,
        "total": total,
    }


def _tiny_e2e(models, mode, views, threads):
    """One bench pair end to end with a tiny SAM pair: seconds per stage, prompts per image."""
    from addon.core.pipeline import Detection, DetectParams

    ref, rescan = bench_pair(200_000, views)
    enc, dec = models
    params = DetectParams(
        renderer="embree",
        method="sam-color",
        segmenter="sam",
        sam_encoder=enc,
        sam_decoder=dec,
        sam_mode=mode,
        sam_threads=threads,
        max_views=views,
    )
    run = Detection(ref, rescan, params)
    t0 = time.perf_counter()
    run.run()
    total = time.perf_counter() - t0
    images = 2 * run.info["views"]
    return {
        "total": total,
        "masks": run.result.timings.get("masks_color", 0.0),
        "images": images,
        "vertices": ref.n_vertices,
        "decoder_runs": run.segmenter.predictor.decoder_runs,
        "objects": len(run.result.objects),
    }


def bench_sam(args) -> int:
    """The SAM mask stage: generator before/after, real architectures, seed-prompted mode."""
    import tempfile

    from addon.segmenters.amg import generate_masks
    from addon.segmenters.sam_onnx import SamSegmenter, import_onnxruntime, pick_providers

    ort = import_onnxruntime()
    log = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731
    load0 = os.getloadavg()[0]
    lines = [
        f"{os.cpu_count()} cores, onnxruntime {ort.__version__}, providers here: "
        f"{', '.join(ort.get_available_providers())}; picked: {pick_providers(ort.get_available_providers())[0]}"
        f"; --sam-threads {args.threads or 'default'}",
        "",
    ]
    before = _amg_before()
    with tempfile.TemporaryDirectory(prefix="bench-sam-") as tmp:
        T, tiny = _tiny_models(tmp)
        image = T.random_scene(3, 240, 320, 25)  # the pipeline's render size
        lines += [
            "AMG at the paper's settings (21 crops, 3072 prompts), one 320x240 image, tiny models (ms per image):",
            "",
            "| models | generator | encode | decode | generator's own work | total | pixels resampled "
            "| masks | same label map |",
            "|---|---|---:|---:|---:|---:|---:|---:|---|",
        ]
        for name, (enc, dec) in tiny.items():
            seg = SamSegmenter(enc, dec, threads=args.threads)
            ms_new, t_new = _timed_amg(generate_masks, seg, image)
            runs = [("after", ms_new, t_new)]
            if before is not None:
                ms_old, t_old = _timed_amg(before.generate_masks, seg, image)
                runs.insert(0, ("before", ms_old, t_old))
            ref = runs[0][1].label_map()
            for label, ms, t in runs:
                lab = ms.label_map()
                same = "yes" if np.array_equal(lab, ref) else f"{100 * _agreement(ref, lab):.2f}% of pixels"
                # Before, every mask passing the IoU test was resampled over its whole crop.
                px = ms_new.stats["resampled_px"] if label == "after" else ms_new.stats["crop_px"]
                lines.append(
                    f"| {name} | {label} | {1e3 * t['encode']:.0f} | {1e3 * t['decode']:.0f} | "
                    f"{1e3 * t['filter']:.0f} | {1e3 * t['total']:.0f} | {px / 1e6:.1f} M | {len(ms)} "
                    f"| {same} |"
                )
            log(f"{name}: done")
        if not args.no_e2e:
            lines += [
                "",
                "One bench pair end to end (`bench_pair`: the bench room, its box moved; embree, "
                "sam-color, tiny SAM2 pair; images = 2 x views):",
                "",
                "| --sam-mode | vertices per scan | images | decoder calls | mask stage (s) | whole run (s) |",
                "|---|---:|---:|---:|---:|---:|",
            ]
            e2e = {}
            for mode, views in (("seeds", args.views), ("amg", min(args.views, args.amg_views))):
                r = _tiny_e2e(tiny["tiny SAM2 (batched)"], mode, views, args.threads)
                e2e[mode] = r
                lines.append(
                    f"| {mode} | {r['vertices']:,} | {r['images']} | {r['decoder_runs']} | "
                    f"{r['masks']:.1f} ({r['masks'] / r['images']:.2f} per image) | {r['total']:.1f} |"
                )
                log(f"e2e {mode}: {r['total']:.0f} s")
            seeds_batches = e2e["seeds"]["decoder_runs"] / e2e["seeds"]["images"]
        else:
            seeds_batches = 1.0
    if args.models:
        lines += _bench_random_models(args, seeds_batches, log)
    lines.append(
        f"\nLoad average (1 min) on this machine: {load0:.1f} at the start, "
        f"{os.getloadavg()[0]:.1f} at the end (other jobs share it)."
    )
    print("\n".join(lines))
    if args.readme:
        write_between_markers(args.readme, "bench-sam", "\n".join(lines))
    return 0


def _agreement(a, b) -> float:
    """Share of pixels whose mask in ``b`` is, by majority, the same mask in ``a``."""
    ok = 0
    for v in np.unique(b):
        _, counts = np.unique(a[b == v], return_counts=True)
        ok += counts.max()
    return ok / a.size


def _bench_random_models(args, seeds_batches, log) -> list:
    """Seconds per image and pair of the random-weight exports (real compute)."""
    from addon.segmenters.sam_onnx import SamSegmenter

    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
    views = 2 * args.pair_views
    out = [
        "",
        f"Random-weight exports of the real architectures (headless/export_random_sam.py), one "
        f"320x240 image; a pair = {views} images ({args.pair_views} views x 2 scans). AMG = 21 "
        "encoder passes + 48 decoder calls of 64 prompts; seeds = 1 encoder pass + "
        f"{seeds_batches:.1f} decoder calls (the mean of the tiny end-to-end run):",
        "",
        "| model | encoder pass (s) | decoder, 64 prompts (s) | AMG s per image | AMG min per pair "
        "| seeds s per image | seeds min per pair | AMG / seeds |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for label, stem in RANDOM_SAM_PAIRS:
        enc = os.path.join(args.models, f"{stem}_encoder.onnx")
        dec = os.path.join(args.models, f"{stem}_decoder.onnx")
        if not (os.path.isfile(enc) and os.path.isfile(dec)):
            out.append(f"| {label} | not built | | | | | | |")
            continue
        seg = SamSegmenter(enc, dec, threads=args.threads)
        pred = seg.predictor
        enc_t, dec_t = [], []
        for _ in range(2):  # the first pass includes onnxruntime's warm-up
            t0 = time.perf_counter()
            pred.set_image(image)
            enc_t.append(time.perf_counter() - t0)
        pts = np.stack(np.meshgrid(np.linspace(5, 315, 8), np.linspace(5, 235, 8)), -1).reshape(-1, 2)
        for _ in range(3):
            t0 = time.perf_counter()
            pred.predict(pts)
            dec_t.append(time.perf_counter() - t0)
        e, d = min(enc_t[1:]), float(np.median(dec_t[1:]))
        amg = 21 * e + 48 * d
        seeds = e + seeds_batches * d
        out.append(
            f"| {label} | {e:.2f} | {d:.2f} | {amg:.1f} | {amg * views / 60:.0f} | {seeds:.2f} | "
            f"{seeds * views / 60:.1f} | {amg / seeds:.0f}x |"
        )
        log(f"{label}: encoder {e:.2f} s, decoder {d:.2f} s")
    out.append("\nCUDA execution provider: not measured (no GPU on this machine).")
    return out


def add_sam_parser(sub):
    s = sub.add_parser("sam", help="the SAM mask stage: generator before/after, real architectures")
    s.add_argument(
        "--models",
        default="",
        help="folder of random-weight exports (headless/export_random_sam.py); default: tiny models only",
    )
    s.add_argument("--threads", type=int, default=0, help="onnxruntime intra-op threads (0 = default)")
    s.add_argument("--views", type=int, default=40, help="views of the end-to-end pair (default 40)")
    s.add_argument("--pair-views", type=int, default=40, help="views per pair for the per-pair columns")
    s.add_argument("--no-e2e", action="store_true", help="skip the end-to-end pair")
    s.add_argument(
        "--readme", default="", help="also write the tables between the bench-sam markers of this file (docs/sam.md)"
    )
    s.add_argument(
        "--amg-views",
        type=int,
        default=4,
        help="views of the end-to-end pair with AMG (default 4: ~10 s per image with the tiny models)",
    )
    s.set_defaults(run=bench_sam)


def main(argv=None) -> int:
    register_renderers()
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("render", help="time the depth/colour renderers")
    p.add_argument("--triangles", type=int, default=200_000, help="mesh size (default 200000)")
    p.add_argument("--poses", type=int, default=20, help="poses per resolution (default 20)")
    p.add_argument("--readme", default="", help="rewrite this file's bench-render block (docs/speed.md)")
    p.set_defaults(run=bench_render)
    b = sub.add_parser("batch", help="pairs per hour, serially and with 2 local workers")
    b.add_argument("--pairs", type=int, default=4, help="pairs to run (default 4)")
    b.add_argument("--renderer", choices=("cycles", "embree"), default="cycles")
    b.add_argument("--root", default="", help="an existing 3RScan folder (default: generate one)")
    b.set_defaults(run=bench_batch)
    d = sub.add_parser("detect", help="seconds per stage and peak memory of one detection")
    d.add_argument("--triangles", type=int, default=400_000, help="mesh size (~200k vertices)")
    d.add_argument("--views", type=int, default=30)
    d.add_argument("--method", default="sam-depth")
    d.add_argument("--renderers", default="embree,cycles")
    d.add_argument("--readme", default="", help="rewrite this file's bench-detect block (docs/speed.md)")
    d.set_defaults(run=bench_detect)
    pr = sub.add_parser("pairing", help="moved-object pairing time at N x N objects")
    pr.add_argument(
        "--objects",
        type=int,
        nargs="+",
        default=[20, 50, 200],
        help="objects per scan, one run each (default 20 50 200)",
    )
    pr.add_argument("--candidates", type=int, default=2, help="max_candidates (default 2)")
    pr.add_argument(
        "--all-pairs-up-to",
        type=int,
        default=20,
        help="also fit every gated pair (the old way) up to this many objects",
    )
    pr.add_argument("--seed", type=int, default=0)
    pr.add_argument("--readme", default="", help="rewrite this file's bench-pairing block (docs/speed.md)")
    pr.set_defaults(run=bench_pairing)
    lg = sub.add_parser("large", help="a real-sized pair end to end: stages and peak memory")
    lg.add_argument("--vertices", type=int, default=1_000_000, help="per scan (default 1000000)")
    lg.add_argument("--views", type=int, default=40)
    lg.add_argument("--renderers", default="embree", help="comma-separated (default embree)")
    lg.add_argument("--readme", default="", help="rewrite this file's bench-large block (docs/speed.md)")
    lg.set_defaults(run=bench_large)
    add_sam_parser(sub)
    if argv is None and sys.argv[1:2] == ["_detect_worker"]:  # internal: one fresh process
        return _detect_worker(sys.argv[2])
    args = parser.parse_args(argv)
    if args.command == "batch" and args.pairs < 1:
        parser.error("--pairs must be >= 1")
    if args.command == "render" and (args.triangles < 12 or args.poses < 1):
        parser.error("--triangles must be >= 12 and --poses >= 1")
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
