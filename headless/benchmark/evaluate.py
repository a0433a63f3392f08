"""Benchmark metrics for changed objects: Recall@k IoU and AP@0.25 (the paper's protocol).

Ground truth, per rescan listed in ``3RScan.json`` (from the two scans'
``labels.instances.annotated.v2.ply`` ``objectId`` and the rescan's entry):

* ``added``     (on the rescan): instances present in the rescan and absent from the
  reference, except ``nonrigid`` ones and id 0 (unlabelled);
* ``moved_new`` (on the rescan): each ``rigid`` record's ``instance_rescan``;
* ``removed``   (on the reference): each ``removed`` id;
* ``moved_old`` (on the reference): each ``rigid`` record's ``instance_reference``.

``nonrigid`` changes (doors, curtains) are not scored. A ground-truth object is the set
of its vertices on that scan; one without vertices there cannot be found and is skipped.

Predictions are the ``objects`` of ``changes.json`` (DESIGN.md §3): ``scan``,
``vertex_indices`` into that scan's vertex order, ``score``. Matching ignores the
predicted type (class-agnostic object discovery, as in the paper) but never crosses
scans: a prediction on the reference cannot match a ground-truth object on the rescan.

IoU, two ways:

* **vertex**: ``|P ∩ G| / |P ∪ G|`` on vertex index sets;
* **voxel** (the predecessor's public code): both sets' positions in the reference frame
  (rescan vertices mapped by the ``3RScan.json`` transform) on a 10 cm grid anchored at
  the reference origin; IoU of the occupied voxel sets.

Metrics (all in percent):

* ``Recall@k`` (k = 0.20, 0.25, 0.50): share of ground-truth objects whose best
  same-scan prediction has IoU > k, **pooled over all objects** of all rescans;
* ``AP@0.25``: every prediction of every rescan ranked by score (ties: rescan order,
  then id); a prediction is a true positive when some still unmatched ground-truth
  object on its rescan and scan has IoU >= 0.25 with it (it takes the best such one),
  else a false positive; all-point interpolated (VOC 2010+) area under precision/recall;
* the predecessor's **per-scan mean** ("Objects can move" code): ground-truth objects
  under 1000 points dropped, recall averaged per rescan, and a rescan with no ground
  truth left scores 1.0 (which inflates it; reported as a second line for comparison).

``evaluate_root(root, pred_dir)`` returns a dict with these keys (values NaN -> None when
undefined, e.g. no ground truth of a type):

``n_rescans``, ``n_gt``, ``n_pred``, ``n_gt_by_type`` {type: n},
``recall_vertex@0.20``, ``recall_vertex@0.25``, ``recall_vertex@0.50``,
``recall_voxel@0.20``, ``recall_voxel@0.25``, ``recall_voxel@0.50``,
``ap_vertex@0.25``, ``ap_voxel@0.25``,
``recall_vertex@0.25/<type>`` (and every other recall key with ``/added``, ``/removed``,
``/moved_old``, ``/moved_new``), ``ap_vertex@0.25/<scan>`` for ``reference``/``rescan``
predictions alone,
``scanmean_recall_vertex@k``, ``scanmean_recall_voxel@k`` for each k,
``scanmean_min_points`` (1000), ``scanmean_empty_rescans`` (rescans scored 1.0),
``objects`` (one dict per ground-truth object: rescan, scan, instance, type,
n_vertices, iou_vertex, iou_voxel, best_vertex, best_voxel = id of the best prediction),
``per_rescan`` (rescan, reference, n_gt, n_pred, recall_vertex@0.25, recall_voxel@0.25),
the list's own figures (:func:`list_metrics`: ``listed_per_pair``, ``list_precision@0.25``,
``list_recall_vertex@0.25``, ``nochange_pairs``, ``nochange_false_per_pair``,
``nochange_false_per_pair_all``, ``nochange_vertex_share``),
``missing_predictions`` (rescans without ``changes.json``: scored as no predictions),
``skipped`` (rescans whose scan folders are not under ``root``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from addon.core.errors import InputError
from addon.core.geometry import is_rigid, transform_points

THRESHOLDS = (0.20, 0.25, 0.50)
AP_THRESHOLD = 0.25
VOXEL = 0.10
SCANMEAN_MIN_POINTS = 1000
GT_TYPES = ("added", "removed", "moved_old", "moved_new")
LABELS_FILE = "labels.instances.annotated.v2.ply"
SCANS = ("reference", "rescan")


@dataclass
class GTObject:
    """A ground-truth changed object: ``vertices`` (k,) sorted int64 on ``scan``."""

    rescan: str
    scan: str
    instance: int
    type: str
    vertices: np.ndarray


@dataclass
class Prediction:
    """A predicted object: ``vertices`` (k,) sorted unique int64 on ``scan``."""

    rescan: str
    scan: str
    id: int
    score: float
    vertices: np.ndarray
    listed: bool = True


@dataclass
class PairTruth:
    """One rescan's ground truth and both scans' vertices in the reference frame.

    points : dict scan -> (n, 3) float64 metres (rescan already mapped by its transform)
    """

    rescan: str
    reference: str
    points: dict
    gt: list


# --------------------------------------------------------------------------- parsing


def _ids(records, key: str) -> list:
    """Instance ids from a list of ints or of records carrying ``key`` (both occur)."""
    out = []
    for r in records or []:
        v = r.get(key) if isinstance(r, dict) else r
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            out.append(int(v))
    return out


def ground_truth(entry: dict, reference_ids: np.ndarray, rescan_ids: np.ndarray, rescan: str) -> list:
    """The ground-truth objects of one rescan.

    Parameters
    ----------
    entry : the rescan's record in ``3RScan.json`` (``rigid``, ``removed``, ``nonrigid``)
    reference_ids, rescan_ids : (n,), (m,) int objectId per vertex of each scan

    Returns
    -------
    list of GTObject (objects without vertices on their scan left out)
    """
    reference_ids, rescan_ids = np.asarray(reference_ids), np.asarray(rescan_ids)
    rigid = [r for r in entry.get("rigid") or [] if isinstance(r, dict)]
    moved_ref = _ids(rigid, "instance_reference")
    moved_resc = _ids(rigid, "instance_rescan")
    removed = _ids(entry.get("removed"), "instance_reference")
    nonrigid = set(_ids(entry.get("nonrigid"), "instance_rescan")) | set(
        _ids(entry.get("nonrigid"), "instance_reference")
    )
    added = sorted(
        set(np.unique(rescan_ids).tolist()) - set(np.unique(reference_ids).tolist()) - set(moved_resc) - nonrigid - {0}
    )
    wanted = (
        [("rescan", i, "added") for i in added]
        + [("rescan", i, "moved_new") for i in moved_resc]
        + [("reference", i, "removed") for i in removed]
        + [("reference", i, "moved_old") for i in moved_ref]
    )
    out, seen = [], set()
    for scan, inst, typ in wanted:
        if (scan, inst) in seen:
            continue
        seen.add((scan, inst))
        v = np.flatnonzero((rescan_ids if scan == "rescan" else reference_ids) == inst)
        if len(v):
            out.append(GTObject(rescan, scan, int(inst), typ, v.astype(np.int64)))
    return out


def _to_reference(T: np.ndarray, rescan_points: np.ndarray, reference_points: np.ndarray) -> np.ndarray:
    """Map rescan points by ``T``. 3RScan's FAQ says the json translations are in mm,
    while its own tools apply them to metres: check numerically. Only a translation
    longer than any room (20 m) is a candidate for mm, and the reading that puts more
    rescan points inside the reference's bounding box (grown by 0.5 m) wins."""
    mapped = transform_points(T, rescan_points)
    if np.linalg.norm(T[:3, 3]) <= 20.0 or not len(rescan_points) or not len(reference_points):
        return mapped
    T_mm = T.copy()
    T_mm[:3, 3] /= 1000.0
    alt = transform_points(T_mm, rescan_points)
    lo, hi = reference_points.min(0) - 0.5, reference_points.max(0) + 0.5
    inside = lambda p: np.mean(np.all((p >= lo) & (p <= hi), axis=1))  # noqa: E731
    return alt if inside(alt) > inside(mapped) else mapped


