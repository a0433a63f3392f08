"""Fit the detections' confidence on tuning seeds: ``score`` becomes a probability.

A detection's ranking score (``addon/core/objects.py``) orders detections but is not the
chance that a detection is a real change. This fits, per method, a logistic regression
(scikit-learn's ``LogisticRegression`` on standardised features) from each detection's
evidence (``changes.json``'s ``evidence``, ``addon/core/evidence.py``; the ranking score
and whether the detection is one place of a paired move join them) to whether it is real:
its vertex IoU with a ground-truth changed object of its scan is at least 0.25 (the
benchmark's matching threshold). The coefficients are written as data
(``addon/core/data/confidence.json``, read by ``addon/core/confidence.py``), never code.

Before the final fit, each run is predicted by a model fitted on the other runs (leave one
run out) and that held-out reliability is printed: it is what the report seeds can expect.

The logistic model's probabilities are then re-calibrated by isotonic regression
(scikit-learn's ``IsotonicRegression``) fitted on those held-out predictions: on the
tuning seeds the held-out logistic was under-confident between 0.4 and 0.8 and
over-confident above 0.9, and a monotone map fixes that without reordering detections.
The map's breakpoints ship with the coefficients.

The operating point is chosen on the same tuning seeds (:func:`operating_point`): the
lowest threshold at which the no-change pairs and the list's precision are well inside
the issue's targets. ``--set-default`` makes it the run's default ``min_confidence``
(``confidence.json``'s ``min_confidence``).

Only tuning seeds go in. Usage::

    .venv/bin/python headless/calibrate.py --method sam-depth \\
        --runs out/bench_sensor_seed0:out/bench_sensor_seed0_run ... [--write]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from addon.core.confidence import DATA_PATH, FEATURE_NAMES, feature_matrix  # noqa: E402
from headless.benchmark.pooled import load_run  # noqa: E402

#: The operating point's conditions on the pooled tuning pairs (see :func:`operating_point`).
MAX_FALSE_PER_NOCHANGE = 0.5
MIN_LIST_PRECISION = 70.0
#: IoU at which a detection counts as a real change (the benchmark's matching threshold).
REAL_IOU = 0.25
#: Inverse L2 regularisation of the logistic fit (scikit-learn's default).
C_DEFAULT = 1.0


def with_confidence(pieces: list, confidence: dict, threshold: float) -> list:
    """Copies of ``pieces`` (pooled.PairPieces) scored by ``confidence`` {rescan: (P,)} and
    listed at ``threshold``."""
    import dataclasses

    return [dataclasses.replace(p, scores=confidence[p.rescan], listed=confidence[p.rescan] >= threshold)
            for p in pieces]


def operating_point(pieces: list, confidence: dict) -> tuple:
    """The lowest threshold (steps of 0.05) at which the pooled tuning pairs hold at most
    :data:`MAX_FALSE_PER_NOCHANGE` listed false changes per no-change pair and the list's
    precision reaches :data:`MIN_LIST_PRECISION` (each half-way or more inside the issue's
    targets of 1 and 60 %, a margin for seeds it did not see); the lowest threshold keeps
    the most recall. Returns (threshold, rows of (threshold, pooled.figures)); threshold
    None when no step meets both."""
    from headless.benchmark.pooled import figures

    rows, best = [], None
    for t in np.round(np.arange(0.0, 0.96, 0.05), 2):
        m = figures(with_confidence(pieces, confidence, float(t)))
        rows.append((float(t), m))
        quiet = not m["nochange_pairs"] or m["nochange_false_per_pair"] <= MAX_FALSE_PER_NOCHANGE
        if best is None and quiet and m["list_precision"] >= MIN_LIST_PRECISION:
            best = float(t)
    return best, rows


def fit(objects: list, labels: np.ndarray, C: float = 1.0) -> dict:
    """The standardised logistic model of ``labels`` from ``objects``' features."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.preprocessing import StandardScaler

    X = feature_matrix(objects)
    scaler = StandardScaler().fit(X)
    model = LogisticRegression(C=C, max_iter=5000).fit(scaler.transform(X), labels)
    return {"mean": scaler.mean_.tolist(), "scale": scaler.scale_.tolist(),
            "coef": model.coef_[0].tolist(), "intercept": float(model.intercept_[0])}


