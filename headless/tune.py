"""Parameter sweeps on a benchmark set, computing the shared stages only once per pair.

``python headless/tune.py --root out/bench0 --methods sam-color,sam-depth \\
    --grid lam=0.05,0.15,0.3 min_seed_share=0.1,0.2``

Renders, seeds, supervoxels and masks do not depend on the swept parameters (those of the
optimisation and the objects), so each pair runs them once; every grid point then re-runs
only the optimisation and object extraction, and is evaluated with the benchmark's
evaluator. Tune on one seed (0) and report on another (1): see ``headless/run_benchmark.py``.

``--prepared FILE`` keeps the prepared runs (renders, seeds, supervoxels, masks) in a
pickle and reuses them on the next call with the same root, renderer and source code of
``addon/`` and a subset of its methods: the ablations on one seed (``docs/ablations.md``)
share one preparation.

``--masks oracle`` replaces the segmenter's masks by the ground truth's instances
(``headless/benchmark/oracle.py``): what perfect masks would give, all else as it is.
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import os
import pickle
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from addon.blender import register_renderers  # noqa: E402
from addon.core.pipeline import Detection, DetectParams  # noqa: E402

SWEEPABLE = (
    "lam",
    "min_seed_share",
    "mask_weight",
    "unary_seed",
    "voxel",
    "min_vertices",
    "photo_gamma",
    "pair_moves",
    "keep_seeds",
    "split_by_masks",
    "split_min_supervoxels",
    "split_concave_deg",
    "split_min_standing",
    "split_score",
    "refine_cut",
    "trim_share",
    "enclave_max_supervoxels",
)


def parse_grid(items):
    grid = {}
    defaults = DetectParams()
    for item in items:
        name, _, values = item.partition("=")
        if name not in SWEEPABLE:
            raise SystemExit(f"{name} cannot be swept (only {', '.join(SWEEPABLE)})")
        cast = type(getattr(defaults, name))
        grid[name] = [cast(v) if cast is not bool else v.lower() in ("1", "true") for v in values.split(",")]
    return grid


def _quiet(msg: str) -> None:
    """The runs' log (module level, so that prepared runs can be pickled)."""


def _code_stamp() -> str:
    """Hash of the pipeline's source (``addon/``): runs prepared by other code are not reused."""
    h = hashlib.sha256()
    for f in sorted((ROOT / "addon").rglob("*.py")):
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def prepare_runs(root, methods, renderer: str, cache: str = "") -> dict:
    """{rescan id: Detection} with every shared stage run, from ``cache`` when it matches."""
    from addon.core.io_3rscan import list_rescans, load_3rscan_pair

    key = {"root": str(Path(root).resolve()), "renderer": renderer, "code": _code_stamp()}
    if cache and Path(cache).is_file():
        with open(cache, "rb") as f:
            saved = pickle.load(f)
        if saved.get("key") == key and set(methods) <= set(saved.get("methods", ())):
            print(f"prepared runs read from {cache}", file=sys.stderr, flush=True)
            return saved["runs"]
    runs = {}
    for rid in list_rescans(root):
        pair = load_3rscan_pair(root, rid)
        run = Detection(pair.reference, pair.rescan, DetectParams(renderer=renderer), methods=methods, log=_quiet)
        for _ in run.steps():
            pass
        run.segmenter = None  # rebuilt on demand; not needed to re-run the optimisation
        runs[rid] = run
        print(f"prepared {rid}", file=sys.stderr, flush=True)
    if cache:
        tmp = Path(str(cache) + ".tmp")
        with open(tmp, "wb") as f:
            pickle.dump({"key": key, "methods": list(methods), "runs": runs}, f, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, cache)
    return runs


def main(argv=None) -> int:
    register_renderers()
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", required=True)
    ap.add_argument("--methods", default="sam-color,sam-depth")
    ap.add_argument("--grid", nargs="*", default=[])
    ap.add_argument("--renderer", default="embree")
    ap.add_argument("--readme", default="", help="Markdown file to write the table into (docs/ablations.md)")
    ap.add_argument("--marker", default="ablation", help="block name in that file (<!-- NAME:start -->)")
    ap.add_argument(
        "--masks",
        choices=("segmenter", "oracle"),
        default="segmenter",
        help="oracle: ground-truth instances replace the segmenter's masks "
        "(a diagnostic upper bound, headless/benchmark/oracle.py)",
    )
    ap.add_argument("--prepared", default="", help="pickle to keep the prepared runs in and reuse (module docstring)")
    args = ap.parse_args(argv)

    from addon.core.output_folder import write_json_atomic
    from headless.benchmark.evaluate import evaluate_root

    methods = args.methods.split(",")
    grid = parse_grid(args.grid)
    runs = prepare_runs(args.root, methods, args.renderer, args.prepared)
    if args.masks == "oracle":
        from headless.benchmark.oracle import apply_oracle_masks

        for rid, run in runs.items():
            apply_oracle_masks(run, args.root, rid)
    names = list(grid)
    cols = ["method", "R@0.20", "R@0.25", "R@0.50", "AP@0.25", "R@0.25 vox"]
    lines = ["| " + " | ".join(names + cols) + " |", "|" + "---|" * len(names) + "---|" + "---:|" * (len(cols) - 1)]
    print("\n".join(lines), flush=True)
    for values in itertools.product(*(grid[n] for n in names)):
        with tempfile.TemporaryDirectory() as tmp:
            for rid, run in runs.items():
                for n, v in zip(names, values):
                    setattr(run.params, n, v)
                for m in methods:
                    run.changed(m)
                    res = run.objects()
                    d = Path(tmp) / m / rid
                    d.mkdir(parents=True)
                    write_json_atomic(d / "changes.json", res.to_json())
            for m in methods:
                s = evaluate_root(args.root, Path(tmp) / m)
                n_gt = s["n_gt"]
                lines.append(
                    "| "
                    + " | ".join(
                        [str(v) for v in values]
                        + [m]
                        + [
                            f"{s[k]:.1f}"
                            for k in (
                                "recall_vertex@0.20",
                                "recall_vertex@0.25",
                                "recall_vertex@0.50",
                                "ap_vertex@0.25",
                                "recall_voxel@0.25",
                            )
                        ]
                    )
                    + " |"
                )
                print(lines[-1], flush=True)
    if args.readme:
        from headless.readme_blocks import write_between_markers

        grid_arg = f" --grid {' '.join(args.grid)}" if args.grid else ""
        masks_arg = " --masks oracle" if args.masks == "oracle" else ""
        head = (
            f"`headless/tune.py --root {args.root} --methods {args.methods}{grid_arg}"
            f"{masks_arg}`: {len(runs)} pairs, {n_gt} ground-truth objects, "
            f"renderer {args.renderer}, every other parameter at its default."
        )
        write_between_markers(args.readme, args.marker, head + "\n\n" + "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