def _read_labels(folder: Path):
    """(points (n, 3), objectId (n,)) of a scan folder's instance labels."""
    from addon.core.io_mesh import read_ply_properties

    path = folder / LABELS_FILE
    if not path.is_file():
        raise InputError(path, "missing (every scan of a 3RScan root needs its instance labels)")
    props = read_ply_properties(path)
    for k in ("x", "y", "z", "objectId"):
        if k not in props:
            raise InputError(path, f"has no vertex property '{k}'")
    pts = np.column_stack([props["x"], props["y"], props["z"]]).astype(np.float64)
    return pts, props["objectId"].astype(np.int64)


def load_predictions(path, rescan: str, n_vertices: dict) -> list:
    """The objects of a ``changes.json`` as Predictions.

    Parameters
    ----------
    path : the changes.json
    n_vertices : dict scan -> vertex count, to check ``vertex_indices``

    Raises
    ------
    InputError on malformed JSON, a bad ``scan`` name, a missing or out-of-range score,
    or vertex indices outside the scan.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(path, f"cannot read JSON ({e})") from None
    objects = data.get("objects") if isinstance(data, dict) else None
    if not isinstance(objects, list):
        raise InputError(path, "has no 'objects' list")
    out = []
    for k, o in enumerate(objects):
        name = f"object {o.get('id', k + 1) if isinstance(o, dict) else k + 1}"
        if not isinstance(o, dict) or o.get("scan") not in SCANS:
            raise InputError(path, f"{name}: 'scan' must be 'reference' or 'rescan'")
        score = o.get("score")
        if not isinstance(score, (int, float)) or not math.isfinite(score) or not 0 <= score <= 1:
            raise InputError(path, f"{name}: 'score' must be a number in [0, 1]")
        try:
            v = np.asarray(o.get("vertex_indices", []), dtype=np.int64).reshape(-1)
        except (TypeError, ValueError):
            raise InputError(path, f"{name}: 'vertex_indices' must be a list of integers") from None
        n = n_vertices[o["scan"]]
        if len(v) and (v.min() < 0 or v.max() >= n):
            raise InputError(
                path,
                f"{name}: vertex index {int(v.max() if v.max() >= n else v.min())} "
                f"outside the {o['scan']}'s {n} vertices",
            )
        listed = o.get("listed", True)
        if not isinstance(listed, bool):
            raise InputError(path, f"{name}: 'listed' must be true or false")
        out.append(Prediction(rescan, o["scan"], int(o.get("id", k + 1)), float(score), np.unique(v), listed))
    return out


# --------------------------------------------------------------------------- IoU


def vertex_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two sorted unique index arrays."""
    inter = len(np.intersect1d(a, b, assume_unique=True))
    union = len(a) + len(b) - inter
    return inter / union if union else 0.0


