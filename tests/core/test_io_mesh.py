"""Mesh reading and writing: vertex order preserved exactly, colours, textures, errors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from addon.core.errors import InputError
from addon.core.io_mesh import fan_triangulate, read_mesh, read_ply_properties, sample_bilinear, write_obj, write_ply


def shuffled_mesh(n_side=12, seed=0):
    """A wavy grid whose vertices are stored in a known random order.

    Returns vertices (n, 3), faces (m, 3) indexing the shuffled order, colours (n, 3).
    """
    rng = np.random.default_rng(seed)
    s, t = np.meshgrid(np.arange(n_side), np.arange(n_side), indexing="ij")
    verts = np.stack([s.ravel() * 0.1, t.ravel() * 0.1, 0.05 * np.sin(s.ravel() + t.ravel())], 1)
    idx = np.arange(n_side * n_side).reshape(n_side, n_side)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    perm = rng.permutation(len(verts))  # new index i holds old vertex perm[i]
    inverse = np.argsort(perm)
    colors = rng.random((len(verts), 3))
    return verts[perm] + rng.normal(0, 1e-3, verts.shape), inverse[faces], colors


# ----------------------------------------------------------------------------- PLY


def test_ply_binary_round_trip_keeps_vertex_order(tmp_path):
    verts, faces, colors = shuffled_mesh()
    ids = np.arange(len(verts), dtype=np.int32)[::-1].copy()
    obj = (np.arange(len(verts)) % 7).astype(np.uint16)
    write_ply(tmp_path / "m.ply", verts, faces, colors, {"change_id": ids, "objectId": obj})
    scan = read_mesh(tmp_path / "m.ply")
    assert np.array_equal(scan.vertices, verts)
    assert np.array_equal(scan.faces, faces)
    assert np.abs(scan.colors - colors).max() <= 0.5 / 255 + 1e-6
    assert scan.id == "m"
    props = read_ply_properties(tmp_path / "m.ply")
    assert np.array_equal(props["change_id"], ids) and props["change_id"].dtype == np.int32
    assert np.array_equal(props["objectId"], obj) and props["objectId"].dtype == np.uint16


def test_ply_ascii_keeps_vertex_order_and_fan_triangulates(tmp_path):
    verts, _, _ = shuffled_mesh(n_side=4, seed=1)
    rgb = (np.arange(len(verts) * 3).reshape(-1, 3) * 5 % 256).astype(int)
    polys = [[0, 1, 2], [3, 4, 5, 6], [7, 8, 9, 10, 11]]  # triangle, quad, pentagon
    lines = [
        "ply",
        "format ascii 1.0",
        "comment mixed polygons",
        f"element vertex {len(verts)}",
        "property double x",
        "property double y",
        "property double z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        f"element face {len(polys)}",
        "property list uchar int vertex_index",
        "end_header",
    ]
    lines += [f"{x!r} {y!r} {z!r} {r} {g} {b}" for (x, y, z), (r, g, b) in zip(verts.tolist(), rgb.tolist())]
    lines += [f"{len(p)} " + " ".join(map(str, p)) for p in polys]
    (tmp_path / "a.ply").write_text("\n".join(lines) + "\n\n")
    scan = read_mesh(tmp_path / "a.ply")
    assert np.array_equal(scan.vertices, verts)
    assert np.allclose(scan.colors, rgb / 255.0, atol=1e-7)
    expected = [[0, 1, 2], [3, 4, 5], [3, 5, 6], [7, 8, 9], [7, 9, 10], [7, 10, 11]]
    assert scan.faces.tolist() == expected


def test_ply_big_endian_float_colours(tmp_path):
    verts, faces, colors = shuffled_mesh(n_side=5, seed=2)
    vdt = np.dtype([("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("red", ">f4"), ("green", ">f4"), ("blue", ">f4")])
    v = np.empty(len(verts), vdt)
    for i, k in enumerate("xyz"):
        v[k] = verts[:, i]
    for i, k in enumerate(("red", "green", "blue")):
        v[k] = colors[:, i]
    f = np.empty(len(faces), np.dtype([("n", "u1"), ("i", ">i4", (3,))]))
    f["n"], f["i"] = 3, faces
    header = (
        f"ply\nformat binary_big_endian 1.0\nelement vertex {len(v)}\n"
        + "".join(f"property float {k}\n" for k in ("x", "y", "z", "red", "green", "blue"))
        + f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    (tmp_path / "be.ply").write_bytes(header.encode() + v.tobytes() + f.tobytes())
    scan = read_mesh(tmp_path / "be.ply")
    assert np.array_equal(scan.vertices, verts.astype(np.float32).astype(np.float64))
    assert np.array_equal(scan.faces, faces)
    assert np.allclose(scan.colors, colors, atol=1e-7)


def test_ply_binary_mixed_polygon_sizes(tmp_path):
    # Triangles and quads in one binary face element take the record-by-record path.
    verts = np.random.default_rng(3).random((8, 3))
    header = (
        "ply\nformat binary_little_endian 1.0\nelement vertex 8\nproperty float x\n"
        "property float y\nproperty float z\nelement face 3\nproperty uchar flags\n"
        "property list uchar uint vertex_indices\nend_header\n"
    )
    body = verts.astype("<f4").tobytes()
    for poly in ([0, 1, 2], [3, 4, 5, 6], [7, 0, 3]):
        body += bytes([9, len(poly)]) + np.array(poly, "<u4").tobytes()
    (tmp_path / "mixed.ply").write_bytes(header.encode() + body)
    scan = read_mesh(tmp_path / "mixed.ply")
    assert scan.faces.tolist() == [[0, 1, 2], [3, 4, 5], [3, 5, 6], [7, 0, 3]]
    assert np.array_equal(scan.vertices, verts.astype(np.float32).astype(np.float64))
    assert np.all(scan.colors == 0.5)  # no colours in the file: grey


# ----------------------------------------------------------------------------- OBJ


def test_obj_vertex_colours_round_trip_keeps_vertex_order(tmp_path):
    verts, faces, colors = shuffled_mesh(seed=4)
    write_obj(tmp_path / "m.obj", verts, faces, colors)
    scan = read_mesh(tmp_path / "m.obj")
    assert np.array_equal(scan.vertices, verts)
    assert np.array_equal(scan.faces, faces)
    assert np.abs(scan.colors - colors).max() < 1e-7


def test_obj_colours_0_255_face_forms_and_negative_indices(tmp_path):
    text = """# colours in 0..255, every corner form, relative indices, a quad
