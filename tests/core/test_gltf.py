"""The one GLB writer (addon/core/gltf.py) without Blender: layout, Y-up, read-back."""

import json
import struct

import numpy as np
import pytest

from addon.core.gltf import ATTRIBUTES, GlbObject, change_extras, glb_bytes, read_glb, write_glb


def _obj(cid=7):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3], [5, 5, 5]], float)
    return GlbObject(
        name=f"{cid:03d}_added",
        vertices=v,
        faces=np.array([[0, 1, 2], [0, 2, 3]]),
        colors=np.linspace(0, 1, 15).reshape(5, 3),
        change_id=cid,
        scores=np.full(5, 0.25),
        scan_index=np.array([10, 11, 12, 13, 99]),
        extras=change_extras(
            {
                "id": cid,
                "type": "added",
                "scan": "rescan",
                "vertex_indices": [10, 11, 12, 13, 99],
                "score": 0.25,
                "bbox_min": np.zeros(3),
                "bbox_max": np.ones(3),
            }
        ),
    )


def test_layout_is_valid_glb():
    data = glb_bytes([_obj()])
    magic, version, total = struct.unpack_from("<4sII", data)
    assert (magic, version, total) == (b"glTF", 2, len(data))
    jlen, jtype = struct.unpack_from("<I4s", data, 12)
    assert jtype == b"JSON" and jlen % 4 == 0
    doc = json.loads(data[20 : 20 + jlen])
    blen, btype = struct.unpack_from("<I4s", data, 20 + jlen)
    assert btype == b"BIN\0" and blen % 4 == 0 and 28 + jlen + blen == len(data)
    (prims,) = [m["primitives"] for m in doc["meshes"]]
    assert [p["mode"] for p in prims] == [4, 0]  # triangles, then the loose vertex as a point
    pos = doc["accessors"][prims[0]["attributes"]["POSITION"]]
    assert pos["min"] == [0, 0, -5] and pos["max"] == [5, 5, 0]  # Y-up: (x, z, -y)


def test_reads_back_what_was_written(tmp_path):
    path = tmp_path / "o.glb"
    write_glb(path, [_obj(7), _obj(8)])
    assert [p.name for p in tmp_path.iterdir()] == ["o.glb"]  # no temporary file left
    a, b = read_glb(path)
    assert (a["name"], b["name"]) == ("007_added", "008_added")
    np.testing.assert_allclose(a["attributes"]["POSITION"], _obj().vertices, atol=1e-6)
    assert sorted(a["attributes"]) == sorted(["POSITION", "COLOR_0", *ATTRIBUTES])
    assert (b["attributes"]["_CHANGE_ID"] == 8).all()
    np.testing.assert_array_equal(a["attributes"]["_SCAN_INDEX"], [10, 11, 12, 13, 99])
    np.testing.assert_array_equal(a["triangles"], [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_array_equal(a["points"], [4])
    assert a["extras"] == {
        "change_id": 7,
        "type": "added",
        "scan": "rescan",
        "score": 0.25,
        "bbox_min": [0.0, 0.0, 0.0],
        "bbox_max": [1.0, 1.0, 1.0],
    }


def test_trimesh_reads_it():
    trimesh = pytest.importorskip("trimesh")
    import io

    scene = trimesh.load(io.BytesIO(glb_bytes([_obj()])), file_type="glb")
    tri = [g for g in scene.geometry.values() if isinstance(g, trimesh.Trimesh)]
    assert len(tri) == 1 and len(tri[0].faces) == 2
