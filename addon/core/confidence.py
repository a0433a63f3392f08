"""A detection's confidence: the estimated probability that it is a real change (issue 24).

A logistic model of the detection's evidence (``addon/core/evidence.py``) and its ranking
score, re-calibrated by an isotonic map, fitted per method on the benchmark's
tuning seeds by ``headless/calibrate.py`` and shipped as data in
``addon/core/data/confidence.json`` (``{"version": 2, "min_confidence", "methods":
{method: {"mean", "scale", "coef", "intercept", "isotonic": {"x", "y"}, "features", "operating_point",
"fitted_on", ...}}}``). A method without a fitted model keeps its ranking score and lists
every detection.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import numpy as np

DATA_PATH = Path(__file__).resolve().parent / "data" / "confidence.json"


def _data() -> dict:
    return json.loads(DATA_PATH.read_text()) if DATA_PATH.is_file() else {}


#: The default operating point: detections less likely than this to be real are not
#: listed. Chosen on the tuning seeds by ``headless/calibrate.py --set-default`` and read
#: from the data file (0: list everything, when there is none).
MIN_CONFIDENCE = float(_data().get("min_confidence", 0.0))
#: The model's inputs, in order (see :func:`features`).
FEATURE_NAMES = (
    "log_vertices",
    "log_voxels",
    "log_extent",
    "log_thickness",
    "log_other_distance",
    "seed_share",
    "vote_share",
    "log_seen_views",
    "border_share",
    "long_edge_share",
    "mask_agreement",
    "has_masks",
    "rank_score",
)


def features(obj: dict) -> list:
    """The model's inputs (:data:`FEATURE_NAMES`) from one ``changes.json`` object dict
    (its ``evidence``, with the ``rank_score``). Whether the object was paired is not an
    input: only places confident on their own are paired (``pipeline``)."""
    e = obj["evidence"]
    has_masks = e["mask_agreement"] >= 0
    return [
        math.log1p(e["n_vertices"]),
        math.log1p(e["voxels"]),
        math.log(e["extent_m"] + 0.01),
        math.log(e["thickness_m"] + 0.005),
        math.log(e["other_distance_m"] + 0.005),
        e["seed_share"],
        e["vote_share"],
        math.log1p(e["seen_views"]),
        e["border_share"],
        e["long_edge_share"],
        e["mask_agreement"] if has_masks else 0.0,
        float(has_masks),
        float(e["rank_score"] if "rank_score" in e else obj["score"]),
    ]


def feature_matrix(objects: list) -> np.ndarray:
    """(n, len(FEATURE_NAMES)) float64 of :func:`features` per object."""
    return np.array([features(o) for o in objects], np.float64).reshape(-1, len(FEATURE_NAMES))


def probability(model: dict, obj: dict) -> float:
    """The model's probability in [0, 1] that ``obj`` is a real change."""
    x = (np.asarray(features(obj)) - np.asarray(model["mean"])) / np.asarray(model["scale"])
    z = float(np.dot(model["coef"], x) + model["intercept"])
    p = 1.0 / (1.0 + math.exp(-z)) if z > -700 else 0.0
    if "isotonic" in model:  # the monotone re-calibration fitted on held-out predictions
        p = float(np.interp(p, model["isotonic"]["x"], model["isotonic"]["y"]))
    return p


@functools.lru_cache(maxsize=1)
def _models() -> dict:
    models = _data().get("methods", {})
    for name, m in models.items():
        if m.get("features", list(FEATURE_NAMES)) != list(FEATURE_NAMES):
            raise RuntimeError(
                f"{DATA_PATH}: the {name} model was fitted on other features; refit it with headless/calibrate.py"
            )
    return models


def model_for(method: str) -> "dict | None":
    """The fitted model of ``method`` (None when none was fitted)."""
    return _models().get(method)


def calibrate(objects: list, method: str, min_confidence: float = MIN_CONFIDENCE) -> None:
    """Each object's score (of ``objects``, ChangeObjects) becomes its confidence: the
    fitted probability that it is a real change; it is listed when that reaches
    ``min_confidence``. A method without a fitted model keeps its ranking scores."""
    model = model_for(method)
    if model is None:
        return
    for o in objects:
        o.score = probability(model, {"evidence": o.evidence, "type": o.type})
        o.listed = o.score >= min_confidence