v 0 0 0 255 0 0
v 1 0 0 0 255 0
v 1 1 0 0 0 255
vt 0 0
vt 1 0
vn 0 0 1
f 1/1/1 2/2/1 3/1/1
v 0 1 0 255 255 255
f -4//1 -2//1 -1//1
f 1 2 3 4
v 2 2 2 51 102 153
f -1/-1 -4/-2 -3/-1
"""
    (tmp_path / "forms.obj").write_text(text)
    scan = read_mesh(tmp_path / "forms.obj")
    assert scan.vertices.tolist() == [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 2, 2]]
    # -4//1 after 4 vertices is vertex 0; -1/-1 after 5 vertices is vertex 4.
    assert scan.faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 2], [0, 2, 3], [4, 1, 2]]
    assert np.allclose(scan.colors[4], [0.2, 0.4, 0.6], atol=1e-6)
    assert np.allclose(scan.colors[:3], np.eye(3), atol=1e-7)


def test_obj_mixed_corner_forms_in_one_file(tmp_path):
    (tmp_path / "mix.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nf 1 2/1 3//1\nf 2/1/1 4 3\n")
    scan = read_mesh(tmp_path / "mix.obj")
    assert scan.faces.tolist() == [[0, 1, 2], [1, 3, 2]]


def _write_textured(tmp_path, verts, faces, uvs, corner_uv, texture_rgb):
    """An OBJ + mtl + PNG; corner_uv[f][k] is the vt index (0-based) of face f's corner k."""
    cv2.imwrite(str(tmp_path / "tex.png"), texture_rgb[:, :, ::-1])
    (tmp_path / "m.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd -s 1 1 1 tex.png\nnewmtl plain\nKd 1 0 0\n")
    lines = ["mtllib m.mtl"] + [f"v {x!r} {y!r} {z!r}" for x, y, z in verts.tolist()]
    lines += [f"vt {u!r} {v!r}" for u, v in uvs]
    lines.append("usemtl skin")
    for f, cuv in zip(faces, corner_uv):
        lines.append("f " + " ".join(f"{a + 1}/{t + 1}" for a, t in zip(f, cuv)))
    (tmp_path / "m.obj").write_text("\n".join(lines) + "\n")


