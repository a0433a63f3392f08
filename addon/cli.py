"""``blender -c scan_changes detect ...``: batch jobs for someone who installed only the
extension (registered with ``bpy.utils.register_cli_command`` by :mod:`.ui`).

The same outputs as the repository's ``headless/run.py detect`` (the output contract:
``changes.json``, ``reference_labels.ply`` / ``rescan_labels.ply``, ``objects/*.glb``,
``report.png``, written atomically) and the same method flags (one per
:class:`~.core.pipeline.DetectParams` field). Exit codes: 0 success, 2 bad input or
arguments (one line on stderr), 1 internal error, 130 interrupted.

Example::

    blender -c scan_changes detect --3rscan ROOT --rescan ID --out results/
    blender -c scan_changes detect --reference a.ply --rescan-mesh b.ply --out results/
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
import traceback
from pathlib import Path

from .core.errors import InputError
from .core.pipeline import METHODS, RENDERERS, SEGMENTERS, VIEWPOINTS, DetectParams

COMMAND = "scan_changes"
_OWN_FLAGS = ("method", "segmenter", "sam_encoder", "sam_decoder", "renderer", "viewpoints",
              "refine_alignment", "cache_dir")


class _Parser(argparse.ArgumentParser):
    """argparse that reports a bad argument as one line (exit 2), not a usage dump."""

    def error(self, message):
        raise InputError(None, f"{self.prog}: {message} (see --help)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=f"blender -c {COMMAND}",
                     description="Scan Changes: find what changed between two scans.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    d = DetectParams()
    det = sub.add_parser("detect", help="detect changed objects")
    g = det.add_argument_group("scan pair (one of)")
    g.add_argument("--3rscan", dest="root", help="3RScan root (holds 3RScan.json)")
    g.add_argument("--rescan", help="rescan id in the 3RScan root")
    g.add_argument("--reference", help="reference mesh (PLY, OBJ, GLB)")
    g.add_argument("--rescan-mesh", help="rescan mesh (PLY, OBJ, GLB)")
    g.add_argument("--transform", help="rescan->reference 4x4 (text or JSON)")
    g.add_argument("--frames", help="frames.json with the rescan's poses")
    det.add_argument("--out", required=True, help="output folder (replaced atomically)")
    det.add_argument("--method", choices=METHODS, default=d.method)
    det.add_argument("--segmenter", choices=SEGMENTERS, default=d.segmenter)
    det.add_argument("--sam-encoder", default="", help="SAM/SAM2 encoder ONNX file")
    det.add_argument("--sam-decoder", default="", help="SAM/SAM2 decoder ONNX file")
    det.add_argument("--renderer", choices=RENDERERS, default=d.renderer)
    det.add_argument("--viewpoints", choices=VIEWPOINTS, default=d.viewpoints)
    det.add_argument("--cache-dir", default="", help="mask cache folder")
    det.add_argument("--no-refine-alignment", action="store_true",
                     help="trust the given alignment (skip ICP refinement)")
    for f in dataclasses.fields(DetectParams):
        if f.name not in _OWN_FLAGS:
            det.add_argument("--" + f.name.replace("_", "-"), type=type(f.default),
                             default=f.default, help=f"default {f.default!r}")
    return parser


def _load_pair(args):
    from .core import io_3rscan

    if args.root:
        if args.reference or args.rescan_mesh:
            raise InputError(None, "give either --3rscan or --reference/--rescan-mesh, not both")
        if not args.rescan:
            raise InputError(None, "--3rscan needs --rescan ID")
        return io_3rscan.load_3rscan_pair(args.root, args.rescan)
    if args.reference and args.rescan_mesh:
        return io_3rscan.load_generic_pair(args.reference, args.rescan_mesh, args.transform,
                                           args.frames)
    raise InputError(None, "name a scan pair: --3rscan ROOT --rescan ID, or "
                           "--reference A --rescan-mesh B")


def detect(args) -> dict:
    """Run one pair and write its outputs; returns a summary dict."""
    import numpy as np

    from .blender import register_renderers
    from .blender.report import write_report
    from .core.outputs import write_outputs
    from .core.pipeline import Detection

    fields = {f.name for f in dataclasses.fields(DetectParams)}
    params = DetectParams(**{k: v for k, v in vars(args).items() if k in fields})
    params.refine_alignment = not args.no_refine_alignment
    params.validate()
    register_renderers()
    pair = _load_pair(args)
    run = Detection(pair.reference, pair.rescan, params, log=lambda m: print(f"  {m}", flush=True))
    t0 = time.perf_counter()
    last = None
    for stage, _ in run.steps():
        if stage != last:
            print(f"  [{time.perf_counter() - t0:6.1f}s] {stage}", flush=True)
            last = stage
    to_own = np.linalg.inv(run.alignment_correction @ pair.transform)
    write_outputs(Path(args.out), run.reference, run.rescan, run.result, rescan_to_own=to_own,
                  report_writer=write_report)
    objects = run.result.objects
    counts = {t: sum(o.type == t for o in objects) for t in ("added", "removed", "moved")}
    return {"objects": len(objects), **counts, "seconds": time.perf_counter() - t0}


def main(argv) -> int:
    """The command's entry point: ``argv`` are the arguments after the command name."""
    try:
        args = build_parser().parse_args(list(argv))
        s = detect(args)
        print(f"{s['objects']} changed objects ({s['added']} added, {s['removed']} removed, "
              f"{s['moved']} moved) in {s['seconds']:.1f} s -> {Path(args.out) / 'changes.json'}",
              flush=True)
        return 0
    except InputError as e:
        print(f"error: {e}", file=sys.stderr, flush=True)
        return 2
    except KeyboardInterrupt:
        print("interrupted; no output written", file=sys.stderr, flush=True)
        return 130
    except SystemExit as e:  # --help
        return int(e.code or 0)
    except Exception:  # noqa: BLE001 - an internal error: the traceback helps a bug report
        traceback.print_exc()
        return 1
