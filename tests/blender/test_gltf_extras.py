"""The GLB's node extras are in glTF's frame (+Y up) like its positions, and always valid
JSON (issue 26). The writer (addon/core/gltf.py) needs no Blender; the CLI's writer
(``output_folder.write_object_glb``) and the add-on's export both go through it."""

import json
import math
import struct

import numpy as np
import pytest

from addon.core.detection_result import ChangeObject
from addon.core.gltf import GlbObject, change_extras, glb_bytes, read_glb, write_glb
from addon.core.output_folder import write_object_glb
from addon.core.scan import Scan


def _strict_json(data: bytes) -> dict:
    """The JSON chunk, parsed the way strict readers (browsers, glTF validators) do."""
    (jlen,) = struct.unpack_from("<I", data, 12)

    def refuse(name):
        raise ValueError(f"{name} is not JSON")

    return json.loads(data[20 : 20 + jlen], parse_constant=refuse)


def _rot_z(deg, t):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = t
    return m


def _yup(p):
    """A Z-up point (x, y, z) in glTF's frame: (x, z, -y)."""
    p = np.asarray(p, float)
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], axis=-1)


def _moved_box():
    """An object (a box corner at (1, 2, 3)) and the move that takes it 90 deg about +Z."""
    rng = np.random.default_rng(3)
    v = rng.uniform([1, 2, 3], [1.5, 2.8, 3.2], (40, 3))
    T = _rot_z(90, (0.5, -1.0, 0.25))
    fields = {
        "id": 5,
        "type": "moved",
        "scan": "reference",
        "n_vertices": 40,
        "score": 0.75,
        "bbox_min": v.min(0),
        "bbox_max": v.max(0),
        "centroid": v.mean(0),
        "match": 6,
        "transform": T.reshape(-1),
    }
    obj = GlbObject(
        name="005_moved",
        vertices=v,
        faces=np.array([[0, 1, 2]]),
        colors=np.full((40, 3), 0.5),
        change_id=5,
        scores=np.full(40, 0.75),
        scan_index=np.arange(40),
        extras=change_extras(fields),
    )
    return obj, v, T


def test_extras_are_in_the_frame_of_the_positions():
    obj, v, T = _moved_box()
    doc = _strict_json(glb_bytes([obj]))
    extras = doc["nodes"][0]["extras"]
    pos = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
    # The box of the object is the box of its glTF positions.
    np.testing.assert_allclose(extras["bbox_min"], pos["min"], atol=1e-6)
    np.testing.assert_allclose(extras["bbox_max"], pos["max"], atol=1e-6)
    np.testing.assert_allclose(extras["centroid"], _yup(v.mean(0)), atol=1e-12)
    # The move, applied to the glTF positions, gives the glTF positions of the moved
    # object (row-major 4x4, as in changes.json).
    M = np.array(extras["transform"]).reshape(4, 4)
    moved_z_up = v @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(_yup(v) @ M[:3, :3].T + M[:3, 3], _yup(moved_z_up), atol=1e-12)
    np.testing.assert_allclose(M[3], [0, 0, 0, 1])
    # Up is +Y: the rotation about the scan's up axis is one about glTF's +Y.
    np.testing.assert_allclose(M[:3, :3] @ [0, 1, 0], [0, 1, 0], atol=1e-12)
    # What is not a place stays as it was.
    assert {k: extras[k] for k in ("change_id", "type", "scan", "n_vertices", "score", "match")} == {
        "change_id": 5,
        "type": "moved",
        "scan": "reference",
        "n_vertices": 40,
        "score": 0.75,
        "match": 6,
    }


def test_read_glb_gives_the_scan_frame_back(tmp_path):
    obj, v, T = _moved_box()
    write_glb(tmp_path / "o.glb", [obj])
    (node,) = read_glb(tmp_path / "o.glb")
    for key in ("bbox_min", "bbox_max", "centroid", "transform"):
        np.testing.assert_allclose(node["extras"][key], obj.extras[key], atol=1e-12, err_msg=key)
    np.testing.assert_allclose(node["attributes"]["POSITION"], v, atol=1e-6)


def test_cli_objects_have_their_box_around_their_positions(tmp_path):
    """output_folder.write_object_glb (the CLI's objects/<id>_<type>.glb): the change's box from
    the pipeline and the positions cut from the scan agree in the file."""
    import trimesh

    rng = np.random.default_rng(0)
    verts = rng.uniform([0, 0, 0], [4, 3, 2.5], (200, 3))
    faces = np.array([[i, i + 1, i + 2] for i in range(0, 198, 3)])
    scan = Scan("ref", verts, faces, rng.uniform(0, 1, (200, 3)))
    idx = np.flatnonzero(verts[:, 0] < 1.5)
    pts = verts[idx]
    change = ChangeObject(1, "reference", "removed", idx, 0.9, pts.min(0), pts.max(0), pts.mean(0))
    path = tmp_path / "1_removed.glb"
    write_object_glb(path, scan, change, np.full(200, 0.9, np.float32))
    extras = _strict_json(path.read_bytes())["nodes"][0]["extras"]
    geom = next(iter(trimesh.load(path, process=False).geometry.values()))  # another reader
    np.testing.assert_allclose(extras["bbox_min"], geom.vertices.min(0), atol=1e-6)
    np.testing.assert_allclose(extras["bbox_max"], geom.vertices.max(0), atol=1e-6)


def test_non_finite_numbers_become_null():
    obj, _, _ = _moved_box()
    obj.extras["score"] = float("nan")
    obj.extras["centroid"] = [1.0, float("inf"), 2.0]
    obj.extras["transform"][3] = float("nan")  # the x translation
    doc = _strict_json(glb_bytes([obj]))  # raises on NaN / Infinity
    extras = doc["nodes"][0]["extras"]
    assert extras["score"] is None
    assert extras["centroid"][0] == 1.0 and extras["centroid"][2] is None  # y -> -z
    M = extras["transform"]
    assert M[3] is None and sum(x is None for x in M) == 1  # still the x translation
    with pytest.raises(ValueError, match="non-finite"):
        obj.vertices[0, 1] = np.nan
        glb_bytes([obj])
