"""``make benchmark``: synthetic changing rooms, every method, the paper's metrics.

1. Generates the benchmark set with ``headless/synth.py`` (fixed seed, ``--realism``:
   ``sensor`` = every scan reconstructed from simulated depth frames, the README's headline
   table; ``exact`` = the ray-cast surfaces) unless it exists.
2. Runs every method on every pair; the stages the methods share (alignment, supervoxels,
   renders, seeds, masks) run once per pair. Predictions go to ``OUT/<method>/<rescan>/
   changes.json``.
3. Evaluates each method with ``headless/benchmark/evaluate.py``'s library and writes a table
   (like the paper's Table 1, plus seconds per pair and where each method's masks came
   from) into README.md between the markers ``<!-- NAME:start -->`` and
   ``<!-- NAME:end -->`` (``--marker NAME``, default ``benchmark``).

Parameters are tuned on seed 0 (``--seed 0``) and reported on seed 1 (the default), so the
README's numbers come from rooms the parameters never saw.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from addon.core.errors import InputError  # noqa: E402
from addon.core.pipeline import METHODS, Detection, DetectParams  # noqa: E402

TIERS = {
    "sensor": "sensor tier: every scan reconstructed from its own simulated depth frames "
    "(TSDF, marching cubes, holes where unseen, 2-5 cm triangles in half the scans)",
    "exact": "exact tier: ray-cast surfaces, exact depth",
    "hololens": "hololens tier: real HoloLens RGB-D frames of one unchanging room (hololens-000), "
    "reference and rescan fused from alternating chunks of 6-11 frames (each seed its own split); pair 0 has no change "
    "(every detection is false), the others synthetic objects rendered into the real frames",
}


def generator_version(realism: str) -> str:
    """The ``generator`` a set of this tier made by today's code records."""
    if realism == "hololens":
        from headless.benchmark.hololens import GENERATOR

        return GENERATOR
    from headless.benchmark import rooms

    return getattr(rooms, "GENERATOR", "scan-changes synth_rooms v1")


def generate(root: Path, pairs: int, seed: int, realism: str = "exact") -> None:
    """Write the benchmark set into ``root`` unless it holds exactly this one already.

    A set of the same pairs, seed and tier made by an older version of our generator
    (``benchmark_truth.json``'s ``generator``) is a stale cache: it is made again. A
    ``root`` holding anything else (another set, or files of the user's) is refused: the
    generator would overwrite it.
    """
    stamp = root / "benchmark_truth.json"
    if stamp.exists():
        truth = json.loads(stamp.read_text())
        have = (truth.get("pairs"), truth.get("seed"), truth.get("realism", "exact"))
        if have == (pairs, seed, realism) and truth.get("generator") == generator_version(realism):
            return
        if have == (pairs, seed, realism) and str(truth.get("generator", "")).startswith("scan-changes "):
            # Our own set of this seed, made by an older generator: a cache, made again.
            print(
                f"{root}: made by {truth.get('generator')}, not {generator_version(realism)}; generating it again",
                flush=True,
            )
            shutil.rmtree(root)
            return generate(root, pairs, seed, realism)
        if have == (pairs, seed, realism):
            raise InputError(
                root,
                f"holds a benchmark set made by {truth.get('generator')!r}, not by "
                f"this project's generator; choose another --root",
            )
        raise InputError(
            root,
            f"holds another benchmark set ({have[0]} pairs, seed {have[1]}, "
            f"{have[2]} tier); pass --pairs {have[0]} --seed {have[1]} "
            f"--realism {have[2]}, or another --root",
        )
    if root.exists() and any(root.iterdir()):
        raise InputError(root, "is not empty and holds no benchmark set; choose another --root")
    if realism == "hololens":  # real frames (headless/benchmark/hololens.py), in this process
        from headless.benchmark.hololens import generate_hololens

        t0 = time.perf_counter()
        generate_hololens(
            root,
            pairs,
            seed,
            progress=lambda done, total: print(
                f"pair {done}/{total} written ({time.perf_counter() - t0:.0f} s)", flush=True
            ),
        )
        print(f"generated {pairs} pairs (seed {seed}, {realism}) in {time.perf_counter() - t0:.0f} s", flush=True)
        return
    cmd = [
        sys.executable,
        str(ROOT / "headless" / "synth.py"),
        "--out",
        str(root),
        "--pairs",
        str(pairs),
        "--seed",
        str(seed),
        "--jobs",
        "2",
        "--realism",
        realism,
    ]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    print(f"generated {pairs} pairs (seed {seed}, {realism}) in {time.perf_counter() - t0:.0f} s", flush=True)