def voxel_keys(points: np.ndarray, voxel: float = VOXEL) -> np.ndarray:
    """(k,) sorted unique int64 keys of the ``voxel``-metre cells holding (n, 3) points."""
    ijk = np.floor(np.asarray(points, dtype=np.float64) / voxel).astype(np.int64) + (1 << 20)
    return np.unique((ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2])


def iou_matrices(pair: PairTruth, preds: list, voxel: float = VOXEL):
    """(G, P) vertex and voxel IoU of ``pair``'s ground truth against ``preds`` (0
    across scans)."""
    G, P = len(pair.gt), len(preds)
    iv, ix = np.zeros((G, P)), np.zeros((G, P))
    gkeys = [voxel_keys(pair.points[g.scan][g.vertices], voxel) for g in pair.gt]
    for j, p in enumerate(preds):
        if not len(p.vertices):
            continue
        pkeys = voxel_keys(pair.points[p.scan][p.vertices], voxel)
        for i, g in enumerate(pair.gt):
            if g.scan == p.scan:
                iv[i, j] = vertex_iou(g.vertices, p.vertices)
                ix[i, j] = vertex_iou(gkeys[i], pkeys)
    return iv, ix


# --------------------------------------------------------------------------- metrics


def average_precision(is_tp: np.ndarray, n_gt: int) -> float:
    """All-point interpolated AP (fraction) of a ranked list of TP/FP flags."""
    if n_gt == 0:
        return float("nan")
    tp = np.cumsum(np.asarray(is_tp, dtype=np.float64))
    if not len(tp):
        return 0.0
    recall = tp / n_gt
    precision = tp / np.arange(1, len(tp) + 1)
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]  # the precision envelope
    step = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[step + 1] - mrec[step]) * mpre[step + 1]))


