"""The benchmark's headline: methods pooled over report seeds, with 95 % bootstrap intervals.

Reads the runs ``run_benchmark.py`` made (``ROOT:OUT``: a benchmark set and the folder of
its ``<method>/<rescan>/changes.json``), pools their pairs per method
(``headless/benchmark/pooled.py``) and prints, or writes between README markers, one table
of the list a user gets (at each run's own ``listed`` flags, i.e. the default operating
point) and the unthresholded R@0.25 and AP@0.25, each with the 2.5-97.5 % bootstrap
interval over pairs, then the reliability table of the calibrated methods.

Usage::

    .venv/bin/python headless/pool_seeds.py --runs out/a:out/a_run out/b:out/b_run ... \\
        [--methods sam-depth,c2c] [--readme README.md --marker benchmark-headline]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from addon.core.errors import InputError  # noqa: E402


def _cell(value, interval, digits=1) -> str:
    if value is None or not math.isfinite(value):
        return "-"
    if not interval:
        return f"{value:.{digits}f}"
    return f"{value:.{digits}f} [{interval[0]:.{digits}f}, {interval[1]:.{digits}f}]"


def pooled_text(runs: list, methods: list, resamples: int) -> str:
    """The headline block for ``runs`` [(root, out)] and ``methods``."""
    from addon.core.confidence import model_for
    from headless.benchmark.pooled import bootstrap, figures, load_run, pair_pieces, reliability

    head = (
        "| method | listed per pair | precision of the list | R@0.25 of the list | "
        "false changes per no-change pair | vertices they cover (largest, %) | R@0.25 | R@0.50 | "
        "AP@0.25 | AP@0.25 by the ranking score |"
    )
    rows = [head, "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    calibrated, counts = [], None
    for m in methods:
        pieces, ranked = [], []
        for root, out in runs:
            pairs, preds, objects = load_run(root, Path(out) / m)
            if not pairs:
                raise InputError(Path(out) / m, "holds no changes.json of this benchmark set")
            pieces += pair_pieces(pairs, preds)
            # The same detections ranked as before the confidence (its evidence's rank_score).
            ranked += [
                dataclasses.replace(
                    pc,
                    scores=np.array(
                        [o.get("evidence", {}).get("rank_score", o["score"]) for o in objects[pc.rescan]], np.float64
                    ),
                )
                for pc in pieces[len(ranked) :]
            ]
        f, ci = figures(pieces), bootstrap(pieces, resamples)
        fr, cir = figures(ranked), bootstrap(ranked, resamples)
        counts = (f["pairs"], f["nochange_pairs"], f["n_gt"])
        rows.append(
            f"| {m} | {_cell(f['listed_per_pair'], ci['listed_per_pair'])} | "
            f"{_cell(f['list_precision'], ci['list_precision'])} | "
            f"{_cell(f['list_recall@0.25'], ci['list_recall@0.25'])} | "
            f"{_cell(f['nochange_false_per_pair'], ci['nochange_false_per_pair'], 2)} | "
            f"{_cell(f['nochange_cover'], None, 2)} | "
            f"{_cell(f['recall@0.25'], ci['recall@0.25'])} | {_cell(f['recall@0.50'], ci['recall@0.50'])} | "
            f"{_cell(f['ap@0.25'], ci['ap@0.25'])} | "
            f"{_cell(fr['ap@0.25'], cir['ap@0.25'])} |"
        )
        if model_for(m) is not None:
            calibrated.append((m, reliability(pieces)))
    names = ", ".join(f"{Path(r).name}" for r, _ in runs)
    text = (
        f"Pooled over {len(runs)} report runs ({names}): {counts[0]} pairs, {counts[1]} of them "
        f"without change, {counts[2]} ground-truth objects. Each figure with its 95 % bootstrap "
        f"interval over pairs ({resamples} resamples). The list is what the default outputs "
        f"show (objects at or above the default min_confidence); R@0.25 and AP@0.25 score every "
        f"detection, ranked by its confidence, and the last column ranks the same detections by "
        f"the score they had before the confidence (its evidence's rank_score).\n\n" + "\n".join(rows)
    )
    for m, rel in calibrated:
        text += (
            f"\n\nReliability of {m}'s confidence (every detection; real = vertex IoU >= 0.25 with "
            "a ground-truth change):\n\n| confidence | detections | mean confidence | share real |\n"
            "|---|---:|---:|---:|\n"
        )
        text += "\n".join(f"| {lo:.1f}-{hi:.1f} | {n} | {mp:.2f} | {obs:.2f} |" for lo, hi, n, mp, obs in rel)
    return text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--runs",
        nargs="+",
        required=True,
        metavar="ROOT:OUT",
        help="report-seed benchmark sets and their run_benchmark.py --out folders",
    )
    ap.add_argument("--methods", default="sam-depth,seeds,c2c")
    ap.add_argument("--resamples", type=int, default=1000)
    ap.add_argument("--readme", default="", help="file to write the block into")
    ap.add_argument("--marker", default="benchmark-headline")
    args = ap.parse_args(argv)
    runs = []
    for r in args.runs:
        if r.count(":") != 1:
            raise InputError(None, f"--runs takes ROOT:OUT, not {r!r}")
        runs.append(tuple(Path(x) for x in r.split(":")))
    text = pooled_text(runs, [m for m in args.methods.split(",") if m], args.resamples)
    print(text)
    if args.readme:
        from headless.readme_blocks import write_between_markers

        write_between_markers(args.readme, args.marker, text)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except InputError as e:
        print(f"pool_seeds.py: {e}", file=sys.stderr)
        sys.exit(2)
