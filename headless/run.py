"""Scan Changes from the command line (the binding CLI of DESIGN.md §3).

Runs as ``python headless/run.py SUBCOMMAND ...`` (with the ``bpy`` wheel) and as
``blender -b --python-exit-code 1 -P headless/run.py -- SUBCOMMAND ...``.

Subcommands:

* ``detect``  find changed objects; writes ``changes.json``, labelled PLYs, one GLB per
  object and ``report.png`` into ``--out`` (atomically).
* ``render``  write depth and colour renders of both scans from the rescan's poses
  (PNG previews and ``.npy``), to look at.
* ``demo``    ``detect`` on the bundled demo pair in ``assets/demo``.

Exit codes: 0 success, 2 bad input or arguments (one line on stderr), 1 internal error,
130 interrupted (no partial output left behind).
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

if __name__ == "__mp_main__" and hasattr(os, "setpgid"):
    # This is a batch worker process (multiprocessing's spawn imports the main script
    # first). Leave the terminal's process group: Ctrl-C then reaches only the batch
    # process, which shuts the workers down, instead of a KeyboardInterrupt in each.
    os.setpgid(0, 0)

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from addon.cli import (  # noqa: E402
    ArgParser,
    add_detect_args,
    add_force_arg,
    add_pair_args,
    load_pairs,
    params_from_args,
    run_detection,
    summary_line,
)
from addon.core.errors import InputError  # noqa: E402
from addon.core.pipeline import RENDERERS, DetectParams  # noqa: E402

DEMO_ROOT = ROOT / "assets" / "demo"


def script_argv(argv=None):
    """The script's own arguments: what follows ``--`` under Blender, else ``argv[1:]``."""
    argv = list(sys.argv if argv is None else argv)
    if "--" in argv:
        return argv[argv.index("--") + 1 :]
    return argv[1:]


