"""A tiny 3RScan-layout folder for tests: two box rooms, a few RGB-D frames, 3RScan.json.

``make_tiny_3rscan(root)`` writes, in the real dataset's layout and file formats::

    ROOT/3RScan.json                    one reference entry with one rescan; the
                                        rescan->reference transform stored column-major
    ROOT/<id>/mesh.refined.v2.obj       textured OBJ (mtllib + usemtl + vt), 3RScan style
    ROOT/<id>/mesh.refined.mtl, mesh.refined_0.png
    ROOT/<id>/labels.instances.annotated.v2.ply   same vertex order, objectId per vertex
    ROOT/<id>/semseg.v2.json            segGroups with objectId and label
    ROOT/<id>/sequence/ (or sequence.zip)  _info.txt, frame-NNNNNN.{color.jpg,depth.pgm,pose.txt}

The scene, in the reference frame (metres, +Z up): a 4 x 3 x 2.5 m room (floor,
ceiling, four walls, each its own objectId) holding boxes on the floor. Box 7 moves
between the scans, box 8 is only in the reference (removed), box 9 only in the rescan
(added). The rescan's files are written in the rescan's own frame, i.e. mapped by the
inverse of the returned ``transform``. Frames are ray-cast from the analytic scene, so
colour and depth images agree with the meshes and the poses.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import cv2
import numpy as np

from addon.core.geometry import look_at, pixel_rays, transform_points
from addon.core.io_mesh import write_ply
from addon.core.scan import Intrinsics
from tests.scenes import quad

REFERENCE_ID = "0a1b2c3d-0000-4000-8000-00000000ref0"
RESCAN_ID = "0a1b2c3d-0000-4000-8000-0000000resc1"
ROOM_LO, ROOM_HI = np.array([0.0, 0.0, 0.0]), np.array([4.0, 3.0, 2.5])
# Palette (RGB 0..255) by objectId; a texel each in the meshes' texture.
PALETTE = {
    1: (120, 100, 80),
    2: (230, 230, 230),
    3: (200, 60, 60),
    4: (60, 160, 60),
    5: (60, 60, 200),
    6: (200, 200, 60),
    7: (220, 120, 20),
    8: (40, 200, 200),
    9: (160, 40, 160),
}
LABELS = {1: "floor", 2: "ceiling", 3: "wall", 4: "wall", 5: "wall", 6: "wall", 7: "box", 8: "box", 9: "box"}
# Boxes (objectId -> (min corner, max corner)) in the reference frame.
REFERENCE_BOXES = {7: ((0.6, 0.5, 0.0), (1.1, 0.9, 0.6)), 8: ((2.8, 2.0, 0.0), (3.3, 2.5, 0.4))}
RESCAN_BOXES = {7: ((1.9, 0.6, 0.0), (2.4, 1.0, 0.6)), 9: ((0.5, 2.1, 0.0), (0.9, 2.6, 0.5))}
COLOR_INTRINSICS = Intrinsics(fx=40.0, fy=40.0, cx=31.5, cy=23.5, width=64, height=48)
DEPTH_INTRINSICS = COLOR_INTRINSICS.scaled(32, 24)


def true_transform() -> np.ndarray:
    """(4, 4) rescan->reference: 30 deg about Z, a slight tilt, and a translation."""
    a, b = np.deg2rad(30.0), np.deg2rad(2.0)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    T = np.eye(4)
    T[:3, :3] = rz @ rx
    T[:3, 3] = [0.7, -0.4, 0.05]
    return T


def _box_surfaces(lo, hi):
    """Five faces of an axis-aligned box standing on the floor (no bottom): (o, u, v)."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    dx, dy, dz = (x1 - x0, 0, 0), (0, y1 - y0, 0), (0, 0, z1 - z0)
    return [
        ((x0, y0, z1), dx, dy),
        ((x0, y0, z0), dz, dx),
        ((x0, y1, z0), dx, dz),
        ((x0, y0, z0), dy, dz),
        ((x1, y0, z0), dz, dy),
    ]


