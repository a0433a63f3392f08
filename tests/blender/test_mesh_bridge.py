"""Scan <-> Blender mesh object bridge (addon/blender/mesh.py)."""

from __future__ import annotations

import json
import os
import tempfile

import numpy as np
import pytest

# Keep Blender's user configuration out of the home folder; must precede `import bpy`.
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="scan_changes_bpy_"))
bpy = pytest.importorskip("bpy")
from mathutils import Matrix  # noqa: E402  (ships with bpy)

from addon.blender.mesh import (  # noqa: E402
    FRAMES_PROPERTY,
    frames_from_json,
    frames_to_json,
    object_from_scan,
    scan_from_object,
)
from addon.core.errors import InputError  # noqa: E402
from addon.core.geometry import look_at  # noqa: E402
from addon.core.scan import Frames, Intrinsics, Scan  # noqa: E402


@pytest.fixture(autouse=True)
def empty_file():
    bpy.ops.wm.read_homefile(use_empty=True)
    yield


def _frames() -> Frames:
    poses = np.stack([look_at((1.0, 2.0, 1.5), (0.0, 0.0, 0.5)), look_at((-1.0, 0.5, 1.2), (0.3, 0.1, 0.0))])
    return Frames(
        intrinsics=Intrinsics(577.6, 578.7, 318.9, 242.7, 640, 480),
        poses=poses,
        color_paths=["a/frame-000000.color.jpg", "a/frame-000001.color.jpg"],
        depth_paths=["a/frame-000000.depth.pgm", "a/frame-000001.depth.pgm"],
        depth_intrinsics=Intrinsics(288.8, 289.3, 159.2, 121.1, 320, 240),
        names=["frame-000000", "frame-000001"],
    )


def _random_scan(n=2000, m=3000, seed=0) -> Scan:
    """Vertices in random order (float32-representable, as read from a PLY file)."""
    rng = np.random.default_rng(seed)
    vertices = rng.uniform(-3, 3, (n, 3)).astype(np.float32).astype(np.float64)
    faces = np.stack([rng.choice(n, 3, replace=False) for _ in range(m)])
    colors = rng.uniform(0, 1, (n, 3)).astype(np.float32)
    return Scan("random", vertices, faces, colors, frames=_frames())


def _assert_frames_equal(a: Frames, b: Frames):
    assert a.intrinsics == b.intrinsics and a.depth_intrinsics == b.depth_intrinsics
    np.testing.assert_array_equal(a.poses, b.poses)
    assert (a.color_paths, a.depth_paths, a.names, a.depth_shift) == (
        b.color_paths,
        b.depth_paths,
        b.names,
        b.depth_shift,
    )


def test_round_trip_keeps_vertices_bit_identical_and_order():
    scan = _random_scan()
    obj = object_from_scan(scan, "scan")
    back = scan_from_object(obj)
    assert back.id == obj.name
    np.testing.assert_array_equal(back.vertices, scan.vertices)  # bit-identical, same order
    np.testing.assert_array_equal(back.faces, scan.faces)
    np.testing.assert_allclose(back.colors, scan.colors, atol=1e-6)
    _assert_frames_equal(back.frames, scan.frames)

    attr = obj.data.color_attributes.active_color
    assert (attr.name, attr.data_type, attr.domain) == ("Col", "FLOAT_COLOR", "POINT")
    assert obj.data.color_attributes.default_color_name == "Col"
    # Stored linear, as Blender expects: sRGB 0.5 is linear 0.214.
    lin = np.empty(4 * scan.n_vertices, np.float32)
    attr.data.foreach_get("color", lin)
    c = scan.colors[:, 0].astype(np.float64)
    want = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    np.testing.assert_allclose(lin.reshape(-1, 4)[:, 0], want, atol=1e-6)
    assert obj.name in bpy.context.scene.collection.objects


def test_collection_and_world_transform():
    scan = _random_scan(n=50, m=40)
    collection = bpy.data.collections.new("Scans")
    bpy.context.scene.collection.children.link(collection)
    obj = object_from_scan(scan, "moved", collection=collection, color_attribute="Paint")
    assert obj.name in collection.objects and obj.data.color_attributes.active_color.name == "Paint"
    T = look_at((0.5, -1.0, 2.0), (3.0, 1.0, 0.0))  # some rigid motion
    obj.matrix_world = Matrix(T.tolist())  # (a nested list would be read column-major)
    world = scan_from_object(obj, scan_id="w")
    local = scan_from_object(obj, world=False)
    assert world.id == "w"
    np.testing.assert_array_equal(local.vertices, scan.vertices)
    np.testing.assert_allclose(world.vertices, scan.vertices @ T[:3, :3].T + T[:3, 3], atol=1e-6)
    np.testing.assert_allclose(world.frames.poses, T @ scan.frames.poses, atol=1e-6)
    obj.scale = (2.0, 2.0, 2.0)
    bpy.context.view_layer.update()
    with pytest.raises(InputError, match="scaled"):
        scan_from_object(obj)


