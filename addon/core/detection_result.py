"""What a detection run returns: changed objects and per-vertex labels of both scans.

:meth:`DetectionResult.to_json` produces the binding ``changes.json`` contract
(DESIGN.md §3).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

SCANS = ("reference", "rescan")
TYPES = ("added", "removed", "moved")


@dataclass
class ChangeObject:
    """One changed object, on one scan.

    Attributes
    ----------
    id : int
        1-based id, unique within a run.
    scan : {"reference", "rescan"}
        The scan whose vertices hold it (added / moved-to live in the rescan; removed /
        moved-from in the reference).
    type : {"added", "removed", "moved"}
    vertex_indices : (k,) int64
        Indices into that scan's input vertex order, sorted.
    score : float
        Confidence in [0, 1], used to rank detections (AP).
    bbox_min, bbox_max, centroid : (3,) float64
        In the reference frame, metres.
    match : int or None
        For a moved object paired across scans: the id of its other place.
    transform : (4, 4) float64 or None
        For a paired moved object: old place -> new place (reference frame).
    evidence : dict or None
        What the pipeline measured on it (:data:`addon.core.evidence.FEATURES`), for the
        confidence; ``changes.json`` carries it as ``evidence``.
    listed : bool
        False when its confidence is below the run's ``min_confidence``: kept in
        ``changes.json``, left out of the default outputs (:meth:`DetectionResult.listed_only`).
    """

    id: int
    scan: str
    type: str
    vertex_indices: np.ndarray
    score: float
    bbox_min: np.ndarray
    bbox_max: np.ndarray
    centroid: np.ndarray
    match: Optional[int] = None
    transform: Optional[np.ndarray] = None
    evidence: Optional[dict] = None
    listed: bool = True

    def to_json(self) -> dict:
        d = {
            "id": int(self.id),
            "scan": self.scan,
            "type": self.type,
            "vertex_indices": [int(i) for i in self.vertex_indices],
            "n_vertices": int(len(self.vertex_indices)),
            "bbox_min": [float(x) for x in self.bbox_min],
            "bbox_max": [float(x) for x in self.bbox_max],
            "centroid": [float(x) for x in self.centroid],
            "score": float(self.score),
            "listed": bool(self.listed),
        }
        if self.match is not None:
            d["match"] = int(self.match)
        if self.transform is not None:
            d["transform"] = [float(x) for x in np.asarray(self.transform).reshape(-1)]
        if self.evidence is not None:
            d["evidence"] = {k: round(float(v), 6) for k, v in self.evidence.items()}
        return d


@dataclass
class DetectionResult:
    """Changed objects plus per-vertex labels of both scans.

    Attributes
    ----------
    reference_id, rescan_id : str
    objects : list of ChangeObject
    labels : dict scan -> (n,) int32
        Change id per vertex of that scan, -1 where unchanged.
    scores : dict scan -> (n,) float32
        Per-vertex change score in [0, 1] (0 where unchanged).
    params : dict
        Every parameter of the run (method, segmenter, thresholds ...), JSON-ready.
    timings : dict
        Seconds per stage.
    """

    reference_id: str
    rescan_id: str
    objects: list
    labels: dict
    scores: dict
    params: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)

    def listed_only(self) -> "DetectionResult":
        """This result without its unlisted objects (a copy): their vertices unchanged in
        ``labels`` (-1) and ``scores`` (0), a moved object whose other place is unlisted
        left unpaired. What the default outputs show: collections, attributes, GLBs, report."""
        keep = {o.id for o in self.objects if o.listed}
        if len(keep) == len(self.objects):
            return self
        from dataclasses import replace

        objects = []
        for o in self.objects:
            if o.id in keep:
                objects.append(
                    o
                    if o.match is None or o.match in keep
                    else replace(o, match=None, transform=None, type="added" if o.scan == "rescan" else "removed")
                )
        labels, scores = {}, {}
        for scan, lab in self.labels.items():
            hidden = (lab >= 0) & ~np.isin(lab, list(keep))
            labels[scan] = np.where(hidden, -1, lab).astype(lab.dtype)
            scores[scan] = np.where(hidden, 0, self.scores[scan]).astype(self.scores[scan].dtype)
        return replace(self, objects=objects, labels=labels, scores=scores)

    def with_threshold(self, threshold: float) -> "DetectionResult":
        """This result (a copy) with each object listed exactly when its confidence
        reaches ``threshold`` (``score >= threshold``); everything else, pairs included, as
        it is (:meth:`listed_only` unpairs what the threshold splits)."""
        from dataclasses import replace

        return replace(self, objects=[replace(o, listed=bool(o.score >= threshold)) for o in self.objects])

    def listed_at(self, threshold: float) -> "DetectionResult":
        """What the outputs would show at ``threshold``: :meth:`with_threshold` then
        :meth:`listed_only` (the add-on's confidence slider)."""
        return self.with_threshold(threshold).listed_only()

    def to_json(self) -> dict:
        return {
            "version": 1,
            "reference": self.reference_id,
            "rescan": self.rescan_id,
            "objects": [o.to_json() for o in self.objects],
            "params": self.params,
            "timings": {k: round(float(v), 4) for k, v in self.timings.items()},
        }