def greedy_match(iou_blocks: list, score_blocks: list, thr: float = AP_THRESHOLD) -> np.ndarray:
    """TP flags of all predictions ranked by score (see the module docstring).

    Parameters
    ----------
    iou_blocks : list of (G_r, P_r) IoU arrays, one per rescan
    score_blocks : list of (P_r,) scores

    Returns
    -------
    (sum P_r,) bool, in ranked order
    """
    order = []
    for r, scores in enumerate(score_blocks):
        order += [(-float(s), r, j) for j, s in enumerate(scores)]
    order.sort()
    matched = [np.zeros(b.shape[0], bool) for b in iou_blocks]
    flags = np.zeros(len(order), bool)
    for k, (_, r, j) in enumerate(order):
        col = np.where(matched[r], -1.0, iou_blocks[r][:, j]) if iou_blocks[r].size else np.zeros(0)
        if col.size and col.max() >= thr:
            matched[r][int(np.argmax(col))] = True
            flags[k] = True
    return flags


def _pct(x) -> Optional[float]:
    return None if x is None or not np.isfinite(x) else round(100.0 * float(x), 4)


def evaluate(
    pairs: list, predictions: dict, thresholds=THRESHOLDS, voxel: float = VOXEL, min_points: int = SCANMEAN_MIN_POINTS
) -> dict:
    """Metrics over ``pairs`` (PairTruth) with ``predictions`` {rescan: [Prediction]}.

    Returns the dict described in the module docstring (without ``missing_predictions``
    and ``skipped``, which :func:`evaluate_root` adds).
    """
    best = {"vertex": [], "voxel": []}
    arg = {"vertex": [], "voxel": []}
    blocks = {"vertex": [], "voxel": []}
    scores, objects, per_rescan = [], [], []
    scanmean = {(m, k): [] for m in best for k in thresholds}
    empty = 0
    for pair in pairs:
        preds = predictions.get(pair.rescan, [])
        iv, ix = iou_matrices(pair, preds, voxel)
        scores.append(np.array([p.score for p in preds]))
        row = {"rescan": pair.rescan, "reference": pair.reference, "n_gt": len(pair.gt), "n_pred": len(preds)}
        for mode, M in (("vertex", iv), ("voxel", ix)):
            blocks[mode].append(M)
            b = M.max(1) if M.shape[1] else np.zeros(len(pair.gt))
            a = M.argmax(1) if M.shape[1] else np.full(len(pair.gt), -1)
            best[mode].append(b)
            arg[mode].append(a)
            row[f"recall_{mode}@0.25"] = _pct(np.mean(b > 0.25)) if len(b) else None
            big = np.array([len(g.vertices) >= min_points for g in pair.gt], bool)
            for k in thresholds:
                scanmean[(mode, k)].append(float(np.mean(b[big] > k)) if big.any() else 1.0)
        empty += not any(len(g.vertices) >= min_points for g in pair.gt)
        per_rescan.append(row)
        for i, g in enumerate(pair.gt):
            objects.append(
                {
                    "rescan": g.rescan,
                    "scan": g.scan,
                    "instance": g.instance,
                    "type": g.type,
                    "n_vertices": int(len(g.vertices)),
                    "iou_vertex": round(float(best["vertex"][-1][i]), 4),
                    "iou_voxel": round(float(best["voxel"][-1][i]), 4),
                    "best_vertex": int(preds[arg["vertex"][-1][i]].id) if preds and best["vertex"][-1][i] > 0 else None,
                    "best_voxel": int(preds[arg["voxel"][-1][i]].id) if preds and best["voxel"][-1][i] > 0 else None,
                }
            )

    types = np.array([o["type"] for o in objects])
    n_gt = len(objects)
    out = {
        "n_rescans": len(pairs),
        "n_gt": n_gt,
        "n_pred": int(sum(len(s) for s in scores)),
        "n_gt_by_type": {t: int(np.sum(types == t)) for t in GT_TYPES},
    }
    gt_scans = np.array([o["scan"] for o in objects])
    for mode in ("vertex", "voxel"):
        b = np.concatenate(best[mode]) if best[mode] else np.zeros(0)
        for k in thresholds:
            out[f"recall_{mode}@{k:.2f}"] = _pct(np.mean(b > k)) if n_gt else None
            for t in GT_TYPES:
                sel = types == t
                out[f"recall_{mode}@{k:.2f}/{t}"] = _pct(np.mean(b[sel] > k)) if sel.any() else None
        out[f"ap_{mode}@{AP_THRESHOLD:.2f}"] = _pct(average_precision(greedy_match(blocks[mode], scores), n_gt))
        # AP of one scan's predictions against that scan's ground truth alone.
        for scan in SCANS:
            sub_blocks, sub_scores = [], []
            for pair, M, s in zip(pairs, blocks[mode], scores):
                preds = predictions.get(pair.rescan, [])
                gi = [i for i, g in enumerate(pair.gt) if g.scan == scan]
                pj = [j for j, p in enumerate(preds) if p.scan == scan]
                sub_blocks.append(M[np.ix_(gi, pj)])
                sub_scores.append(s[pj] if len(pj) else np.zeros(0))
            n_scan = int(np.sum(gt_scans == scan))
            out[f"ap_{mode}@{AP_THRESHOLD:.2f}/{scan}"] = _pct(
                average_precision(greedy_match(sub_blocks, sub_scores), n_scan)
            )
        for k in thresholds:
            vals = scanmean[(mode, k)]
            out[f"scanmean_recall_{mode}@{k:.2f}"] = _pct(np.mean(vals)) if vals else None
    out["scanmean_min_points"] = min_points
    out["scanmean_empty_rescans"] = int(empty)
    out.update(list_metrics(pairs, predictions, blocks["vertex"]))
    out["objects"] = objects
    out["per_rescan"] = per_rescan
    return out


