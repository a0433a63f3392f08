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
from .core.params import DetectParams, flag

COMMAND = "scan_changes"


class ArgParser(argparse.ArgumentParser):
    """argparse that reports a bad argument as one line (an InputError: exit 2), not a usage dump."""

    def error(self, message):
        raise InputError(None, f"{self.prog}: {message} (see --help)")


def add_pair_args(p, batch: bool = False) -> None:
    """The scan-pair flags (the command-line contract, DESIGN.md §3); ``--all`` with ``batch``."""
    g = p.add_argument_group("scan pair (one of)")
    g.add_argument("--3rscan", dest="root", help="3RScan root (holds 3RScan.json)")
    g.add_argument("--rescan", help="rescan id in the 3RScan root")
    if batch:
        g.add_argument("--all", action="store_true", help="every rescan listed in 3RScan.json")
    g.add_argument("--reference", help="reference mesh (PLY, OBJ, GLB)")
    g.add_argument("--rescan-mesh", help="rescan mesh (PLY, OBJ, GLB)")
    g.add_argument("--transform", help="rescan->reference 4x4 (text or JSON)")
    g.add_argument("--frames", help="frames.json with the rescan's poses")


def add_force_arg(p) -> None:
    p.add_argument(
        "--force",
        action="store_true",
        help="write into an existing folder that holds files this tool did not "
        "write (they are kept; a file of an output's name is still refused)",
    )


def add_detect_args(p) -> None:
    """``--out``, ``--force`` and one flag per :class:`DetectParams` field, made from the
    field's metadata (:mod:`.core.params`: help, choices, range, default).

    Booleans come in pairs (``--pair-moves / --no-pair-moves``): ``type=bool`` would read
    "False" as True. Ranges are checked by :meth:`DetectParams.validate` (one message).
    """
    p.add_argument("--out", required=True, help="output folder (new, empty, or a previous result; written atomically)")
    add_force_arg(p)
    g = p.add_argument_group("method parameters (addon/DESIGN.md section 4 says where each default came from)")
    for f in dataclasses.fields(DetectParams):
        s = f.metadata["spec"]
        if isinstance(f.default, bool):
            g.add_argument(
                flag(f.name),
                action=argparse.BooleanOptionalAction,
                default=f.default,
                help=f"{s.help} (default {'on' if f.default else 'off'})",
            )
            continue
        words = [s.help]
        if s.range_text():
            words.append("must " + s.range_text())
        shown = f"{f.default!r}" if not isinstance(f.default, str) else (f.default or "none")
        help_text = "; ".join(words) + f" (default {shown}" + (f" {s.unit}" if s.unit else "") + ")"
        kw = {"choices": s.choices} if s.choices else {"type": type(f.default)}
        g.add_argument(flag(f.name), default=f.default, help=help_text.replace("%", "%%"), **kw)


def params_from_args(args) -> DetectParams:
    """The validated DetectParams of parsed ``detect`` arguments (one flag per field)."""
    fields = {f.name for f in dataclasses.fields(DetectParams)}
    return DetectParams(**{k: v for k, v in vars(args).items() if k in fields}).validate()


def load_pairs(args) -> list:
    """``[(name, loader)]`` for the pair(s) the arguments name; ``loader()`` gives a ScanPair."""
    from .core import io_3rscan

    if args.root:
        if args.reference or args.rescan_mesh:
            raise InputError(None, "give either --3rscan or --reference/--rescan-mesh, not both")
        if getattr(args, "all", False):
            ids = io_3rscan.list_rescans(args.root)
        elif args.rescan:
            ids = [args.rescan]
        else:
            raise InputError(None, "--3rscan needs --rescan ID" + (" or --all" if hasattr(args, "all") else ""))
        return [(i, (lambda i=i: io_3rscan.load_3rscan_pair(args.root, i))) for i in ids]
    if args.reference and args.rescan_mesh:
        return [
            (
                Path(args.rescan_mesh).stem,
                lambda: io_3rscan.load_generic_pair(args.reference, args.rescan_mesh, args.transform, args.frames),
            )
        ]
    raise InputError(None, "name a scan pair: --3rscan ROOT --rescan ID, or --reference A --rescan-mesh B")


