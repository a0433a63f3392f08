"""Why was this flagged, and why was that lost? Per-region explanations of a run.

:func:`explain_run` takes a finished :class:`~addon.core.pipeline.Detection` and one of
its methods and describes, per region of one scan:

* every output object ("changed"), and
* every cluster of seed vertices (10 cm grid) that no output object covers ("lost":
  render-and-compare saw a change there, the optimisation dropped it),

with what decided its fate:

* ``seed_pixels_per_view``: per render view, how many of its pixels were seed pixels
  (depth difference beyond the threshold, comparable, not on a depth edge) showing the
  region, and how many of its pixels the view showed at all;
* ``seeded_vertices``, ``unseen_seed_vertices`` (seeds dropped because the other scan's
  cameras never looked there), and the region's own seed share;
* ``components``: the optimiser's components holding the region's supervoxels, each with
  its size (supervoxels, vertices), its node-weighted seed share against the decision
  threshold, and whether it was called changed;
* ``joining_masks``: for the largest component, the masks that joined the region to the
  rest of it: per (image, mask label), how many same-mask edges cross the region's
  boundary inside that component and how many supervoxels that mask covers in all.

:func:`explain_region` does the same for any vertex set (e.g. a ground-truth object).
Everything is plain JSON-ready Python. No bpy.
"""

from __future__ import annotations

import numpy as np

from .seeds import depth_edges


def _seed_pixels(det, side_name: str):
    """Per view: (H, W) bool seed pixels of ``side_name`` and (H, W) comparable pixels."""
    ref, res = det.sides
    thr = det.info.get("seed_threshold_m", det.params.seed_threshold)
    out = []
    for zr, zs in zip(ref.depth, res.depth):
        zr = np.asarray(zr, dtype=np.float64)
        zs = np.asarray(zs, dtype=np.float64)
        both = np.isfinite(zr) & np.isfinite(zs)
        comparable = both & ~(depth_edges(zr) | depth_edges(zs))
        with np.errstate(invalid="ignore"):
            d = zr - zs
            seed = comparable & ((d > thr) if side_name == "rescan" else (d < -thr))
        out.append((seed, comparable))
    return out