def list_metrics(pairs: list, predictions: dict, iou_blocks: list) -> dict:
    """What a user reads off the list the tool gives: the *listed* predictions only.

    Parameters
    ----------
    pairs : list of PairTruth
    predictions : {rescan: [Prediction]}
    iou_blocks : per pair, its (G, P) vertex IoU against all its predictions

    Returns
    -------
    dict, percentages and counts:
    ``listed_per_pair`` (listed predictions per rescan), ``list_precision@0.25`` (share of
    listed predictions matched, greedily by score, to a ground-truth object at vertex IoU
    >= 0.25), ``list_recall_vertex@0.25`` (share of ground-truth objects a listed
    prediction covers at IoU > 0.25), and over the rescans with no ground truth (no-change
    pairs, where every prediction is false): ``nochange_pairs``,
    ``nochange_false_per_pair`` (listed) and ``nochange_false_per_pair_all`` (every
    prediction), ``nochange_vertex_share`` (the largest share of a scan's vertices that
    listed predictions cover, over those pairs and both scans).
    """
    listed_blocks, listed_scores, best = [], [], []
    nochange, false_listed, false_all, share = 0, [], [], 0.0
    for pair, M in zip(pairs, iou_blocks):
        preds = predictions.get(pair.rescan, [])
        keep = [j for j, p in enumerate(preds) if p.listed]
        sub = M[:, keep] if M.size else np.zeros((len(pair.gt), len(keep)))
        listed_blocks.append(sub)
        listed_scores.append(np.array([preds[j].score for j in keep]))
        best.append(sub.max(1) if sub.shape[1] else np.zeros(len(pair.gt)))
        if not pair.gt:
            nochange += 1
            false_listed.append(len(keep))
            false_all.append(len(preds))
            for scan in SCANS:
                n = len(pair.points[scan])
                covered = np.unique(
                    np.concatenate(
                        [preds[j].vertices for j in keep if preds[j].scan == scan] or [np.zeros(0, np.int64)]
                    )
                )
                share = max(share, len(covered) / n if n else 0.0)
    n_listed = int(sum(len(s) for s in listed_scores))
    tp = greedy_match(listed_blocks, listed_scores) if n_listed else np.zeros(0, bool)
    b = np.concatenate(best) if best else np.zeros(0)
    return {
        "listed_per_pair": round(n_listed / len(pairs), 2) if pairs else None,
        f"list_precision@{AP_THRESHOLD:.2f}": _pct(tp.mean()) if n_listed else None,
        f"list_recall_vertex@{AP_THRESHOLD:.2f}": _pct(np.mean(b > AP_THRESHOLD)) if len(b) else None,
        "nochange_pairs": nochange,
        "nochange_false_per_pair": round(float(np.mean(false_listed)), 2) if nochange else None,
        "nochange_false_per_pair_all": round(float(np.mean(false_all)), 2) if nochange else None,
        "nochange_vertex_share": _pct(share) if nochange else None,
    }


