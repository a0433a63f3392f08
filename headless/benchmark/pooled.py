"""Benchmark figures pooled over several seeds, with 95 % bootstrap intervals (issue 24).

Every figure of the headline (R@0.25, AP@0.25, the list's precision and recall, false
changes per no-change pair, the share of a scan they cover) is a function of per-pair
pieces: each pair's (G, P) vertex-IoU block, its predictions' scores and ``listed`` flags.
:func:`pair_pieces` computes those once; :func:`figures` pools any multiset of pairs;
:func:`bootstrap` resamples the pairs (a pair is the unit that is independent: objects of
one room share its scans) and reports the 2.5 / 97.5 percentiles.

:func:`reliability` is the calibration table: predicted confidence in bins against the
observed share of detections that are real (best vertex IoU with a ground-truth object
of their scan at least 0.25, the matching threshold).

Pure numpy; no bpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .evaluate import AP_THRESHOLD, SCANS, average_precision, greedy_match, iou_matrices

#: Reliability bins (predicted confidence).
BINS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
#: A reliability row holds at least this many detections (sparser bins are merged).
MIN_BIN = 20
#: Bootstrap resamples.
RESAMPLES = 1000


@dataclass
class PairPieces:
    """One pair's share of every pooled figure.

    iou : (G, P) vertex IoU of ground-truth objects and predictions
    scores : (P,) float; listed : (P,) bool
    real : (P,) bool, best IoU with a ground-truth object >= AP_THRESHOLD
    vertices : [(scan, (k,) int64 vertex indices)] per prediction
    n_vertices : {scan: vertex count}
    """

    rescan: str
    iou: np.ndarray
    scores: np.ndarray
    listed: np.ndarray
    real: np.ndarray
    vertices: list
    n_vertices: dict

    def cover(self) -> float:
        """The largest share of a scan's vertices its listed predictions cover."""
        best = 0.0
        for scan, n in self.n_vertices.items():
            keep = [v for (sc, v), ok in zip(self.vertices, self.listed) if ok and sc == scan]
            if n and keep:
                best = max(best, len(np.unique(np.concatenate(keep))) / n)
        return best


def load_run(root, pred_dir) -> tuple:
    """Ground truth and detections of one benchmark run.

    Parameters
    ----------
    root : a benchmark set (3RScan layout with ``3RScan.json``)
    pred_dir : one method's predictions, ``<rescan>/changes.json``

    Returns
    -------
    pairs : [PairTruth] of the rescans that have predictions
    predictions : {rescan: [Prediction]}
    objects : {rescan: [object dicts of changes.json]}, in the Predictions' order
    """
    import json
    from pathlib import Path

    from addon.core.io_3rscan import column_major_transform, read_3rscan_index

    from .evaluate import PairTruth, _read_labels, _to_reference, ground_truth, load_predictions

    root, pred_dir = Path(root), Path(pred_dir)
    pairs, predictions, objects = [], {}, {}
    for entry in read_3rscan_index(root):
        ref_id = entry["reference"]
        ref_pts, ref_ids = _read_labels(root / ref_id)
        for rec in entry.get("scans", []):
            rid = rec["reference"]
            changes = pred_dir / rid / "changes.json"
            if not changes.is_file():
                continue
            resc_pts, resc_ids = _read_labels(root / rid)
            T = column_major_transform(rec.get("transform", np.eye(4).reshape(-1).tolist()))
            pairs.append(
                PairTruth(
                    rid,
                    ref_id,
                    {"reference": ref_pts, "rescan": _to_reference(T, resc_pts, ref_pts)},
                    ground_truth(rec, ref_ids, resc_ids, rid),
                )
            )
            objects[rid] = json.loads(changes.read_text())["objects"]
            predictions[rid] = load_predictions(changes, rid, {"reference": len(ref_pts), "rescan": len(resc_pts)})
    return pairs, predictions, objects


def pair_pieces(pairs: list, predictions: dict) -> list:
    """[PairPieces] of ``pairs`` (evaluate.PairTruth) and ``predictions`` {rescan: [Prediction]}."""
    out = []
    for pair in pairs:
        preds = predictions.get(pair.rescan, [])
        iv, _ = iou_matrices(pair, preds)
        iv = iv if iv.size else np.zeros((len(pair.gt), len(preds)))
        listed = np.array([p.listed for p in preds], bool)
        out.append(
            PairPieces(
                pair.rescan,
                iv,
                np.array([p.score for p in preds], np.float64),
                listed,
                (iv.max(0) >= AP_THRESHOLD) if iv.shape[0] else np.zeros(len(preds), bool),
                [(p.scan, np.asarray(p.vertices)) for p in preds],
                {scan: len(pair.points[scan]) for scan in SCANS},
            )
        )
    return out