def run_detection(pair, params: DetectParams, out_dir: Path, force: bool = False, report_writer=None, inputs=None):
    """Detect changes on ``pair`` and write the outputs into ``out_dir`` (atomically).

    Prints a line per stage. Returns ``(run, summary)``: the finished
    :class:`~.core.pipeline.Detection` and ``{"objects", "added", "removed", "moved",
    "seconds"}``. ``force``: see :func:`~.core.output_folder.write_outputs`. ``inputs``: a
    fingerprint of the input files (``io_3rscan.pair_fingerprint``), kept in
    ``changes.json`` as ``params["inputs"]`` for ``--resume``.
    """
    import numpy as np

    from .blender import register_renderers
    from .core.output_folder import check_detect_output, write_outputs
    from .core.pipeline import Detection

    # The loaded scans tell how much the outputs will take: refused now, not after the run.
    check_detect_output(out_dir, force, scans=(pair.reference, pair.rescan))
    register_renderers()
    run = Detection(pair.reference, pair.rescan, params, log=lambda m: print(f"  {m}", flush=True))
    t0 = time.perf_counter()
    last = None
    for stage, _ in run.steps():
        if stage != last:
            print(f"  [{time.perf_counter() - t0:6.1f}s] {stage}", flush=True)
            last = stage
    result = run.result
    if inputs is not None:
        result.params["inputs"] = inputs
    to_own = np.linalg.inv(run.alignment_correction @ pair.transform)
    t1 = time.perf_counter()
    write_outputs(
        out_dir, run.reference, run.rescan, result, rescan_to_own=to_own, report_writer=report_writer, force=force
    )
    result.timings["write"] = time.perf_counter() - t1
    # What the user is shown: the listed objects (changes.json keeps every detection).
    listed = [o for o in result.objects if o.listed]
    counts = {t: sum(o.type == t for o in listed) for t in ("added", "removed", "moved")}
    return run, {
        "objects": len(listed),
        "detections": len(result.objects),
        **counts,
        "min_confidence": params.min_confidence,
        "seconds": time.perf_counter() - t0,
    }


def summary_line(s: dict) -> str:
    """One line for the user: what is listed, and what changes.json holds beyond it."""
    line = f"{s['objects']} changes listed ({s['added']} added, {s['removed']} removed, {s['moved']} moved)"
    more = s.get("detections", s["objects"]) - s["objects"]
    if more:
        line += f"; {more} more detections below --min-confidence {s['min_confidence']:.2f} in changes.json"
    return line + f", in {s['seconds']:.1f} s"


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``blender -c scan_changes``: ``detect`` with the contract's flags."""
    parser = ArgParser(prog=f"blender -c {COMMAND}", description="Scan Changes: find what changed between two scans.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=ArgParser)
    det = sub.add_parser("detect", help="detect changed objects")
    add_pair_args(det)
    add_detect_args(det)
    return parser


def detect(args) -> dict:
    """Run one pair and write its outputs; returns the summary dict."""
    from .blender.report_cycles import write_report
    from .core.output_folder import check_detect_output

    params = params_from_args(args)
    out = Path(args.out)
    check_detect_output(out, args.force)  # refused before any work
    ((_, load),) = load_pairs(args)
    return run_detection(load(), params, out, args.force, report_writer=write_report)[1]


def main(argv) -> int:
    """The command's entry point: ``argv`` are the arguments after the command name."""
    try:
        args = build_parser().parse_args(list(argv))
        s = detect(args)
        print(f"{summary_line(s)} -> {Path(args.out) / 'changes.json'}", flush=True)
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