def test_quads_corner_colors_and_no_colors():
    # A 2x1 strip of quads built by Blender's own API, corner-domain colours.
    mesh = bpy.data.meshes.new("strip")
    mesh.from_pydata(
        [(0, 0, 0), (1, 0, 0), (2, 0, 0), (0, 1, 0), (1, 1, 0), (2, 1, 0)], [], [(0, 1, 4, 3), (1, 2, 5, 4)]
    )
    obj = bpy.data.objects.new("strip", mesh)
    bpy.context.scene.collection.objects.link(obj)

    grey = scan_from_object(obj)
    assert grey.faces.shape == (4, 3) and np.all(grey.colors == 0.5)
    # Each quad's two triangles cover exactly its four corners.
    assert set(grey.faces[:2].ravel()) == {0, 1, 4, 3}
    assert set(grey.faces[2:].ravel()) == {1, 2, 5, 4}

    attr = mesh.color_attributes.new("Corner", "FLOAT_COLOR", "CORNER")
    mesh.color_attributes.active_color = attr
    loop_vertex = np.empty(len(mesh.loops), np.int32)
    mesh.loops.foreach_get("vertex_index", loop_vertex)
    face_of_loop = np.repeat([0, 1], 4)
    srgb = np.ones((8, 4), np.float32)
    srgb[:, 0] = np.where(face_of_loop == 0, 0.2, 0.6)  # red differs per face
    srgb[:, 1] = 0.3
    srgb[:, 2] = loop_vertex / 10.0
    attr.data.foreach_set("color_srgb", srgb.ravel())
    colors = scan_from_object(obj).colors
    shared = [1, 4]  # vertices used by both quads average their two corners
    np.testing.assert_allclose(colors[shared, 0], 0.4, atol=1e-4)
    np.testing.assert_allclose(colors[[0, 3], 0], 0.2, atol=1e-4)
    np.testing.assert_allclose(colors[[2, 5], 0], 0.6, atol=1e-4)
    np.testing.assert_allclose(colors[:, 1], 0.3, atol=1e-4)
    np.testing.assert_allclose(colors[:, 2], np.arange(6) / 10.0, atol=1e-4)


def test_large_mesh_round_trips():
    n = 500_000
    rng = np.random.default_rng(2)
    scan = Scan("big", rng.uniform(0, 5, (n, 3)), rng.integers(0, n, (n, 3)), rng.uniform(0, 1, (n, 3)))
    obj = object_from_scan(scan, "big")
    back = scan_from_object(obj)
    assert back.n_vertices == n and len(back.faces) == n
    assert np.array_equal(back.faces, scan.faces)


def test_frames_json_round_trip_and_errors():
    frames = _frames()
    text = frames_to_json(frames)
    doc = json.loads(text)
    assert doc["intrinsics"]["fx"] == 577.6 and len(doc["frames"][0]["pose"]) == 16
    assert doc["frames"][1]["pose"][3] == frames.poses[1][0, 3]  # row-major
    _assert_frames_equal(frames_from_json(text), frames)

    bare = Frames(Intrinsics(100, 100, 50, 40, 100, 80), frames.poses)
    back = frames_from_json(frames_to_json(bare))
    assert back.color_paths is None and back.depth_paths is None and back.depth_intrinsics is None
    _assert_frames_equal(back, bare)

    with pytest.raises(InputError, match="not a frames JSON"):
        frames_from_json("{oops", "obj[scan_changes_frames]")
    doc["frames"][0]["pose"] = doc["frames"][0]["pose"][:15]
    with pytest.raises(InputError, match="16 finite numbers|bad pose"):
        frames_from_json(json.dumps(doc))
    doc = json.loads(text)
    del doc["frames"][1]["color"]
    with pytest.raises(InputError, match="some frames only"):
        frames_from_json(json.dumps(doc))

    obj = object_from_scan(_random_scan(n=20, m=10), "bad frames")
    obj[FRAMES_PROPERTY] = "[]"
    with pytest.raises(InputError, match="bad frames"):
        scan_from_object(obj)


def test_bad_input():
    with pytest.raises(InputError, match="outside the 3 vertices"):
        object_from_scan(Scan("bad", np.zeros((3, 3)), [[0, 1, 3]], np.zeros((3, 3))), "bad")
    camera = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    with pytest.raises(InputError, match="not a mesh"):
        scan_from_object(camera)