def build_room(boxes: dict, step: float):
    """The scene as a mesh in the reference frame.

    Returns
    -------
    vertices (n, 3) float64, faces (m, 3) int64, object_ids (n,) uint16
    """
    (x0, y0, z0), (x1, y1, z1) = ROOM_LO, ROOM_HI
    X, Y, Z = (x1 - x0, 0, 0), (0, y1 - y0, 0), (0, 0, z1 - z0)
    surfaces = [
        (1, (x0, y0, z0), X, Y),
        (2, (x0, y0, z1), Y, X),
        (3, (x0, y0, z0), Z, Y),
        (4, (x1, y0, z0), Y, Z),
        (5, (x0, y0, z0), X, Z),
        (6, (x0, y1, z0), Z, X),
    ]
    for oid, (lo, hi) in boxes.items():
        surfaces += [(oid, o, u, v) for o, u, v in _box_surfaces(lo, hi)]
    verts, faces, ids, offset = [], [], [], 0
    for oid, o, u, v in surfaces:
        gv, gf = quad(o, u, v, step if oid <= 6 else step / 2)
        verts.append(gv)
        faces.append(gf + offset)
        ids.append(np.full(len(gv), oid, np.uint16))
        offset += len(gv)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(ids)


def _write_textured_obj(folder: Path, vertices, faces, object_ids):
    """3RScan-style textured OBJ: one texel per palette colour, UVs at texel centres."""
    keys = sorted(PALETTE)
    texture = np.array([[PALETTE[k] for k in keys]], np.uint8)  # (1, K, 3) RGB
    cv2.imwrite(str(folder / "mesh.refined_0.png"), texture[:, :, ::-1])
    (folder / "mesh.refined.mtl").write_text("newmtl material_0\nKa 1 1 1\nKd 1 1 1\nmap_Kd mesh.refined_0.png\n")
    slot = {k: i for i, k in enumerate(keys)}
    vt_of_vertex = np.array([slot[int(k)] for k in object_ids]) + 1
    lines = ["# tiny 3RScan fixture", "mtllib mesh.refined.mtl"]
    lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in vertices.tolist()]
    lines += [f"vt {(i + 0.5) / len(keys)!r} 0.5" for i in range(len(keys))]
    lines.append("usemtl material_0")
    lines += [
        f"f {a + 1}/{vt_of_vertex[a]} {b + 1}/{vt_of_vertex[b]} {c + 1}/{vt_of_vertex[c]}" for a, b, c in faces.tolist()
    ]
    (folder / "mesh.refined.v2.obj").write_text("\n".join(lines) + "\n")