def explain_region(det, method: str, side_name: str, vertices, _pixels=None, max_masks: int = 8) -> dict:
    """Explain one vertex set of one scan under ``method`` (see the module docstring).

    Parameters
    ----------
    det : Detection
        A finished run (``det.steps()`` exhausted) that computed ``method``.
    method : str
        One of the run's methods other than ``c2c``.
    side_name : "reference" or "rescan"
    vertices : (k,) int
        Vertex indices of the region in that scan.
    """
    side = {s.name: s for s in det.sides}[side_name]
    idx = np.unique(np.asarray(vertices, dtype=np.int64))
    in_region = np.zeros(side.scan.n_vertices, dtype=bool)
    in_region[idx] = True
    out = {
        "scan": side_name,
        "vertices": int(len(idx)),
        "seeded_vertices": int(side.seed[idx].sum()),
        "seed_share_vertices": float(side.seed[idx].mean()) if len(idx) else 0.0,
    }
    if side.seed_unseen is not None:
        out["unseen_seed_vertices"] = int(in_region[side.seed_unseen].sum())
    if len(idx):
        pts = side.scan.vertices[idx]
        out["bbox_min"] = pts.min(0).round(3).tolist()
        out["bbox_max"] = pts.max(0).round(3).tolist()

    pixels = _pixels if _pixels is not None else _seed_pixels(det, side_name)
    per_view = []
    for k, (seed, comparable) in enumerate(pixels):
        pv = side.pixel_vertex[k]
        shows = (pv >= 0) & in_region[np.maximum(pv, 0)]
        n_show = int(shows.sum())
        if n_show:
            per_view.append(
                {
                    "view": k,
                    "pixels": n_show,
                    "comparable": int((shows & comparable).sum()),
                    "seed_pixels": int((shows & seed).sum()),
                }
            )
    out["seed_pixels_per_view"] = per_view

    opt = det.optimisations.get(method, {}).get(side_name)
    if opt is None:  # seeds-only or c2c: no optimiser
        return out
    labels = side.sv.labels
    sv = np.unique(labels[idx])
    comp = opt.component
    comps = []
    sizes_sv = np.bincount(comp, minlength=int(comp.max()) + 1)
    sizes_v = np.bincount(comp[labels], minlength=len(sizes_sv))
    for c in np.unique(comp[sv]):
        members = np.flatnonzero(comp == c)
        comps.append(
            {
                "component": int(c),
                "region_supervoxels": int(np.isin(sv, members).sum()),
                "supervoxels": int(sizes_sv[c]),
                "vertices": int(sizes_v[c]),
                "seed_share": round(float(opt.seed_share[members[0]]), 4),
                "changed": bool(opt.seed_share[members[0]] >= det.params.min_seed_share - 1e-12),
            }
        )
    comps.sort(key=lambda d: -d["region_supervoxels"])
    out["components"] = comps
    out["min_seed_share"] = det.params.min_seed_share
    # Changed supervoxels of the region by cause: their component's seed share reached
    # the threshold, they are seeds kept although it did not (keep_seeds), or changed
    # supervoxels enclose them and the masks hold them there (fill_enclaves).
    by_share = opt.seed_share[sv] >= det.params.min_seed_share - 1e-12
    enclosed = opt.enclosed[sv] if opt.enclosed is not None else np.zeros(len(sv), bool)
    out["changed_supervoxels_by_share"] = int((opt.changed[sv] & by_share).sum())
    out["changed_supervoxels_kept_seeds"] = int((opt.changed[sv] & ~by_share & ~enclosed).sum())
    out["changed_supervoxels_enclosed"] = int(enclosed.sum())

    # Masks that tied the region to the rest of its main component.
    masks = det.mask_labels_for(method, side_name)
    if comps and masks:
        main = comps[0]["component"]
        region_sv = np.zeros(side.sv.n, dtype=bool)
        region_sv[sv] = True
        e = np.asarray(side.sv.edges, dtype=np.int64)
        cross = (region_sv[e[:, 0]] != region_sv[e[:, 1]]) & (comp[e[:, 0]] == main) & (comp[e[:, 1]] == main)
        e = e[cross]
        joins = []
        for k, lab in enumerate(masks):
            a, b = lab[e[:, 0]], lab[e[:, 1]]
            same = (a == b) & (a >= 0)
            if not same.any():
                continue
            for m, n in zip(*np.unique(a[same], return_counts=True)):
                joins.append(
                    {
                        "image": k,
                        "mask": int(m),
                        "boundary_edges": int(n),
                        "mask_supervoxels": int((lab == m).sum()),
                        "mask_supervoxels_in_region": int(((lab == m) & region_sv).sum()),
                    }
                )
        joins.sort(key=lambda d: -d["boundary_edges"])
        out["boundary_edges_in_component"] = int(len(e))
        out["joining_masks"] = joins[:max_masks]
    return out


def _clusters(points: np.ndarray, voxel: float):
    from .objects import connected_objects

    return connected_objects(points, voxel=voxel, min_points=1)


def explain_run(det, method: str, min_lost_vertices: int = 20) -> dict:
    """Explanations of every changed object and every lost seed cluster of ``method``.

    Returns
    -------
    dict with ``method``, ``seed_threshold_m``, ``info`` (the run's notes) and
    ``regions``: a list of :func:`explain_region` dicts, each with ``kind`` ("changed"
    with the object's ``id``/``type``/``score``, or "lost") .
    """
    result = det.results[method]
    regions = []
    for side in det.sides:
        pixels = _seed_pixels(det, side.name)
        covered = np.zeros(side.scan.n_vertices, dtype=bool)
        for o in result.objects:
            if o.scan != side.name:
                continue
            covered[o.vertex_indices] = True
            r = explain_region(det, method, side.name, o.vertex_indices, _pixels=pixels)
            r.update(kind="changed", id=o.id, type=o.type, score=round(float(o.score), 4))
            if o.match is not None:
                r["match"] = int(o.match)
            regions.append(r)
        lost = np.flatnonzero(side.seed & ~covered)
        for comp in _clusters(side.scan.vertices[lost], det.params.voxel):
            if len(comp) < min_lost_vertices:
                continue
            r = explain_region(det, method, side.name, lost[comp], _pixels=pixels)
            r.update(kind="lost")
            regions.append(r)
    return {
        "method": method,
        "seed_threshold_m": det.info.get("seed_threshold_m"),
        "info": {k: det.info[k] for k in ("seed_vertices", "seeds_dropped_unseen", "views") if k in det.info},
        "regions": regions,
    }
