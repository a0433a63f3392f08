"""A picture a person reads at a glance: both scans from above, changes coloured by type.

bpy-free (numpy + OpenCV): points are splatted into a top view with a z-buffer, so it
works in any Python. The Blender add-on has its own Cycles-rendered variant.
"""

from __future__ import annotations

import cv2
import numpy as np

from .detection_result import DetectionResult
from .output_folder import TYPE_COLORS, change_colors
from .scan import Scan


def top_view(vertices: np.ndarray, colors: np.ndarray, bounds, px_per_m: float, size):
    """Orthographic top view of coloured points.

    Parameters
    ----------
    vertices : (n, 3) metres, reference frame
    colors : (n, 3) float in [0, 1]
    bounds : ((xmin, ymin), (xmax, ymax)) of the picture, metres
    px_per_m : float
    size : (height, width) pixels

    Returns
    -------
    (height, width, 3) uint8 BGR image (white background).
    """
    h, w = size
    img = np.full((h, w, 3), 255, dtype=np.uint8)
    if len(vertices) == 0:
        return img
    (xmin, ymin), _ = bounds
    order = np.argsort(vertices[:, 2], kind="stable")  # low first: the top surface wins
    v = vertices[order]
    c = (np.clip(colors[order], 0, 1) * 255).astype(np.uint8)[:, ::-1]
    col = ((v[:, 0] - xmin) * px_per_m).astype(np.int64)
    row = (h - 1 - (v[:, 1] - ymin) * px_per_m).astype(np.int64)
    for dr in (0, 1):  # 2x2 splats close the gaps between vertices
        for dc in (0, 1):
            r, cc = row + dr, col + dc
            ok = (r >= 0) & (r < h) & (cc >= 0) & (cc < w)
            img[r[ok], cc[ok]] = c[ok]  # later (higher) points overwrite earlier ones
    return img


def draw_report(path, reference: Scan, rescan: Scan, result: DetectionResult, width: int = 1600) -> None:
    """Write ``path`` (PNG): reference on the left, rescan on the right, changes coloured.

    Each object is labelled with its id at its centroid; a legend names the colours.
    """
    types = {o.id: o.type for o in result.objects}
    both = np.concatenate([reference.vertices, rescan.vertices]) if rescan.n_vertices else reference.vertices
    lo, hi = both[:, :2].min(axis=0) - 0.2, both[:, :2].max(axis=0) + 0.2
    panel_w = width // 2
    px_per_m = panel_w / max(hi[0] - lo[0], 1e-6)
    panel_h = int(np.clip((hi[1] - lo[1]) * px_per_m, 100, 2000))
    px_per_m = min(px_per_m, panel_h / max(hi[1] - lo[1], 1e-6))
    panels = []
    for name, scan in (("reference", reference), ("rescan", rescan)):
        colors = change_colors(scan.colors, result.labels[name], types)
        img = top_view(scan.vertices, colors, (lo, hi), px_per_m, (panel_h, panel_w))
        for o in result.objects:
            if o.scan != name:
                continue
            x = int((o.centroid[0] - lo[0]) * px_per_m)
            y = int(panel_h - 1 - (o.centroid[1] - lo[1]) * px_per_m)
            cv2.putText(img, str(o.id), (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 2)
        cv2.putText(img, f"{name}: {scan.id}", (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 2)
        panels.append(img)
    legend = np.full((36, panel_w * 2, 3), 255, dtype=np.uint8)
    x = 10
    for typ, rgb in TYPE_COLORS.items():
        n = sum(1 for o in result.objects if o.type == typ)
        bgr = tuple(int(255 * c) for c in rgb[::-1])
        cv2.rectangle(legend, (x, 8), (x + 20, 28), bgr, -1)
        cv2.putText(legend, f"{typ} ({n})", (x + 28, 26), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1)
        x += 180
    picture = np.vstack([np.hstack(panels), legend])
    ok, buf = cv2.imencode(".png", picture)
    if not ok:
        raise RuntimeError("OpenCV could not encode report.png")
    with open(path, "wb") as f:
        f.write(buf.tobytes())