# --------------------------------------------------------------------------- files


def evaluate_root(root, pred_dir, split: Optional[str] = None, rescans: Optional[list] = None) -> dict:
    """Evaluate ``pred_dir/<rescan_id>/changes.json`` against a 3RScan-layout ``root``.

    Parameters
    ----------
    root : folder with ``3RScan.json`` and one folder per scan
    pred_dir : folder with one ``<rescan_id>/changes.json`` per rescan
    split : only rescans of reference entries with this ``type`` (e.g. "validation");
        default all but "test" (which has no ground truth)
    rescans : only these rescan ids

    Returns
    -------
    dict (see the module docstring)
    """
    from addon.core.io_3rscan import column_major_transform, read_3rscan_index

    root, pred_dir = Path(root), Path(pred_dir)
    if not pred_dir.is_dir():
        raise InputError(pred_dir, "prediction folder not found")
    index = [(e["reference"], e.get("type"), s) for e in read_3rscan_index(root) for s in e.get("scans", [])]
    pairs, predictions, missing, skipped = [], {}, [], []
    ref_cache = {}
    for ref_id, typ, rec in index:
        rid = rec["reference"]
        if (split is not None and typ != split) or (split is None and typ == "test"):
            continue
        if rescans is not None and rid not in rescans:
            continue
        if not (root / rid).is_dir() or not (root / ref_id).is_dir():
            skipped.append(rid)
            continue
        if ref_id not in ref_cache:
            ref_cache = {ref_id: _read_labels(root / ref_id)}  # rescans of a reference are adjacent
        ref_pts, ref_ids = ref_cache[ref_id]
        resc_pts, resc_ids = _read_labels(root / rid)
        T = column_major_transform(rec.get("transform", np.eye(4).reshape(-1).tolist()))
        if not is_rigid(T, tol=1e-2):
            raise InputError(
                root / "3RScan.json", f"the transform of rescan {rid} is not rigid (expected 16 column-major numbers)"
            )
        points = {"reference": ref_pts, "rescan": _to_reference(T, resc_pts, ref_pts)}
        pairs.append(PairTruth(rid, ref_id, points, ground_truth(rec, ref_ids, resc_ids, rid)))
        changes = pred_dir / rid / "changes.json"
        if changes.is_file():
            predictions[rid] = load_predictions(changes, rid, {"reference": len(ref_pts), "rescan": len(resc_pts)})
        else:
            missing.append(rid)
    if rescans is not None:
        unknown = sorted(set(rescans) - {p.rescan for p in pairs} - set(skipped))
        if unknown:
            raise InputError(root / "3RScan.json", f"lists no rescan {unknown[0]}")
    if not pairs:
        raise InputError(root, "no rescan to evaluate (none listed, or their scan folders are missing)")
    out = evaluate(pairs, predictions)
    out["missing_predictions"] = missing
    out["skipped"] = skipped
    return out


