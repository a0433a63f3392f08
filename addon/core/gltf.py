"""The one glTF (GLB) writer of change objects, used by the CLI and by the add-on.

A change object becomes one glTF node with one mesh:

* ``POSITION`` (float32 VEC3, metres): glTF is +Y up, so a vertex (x, y, z) of the scan's
  Z-up frame is stored as (x, z, -y);
* ``COLOR_0`` (float32 VEC4): the scan's colour, scene-linear as glTF requires (the CLI
  decodes the scan's sRGB values with :func:`~.colors.srgb_to_linear`; Blender stores
  them linear already), alpha 1;
* ``_CHANGE_ID``, ``_CHANGE_SCORE``, ``_SCAN_INDEX`` (float32 SCALAR, one per vertex;
  integers below 2**24 are exact): the change id, the vertex's score, and the vertex's
  index in its scan, so a tool can map the object back onto the scan;
* a TRIANGLES primitive over the faces whose three corners are in the change and, when
  some vertices are used by no such face, a POINTS primitive on those, so every vertex of
  the change is in the file in the order of its ``vertex_indices``;
* node ``extras``: the change's fields of ``changes.json`` (``change_id``, ``type``,
  ``scan``, ``n_vertices``, boxes, ``score``, ``match``, ``transform``) without the vertex
  list, its places in glTF's frame like ``POSITION``: ``bbox_min`` / ``bbox_max`` the
  box of the positions (metres), ``centroid`` (x, z, -y), ``transform`` the row-major 4x4
  move (old -> new place) acting on glTF coordinates. Numbers that are not finite are
  written as ``null`` (JSON has no NaN).

No normals, materials or textures. :func:`read_glb` reads such a file back (tests, tools),
positions and extras in the scan's Z-up frame again.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ATTRIBUTES = ("_CHANGE_ID", "_CHANGE_SCORE", "_SCAN_INDEX")
# Z-up (the scans) to glTF's Y-up: (x, y, z) -> (x, z, -y).
Z_UP_TO_Y_UP = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
_FLOAT, _UINT = 5126, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_POINTS, _TRIANGLES = 0, 4


@dataclass
class GlbObject:
    """One change object, ready to write.

    vertices (n, 3) float, Z-up metres; faces (f, 3) int into ``vertices``; colors (n, 3)
    float, scene-linear in [0, 1]; scores (n,) float; scan_index (n,) int; extras: JSON-ready
    dict (:func:`change_extras`), its places in the same Z-up frame as ``vertices`` (the
    writer turns both to glTF's frame).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    change_id: int
    scores: np.ndarray
    scan_index: np.ndarray
    extras: dict = field(default_factory=dict)


def change_extras(fields: dict) -> dict:
    """Node extras of a change from its ``changes.json`` fields (``ChangeObject.to_json()``
    or the add-on's custom properties): the id as ``change_id``, no vertex list."""
    keys = ("type", "scan", "n_vertices", "bbox_min", "bbox_max", "centroid", "score", "match", "transform")
    out = {"change_id": int(fields["change_id"] if "change_id" in fields else fields["id"])}
    for k in keys:
        if k in fields:
            v = fields[k]
            out[k] = [float(x) for x in v] if isinstance(v, (list, tuple, np.ndarray)) else v
    return out


def _numbers(values) -> np.ndarray:
    """float64 array of a JSON list of numbers (``null`` -> NaN)."""
    return np.array([np.nan if x is None else x for x in values], dtype=np.float64)


def _extras_frame(extras: dict, A: np.ndarray) -> dict:
    """``extras`` with its places mapped by the signed axis permutation ``A`` (3, 3):
    ``centroid`` (3,) -> A c, the box ``bbox_min`` / ``bbox_max`` (3,) -> the box of the
    mapped corners, ``transform`` (16,) row-major 4x4 -> A4 T A4^T.

    Applied as a permutation with signs, not a matrix product, so a NaN or an infinity
    stays in its one place (``0 * inf`` would spread NaN over a row)."""
    perm = np.append(np.abs(A).argmax(axis=1), 3)  # glTF axis i is scan axis perm[i]
    sign = np.append(A[np.arange(3), perm[:3]], 1.0)
    out = dict(extras)
    if "centroid" in out:
        out["centroid"] = (sign[:3] * _numbers(out["centroid"])[perm[:3]]).tolist()
    if ("bbox_min" in out) != ("bbox_max" in out):
        raise ValueError("extras hold bbox_min and bbox_max together or neither")
    if "bbox_min" in out:
        lo = sign[:3] * _numbers(out["bbox_min"])[perm[:3]]
        hi = sign[:3] * _numbers(out["bbox_max"])[perm[:3]]
        flip = sign[:3] < 0  # a flipped axis swaps the box's ends
        out["bbox_min"] = np.where(flip, hi, lo).tolist()
        out["bbox_max"] = np.where(flip, lo, hi).tolist()
    if "transform" in out:
        T = _numbers(out["transform"]).reshape(4, 4)
        out["transform"] = (np.outer(sign, sign) * T[np.ix_(perm, perm)]).reshape(-1).tolist()
    return out


def _json_safe(value):
    """``value`` (dicts, lists, numbers) with every non-finite float as None."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def _pad(data: bytes, fill: bytes) -> bytes:
    return data + fill * (-len(data) % 4)


def glb_bytes(objects: list) -> bytes:
    """The GLB of ``objects`` (list of :class:`GlbObject`), one node each."""
    blob = bytearray()
    views, accessors, meshes, nodes = [], [], [], []

    def add(array: np.ndarray, kind: str, target: int, bounds=False) -> int:
        array = np.ascontiguousarray(array)
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": array.nbytes, "target": target})
        blob.extend(_pad(array.tobytes(), b"\0"))
        acc = {
            "bufferView": len(views) - 1,
            "count": int(len(array)),
            "type": kind,
            "componentType": _UINT if array.dtype == np.uint32 else _FLOAT,
        }
        if bounds:  # POSITION must carry its bounds
            acc["min"] = array.min(0).tolist()
            acc["max"] = array.max(0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    for obj in objects:
        v = np.asarray(obj.vertices, dtype=np.float64).reshape(-1, 3)
        n = len(v)
        if n == 0:
            raise ValueError(f"change object {obj.name!r} has no vertices")
        if not np.isfinite(v).all():
            raise ValueError(f"change object {obj.name!r} has non-finite vertex positions")
        faces = np.asarray(obj.faces, dtype=np.int64).reshape(-1, 3)
        rgba = np.ones((n, 4), np.float32)
        rgba[:, :3] = np.asarray(obj.colors, dtype=np.float32).reshape(n, 3)
        attrs = {
            "POSITION": add((v @ Z_UP_TO_Y_UP.T).astype(np.float32), "VEC3", _ARRAY_BUFFER, True),
            "COLOR_0": add(rgba, "VEC4", _ARRAY_BUFFER),
        }
        per_vertex = (np.full(n, obj.change_id), obj.scores, obj.scan_index)
        for name, values in zip(ATTRIBUTES, per_vertex):
            attrs[name] = add(np.asarray(values, dtype=np.float32).reshape(n), "SCALAR", _ARRAY_BUFFER)
        prims = []
        if len(faces):
            prims.append(
                {
                    "attributes": attrs,
                    "mode": _TRIANGLES,
                    "indices": add(faces.astype(np.uint32).reshape(-1), "SCALAR", _ELEMENT_ARRAY_BUFFER),
                }
            )
        loose = np.setdiff1d(np.arange(n), faces.reshape(-1))
        if len(loose):
            prims.append(
                {
                    "attributes": attrs,
                    "mode": _POINTS,
                    "indices": add(loose.astype(np.uint32), "SCALAR", _ELEMENT_ARRAY_BUFFER),
                }
            )
        meshes.append({"name": obj.name, "primitives": prims})
        nodes.append(
            {"name": obj.name, "mesh": len(meshes) - 1, "extras": _json_safe(_extras_frame(obj.extras, Z_UP_TO_Y_UP))}
        )

    doc = {
        "asset": {"version": "2.0", "generator": "Scan Changes"},
        "scene": 0,
        "scenes": [{"nodes": list(range(len(nodes)))}],
        "nodes": nodes,
        "meshes": meshes,
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": len(blob)}],
    }
    js = _pad(json.dumps(doc, separators=(",", ":"), allow_nan=False).encode(), b" ")
    bin_ = bytes(blob)
    total = 12 + 8 + len(js) + 8 + len(bin_)
    return (
        struct.pack("<4sII", b"glTF", 2, total)
        + struct.pack("<I4s", len(js), b"JSON")
        + js
        + struct.pack("<I4s", len(bin_), b"BIN\0")
        + bin_
    )


def write_glb(path, objects: list) -> None:
    """Write :func:`glb_bytes` to ``path`` atomically (:func:`~.output_folder.atomic_file`: a
    temporary file beside it, flushed, then renamed onto ``path``; on any error ``path``
    keeps what it held)."""
    from .output_folder import atomic_file

    with atomic_file(path) as tmp:
        tmp.write_bytes(glb_bytes(objects))


def read_glb(path) -> list:
    """Read a GLB written by :func:`write_glb` (any GLB with float or uint accessors).

    Returns a list of dicts per node: ``name``, ``extras`` (their places back in Z-up,
    ``null`` numbers as None), ``attributes`` {name: array} (POSITION back in Z-up),
    ``triangles`` (f, 3) and ``points`` (p,) index arrays.
    """
    data = Path(path).read_bytes()
    magic, _, _ = struct.unpack_from("<4sII", data, 0)
    if magic != b"glTF":
        raise ValueError(f"{path} is not a GLB file")
    jlen, _ = struct.unpack_from("<I4s", data, 12)
    doc = json.loads(data[20 : 20 + jlen])
    blen, _ = struct.unpack_from("<I4s", data, 20 + jlen)
    blob = data[28 + jlen : 28 + jlen + blen]
    comps = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
    types = {_FLOAT: np.float32, _UINT: np.uint32, 5123: np.uint16, 5121: np.uint8}

    def accessor(i):
        a = doc["accessors"][i]
        view = doc["bufferViews"][a["bufferView"]]
        dt = np.dtype(types[a["componentType"]])
        k = comps[a["type"]]
        start = view.get("byteOffset", 0) + a.get("byteOffset", 0)
        arr = np.frombuffer(blob, dt, a["count"] * k, start)
        return arr.reshape(-1, k) if k > 1 else arr

    out = []
    for node in doc.get("nodes", []):
        if "mesh" not in node:
            continue
        mesh = doc["meshes"][node["mesh"]]
        extras = node.get("extras", {})
        if isinstance(extras, dict):
            extras = _json_safe(_extras_frame(extras, Z_UP_TO_Y_UP.T))
        item = {
            "name": node.get("name", ""),
            "extras": extras,
            "attributes": {},
            "triangles": np.zeros((0, 3), np.int64),
            "points": np.zeros(0, np.int64),
        }
        for prim in mesh["primitives"]:
            for name, idx in prim["attributes"].items():
                item["attributes"].setdefault(name, accessor(idx))
            ind = accessor(prim["indices"]).astype(np.int64)
            if prim.get("mode", _TRIANGLES) == _TRIANGLES:
                item["triangles"] = ind.reshape(-1, 3)
            elif prim["mode"] == _POINTS:
                item["points"] = ind
        pos = item["attributes"].get("POSITION")
        if pos is not None:
            item["attributes"]["POSITION"] = pos.astype(np.float64) @ Z_UP_TO_Y_UP
        out.append(item)
    return out
