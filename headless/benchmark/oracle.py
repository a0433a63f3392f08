"""Ground-truth instance masks in place of a segmenter's: how far better masks could go.

A benchmark diagnostic, never a method: ``headless/tune.py --masks oracle`` gives every
supervoxel, in every image where the real segmenter labelled it, the ground-truth instance
most of its vertices belong to. The views, the pixels each view sees and which
supervoxels each view labels stay those of the real run; only *which supervoxels share a
mask* changes. Seeds, supervoxels, the optimiser and the objects stage are the method's
own, so the figures it gives are an upper bound on what better masks (e.g. SAM's) could
add to this pipeline, with everything else as it is.
"""

from __future__ import annotations

from pathlib import Path
from typing import List

import numpy as np

from addon.core.errors import InputError


def supervoxel_instances(sv_of_vertex: np.ndarray, vertex_instance: np.ndarray, n_supervoxels: int) -> np.ndarray:
    """The instance most of each supervoxel's vertices carry.

    Parameters
    ----------
    sv_of_vertex : (n,) int
        Supervoxel of every vertex (-1: none).
    vertex_instance : (n,) int
        Ground-truth instance id of every vertex (0 = unlabelled is an instance too: the
        unlabelled background is one region of its own).
    n_supervoxels : int

    Returns
    -------
    (n_supervoxels,) int64 instance ids; -1 for a supervoxel without vertices. Ties go to
    the smaller instance id.
    """
    sv = np.asarray(sv_of_vertex, dtype=np.int64)
    inst = np.asarray(vertex_instance, dtype=np.int64)
    if sv.shape != inst.shape:
        raise ValueError(f"sv_of_vertex {sv.shape} and vertex_instance {inst.shape} differ")
    ok = sv >= 0
    out = np.full(n_supervoxels, -1, dtype=np.int64)
    if not ok.any():
        return out
    pairs, counts = np.unique(np.stack([sv[ok], inst[ok]], 1), axis=0, return_counts=True)
    order = np.lexsort((pairs[:, 1], -counts, pairs[:, 0]))  # per sv: most, then smallest id
    pairs = pairs[order]
    first = np.r_[True, pairs[1:, 0] != pairs[:-1, 0]]
    out[pairs[first, 0]] = pairs[first, 1]
    return out


def oracle_labels(per_image: List[np.ndarray], sv_instance: np.ndarray) -> List[np.ndarray]:
    """Per image (S,) mask labels: where the real masks labelled a supervoxel (>= 0), its
    instance; elsewhere -1, as before."""
    return [np.where(np.asarray(lab) >= 0, sv_instance, -1) for lab in per_image]


def apply_oracle_masks(det, root, rescan_id: str) -> None:
    """Replace a finished Detection's mask labels (every kind, both scans) by the ground
    truth's instances read from the 3RScan root's label files."""
    from addon.core.io_3rscan import find_rescan

    from .evaluate import _read_labels

    root = Path(root)
    ref_id, _ = find_rescan(root, rescan_id)
    for k, (side, folder) in enumerate(zip(det.sides, (root / ref_id, root / rescan_id))):
        _, ids = _read_labels(folder)
        if len(ids) != side.scan.n_vertices:
            raise InputError(
                folder,
                f"its labels hold {len(ids)} vertices but the scan "
                f"{side.scan.n_vertices}: oracle masks need the same mesh",
            )
        sv_inst = supervoxel_instances(side.sv.labels, ids, side.sv.n)
        for kind in det.mask_labels:
            det.mask_labels[kind][k] = oracle_labels(det.mask_labels[kind][k], sv_inst)
