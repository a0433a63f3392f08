"""Cycles renderer: the analytic checks of tests/core/test_raycast.py, agreement with
Embree on a room-sized mesh, the EXR reader, the camera mapping and scene hygiene."""

from __future__ import annotations

import os
import tempfile

import numpy as np
import pytest

# Keep Blender's user configuration out of the home folder; must precede `import bpy`.
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="scan_changes_bpy_"))
bpy = pytest.importorskip("bpy")
pytest.importorskip("embreex")

from addon.blender import register_renderers  # noqa: E402
from addon.blender.exr import read_exr  # noqa: E402
from addon.blender.render_cycles import CyclesRenderer, camera_settings  # noqa: E402
from addon.core.errors import InputError  # noqa: E402
from addon.core.rendering import make_renderer  # noqa: E402

register_renderers()
from addon.core.scan import Intrinsics  # noqa: E402
from headless.bench import room_poses, room_scan  # noqa: E402
from tests.core.test_raycast import (  # noqa: E402
    INTRINSICS,
    POSES,
    analytic_scan,
    check_colors,
    check_cube,
    check_planes,
    check_silhouette,
)


@pytest.fixture(scope="module", autouse=True)
def empty_file():
    bpy.ops.wm.read_homefile(use_empty=True)
    yield


@pytest.fixture(scope="module", params=sorted(INTRINSICS))
def cycles(request):
    intr = INTRINSICS[request.param]
    with make_renderer("cycles", analytic_scan(), intr) as renderer:
        assert isinstance(renderer, CyclesRenderer)
        yield renderer, intr


def test_planes(cycles):
    renderer, intr = cycles
    errors = check_planes(renderer, intr)
    assert max(errors.values()) < 2e-4  # measured ~6e-5 m


def test_cube(cycles):
    check_cube(*cycles)


def test_silhouette(cycles):
    # One sample per pixel through a 0.01 px box filter: within 0.005 px of the centre.
    check_silhouette(*cycles, jitter_px=0.005)


def test_colors_match_the_stored_vertex_colours(cycles):
    renderer, intr = cycles
    assert check_colors(renderer, intr, tol=2) <= 2
    view = renderer.render(POSES["cube"])
    assert view.tri_id.dtype == np.int32 and ((view.tri_id >= 0) == view.valid).all()


def test_triangle_ids_agree_with_embree_on_coarse_triangles():
    # A decimated-looking mesh: ~10 cm triangles (the nearest-vertex mapping within 3 cm
    # loses ~70 % of such a mesh's pixels; the triangle id loses none).
    from scipy.spatial import cKDTree

    from addon.core.projection import pixel_vertices, pixel_vertices_from_tri

    scan = room_scan(19_000)
    edges = np.linalg.norm(scan.vertices[scan.faces[:, 0]] - scan.vertices[scan.faces[:, 1]], axis=1)
    assert 0.09 < np.median(edges) < 0.12
    intr = Intrinsics(fx=260.0, fy=250.0, cx=165.2, cy=112.7, width=320, height=240)
    tree = cKDTree(scan.vertices)
    with make_renderer("cycles", scan, intr) as cyc, make_renderer("embree", scan, intr) as emb:
        for pose in room_poses(3):
            a, b = cyc.render(pose), emb.render(pose)
            hit = (a.tri_id >= 0) | (b.tri_id >= 0)
            assert hit.mean() > 0.99
            agree = (a.tri_id == b.tri_id)[hit].mean()
            assert agree >= 0.99, agree  # measured 0.9998
            pa = pixel_vertices_from_tri(a.tri_id, a.depth, intr, pose, scan.vertices, scan.faces)
            pb = pixel_vertices_from_tri(b.tri_id, b.depth, intr, pose, scan.vertices, scan.faces)
            assert (pa[a.valid] >= 0).all() and (pa == pb)[hit].mean() >= 0.99
            lost = (pixel_vertices(a.depth, intr, pose, tree)[a.valid] < 0).mean()
            assert lost > 0.5  # what the nearest-vertex cut-off did (measured ~0.71)


def test_agrees_with_embree_on_a_room():
    scan = room_scan(30_000)
    intr = Intrinsics(fx=260.0, fy=250.0, cx=165.2, cy=112.7, width=320, height=240)
    with make_renderer("cycles", scan, intr) as cyc, make_renderer("embree", scan, intr) as emb:
        for pose in room_poses(4):
            a, b = cyc.render(pose), emb.render(pose)
            both = a.valid & b.valid
            assert both.mean() > 0.99  # inside the room nearly every pixel sees a surface
            diff = np.abs(a.depth - b.depth)[both]
            assert np.median(diff) < 1e-3 and np.percentile(diff, 99) < 1e-3, (np.median(diff), np.percentile(diff, 99))
            # Where they disagree about a surface, the pixel is on a depth edge.
            disagree = (diff > 1e-2).mean() + (a.valid != b.valid).mean()
            assert disagree < 2e-3, disagree
            same = both.copy()
            same[both] = diff < 1e-3
            colour_diff = np.abs(a.color.astype(int) - b.color)[same]
            assert np.percentile(colour_diff, 99) <= 2