def format_report(m: dict, per_object: bool = False) -> str:
    """The metrics as the few lines the CLI prints."""
    f = lambda x: "   -  " if x is None else f"{x:6.2f}"  # noqa: E731
    by = m["n_gt_by_type"]
    lines = [
        f"{m['n_rescans']} rescans, {m['n_gt']} ground-truth objects ("
        + ", ".join(f"{t} {by[t]}" for t in GT_TYPES)
        + f"), {m['n_pred']} predictions"
    ]
    for mode, name in (("vertex", "vertex sets  "), ("voxel", "10 cm voxels ")):
        lines.append(
            f"IoU on {name}  R@0.20 {f(m[f'recall_{mode}@0.20'])}  R@0.25 {f(m[f'recall_{mode}@0.25'])}"
            f"  R@0.50 {f(m[f'recall_{mode}@0.50'])}  AP@0.25 {f(m[f'ap_{mode}@0.25'])}"
            "   (pooled over objects)"
        )
    for mode in ("vertex", "voxel"):
        lines.append(
            f"  R@0.25 by type ({mode:6s}): " + "  ".join(f"{t} {f(m[f'recall_{mode}@0.25/{t}'])}" for t in GT_TYPES)
        )
    lines.append(
        f"per-scan mean as the predecessor (voxel IoU; GT objects under {m['scanmean_min_points']} "
        f"points dropped; {m['scanmean_empty_rescans']} of {m['n_rescans']} rescans have no GT left "
        f"and score 100): R@0.20 {f(m['scanmean_recall_voxel@0.20'])}  R@0.25 "
        f"{f(m['scanmean_recall_voxel@0.25'])}  R@0.50 {f(m['scanmean_recall_voxel@0.50'])}"
    )
    lines.append(
        f"the list (listed objects only): {m['listed_per_pair']} per pair, precision@0.25 "
        f"{f(m['list_precision@0.25'])}, R@0.25 {f(m['list_recall_vertex@0.25'])}"
    )
    if m["nochange_pairs"]:
        lines.append(
            f"{m['nochange_pairs']} no-change pairs: {m['nochange_false_per_pair']} false changes "
            f"listed per pair ({m['nochange_false_per_pair_all']} in all), covering at most "
            f"{f(m['nochange_vertex_share'])} % of a scan's vertices"
        )
    if m.get("missing_predictions"):
        lines.append(
            f"no changes.json for {len(m['missing_predictions'])} rescans (scored as no predictions): "
            + ", ".join(m["missing_predictions"][:5])
            + (" ..." if len(m["missing_predictions"]) > 5 else "")
        )
    if m.get("skipped"):
        lines.append(f"skipped {len(m['skipped'])} rescans whose scan folders are not under the root")
    if per_object:
        lines.append(
            "rescan                                scan       instance  type       vertices  IoU(vertex) IoU(voxel)"
        )
        for o in m["objects"]:
            lines.append(
                f"{o['rescan']:37s} {o['scan']:10s} {o['instance']:8d}  {o['type']:10s} "
                f"{o['n_vertices']:8d}  {o['iou_vertex']:10.3f} {o['iou_voxel']:10.3f}"
            )
    return "\n".join(lines)