def test_obj_texture_sampled_bilinearly_and_averaged_per_vertex(tmp_path):
    rng = np.random.default_rng(5)
    tex = rng.integers(0, 256, (4, 6, 3)).astype(np.uint8)  # RGB, row 0 = top
    verts = rng.normal(size=(4, 3))
    faces = [[2, 0, 1], [2, 1, 3]]
    # Vertex 0 at texel (row 3, col 0)'s centre; vertex 1 halfway between texel columns
    # 1 and 2 of row 1; vertex 2 is used with two different UVs (averaged); vertex 3
    # repeats past u = 1 (u = 1.25 == u = 0.25).
    uvs = [
        (0.5 / 6, 0.5 / 4),
        (2.0 / 6, 1 - 1.5 / 4),
        (5.5 / 6, 1 - 0.5 / 4),
        (4.5 / 6, 1 - 2.5 / 4),
        (1.25, 1 - 3.5 / 4),
    ]
    corner_uv = [[2, 0, 1], [3, 1, 4]]
    _write_textured(tmp_path, verts, faces, uvs, corner_uv, tex)
    scan = read_mesh(tmp_path / "m.obj")
    assert np.array_equal(scan.vertices, verts)
    t = tex.astype(np.float64) / 255.0
    expected = np.array(
        [
            t[3, 0],
            (t[1, 1] + t[1, 2]) / 2,  # x = 2/6 * 6 - 0.5 = 1.5
            (t[0, 5] + t[2, 4]) / 2,  # the mean of its two corners' samples
            t[3, 1],  # u = 1.25 repeats as 0.25: x = 0.25 * 6 - 0.5 = 1.0
        ]
    )
    assert np.abs(scan.colors - expected).max() < 1e-6


def test_obj_missing_texture_falls_back_to_grey(tmp_path, caplog):
    verts = np.eye(3)
    _write_textured(tmp_path, verts, [[0, 1, 2]], [(0, 0)], [[0, 0, 0]], np.zeros((2, 2, 3), np.uint8))
    (tmp_path / "tex.png").unlink()
    with caplog.at_level("WARNING"):
        scan = read_mesh(tmp_path / "m.obj")
    assert np.all(scan.colors == 0.5)
    assert "tex.png" in caplog.text


def test_sample_bilinear_interpolates_between_texel_centres():
    img = np.array([[[0.0], [1.0]], [[2.0], [3.0]]])  # 2 x 2, row 0 = top (v = 1)
    uv = np.array([[0.25, 0.75], [0.75, 0.25], [0.5, 0.5], [0.0, 1.0], [0.5, 0.75]])
    got = sample_bilinear(img, uv)[:, 0]
    assert np.allclose(got, [0.0, 3.0, 1.5, 0.0, 0.5])


def test_fan_triangulate():
    tris = fan_triangulate(np.array([5, 6, 7, 8, 9, 1, 2, 3, 0, 1]), np.array([5, 3, 2]))
    assert tris.tolist() == [[5, 6, 7], [5, 7, 8], [5, 8, 9], [1, 2, 3]]


# ----------------------------------------------------------------------------- glTF


def test_glb_round_trip_keeps_vertex_order_and_turns_y_up_into_z_up(tmp_path):
    import trimesh

    verts, faces, colors = shuffled_mesh(seed=6)
    verts = verts.astype(np.float32).astype(np.float64)  # glTF stores float32
    rgba = np.hstack([np.round(colors * 255), np.full((len(verts), 1), 255)]).astype(np.uint8)
    yup = np.stack([verts[:, 0], verts[:, 2], -verts[:, 1]], 1)  # Z-up -> glTF's Y-up
    trimesh.Trimesh(yup, faces, vertex_colors=rgba, process=False).export(tmp_path / "m.glb")
    scan = read_mesh(tmp_path / "m.glb")
    assert np.array_equal(scan.vertices, verts)
    assert np.array_equal(scan.faces, faces)
    assert np.abs(scan.colors - rgba[:, :3] / 255.0).max() < 1e-6


# ----------------------------------------------------------------------------- bad input


def _ply_header(n_vertex, n_face=0, fmt="ascii"):
    return (
        f"ply\nformat {fmt} 1.0\nelement vertex {n_vertex}\nproperty float x\nproperty float y\n"
        f"property float z\nelement face {n_face}\nproperty list uchar int vertex_indices\nend_header\n"
    )