def build_parser():
    parser = ArgParser(prog="run.py", description="Scan Changes: find what changed between two scans.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=ArgParser)
    defaults = DetectParams()

    det = sub.add_parser("detect", help="detect changed objects")
    add_pair_args(det, batch=True)
    add_detect_args(det)
    det.add_argument("--save-blend", default="", help="also save a .blend with the results")
    det.add_argument(
        "--debug",
        default="",
        metavar="DIR",
        help="write DIR/debug.json: per changed object and per lost seed cluster, "
        "its seeds per view, its optimiser component (size, seed share) and "
        "the masks that joined it to the rest (why it was flagged or lost)",
    )
    from headless.batch import add_batch_arguments

    add_batch_arguments(det)

    ren = sub.add_parser("render", help="render both scans from the rescan's poses")
    add_pair_args(ren)
    ren.add_argument("--out", required=True)
    add_force_arg(ren)
    ren.add_argument("--renderer", choices=RENDERERS, default=defaults.renderer)
    ren.add_argument("--width", type=int, default=defaults.width)
    ren.add_argument("--max-views", type=int, default=8)

    demo = sub.add_parser("demo", help="detect changes on the bundled demo pair")
    demo.add_argument("--out", default="out/demo")
    demo.add_argument("--renderer", choices=RENDERERS, default=defaults.renderer)
    add_force_arg(demo)
    return parser


def _reset_blender():
    """Blender starts with a default cube, camera and light: start from an empty file."""
    if "bpy" in sys.modules:
        import bpy

        bpy.ops.wm.read_factory_settings(use_empty=True)


def _report_writer():
    """Blender's rendered report.png where bpy imports, else the plain top-view drawing."""
    try:
        from addon.blender.report_cycles import write_report
    except ImportError:
        return None
    return write_report


def detect_one(
    pair,
    params: DetectParams,
    out_dir: Path,
    save_blend: str = "",
    force: bool = False,
    debug_dir: str = "",
    inputs=None,
) -> dict:
    """Run one pair and write its outputs (``force``: see ``write_outputs``); returns a summary dict.

    ``save_blend``: also save a .blend with the result there. ``debug_dir``: also write
    ``debug_dir/debug.json`` explaining every flagged object and every lost seed cluster
    (:func:`addon.core.explain.explain_run`). Both follow the output folders' rules
    (``addon/core/output_folder.py``): written atomically, never over a file of the user's.
    ``inputs``: see :func:`addon.cli.run_detection`.
    """
    from addon.core.output_folder import atomic_dir, write_json_atomic

    run, summary = run_detection(pair, params, out_dir, force, report_writer=_report_writer(), inputs=inputs)
    if save_blend:
        from addon.blender.scene_results import save_results_blend

        path = Path(save_blend)
        with atomic_dir(path.parent, blend_kind(path), force=True) as tmp:
            save_results_blend(tmp / path.name, run.reference, run.rescan, run.result)
    if debug_dir:
        from addon.core.explain import explain_run

        with atomic_dir(debug_dir, "debug", force) as tmp:
            write_json_atomic(
                tmp / "debug.json",
                explain_run(run, params.method)
                if params.method != "c2c"
                else {"method": "c2c", "regions": [], "note": "c2c renders nothing"},
            )
        print(f"  explanations -> {Path(debug_dir) / 'debug.json'}", flush=True)
    return summary


def blend_kind(path: Path) -> str:
    """The manifest kind of one saved .blend: its own, so saving another file there keeps it."""
    return f"blend:{path.name}"


def check_outputs(args) -> None:
    """Every path ``detect`` will write, refused before any work (one line, exit 2)."""
    from addon.core.output_folder import check_detect_output, check_output_dir

    check_detect_output(Path(args.out), args.force)
    if args.debug:
        check_output_dir(args.debug, "debug", args.force, new_files=["debug.json"])
    if args.save_blend:
        path = Path(args.save_blend)
        if not path.name.endswith(".blend") or path.is_dir():
            raise InputError(path, "--save-blend needs a file name ending in .blend")
        # Its folder may hold anything of the user's; the file itself must be new or ours.
        check_output_dir(path.parent, blend_kind(path), force=True, new_files=[path.name])


def cmd_detect(args) -> int:
    params = params_from_args(args)
    if args.workers < 1:
        raise InputError(None, f"--workers must be a whole number >= 1, not {args.workers}")
    out = Path(args.out)
    if args.all or args.workers > 1 or args.scheduler or args.resume:
        # Many pairs: local worker processes or a Dask cluster, resumable (headless/batch.py).
        if not args.root or not args.all:
            raise InputError(None, "--workers, --scheduler and --resume go with --3rscan ROOT --all")
        if args.debug or args.save_blend:
            raise InputError(None, "--debug and --save-blend are for one pair: use them without --all")
        from addon.core.io_3rscan import list_rescans
        from headless.batch import run_batch

        summary = run_batch(
            args.root,
            list_rescans(args.root),
            params,
            out,
            workers=args.workers,
            scheduler=args.scheduler,
            resume=args.resume,
            force=args.force,
        )
        return summary.exit_code
    # Everything is checked before any work: every output path too (refused in one line).
    check_outputs(args)
    if params.renderer == "cycles" or args.save_blend:
        _reset_blender()
    pairs = load_pairs(args)
    ((name, load),) = pairs
    print(f"{name} -> {out}", flush=True)
    summary = detect_one(load(), params, out, args.save_blend, force=args.force, debug_dir=args.debug)
    print(f"  {summary_line(summary)} -> {out / 'changes.json'}", flush=True)
    return 0


def cmd_render(args) -> int:
    import numpy as np

    from addon.blender import register_renderers
    from addon.core.rendering import make_renderer

    register_renderers()
    from addon.core.output_folder import atomic_dir, check_output_dir
    from addon.core.pipeline import MAX_VIEWS, MAX_WIDTH, check_render_memory
    from addon.core.viewpoints import render_poses

    if not (16 <= args.width <= MAX_WIDTH and 1 <= args.max_views <= MAX_VIEWS):
        raise InputError(
            None,
            f"--width must lie in [16, {MAX_WIDTH}] pixels and --max-views "
            f"in [1, {MAX_VIEWS}], not {args.width} and {args.max_views}",
        )
    check_render_memory(args.width, args.max_views)
    out = Path(args.out)
    check_output_dir(out, "render", args.force)
    if args.renderer == "cycles":
        _reset_blender()
    pairs = load_pairs(args)
    if len(pairs) != 1:
        raise InputError(None, "render takes one pair (no --all)")
    pair = pairs[0][1]()
    # The pipeline's own poses stage (viewpoints "frames": the coverage ones without frames).
    intr, poses, _ = render_poses(pair.reference, pair.rescan, pair.rescan.frames, "frames", args.width, args.max_views)
    with atomic_dir(out, "render", args.force) as tmp:
        for name, scan in (("reference", pair.reference), ("rescan", pair.rescan)):
            with make_renderer(args.renderer, scan, intr) as r:
                views = [r.render(p) for p in poses]
            depth = np.stack([v.depth for v in views])
            color = np.stack([v.color for v in views])
            np.save(tmp / f"{name}_depth.npy", depth)
            np.save(tmp / f"{name}_color.npy", color)
            finite = depth[np.isfinite(depth)]
            hi = float(np.percentile(finite, 99)) if finite.size else 1.0
            for i in range(len(views)):
                d = np.nan_to_num(depth[i] / hi, nan=0.0)
                _write_png(tmp / f"{name}_{i:03d}_depth.png", (np.clip(d, 0, 1) * 255).astype(np.uint8))
                _write_png(tmp / f"{name}_{i:03d}_color.png", color[i][:, :, ::-1])
    print(f"{len(poses)} views of both scans at {intr.width}x{intr.height} -> {out}")
    return 0


def _write_png(path: Path, image) -> None:
    """cv2.imwrite, whose failure (a full disk) is an OSError rather than a False ignored."""
    import errno

    import cv2

    if not cv2.imwrite(str(path), image):
        raise OSError(errno.EIO, "the image could not be written", str(path))


def cmd_demo(args) -> int:
    if not (DEMO_ROOT / "3RScan.json").exists():
        raise InputError(DEMO_ROOT, "the demo pair is missing (assets/demo/3RScan.json)")
    from addon.core.io_3rscan import list_rescans

    rescan = list_rescans(DEMO_ROOT)[0]
    ns = build_parser().parse_args(
        ["detect", "--3rscan", str(DEMO_ROOT), "--rescan", rescan, "--out", args.out, "--renderer", args.renderer]
        + (["--force"] if args.force else [])
    )
    code = cmd_detect(ns)
    if code == 0:
        print(f"demo done: open {Path(args.out) / 'report.png'} to see what changed")
    return code


def _sigterm(signum, frame):
    raise KeyboardInterrupt


def main(argv=None) -> int:
    signal.signal(signal.SIGTERM, _sigterm)
    try:
        args = build_parser().parse_args(script_argv(argv))
        return {"detect": cmd_detect, "render": cmd_render, "demo": cmd_demo}[args.command](args)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: no partial output was left", file=sys.stderr)
        return 130


if __name__ == "__main__":
    # Under `blender -b --python-exit-code 1 -P`, SystemExit ends Blender with this code too.
    sys.exit(main())