# --------------------------------------------------------------------------- change types


def _rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def moves_report(root, pred_dir, iou: float = AP_THRESHOLD) -> dict:
    """How well detected objects are typed, and how well paired moves recover the motion.

    Every ground-truth object whose best prediction (vertex IoU) reaches ``iou`` counts
    for the type accuracy: the prediction's ``type`` must be ``moved`` for either place of a
    moved object, else ``added`` / ``removed``. A ground-truth move is *correctly paired*
    when the predictions matched to its old and new places name each other in ``match``;
    its errors are then the distance between where the predicted and the true motion take
    the old place's centroid (cm) and the angle of R_pred^T R_true (degrees). The true
    motion is the ``rigid`` record's ``transform`` (column-major; old -> new in the
    reference frame, as ``headless/synth.py`` writes it).

    Returns
    -------
    dict with ``type_accuracy`` (percent), ``n_typed``, ``confusion`` {gt type: {pred type:
    n}}, ``n_moves``, ``moves_paired`` (correctly paired count), ``translation_cm`` and
    ``rotation_deg`` (lists over the correctly paired moves).
    """
    import json

    from addon.core.io_3rscan import column_major_transform, read_3rscan_index

    root, pred_dir = Path(root), Path(pred_dir)
    m = evaluate_root(root, pred_dir)
    preds = {}
    for rid in {o["rescan"] for o in m["objects"]}:
        path = pred_dir / rid / "changes.json"
        if path.is_file():
            preds[rid] = {o["id"]: o for o in json.loads(path.read_text()).get("objects", [])}
    confusion, typed, correct = {}, 0, 0
    best = {}
    for o in m["objects"]:
        pid = o["best_vertex"]
        if pid is None or o["iou_vertex"] < iou:
            continue
        p = preds.get(o["rescan"], {}).get(pid)
        if p is None:
            continue
        want = "moved" if o["type"].startswith("moved") else o["type"]
        confusion.setdefault(o["type"], {}).setdefault(p["type"], 0)
        confusion[o["type"]][p["type"]] += 1
        typed += 1
        correct += p["type"] == want
        best[(o["rescan"], o["scan"], o["instance"])] = p
    n_moves, paired, t_err, r_err = 0, 0, [], []
    for entry in read_3rscan_index(root):
        for rec in entry.get("scans", []):
            rid = rec["reference"]
            if rid not in preds:
                continue
            ref_pts, ref_ids = _read_labels(root / entry["reference"])
            for r in rec.get("rigid") or []:
                n_moves += 1
                old = best.get((rid, "reference", r.get("instance_reference")))
                new = best.get((rid, "rescan", r.get("instance_rescan")))
                if not (
                    old
                    and new
                    and old.get("match") == new["id"]
                    and new.get("match") == old["id"]
                    and old.get("transform")
                ):
                    continue
                paired += 1
                T_true = column_major_transform(r["transform"])
                T_pred = np.asarray(old["transform"], float).reshape(4, 4)
                c = ref_pts[ref_ids == r["instance_reference"]].mean(axis=0)
                t_err.append(
                    100
                    * float(np.linalg.norm((T_pred[:3, :3] @ c + T_pred[:3, 3]) - (T_true[:3, :3] @ c + T_true[:3, 3])))
                )
                r_err.append(_rotation_deg(T_pred[:3, :3].T @ T_true[:3, :3]))
    return {
        "type_accuracy": _pct(correct / typed) if typed else None,
        "n_typed": typed,
        "confusion": confusion,
        "n_moves": n_moves,
        "moves_paired": paired,
        "translation_cm": t_err,
        "rotation_deg": r_err,
    }