def isotonic_map(p: np.ndarray, y: np.ndarray) -> dict:
    """{"x", "y"}: the breakpoints of the isotonic regression of ``y`` on held-out
    probabilities ``p`` (applied by linear interpolation, clipped at the ends)."""
    from sklearn.isotonic import IsotonicRegression

    iso = IsotonicRegression(out_of_bounds="clip", y_min=0.0, y_max=1.0).fit(p, y.astype(np.float64))
    return {"x": [float(v) for v in iso.X_thresholds_], "y": [float(v) for v in iso.y_thresholds_]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--method", required=True)
    ap.add_argument("--runs", nargs="+", required=True, metavar="ROOT:PRED_DIR",
                    help="tuning-seed benchmark roots and the folder holding <method>/<rescan>/changes.json")
    ap.add_argument("--C", type=float, default=C_DEFAULT, help="inverse regularisation strength")
    ap.add_argument("--write", action="store_true", help=f"write the model into {DATA_PATH}")
    ap.add_argument("--set-default", action="store_true",
                    help="also make this method's operating point the default min_confidence")
    args = ap.parse_args(argv)

    from addon.core.confidence import probability
    from headless.benchmark.pooled import pair_pieces, reliability

    runs, pieces, objects = [], [], {}
    for run in args.runs:
        root, pred = run.split(":")
        p, pr, ob = load_run(Path(root), Path(pred) / args.method)
        runs.append(sorted(ob))
        pieces += pair_pieces(p, pr)
        objects.update(ob)
    real = {pc.rescan: pc.real for pc in pieces}
    order = sorted(objects)
    X = [o for r in order for o in objects[r]]
    y = np.concatenate([real[r] for r in order]) if order else np.zeros(0, bool)
    # Held-out calibration first: each run predicted by a model fitted on the others.
    if len(runs) > 1:
        held = {}
        for k, rids in enumerate(runs):
            train = [r for j, rr in enumerate(runs) if j != k for r in rr]
            yt = np.concatenate([real[r] for r in train])
            if yt.all() or not yt.any():
                continue
            m = fit([o for r in train for o in objects[r]], yt, args.C)
            held.update({r: np.array([probability(m, o) for o in objects[r]]) for r in rids})
        if len(held) == len(order):
            print("held-out (leave one run out) reliability of the logistic model: "
                  "bin | detections | mean confidence | share real")
            for lo, hi, n, mp, obs in reliability(with_confidence(pieces, held, 0.0)):
                print(f"{lo:.1f}-{hi:.1f} | {n} | {mp:.3f} | {obs:.3f}")
    model = fit(X, y, args.C)
    if len(runs) > 1 and len(held) == len(order):
        model["isotonic"] = isotonic_map(np.concatenate([held[r] for r in order]), y)
    confidence = {r: np.array([probability(model, o) for o in objects[r]]) for r in order}
    print(f"{args.method}: {len(y)} detections in {len(pieces)} tuning pairs, {int(y.sum())} real")
    print("in-sample reliability: bin | detections | mean confidence | share real")
    for lo, hi, n, mp, obs in reliability(with_confidence(pieces, confidence, 0.0)):
        print(f"{lo:.1f}-{hi:.1f} | {n} | {mp:.3f} | {obs:.3f}")
    threshold, rows = operating_point(pieces, confidence)
    print("threshold | listed per pair | list precision | list R@0.25 | R@0.25 | AP@0.25 | "
          "false per no-change pair | their cover %")
    for t, m in rows:
        print(f"{t:.2f} | {m['listed_per_pair']:.1f} | {m['list_precision']:.1f} | {m['list_recall@0.25']:.1f} | "
              f"{m['recall@0.25']:.1f} | {m['ap@0.25']:.1f} | {m['nochange_false_per_pair']:.2f} | "
              f"{m['nochange_cover']:.2f}")
    if threshold is None:
        print("no threshold meets the operating point's conditions; nothing is written")
        return 1
    print(f"operating point: min_confidence {threshold:.2f}")
    for name, w in sorted(zip(FEATURE_NAMES, model["coef"]), key=lambda t: -abs(t[1])):
        print(f"  {name}: {w:+.3f}")
    if args.write:
        current = json.loads(DATA_PATH.read_text()) if DATA_PATH.is_file() else {}
        current.setdefault("version", 2)
        current.setdefault("methods", {})
        current["methods"][args.method] = dict(
            model, features=list(FEATURE_NAMES), C=args.C, operating_point=threshold,
            fitted_on=[r.split(":")[0] for r in args.runs], n_detections=int(len(y)), n_real=int(y.sum()))
        if args.set_default:
            current["min_confidence"] = threshold
            current["min_confidence_from"] = args.method
        DATA_PATH.parent.mkdir(parents=True, exist_ok=True)
        DATA_PATH.write_text(json.dumps(current, indent=1) + "\n")
        print(f"written: {DATA_PATH}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