def mask_source(method: str, params: DetectParams) -> str:
    """Where a method's 2D masks come from (the table names it on every row)."""
    if not method.startswith("sam-"):
        return "none"
    if params.segmenter == "sam":
        return "SAM (ONNX, " + Path(params.sam_encoder).name + ")"
    return "default segmenter (weights-free)"


def benchmark_params(methods, args) -> DetectParams:
    """The run's DetectParams from the command line, checked before any scan is generated:
    with ``--segmenter sam`` both ONNX files are opened once here, so a missing file or one
    that is no model is reported by name (the SAM loader's own checks)."""
    params = DetectParams(
        method=methods[0],
        renderer=args.renderer,
        viewpoints=args.viewpoints,
        segmenter=args.segmenter,
        sam_encoder=args.sam_encoder,
        sam_decoder=args.sam_decoder,
    ).validate()
    if params.segmenter == "sam":
        from addon.segmenters import make_segmenter

        make_segmenter("sam", encoder=params.sam_encoder, decoder=params.sam_decoder)
    return params


def _run_pair(args) -> dict:
    """Run ``methods`` on one rescan and write its predictions; returns seconds per method."""
    root, out, rid, methods, params = args
    from addon.core.io_3rscan import load_3rscan_pair
    from addon.core.output_folder import write_json_atomic

    if params.renderer == "cycles":  # a spawned worker starts without the Cycles backend
        from addon.blender import register_renderers

        register_renderers()
    t0 = time.perf_counter()
    pair = load_3rscan_pair(root, rid)
    run = Detection(pair.reference, pair.rescan, params, methods=methods)
    for _ in run.steps():
        pass
    seconds = {}
    for m, res in run.results.items():
        d = out / m / rid
        d.mkdir(parents=True, exist_ok=True)
        write_json_atomic(d / "changes.json", res.to_json())
        seconds[m] = sum(res.timings.values())
    note = "  ".join(f"{m}={len(r.objects)}" for m, r in run.results.items())
    return {"rescan": rid, "seconds": seconds, "wall": time.perf_counter() - t0, "note": note}


def run_methods(root: Path, out: Path, methods, params: DetectParams, jobs: int = 1) -> dict:
    """Run ``methods`` on every rescan (``jobs`` pairs at a time, in spawned processes when
    more than one); returns seconds per pair per method."""
    from addon.core.io_3rscan import list_rescans

    seconds = {m: [] for m in methods}
    ids = list_rescans(root)
    tasks = [(root, out, rid, methods, params) for rid in ids]
    if jobs > 1:
        import multiprocessing as mp

        pool = mp.get_context("spawn").Pool(min(jobs, len(tasks)))
        results = pool.imap(_run_pair, tasks)
    else:
        pool, results = None, map(_run_pair, tasks)
    try:
        for k, r in enumerate(results):
            for m, sec in r["seconds"].items():
                seconds[m].append(sec)
            print(f"[{k + 1}/{len(ids)}] {r['rescan']}: {r['wall']:.1f} s  {r['note']}", flush=True)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    return {m: sum(v) / max(len(v), 1) for m, v in seconds.items()}


def paired_cell(moves: dict) -> str:
    """``paired / moves`` and the median translation error of the paired ones (cm)."""
    cell = f"{moves['moves_paired']} / {moves['n_moves']}"
    if moves["translation_cm"]:
        cell += f" ({float(np.median(moves['translation_cm'])):.1f} cm)"
    return cell


