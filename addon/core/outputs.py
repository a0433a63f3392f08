"""Writing a run's results to disk (ARCHITECTURE §3), atomically.

Everything goes into a temporary sibling folder first; only when every file is complete is
it renamed onto ``out_dir``. A crash or Ctrl-C leaves either the previous results or
nothing, never a half-written folder.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from .errors import InputError
from .result import ChangeObject, DetectionResult
from .scan import Scan

# Colours by change type (RGB in [0, 1]); unchanged vertices keep a dimmed grey of their own.
TYPE_COLORS = {
    "added": (0.10, 0.75, 0.20),
    "removed": (0.90, 0.15, 0.15),
    "moved": (0.15, 0.45, 0.95),
}


@contextlib.contextmanager
def atomic_dir(out_dir):
    """Yield a temporary folder that replaces ``out_dir`` when the block succeeds.

    On any exception (including KeyboardInterrupt) the temporary folder is removed and
    ``out_dir`` is left as it was.
    """
    out_dir = Path(out_dir)
    parent = out_dir.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=parent))
    except OSError as e:
        raise InputError(parent, f"cannot write the output folder ({e.strerror or e})") from None
    try:
        yield tmp
        old = None
        if out_dir.exists():
            old = parent / f".{out_dir.name}.old-{os.getpid()}"
            os.replace(out_dir, old)
        os.replace(tmp, out_dir)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_json_atomic(path, data) -> None:
    """Write ``data`` as JSON to ``path`` through a temp file and ``os.replace``."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def change_colors(base_colors: np.ndarray, labels: np.ndarray, types: dict) -> np.ndarray:
    """Per-vertex colours: the type colour on changed vertices, dimmed grey elsewhere.

    Parameters
    ----------
    base_colors : (n, 3) float in [0, 1]
    labels : (n,) int change id per vertex, -1 = unchanged
    types : dict change id -> type name

    Returns
    -------
    (n, 3) float32 in [0, 1]
    """
    grey = base_colors.mean(axis=1, keepdims=True) * 0.6 + 0.2
    out = np.repeat(grey, 3, axis=1).astype(np.float32)
    for cid, typ in types.items():
        out[labels == cid] = TYPE_COLORS[typ]
    return out


def write_outputs(out_dir, reference: Scan, rescan: Scan, result: DetectionResult,
                  rescan_to_own=None, report_writer=None) -> Path:
    """Write changes.json, the labelled PLYs, one GLB per object and report.png.

    Parameters
    ----------
    out_dir : path
        Final folder; replaced atomically.
    reference, rescan : Scan
        The scans the result indexes, both in the reference frame.
    result : DetectionResult
    rescan_to_own : (4, 4) or None
        Maps the (reference-frame) rescan back to its own frame for ``rescan_labels.ply``,
        so that file overlays the user's rescan mesh.
    report_writer : callable(path, reference, rescan, result) or None
        Draws ``report.png``; the default is the bpy-free top-view drawing.
    """
    from .io_mesh import write_ply
    from .report import draw_report

    types = {o.id: o.type for o in result.objects}
    with atomic_dir(out_dir) as tmp:
        write_json_atomic(tmp / "changes.json", result.to_json())
        for name, scan in (("reference", reference), ("rescan", rescan)):
            verts = scan.vertices
            if name == "rescan" and rescan_to_own is not None:
                from .geometry import transform_points

                verts = transform_points(rescan_to_own, verts)
            labels = result.labels[name].astype(np.int32)
            write_ply(tmp / f"{name}_labels.ply", verts, scan.faces,
                      change_colors(scan.colors, labels, types),
                      vertex_properties={"change_id": labels})
        (tmp / "objects").mkdir()
        by_scan = {"reference": reference, "rescan": rescan}
        for obj in result.objects:
            write_object_glb(tmp / "objects" / f"{obj.id}_{obj.type}.glb",
                             by_scan[obj.scan], obj, result.scores[obj.scan])
        (report_writer or draw_report)(tmp / "report.png", reference, rescan, result)
    return Path(out_dir)


def cut_submesh(scan: Scan, vertex_indices: np.ndarray):
    """The part of ``scan`` spanned by ``vertex_indices``.

    Returns
    -------
    vertices (k, 3), faces (f, 3) re-indexed into the k vertices (faces whose three corners
    are all selected), colors (k, 3). Vertex ``i`` of the result is
    ``scan.vertices[vertex_indices[i]]``.
    """
    idx = np.asarray(vertex_indices, dtype=np.int64)
    remap = np.full(scan.n_vertices, -1, dtype=np.int64)
    remap[idx] = np.arange(len(idx))
    f = remap[scan.faces]
    f = f[(f >= 0).all(axis=1)]
    return scan.vertices[idx], f, scan.colors[idx]


def object_glb(scan: Scan, change: ChangeObject, scores: np.ndarray) -> "GlbObject":
    """The :class:`~.gltf.GlbObject` of ``change``, cut from ``scan`` (``scores``: the
    scan's (n,) per-vertex scores)."""
    from .colors import srgb_to_linear
    from .gltf import GlbObject, change_extras

    idx = np.asarray(change.vertex_indices, dtype=np.int64)
    v, f, c = cut_submesh(scan, idx)
    return GlbObject(name=f"{change.id:03d}_{change.type}", vertices=v, faces=f,
                     colors=srgb_to_linear(c), change_id=change.id,
                     scores=np.asarray(scores)[idx], scan_index=idx,
                     extras=change_extras(change.to_json()))


def write_object_glb(path, scan: Scan, change: ChangeObject, scores: np.ndarray) -> None:
    """One changed object as a GLB (the format of :mod:`.gltf`, as the add-on writes it)."""
    from .gltf import write_glb

    write_glb(path, [object_glb(scan, change, scores)])