def _raises(path, match):
    with pytest.raises(InputError, match=match) as info:
        read_mesh(path)
    assert str(path) in str(info.value)  # the message names the file
    return info.value


def test_missing_file(tmp_path):
    _raises(tmp_path / "nope.ply", "not found")


def test_unknown_extension(tmp_path):
    (tmp_path / "m.stl").write_text("solid x")
    _raises(tmp_path / "m.stl", "unknown mesh format")


def test_unreadable_ply_and_obj(tmp_path):
    (tmp_path / "junk.ply").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    _raises(tmp_path / "junk.ply", "not a PLY file")
    (tmp_path / "junk.obj").write_bytes(b"\x00\x01\x02binary")
    _raises(tmp_path / "junk.obj", "binary data")
    (tmp_path / "junk.glb").write_bytes(b"glTF garbage")
    _raises(tmp_path / "junk.glb", "cannot read")


def test_empty_mesh(tmp_path):
    (tmp_path / "e.ply").write_text(_ply_header(0))
    _raises(tmp_path / "e.ply", "empty")
    (tmp_path / "e.obj").write_text("# nothing here\n")
    _raises(tmp_path / "e.obj", "empty")


def test_nan_and_inf_vertices(tmp_path):
    (tmp_path / "nan.ply").write_text(_ply_header(3, 1) + "0 0 0\n1 nan 0\n0 1 0\n3 0 1 2\n")
    err = _raises(tmp_path / "nan.ply", "NaN or infinite")
    assert "vertex 1" in str(err)
    (tmp_path / "inf.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 inf 0\nf 1 2 3\n")
    assert "vertex 2" in str(_raises(tmp_path / "inf.obj", "NaN or infinite"))


def test_faces_past_the_vertices(tmp_path):
    (tmp_path / "f.ply").write_text(_ply_header(3, 1) + "0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n")
    _raises(tmp_path / "f.ply", "vertex 3 but the mesh has 3 vertices")
    (tmp_path / "neg.ply").write_text(_ply_header(3, 1) + "0 0 0\n1 0 0\n0 1 0\n3 0 -1 2\n")
    _raises(tmp_path / "neg.ply", "vertex -1")
    (tmp_path / "f.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    _raises(tmp_path / "f.obj", "vertex 8 but the mesh has 3 vertices")
    (tmp_path / "neg.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 -3\n")
    _raises(tmp_path / "neg.obj", "vertex -1")


def test_truncated_binary_ply(tmp_path):
    verts, faces, _ = shuffled_mesh(n_side=4)
    write_ply(tmp_path / "ok.ply", verts, faces)
    data = (tmp_path / "ok.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[:-7])
    _raises(tmp_path / "cut.ply", "truncated PLY.*'face'")
    header_end = data.index(b"end_header\n") + len(b"end_header\n")
    (tmp_path / "cut2.ply").write_bytes(data[: header_end + 30])
    _raises(tmp_path / "cut2.ply", "truncated PLY.*'vertex'")


def test_malformed_ply_header(tmp_path):
    (tmp_path / "h1.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n0\n")
    _raises(tmp_path / "h1.ply", "no 'end_header'")
    (tmp_path / "h2.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty quaternion x\nend_header\n0\n")
    _raises(tmp_path / "h2.ply", "line 4.*unknown property type")
    (tmp_path / "h3.ply").write_text("ply\nelement vertex 1\nproperty float x\nend_header\n0\n")
    _raises(tmp_path / "h3.ply", "no 'format' line")
    (tmp_path / "h4.ply").write_text("ply\nformat ascii 1.0\nelement vertex many\nend_header\n")
    _raises(tmp_path / "h4.ply", "line 3")


def test_malformed_text_data(tmp_path):
    (tmp_path / "a.ply").write_text(_ply_header(2) + "0 0 0\n1 zero 0\n")
    _raises(tmp_path / "a.ply", "not a number")
    (tmp_path / "b.obj").write_text("v 0 0 0\nv 1 0\nf 1 2 1\n")
    _raises(tmp_path / "b.obj", "line 2")
    (tmp_path / "c.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x\n")
    _raises(tmp_path / "c.obj", "line 4: malformed face corner 'x'")