def table(scores: dict, seconds: dict, masks: dict, moves: dict) -> str:
    rows = [
        "| method | masks | R@0.20 | R@0.25 | R@0.50 | AP@0.25 | R@0.25 (voxel) | paired moves "
        "(median error) | s / pair |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for m, s in scores.items():
        rows.append(
            f"| {m} | {masks[m]} | {s['recall_vertex@0.20']:.1f} | {s['recall_vertex@0.25']:.1f} | "
            f"{s['recall_vertex@0.50']:.1f} | {s['ap_vertex@0.25']:.1f} | "
            f"{s['recall_voxel@0.25']:.1f} | {paired_cell(moves[m])} | {seconds[m]:.1f} |"
        )
    return "\n".join(rows)


def list_table(scores: dict) -> str:
    """The list a user gets, per method: its listed objects only (evaluate.list_metrics),
    and the false changes on the no-change pairs where the tier has any."""
    f = lambda x, d=1: "-" if x is None else f"{x:.{d}f}"  # noqa: E731
    nochange = any(s["nochange_pairs"] for s in scores.values())
    head = "| method | listed per pair | precision of the list | R@0.25 of the list |"
    rule = "|---|---:|---:|---:|"
    if nochange:
        head += " false changes per no-change pair (listed / all) | vertices they cover (largest, %) |"
        rule += "---:|---:|"
    rows = [head, rule]
    for m, s in scores.items():
        row = f"| {m} | {f(s['listed_per_pair'])} | {f(s['list_precision@0.25'])} | {f(s['list_recall_vertex@0.25'])} |"
        if nochange:
            row += (
                f" {f(s['nochange_false_per_pair'])} / {f(s['nochange_false_per_pair_all'])} | "
                f"{f(s['nochange_vertex_share'], 2)} |"
            )
        rows.append(row)
    return "\n".join(rows)


def main(argv=None) -> int:
    from addon.blender import register_renderers

    register_renderers()
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", default="out/bench_data")
    ap.add_argument("--out", default="out/bench")
    ap.add_argument("--pairs", type=int, default=None, help="default 12; 6 with --realism hololens")
    ap.add_argument("--seed", type=int, default=1, help="1 = report seed; 0 = tuning seed")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--renderer", default="embree", choices=("embree", "cycles"))
    ap.add_argument("--viewpoints", default="frames", choices=("frames", "auto", "both"))
    ap.add_argument("--readme", default="", help="README.md to update with the table")
    ap.add_argument("--jobs", type=int, default=1, help="pairs run in parallel processes")
    ap.add_argument(
        "--realism", default="exact", choices=tuple(TIERS), help="benchmark tier to generate (synth.py --realism)"
    )
    ap.add_argument(
        "--marker", default="benchmark", help="README markers <!-- NAME:start --> / <!-- NAME:end --> to write between"
    )
    ap.add_argument(
        "--segmenter",
        default="default",
        choices=("default", "sam"),
        help="masks of the sam-* methods: the weights-free default segmenter, or "
        "SAM from the user's ONNX files (every row names its mask source)",
    )
    ap.add_argument("--sam-encoder", default="", help="SAM image encoder (.onnx), with --segmenter sam")
    ap.add_argument("--sam-decoder", default="", help="SAM mask decoder (.onnx), with --segmenter sam")
    ap.add_argument(
        "--evaluate-only",
        action="store_true",
        help="score the predictions already in --out (seconds from its scores.json)",
    )
    args = ap.parse_args(argv)
    if args.pairs is None:
        args.pairs = 6 if args.realism == "hololens" else 12

    from headless.benchmark.evaluate import evaluate_root, moves_report

    root, out = Path(args.root), Path(args.out)
    methods = [m for m in args.methods.split(",") if m]
    params = benchmark_params(methods, args)
    generate(root, args.pairs, args.seed, args.realism)
    if args.evaluate_only:
        seconds = json.loads((out / "scores.json").read_text())["seconds"]
    else:
        seconds = run_methods(root, out, methods, params, jobs=max(1, args.jobs))
    scores = {m: evaluate_root(root, out / m) for m in methods}
    moves = {m: moves_report(root, out / m) for m in methods}
    masks = {m: mask_source(m, params) for m in methods}
    (out / "scores.json").write_text(
        json.dumps(
            {
                "scores": scores,
                "seconds": seconds,
                "masks": masks,
                "moves": moves,
                "realism": args.realism,
                "seed": args.seed,
            },
            indent=1,
        )
    )
    n_gt = next(iter(scores.values()))["n_gt"] if scores else 0
    first = next(iter(scores.values())) if scores else {}
    n_pairs, n_quiet = first.get("n_rescans", args.pairs), first.get("nochange_pairs", 0)
    text = (
        f"{TIERS[args.realism]}. {n_pairs} pairs ({n_quiet} without change), seed {args.seed}, "
        f"{n_gt} ground-truth objects, "
        f"renderer {args.renderer}; IoU on vertex sets (and on a 10 cm voxel grid), recall pooled "
        f"over objects; a move is paired when both its places are found (IoU >= 0.25) and "
        f"name each other.\n\n"
        + table(scores, seconds, masks, moves)
        + "\n\nThe list a user gets (listed objects only; precision: the share of them matched to a "
        "real change at IoU >= 0.25):\n\n" + list_table(scores)
    )
    print(text)
    if args.readme:
        from headless.readme_blocks import write_between_markers

        write_between_markers(args.readme, args.marker, text)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except InputError as e:
        print(f"run_benchmark.py: {e}", file=sys.stderr)
        sys.exit(2)