def figures(pieces: list) -> dict:
    """Pooled figures (percent, per pair) of ``pieces``: ``recall@0.25``, ``recall@0.50``, ``ap@0.25``,
    ``listed_per_pair``, ``list_precision``, ``list_recall@0.25``, ``nochange_pairs``,
    ``nochange_false_per_pair``, ``nochange_cover`` (the largest share of a scan's vertices
    the listed false changes of one no-change pair cover, percent)."""
    n_gt = sum(p.iou.shape[0] for p in pieces)
    best = np.concatenate(
        [p.iou.max(1) if p.iou.shape[1] else np.zeros(p.iou.shape[0]) for p in pieces] or [np.zeros(0)]
    )
    lbest = np.concatenate(
        [p.iou[:, p.listed].max(1) if p.listed.any() else np.zeros(p.iou.shape[0]) for p in pieces] or [np.zeros(0)]
    )
    tp = greedy_match([p.iou for p in pieces], [p.scores for p in pieces])
    ltp = greedy_match([p.iou[:, p.listed] for p in pieces], [p.scores[p.listed] for p in pieces])
    n_listed = int(sum(p.listed.sum() for p in pieces))
    nochange = [p for p in pieces if p.iou.shape[0] == 0]
    pct = lambda x: 100.0 * float(x)  # noqa: E731
    return {
        "pairs": len(pieces),
        "n_gt": n_gt,
        "recall@0.25": pct(np.mean(best > AP_THRESHOLD)) if n_gt else float("nan"),
        "recall@0.50": pct(np.mean(best > 0.5)) if n_gt else float("nan"),
        "ap@0.25": pct(average_precision(tp, n_gt)) if n_gt else float("nan"),
        "listed_per_pair": n_listed / len(pieces) if pieces else float("nan"),
        "list_precision": pct(ltp.mean()) if n_listed else float("nan"),
        "list_recall@0.25": pct(np.mean(lbest > AP_THRESHOLD)) if n_gt else float("nan"),
        "nochange_pairs": len(nochange),
        "nochange_false_per_pair": float(np.mean([p.listed.sum() for p in nochange])) if nochange else float("nan"),
        "nochange_cover": pct(max(p.cover() for p in nochange)) if nochange else float("nan"),
    }


def bootstrap(pieces: list, resamples: int = RESAMPLES, seed: int = 0) -> dict:
    """{figure: (low, high)}: 2.5 and 97.5 percentiles of :func:`figures` over ``resamples``
    resamplings of the pairs with replacement (changed and no-change pairs resampled
    separately, so every resample keeps both kinds)."""
    rng = np.random.default_rng(seed)
    groups = [[p for p in pieces if p.iou.shape[0]], [p for p in pieces if not p.iou.shape[0]]]
    draws = []
    for _ in range(resamples):
        sample = [g[i] for g in groups if g for i in rng.integers(0, len(g), len(g))]
        draws.append(figures(sample))
    out = {}
    for key in draws[0]:
        vals = np.array([d[key] for d in draws], np.float64)
        vals = vals[np.isfinite(vals)]
        out[key] = (float(np.percentile(vals, 2.5)), float(np.percentile(vals, 97.5))) if len(vals) else None
    return out


def reliability(pieces: list, bins=BINS, min_count: int = MIN_BIN) -> list:
    """Rows (lo, hi, detections, mean confidence, observed share real) per confidence bin,
    over every prediction (listed or not). A bin holding fewer than ``min_count``
    detections is merged with the next one (the last with the one before), so no row's
    share rests on a handful of detections; empty bins are left out."""
    s = np.concatenate([p.scores for p in pieces] or [np.zeros(0)])
    r = np.concatenate([p.real for p in pieces] or [np.zeros(0, bool)])
    groups, cur = [], None  # [lo, hi, mask] rows; cur: a row still too short
    for lo, hi in zip(bins[:-1], bins[1:]):
        sel = (s >= lo) & ((s < hi) if hi < bins[-1] else (s <= hi))
        if cur is None and not sel.any():
            continue
        cur = [lo, hi, sel] if cur is None else [cur[0], hi, cur[2] | sel]
        if cur[2].sum() >= min_count:
            groups.append(cur)
            cur = None
    if cur is not None:  # the short end joins the row before it
        if groups:
            groups[-1] = [groups[-1][0], cur[1], groups[-1][2] | cur[2]]
        else:
            groups.append(cur)
    return [(lo, hi, int(m.sum()), float(s[m].mean()), float(r[m].mean())) for lo, hi, m in groups]