def raycast(boxes: dict, pose_ref: np.ndarray, intr: Intrinsics):
    """Render the analytic scene from a camera->world pose in the reference frame.

    Returns
    -------
    depth (H, W) float64 camera z in metres, object_id (H, W) int (hit surface's id)
    """
    rays = pixel_rays(intr).reshape(-1, 3)  # camera z = 1, so ray parameter = depth
    d = rays @ pose_ref[:3, :3].T
    o = pose_ref[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        # Leaving the room: per axis the wall the ray points at.
        t_axis = np.where(d > 0, (ROOM_HI - o) / d, (ROOM_LO - o) / d)
        t_axis[~np.isfinite(t_axis)] = np.inf
        axis = np.argmin(t_axis, axis=1)
        depth = t_axis[np.arange(len(d)), axis]
        positive = d[np.arange(len(d)), axis] > 0
        wall = {(0, False): 3, (0, True): 4, (1, False): 5, (1, True): 6, (2, False): 1, (2, True): 2}
        ids = np.array([wall[(int(a), bool(p))] for a, p in zip(axis, positive)])
        for oid, (lo, hi) in boxes.items():
            t1, t2 = (np.asarray(lo) - o) / d, (np.asarray(hi) - o) / d
            near = np.nanmax(np.minimum(t1, t2), axis=1)
            far = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (near <= far) & (near > 0) & (near < depth)
            depth[hit], ids[hit] = near[hit], oid
    return depth.reshape(intr.height, intr.width), ids.reshape(intr.height, intr.width)


def camera_poses(n: int) -> np.ndarray:
    """(n, 4, 4) camera->world poses in the reference frame, inside the room."""
    centre = (ROOM_LO + ROOM_HI) / 2
    poses = []
    for i in range(n):
        a = 2 * np.pi * i / n
        eye = centre + [0.9 * np.cos(a), 0.6 * np.sin(a), 0.2 + 0.1 * (i % 2)]
        target = np.array([centre[0] - 1.6 * np.cos(a + 0.4), centre[1] - 1.2 * np.sin(a + 0.4), 0.4])
        poses.append(look_at(eye, target))
    return np.stack(poses)


def _write_sequence(
    folder: Path, boxes: dict, poses_ref: np.ndarray, to_own: np.ndarray, pose_scale: float, as_zip: bool
):
    """Frames of one scan; poses are stored in the scan's own frame (``to_own @ pose``)."""
    files = {}
    fx, fy, cx, cy = COLOR_INTRINSICS.fx, COLOR_INTRINSICS.fy, COLOR_INTRINSICS.cx, COLOR_INTRINSICS.cy
    dfx, dfy, dcx, dcy = DEPTH_INTRINSICS.fx, DEPTH_INTRINSICS.fy, DEPTH_INTRINSICS.cx, DEPTH_INTRINSICS.cy
    files["_info.txt"] = (
        "m_versionNumber = 4\nm_sensorName = StructureIO\n"
        f"m_colorWidth = {COLOR_INTRINSICS.width}\nm_colorHeight = {COLOR_INTRINSICS.height}\n"
        f"m_depthWidth = {DEPTH_INTRINSICS.width}\nm_depthHeight = {DEPTH_INTRINSICS.height}\n"
        "m_depthShift = 1000\n"
        f"m_calibrationColorIntrinsic = {fx} 0 {cx} 0 0 {fy} {cy} 0 0 0 1 0 0 0 0 1 \n"
        "m_calibrationColorExtrinsic = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1 \n"
        f"m_calibrationDepthIntrinsic = {dfx} 0 {dcx} 0 0 {dfy} {dcy} 0 0 0 1 0 0 0 0 1 \n"
        "m_calibrationDepthExtrinsic = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1 \n"
        f"m_frames.size = {len(poses_ref)}\n"
    ).encode()
    palette = np.zeros((max(PALETTE) + 1, 3), np.uint8)
    for k, rgb in PALETTE.items():
        palette[k] = rgb
    for i, pose in enumerate(poses_ref):
        _, ids = raycast(boxes, pose, COLOR_INTRINSICS)
        depth, _ = raycast(boxes, pose, DEPTH_INTRINSICS)
        own = to_own @ pose
        own[:3, 3] *= pose_scale
        stem = f"frame-{i:06d}"
        files[f"{stem}.color.jpg"] = cv2.imencode(".jpg", palette[ids][:, :, ::-1])[1].tobytes()
        files[f"{stem}.depth.pgm"] = cv2.imencode(".pgm", np.round(depth * 1000).astype(np.uint16))[1].tobytes()
        files[f"{stem}.pose.txt"] = "".join(" ".join(repr(x) for x in row) + "\n" for row in own.tolist()).encode()
    if as_zip:
        with zipfile.ZipFile(folder / "sequence.zip", "w", zipfile.ZIP_DEFLATED) as zf:
            for name, data in files.items():
                zf.writestr(name, data)
    else:
        (folder / "sequence").mkdir()
        for name, data in files.items():
            (folder / "sequence" / name).write_bytes(data)


def _write_scan(
    root: Path, scan_id: str, boxes: dict, step: float, to_own: np.ndarray, poses_ref, pose_scale: float, as_zip: bool
):
    folder = root / scan_id
    folder.mkdir(parents=True)
    verts_ref, faces, ids = build_room(boxes, step)
    verts_own = transform_points(to_own, verts_ref)
    _write_textured_obj(folder, verts_own, faces, ids)
    colors = np.array([PALETTE[int(k)] for k in ids]) / 255.0
    write_ply(
        folder / "labels.instances.annotated.v2.ply", verts_own, faces, colors, vertex_properties={"objectId": ids}
    )
    groups = [{"id": int(k), "objectId": int(k), "label": LABELS[int(k)], "segments": []} for k in np.unique(ids)]
    (folder / "semseg.v2.json").write_text(json.dumps({"scan_id": scan_id, "segGroups": groups}))
    _write_sequence(folder, boxes, poses_ref, to_own, pose_scale, as_zip)
    return verts_ref, verts_own, ids


def make_tiny_3rscan(root, zip_sequence: bool = False, n_frames: int = 6, pose_scale: float = 1.0) -> dict:
    """Write the tiny 3RScan folder into ``root`` (created if missing).

    Parameters
    ----------
    root : str or os.PathLike
    zip_sequence : bool
        Write ``sequence.zip`` instead of a ``sequence/`` folder.
    n_frames : int
        Frames per scan.
    pose_scale : float
        Multiplies the stored pose translations (1000 imitates millimetre poses).

    Returns
    -------
    dict with ``root``, ``reference_id``, ``rescan_id``, ``transform`` (4, 4)
    rescan->reference, ``reference_vertices`` (n, 3), ``rescan_vertices_own`` (the
    rescan file's coordinates), ``rescan_vertices_reference`` (the same vertices in the
    reference frame), ``reference_object_ids``/``rescan_object_ids`` (n,) uint16,
    ``reference_boxes``/``rescan_boxes`` (objectId -> (min, max) in the reference
    frame), ``moved``/``removed``/``added`` objectIds, ``rescan_poses_own`` and
    ``rescan_poses_reference`` (n_frames, 4, 4) in metres, ``intrinsics`` and
    ``depth_intrinsics``.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    T = true_transform()
    T_inv = np.linalg.inv(T)
    poses_ref = camera_poses(n_frames)
    ref_verts, _, ref_ids = _write_scan(
        root, REFERENCE_ID, REFERENCE_BOXES, 0.25, np.eye(4), poses_ref, pose_scale, zip_sequence
    )
    res_verts_ref, res_verts_own, res_ids = _write_scan(
        root, RESCAN_ID, RESCAN_BOXES, 0.2, T_inv, poses_ref, pose_scale, zip_sequence
    )
    (lo_a, _), (lo_b, _) = REFERENCE_BOXES[7], RESCAN_BOXES[7]
    move = np.eye(4)
    move[:3, 3] = np.subtract(lo_b, lo_a)  # box 7's motion, reference -> rescan place
    index = [
        {
            "reference": REFERENCE_ID,
            "type": "validation",
            "scans": [
                {
                    "reference": RESCAN_ID,
                    "transform": T.T.reshape(-1).tolist(),  # column-major, as in 3RScan
                    "rigid": [
                        {"instance_reference": 7, "instance_rescan": 7, "transform": move.T.reshape(-1).tolist()}
                    ],
                    "removed": [8],
                    "nonrigid": [],
                }
            ],
        }
    ]
    (root / "3RScan.json").write_text(json.dumps(index, indent=1))
    return {
        "root": root,
        "reference_id": REFERENCE_ID,
        "rescan_id": RESCAN_ID,
        "transform": T,
        "reference_vertices": ref_verts,
        "rescan_vertices_own": res_verts_own,
        "rescan_vertices_reference": res_verts_ref,
        "reference_object_ids": ref_ids,
        "rescan_object_ids": res_ids,
        "reference_boxes": dict(REFERENCE_BOXES),
        "rescan_boxes": dict(RESCAN_BOXES),
        "moved": [7],
        "removed": [8],
        "added": [9],
        "rescan_poses_reference": poses_ref,
        "rescan_poses_own": np.einsum("ij,njk->nik", T_inv, poses_ref),
        "intrinsics": COLOR_INTRINSICS,
        "depth_intrinsics": DEPTH_INTRINSICS,
    }