def test_close_removes_only_what_it_created():
    scene = bpy.context.scene
    mine = bpy.data.objects.new("user cube", bpy.data.meshes.new("user cube"))
    scene.collection.objects.link(mine)
    before = {
        name: set(getattr(bpy.data, name).keys()) for name in ("scenes", "objects", "meshes", "materials", "cameras")
    }
    engine, camera = scene.render.engine, scene.camera
    renderer = make_renderer("cycles", analytic_scan(), INTRINSICS["square-pixels"])
    renderer.render(POSES["cube"])
    tmpdir = renderer._tmpdir
    assert os.path.isdir(tmpdir)
    renderer.close()
    renderer.close()  # closing twice is harmless
    after = {name: set(getattr(bpy.data, name).keys()) for name in before}
    assert after == before
    assert bpy.context.scene == scene and scene.render.engine == engine
    assert scene.camera == camera and mine.name in scene.collection.objects
    assert not os.path.exists(tmpdir)
    with pytest.raises(RuntimeError, match="closed"):
        renderer.render(POSES["cube"])


def test_camera_settings_formulas():
    s = camera_settings(Intrinsics(fx=320.0, fy=320.0, cx=319.5, cy=239.5, width=640, height=480))
    assert s["lens"] == 18.0 and s["shift_x"] == 0.0 and s["shift_y"] == 0.0
    assert s["pixel_aspect_x"] == s["pixel_aspect_y"] == 1.0
    s = camera_settings(Intrinsics(fx=200.0, fy=300.0, cx=99.5, cy=59.5, width=200, height=100))
    assert (s["pixel_aspect_x"], s["pixel_aspect_y"]) == (1.5, 1.0)
    assert s["shift_x"] == 0.0 and s["shift_y"] == pytest.approx(10.0 / 200.0 / 1.5)
    s = camera_settings(Intrinsics(fx=300.0, fy=200.0, cx=10.0, cy=60.0, width=200, height=100))
    assert (s["pixel_aspect_x"], s["pixel_aspect_y"]) == (1.0, 1.5)
    assert s["shift_x"] == pytest.approx((100 - 10.5) / 200)
    with pytest.raises(InputError, match="too wide"):
        camera_settings(Intrinsics(fx=5.0, fy=5.0, cx=99.5, cy=49.5, width=200, height=100))


def test_exr_reader_reads_known_pixels(tmp_path):
    # A float image with known values saved by Blender as an uncompressed 32-bit EXR.
    w, h = 5, 3
    image = bpy.data.images.new("known", w, h, alpha=True, float_buffer=True)
    pixels = np.arange(w * h * 4, dtype=np.float32).reshape(h, w, 4) / 100.0
    image.pixels.foreach_set(pixels.ravel())  # Blender rows run bottom to top
    scene = bpy.data.scenes.new("exr writer")
    settings = scene.render.image_settings
    settings.file_format, settings.color_depth, settings.exr_codec = "OPEN_EXR", "32", "NONE"
    settings.color_mode = "RGBA"
    path = str(tmp_path / "known.exr")
    image.save_render(path, scene=scene)
    channels = read_exr(path)
    assert set(channels) == {"R", "G", "B", "A"}
    for i, c in enumerate("RGBA"):
        assert channels[c].dtype == np.float32 and channels[c].shape == (h, w)
        np.testing.assert_array_equal(channels[c], pixels[::-1, :, i])  # row 0 = top

    data = open(path, "rb").read()
    (tmp_path / "cut.exr").write_bytes(data[: len(data) - 30])
    with pytest.raises(InputError, match="cut.exr"):
        read_exr(tmp_path / "cut.exr")
    (tmp_path / "junk.exr").write_bytes(b"P6\n1 1\n255\n\0\0\0")
    with pytest.raises(InputError, match="not an OpenEXR"):
        read_exr(tmp_path / "junk.exr")
    settings.exr_codec = "ZIP"
    image.save_render(str(tmp_path / "zip.exr"), scene=scene)
    with pytest.raises(InputError, match="compressed"):
        read_exr(tmp_path / "zip.exr")
    with pytest.raises(InputError, match="cannot read"):
        read_exr(tmp_path / "missing.exr")
    bpy.data.scenes.remove(scene)
    bpy.data.images.remove(image)
