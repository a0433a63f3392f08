"""Fit the detections' confidence on tuning seeds: ``score`` becomes a probability.

A detection's ranking score (``addon/core/objects.py``) orders detections but is not the
chance that a detection is a real change. This fits, per method, a logistic regression
(scikit-learn's ``LogisticRegression`` on standardised features) from each detection's
evidence (``changes.json``'s ``evidence``, ``addon/core/evidence.py``; the ranking score
and whether the detection is one place of a paired move join them) to whether it is real:
its vertex IoU with a ground-truth changed object of its scan is at least 0.25 (the
benchmark's matching threshold). The coefficients are written as data
(``addon/core/data/confidence.json``, read by ``addon/core/confidence.py``), never code.

The model is chosen by leave-one-run-out (each tuning run predicted by a model fitted on
the others): the regularisation ``C`` (:data:`C_CHOICES`) and whether the logistic
probabilities are re-calibrated by isotonic regression (scikit-learn's
``IsotonicRegression`` on the other runs' own held-out predictions; its breakpoints then
ship with the coefficients), by the lowest held-out log loss. The table of every choice,
with its held-out AP@0.25 and reliability, is printed: it is what unseen seeds can expect.

The operating point is chosen on the same tuning seeds (:func:`operating_point`), from
the chosen model's held-out predictions: the lowest threshold at which the no-change
pairs and the list's precision are well inside the issue's targets. ``--set-default``
makes it the run's default ``min_confidence`` (``confidence.json``'s ``min_confidence``).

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
#: Inverse L2 regularisation strengths tried for the logistic fit (1.0: scikit-learn's default).
C_CHOICES = (0.03, 0.1, 0.3, 1.0)


def with_confidence(pieces: list, confidence: dict, threshold: float) -> list:
    """Copies of ``pieces`` (pooled.PairPieces) scored by ``confidence`` {rescan: (P,)} and
    listed at ``threshold``."""
    import dataclasses

    return [
        dataclasses.replace(p, scores=confidence[p.rescan], listed=confidence[p.rescan] >= threshold) for p in pieces
    ]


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
    return {
        "mean": scaler.mean_.tolist(),
        "scale": scaler.scale_.tolist(),
        "coef": model.coef_[0].tolist(),
        "intercept": float(model.intercept_[0]),
    }


def isotonic_map(p: np.ndarray, y: np.ndarray) -> dict:
    """{"x", "y"}: the breakpoints of the isotonic regression of ``y`` on held-out
    probabilities ``p`` (applied by linear interpolation, clipped at the ends)."""
    from sklearn.isotonic import IsotonicRegression

    iso = IsotonicRegression(out_of_bounds="clip", y_min=0.0, y_max=1.0).fit(p, y.astype(np.float64))
    return {"x": [float(v) for v in iso.X_thresholds_], "y": [float(v) for v in iso.y_thresholds_]}


def held_out(runs: list, objects: dict, real: dict, C: float, isotonic: bool) -> dict:
    """{rescan: (P,) confidence}: each run predicted by a model fitted on the other runs
    (with ``isotonic``, its isotonic map fitted on the other runs' own held-out
    predictions, one level further in)."""
    from addon.core.confidence import probability

    out = {}
    for k, rids in enumerate(runs):
        rest = [rr for j, rr in enumerate(runs) if j != k]
        model = fit_runs(rest, objects, real, C, isotonic)
        out.update({r: np.array([probability(model, o) for o in objects[r]]) for r in rids})
    return out


def fit_runs(runs: list, objects: dict, real: dict, C: float, isotonic: bool) -> dict:
    """The model fitted on ``runs`` (lists of rescan ids), with an isotonic map of its
    leave-one-run-out predictions when ``isotonic``."""
    order = [r for rr in runs for r in rr]
    y = np.concatenate([real[r] for r in order])
    model = fit([o for r in order for o in objects[r]], y, C)
    if isotonic and len(runs) > 1:
        inner = held_out(runs, objects, real, C, False)
        model["isotonic"] = isotonic_map(np.concatenate([inner[r] for r in order]), y)
    return model


def log_loss(p: np.ndarray, y: np.ndarray) -> float:
    p = np.clip(p, 1e-6, 1 - 1e-6)
    return float(-np.mean(y * np.log(p) + (1 - y) * np.log(1 - p)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--method", required=True)
    ap.add_argument(
        "--runs",
        nargs="+",
        required=True,
        metavar="ROOT:PRED_DIR",
        help="tuning-seed benchmark roots and the folder holding <method>/<rescan>/changes.json",
    )
    ap.add_argument("--write", action="store_true", help=f"write the model into {DATA_PATH}")
    ap.add_argument(
        "--set-default", action="store_true", help="also make this method's operating point the default min_confidence"
    )
    args = ap.parse_args(argv)

    from addon.core.confidence import probability
    from headless.benchmark.pooled import figures, pair_pieces, reliability

    runs, pieces, objects = [], [], {}
    for run in args.runs:
        root, pred = run.split(":")
        p, pr, ob = load_run(Path(root), Path(pred) / args.method)
        runs.append(sorted(ob))
        pieces += pair_pieces(p, pr)
        objects.update(ob)
    if len(runs) < 2:
        print("calibrate.py: the model is chosen by leave-one-run-out: give at least two runs", file=sys.stderr)
        return 2
    real = {pc.rescan: pc.real for pc in pieces}
    order = sorted(objects)
    y = np.concatenate([real[r] for r in order])
    print(f"{args.method}: {len(y)} detections in {len(pieces)} tuning pairs, {int(y.sum())} real")
    # The model: the regularisation and whether to re-calibrate, by held-out log loss.
    print("leave-one-run-out: C | isotonic | log loss | AP@0.25 | reliability (mean confidence / share real / n)")
    best = None
    for C in C_CHOICES:
        for iso in (False, True):
            held = held_out(runs, objects, real, C, iso)
            p = np.concatenate([held[r] for r in order])
            scored = with_confidence(pieces, held, 0.0)
            ll = log_loss(p, y)
            rel = " ".join(f"{mp:.2f}/{obs:.2f}/{n}" for _, _, n, mp, obs in reliability(scored))
            print(f"{C} | {iso} | {ll:.4f} | {figures(scored)['ap@0.25']:.1f} | {rel}")
            if best is None or ll < best[0]:
                best = (ll, C, iso, held)
    _, C, iso, held = best
    print(f"chosen: C {C}, isotonic {iso}")
    model = fit_runs(runs, objects, real, C, iso)
    confidence = {r: np.array([probability(model, o) for o in objects[r]]) for r in order}
    print("in-sample reliability: bin | detections | mean confidence | share real")
    for lo, hi, n, mp, obs in reliability(with_confidence(pieces, confidence, 0.0)):
        print(f"{lo:.1f}-{hi:.1f} | {n} | {mp:.3f} | {obs:.3f}")
    # The operating point from the held-out predictions: what a seed the model did not see
    # gets (the in-sample list is cleaner than any new seed's).
    threshold, rows = operating_point(pieces, held)
    print(
        "held-out: threshold | listed per pair | list precision | list R@0.25 | R@0.25 | AP@0.25 | "
        "false per no-change pair | their cover %"
    )
    for t, m in rows:
        print(
            f"{t:.2f} | {m['listed_per_pair']:.1f} | {m['list_precision']:.1f} | {m['list_recall@0.25']:.1f} | "
            f"{m['recall@0.25']:.1f} | {m['ap@0.25']:.1f} | {m['nochange_false_per_pair']:.2f} | "
            f"{m['nochange_cover']:.2f}"
        )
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
            model,
            features=list(FEATURE_NAMES),
            C=C,
            operating_point=threshold,
            fitted_on=[r.split(":")[0] for r in args.runs],
            n_detections=int(len(y)),
            n_real=int(y.sum()),
        )
        if args.set_default:
            current["min_confidence"] = threshold
            current["min_confidence_from"] = args.method
        DATA_PATH.parent.mkdir(parents=True, exist_ok=True)
        DATA_PATH.write_text(json.dumps(current, indent=1) + "\n")
        print(f"written: {DATA_PATH}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
