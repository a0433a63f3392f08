"""report.png rendered by Cycles: non-empty, and coloured where (and only where) things changed."""

import os
import tempfile

os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="scan_changes_bl_"))

import bpy
import cv2
import numpy as np
import pytest

from addon.blender import scene_results
from addon.blender.mesh import object_from_scan
from addon.blender.report_cycles import render_report, write_report
from addon.core.detection_result import ChangeObject, DetectionResult
from addon.core.errors import InputError
from addon.core.output_folder import TYPE_COLORS
from addon.core.scan import Scan
from tests.scenes import box, merge, quad

FLOOR_RGB = (0.5, 0.5, 0.5)
GREY = 0.5 * 0.6 + 0.2  # change_colors' grey of an unchanged mid-grey vertex


def _pair():
    floor = quad((0, 0, 0), (3, 0, 0), (0, 2, 0), 0.1)
    gone = box((0.7, 1.0, 0.3), (0.6, 0.6, 0.6), 0.05)[:2]  # removed
    new = box((2.2, 1.0, 0.3), (0.6, 0.6, 0.6), 0.05)[:2]  # added
    ceiling = quad((0, 0, 2.6), (3, 0, 0), (0, 2, 0), 0.2)  # must be cut away
    scans, parts = {}, {}
    for name, extra in (("reference", gone), ("rescan", new)):
        v, f, part = merge([floor, extra, ceiling])
        scans[name] = Scan(name[:3], v, f, np.tile(FLOOR_RGB, (len(v), 1)))
        parts[name] = part
    objs = []
    labels, scores = {}, {}
    for cid, (name, typ) in enumerate((("reference", "removed"), ("rescan", "added")), start=1):
        idx = np.flatnonzero(parts[name] == 1)
        pts = scans[name].vertices[idx]
        objs.append(ChangeObject(cid, name, typ, idx, 0.9, pts.min(0), pts.max(0), pts.mean(0)))
        labels[name] = np.where(parts[name] == 1, cid, -1).astype(np.int32)
        scores[name] = np.where(parts[name] == 1, 0.9, 0.0).astype(np.float32)
    return scans, DetectionResult("ref", "res", objs, labels, scores)


def _rgb_at(img, layout, scan, xy):
    c, r = layout.pixels(scan, [xy])[0].astype(int)
    return img[r - 1 : r + 2, c - 1 : c + 2, ::-1].reshape(-1, 3).mean(axis=0) / 255.0


def test_report_shows_changes_by_type(tmp_path):
    bpy.ops.wm.read_homefile(use_empty=True)
    scans, result = _pair()
    ref = object_from_scan(scans["reference"], "reference")
    res = object_from_scan(scans["rescan"], "rescan")
    scene_results.apply_result(result, ref, res)
    n_objects = len(bpy.data.objects)
    path = tmp_path / "report.png"
    layout = render_report(path, ref, res, result, width=480, samples=4)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None and img.shape == (layout.height, layout.width, 3)
    assert len(bpy.data.objects) == n_objects and len(bpy.data.scenes) == 1  # cleaned up
    assert img.std() > 20  # not a blank picture

    # Off the id labels (drawn at the centroids): a point on each box top, 0.2 m aside.
    removed_xy, added_xy = (0.9, 1.0), (2.4, 1.0)
    floor_xy = (1.5, 0.3)
    tol = 0.06
    np.testing.assert_allclose(_rgb_at(img, layout, "reference", removed_xy), TYPE_COLORS["removed"], atol=tol)
    np.testing.assert_allclose(_rgb_at(img, layout, "rescan", added_xy), TYPE_COLORS["added"], atol=tol)
    # The same places in the other scan are plain floor (grey), as is the floor anywhere:
    # the ceiling above (z = 2.6 m) was cut away.
    for scan, xy in (("rescan", removed_xy), ("reference", added_xy), ("reference", floor_xy), ("rescan", floor_xy)):
        np.testing.assert_allclose(_rgb_at(img, layout, scan, xy), (GREY,) * 3, atol=tol)
    # Labels: dark text at each centroid.
    for o in result.objects:
        c, r = layout.pixels(o.scan, [o.centroid])[0].astype(int)
        s = max(2, int(0.05 * layout.px_per_m))
        assert img[r - s : r + s, c - s : c + s].min() < 60
    # Outside both panels: white background.
    assert (img[:3, :3] > 245).all()


def test_write_report_from_scans_leaves_nothing_behind(tmp_path):
    bpy.ops.wm.read_homefile(use_empty=True)
    scans, result = _pair()
    write_report(tmp_path / "r.png", scans["reference"], scans["rescan"], result, width=200, samples=1)
    assert (tmp_path / "r.png").stat().st_size > 1000
    assert len(bpy.data.objects) == len(bpy.data.meshes) == len(bpy.data.collections) == 0


def test_report_needs_results(tmp_path):
    bpy.ops.wm.read_homefile(use_empty=True)
    scans, result = _pair()
    ref = object_from_scan(scans["reference"], "reference")
    res = object_from_scan(scans["rescan"], "rescan")
    with pytest.raises(InputError, match="holds no results"):
        render_report(tmp_path / "x.png", ref, res, result)


def test_a_path_without_png_gets_it(tmp_path):
    """The report is a PNG: a path without the extension gets ``.png`` added (what
    Blender's render output does), and nothing else is left in the folder (issue 26)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    scans, result = _pair()
    ref = object_from_scan(scans["reference"], "reference")
    res = object_from_scan(scans["rescan"], "rescan")
    scene_results.apply_result(result, ref, res)
    layout = render_report(tmp_path / "top", ref, res, result, width=200, samples=1)
    assert os.listdir(tmp_path) == ["top.png"]
    img = cv2.imread(str(tmp_path / "top.png"), cv2.IMREAD_COLOR)
    assert img.shape == (layout.height, layout.width, 3)

    from addon.blender.report_cycles import report_path  # what the operator reports

    assert report_path(tmp_path / "top") == tmp_path / "top.png"
    assert report_path(tmp_path / "top.PNG") == tmp_path / "top.PNG"
