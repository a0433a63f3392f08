"""How long Detect changes keeps Blender's main thread busy, as the UI runs it.

The add-on is loaded from the repository as Blender loads the installed extension, and a
detection is driven exactly as the operator's modal code does (a background Blender has
no window event loop, so this script plays the timer): :class:`DetectionRun` reads the
scans (main thread), :class:`BackgroundRun` runs the pipeline, Cycles included, in a
background process, a timer tick every 0.1 s polls it, and :meth:`DetectionRun.finish`
applies the result. Every main-thread stretch is timed: the start (reading the scans),
the longest tick, and the apply; each as wall time (CPU time of the main thread in
brackets: the wall time grows with whatever else the machine runs).

Usage::

    .venv/bin/python headless/bench_ui.py demo          # the bundled demo pair
    .venv/bin/python headless/bench_ui.py room --spacing 0.0062   # ~1M vertices per scan
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="scan_changes_bench_"))

import bpy  # noqa: E402


def load_addon():
    spec = importlib.util.spec_from_file_location(
        "scan_changes", ROOT / "__init__.py", submodule_search_locations=[str(ROOT)]
    )
    pkg = importlib.util.module_from_spec(spec)
    sys.modules["scan_changes"] = pkg
    spec.loader.exec_module(pkg)
    pkg.register()
    return pkg


def scene_demo():
    r = bpy.ops.scan_changes.import_pair(
        source="3RSCAN", root=str(ROOT / "assets" / "demo"), rescan_id="e25ba4c4-b70f-7fb9-532a-9b4f0cd51606"
    )
    assert r == {"FINISHED"}, r


def scene_room(spacing: float):
    from scan_changes.addon.blender.mesh import object_from_scan
    from tests.scenes import changing_room

    room = changing_room(spacing=spacing)
    s = bpy.context.scene.scan_changes
    s.reference = object_from_scan(room["reference"], "reference")
    s.rescan = object_from_scan(room["rescan"], "rescan")


def drive(renderer: str) -> dict:
    from scan_changes.addon.ui.detection_run import BackgroundRun, DetectionRun
    from scan_changes.addon.ui.operators import SCANCHANGES_OT_detect as Op

    s = bpy.context.scene.scan_changes
    s.renderer, s.pose_source = renderer, "SCAN"
    n_vertices = len(s.reference.data.vertices) + len(s.rescan.data.vertices)

    def timed(fn):
        """(wall seconds, main-thread CPU seconds, value): CPU time is what the main
        thread itself spent, whatever else the machine runs."""
        w, c = time.perf_counter(), time.thread_time()
        value = fn()
        return time.perf_counter() - w, time.thread_time() - c, value

    t_run = time.perf_counter()
    start, start_cpu, run = timed(lambda: DetectionRun(bpy.context))
    bg, ticks, ticks_cpu, stages = BackgroundRun(run).start(), [], [], []
    while True:
        w, c, state = timed(bg.tick)
        ticks.append(w)
        ticks_cpu.append(c)
        stages.append(run.stage)
        if state != "running":
            break
        time.sleep(Op.TIMER)
    assert state == "done", (state, bg.error)
    finish, finish_cpu, _ = timed(lambda: run.finish(bpy.context))
    total = time.perf_counter() - t_run
    k = max(range(len(ticks)), key=ticks.__getitem__)
    return {
        "vertices": n_vertices,
        "renderer": renderer,
        "start": start,
        "finish": finish,
        "start_cpu": start_cpu,
        "finish_cpu": finish_cpu,
        "tick_cpu": max(ticks_cpu),
        "tick_max": ticks[k],
        "tick_max_stage": stages[k],
        "ticks": len(ticks),
        "total": total,
        "detections": len(s.results),
        "listed": sum(1 for item in s.results if item.listed),
    }


HEADER = (
    "| pair | vertices | renderer | start ms | longest tick ms | apply ms | ticks | run s | detections (listed) |\n"
    "|---|---:|---|---:|---:|---:|---:|---:|---:|"
)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("pairs", nargs="+", choices=("demo", "room"), help="the pairs to run, a table row each")
    ap.add_argument(
        "--spacing", type=float, default=0.0062, help="room: vertex spacing in metres (0.0062: ~1M vertices per scan)"
    )
    ap.add_argument("--renderer", default="cycles", choices=("cycles", "embree"))
    ap.add_argument("--readme", help="Markdown file to write the table into (docs/extension.md)")
    ap.add_argument("--marker", default="bench-ui", help="block name in that file (<!-- NAME:start -->)")
    args = ap.parse_args(argv)
    ms = lambda x: f"{1000 * x:.0f}"  # noqa: E731
    rows = [HEADER]
    for k, pair in enumerate(args.pairs):
        bpy.ops.wm.read_homefile(use_empty=True)  # each pair in an empty scene
        if k == 0:
            load_addon()  # registered once: its classes outlive the scene
        scene_demo() if pair == "demo" else scene_room(args.spacing)
        r = drive(args.renderer)
        rows.append(
            f"| {pair} | {r['vertices']:,} | {r['renderer']} | "
            f"{ms(r['start'])} ({ms(r['start_cpu'])}) | {ms(r['tick_max'])} ({ms(r['tick_cpu'])}) | "
            f"{ms(r['finish'])} ({ms(r['finish_cpu'])}) | {r['ticks']} | {r['total']:.1f} | "
            f"{r['detections']} ({r['listed']}) |"
        )
        print(rows[-1], flush=True)
    if args.readme:
        from headless.readme_blocks import write_between_markers

        write_between_markers(args.readme, args.marker, "\n".join(rows) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
