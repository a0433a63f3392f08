"""'Never seen' is not 'empty': seeds need the other scan's own cameras to have looked
through the place; a half-room rescan of an unchanged room gives no objects."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("embreex")

from addon.core.geometry import look_at, pixel_rays
from addon.core.pipeline import Detection, DetectParams
from addon.core.raycast import RayCaster
from addon.core.scan import Frames, Intrinsics, Scan
from addon.core.visibility import frame_depths, seen_free
from scenes import box, merge, quad

INTR = Intrinsics(200.0, 200.0, 159.5, 119.5, 320, 240)


def _room(spacing=0.04):
    """Floor, four walls and two cabinets; (vertices, faces, colours)."""
    parts = [
        quad((0, 0, 0), (4, 0, 0), (0, 4, 0), spacing),
        quad((0, 0, 0), (4, 0, 0), (0, 0, 2.4), spacing),
        quad((0, 4, 0), (4, 0, 0), (0, 0, 2.4), spacing),
        quad((0, 0, 0), (0, 4, 0), (0, 0, 2.4), spacing),
        quad((4, 0, 0), (0, 4, 0), (0, 0, 2.4), spacing),
        box((2.0, 1.3, 0.4), (0.6, 0.5, 0.8), spacing)[:2],
        box((2.2, 2.8, 0.35), (0.8, 0.4, 0.7), spacing)[:2],
    ]
    v, f, part = merge(parts)
    palette = np.array(
        [
            (0.55, 0.45, 0.35),
            (0.85, 0.85, 0.8),
            (0.8, 0.82, 0.85),
            (0.75, 0.8, 0.7),
            (0.8, 0.75, 0.7),
            (0.2, 0.4, 0.8),
            (0.7, 0.3, 0.2),
        ]
    )
    rng = np.random.default_rng(0)
    col = np.clip(palette[part] + rng.normal(0, 0.02, (len(v), 3)), 0, 1)
    return v, f, col


def _poses(x, look_dx, n=10):
    """Hand-held-like poses along y at ``x``, looking across the room by ``look_dx``."""
    return np.stack([look_at((x, y, 1.5), (x + look_dx, 2.0 + 0.8 * (y - 2.0), 0.3)) for y in np.linspace(0.6, 3.4, n)])


def _reconstruct(name, v, f, col, poses):
    """The scan a trajectory gives: only triangles one of its rays hits survive (holes
    behind objects and wherever it never looked), with the poses as its frames."""
    caster = RayCaster(v, f)
    rays = pixel_rays(INTR).reshape(-1, 3)
    seen = np.zeros(len(f), dtype=bool)
    for pose in poses:
        _, tri, _, _ = caster.cast_rays(np.broadcast_to(pose[:3, 3], rays.shape), rays @ pose[:3, :3].T)
        seen[tri[tri >= 0]] = True
    keep = f[seen]
    used = np.unique(keep)
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    return Scan(name, v[used], remap[keep], col[used], frames=Frames(INTR, poses))


@pytest.fixture(scope="module")
def half_room():
    v, f, col = _room()
    # The reference looks east from the west side; the rescan looks west from the east
    # side and so sees the cabinets' faces (and the floor behind them) the reference never did.
    reference = _reconstruct("reference", v, f, col, _poses(0.4, 3.0))
    rescan = _reconstruct("rescan", v, f, col, _poses(3.6, -3.0))
    return reference, rescan, len(v)


def test_seen_free_counts_views_that_looked_through_a_point():
    pose = look_at((0, 0, 1), (3, 0, 1))  # looks along +x at a wall 3 m away
    depth = np.full((INTR.height, INTR.width), 3.0, dtype=np.float32)
    depth[:, :20] = np.nan  # no measurement on the left edge
    pts = np.array(
        [
            [1.5, 0, 1],  # in front of the wall: seen free
            [2.98, 0, 1],  # on the wall (within the margin): not free
            [4.0, 0, 1],  # behind the wall: not free
            [1.5, 0, 3.5],  # outside the image: not judged
            [-1.0, 0, 1],  # behind the camera
            [1.5, 1.43, 1],
        ]
    )  # projects into the unmeasured strip
    assert (INTR.cx + INTR.fx * (-1.43) / 1.5) < 20  # (the last point's column)
    free = seen_free(pts, [(pose, INTR, depth)] * 2, margin=0.05)
    assert free.tolist() == [2, 0, 0, 0, 0, 0]


def test_half_room_rescan_without_change_gives_no_objects(half_room):
    reference, rescan, n_room = half_room
    # Each scan covers about half the room (measured 54 %): the reconstruction holes are real.
    assert reference.n_vertices < 0.6 * n_room and rescan.n_vertices < 0.6 * n_room
    params = DetectParams(renderer="embree", refine_alignment=False, max_views=10)
    run = Detection(reference, rescan, params, methods=["seeds", "sam-depth", "sam-color"])
    run.run()
    for method, res in run.results.items():
        assert res.objects == [], (method, [(o.scan, len(o.vertex_indices)) for o in res.objects])
    # The holes were read as free space by the renders, and the filter is what removed them.
    dropped = run.info["seeds_dropped_unseen"]
    assert dropped["rescan"] > 100, dropped
    assert run.info["seed_vertices"]["rescan"] < 0.1 * dropped["rescan"]


def test_without_the_references_poses_its_holes_read_as_change(half_room):
    # The same pair with the reference's coverage unknown: the cabinets' east faces,
    # which only the rescan saw, come out as added objects. (Why the filter is needed.)
    reference, rescan, _ = half_room
    reference = Scan(reference.id, reference.vertices, reference.faces, reference.colors)
    params = DetectParams(renderer="embree", refine_alignment=False, max_views=10)
    res = Detection(reference, rescan, params, methods=["seeds"]).run()
    assert any(o.scan == "rescan" for o in res.objects)


def test_depth_frames_are_used_where_they_exist(half_room, tmp_path):
    import cv2

    reference = half_room[0]
    caster = RayCaster(reference.vertices, reference.faces)
    rays = pixel_rays(INTR).reshape(-1, 3)
    paths = []
    for k, pose in enumerate(reference.frames.poses):
        t, _, _, _ = caster.cast_rays(np.broadcast_to(pose[:3, 3], rays.shape), rays @ pose[:3, :3].T)
        mm = np.where(np.isfinite(t), np.round(t * 1000), 0).astype(np.uint16).reshape(INTR.height, INTR.width)
        mm[:, : INTR.width // 2] = 0  # the sensor measured nothing on the left half
        paths.append(str(tmp_path / f"frame-{k:06d}.depth.pgm"))
        cv2.imwrite(paths[-1], mm)
    frames = Frames(INTR, reference.frames.poses, depth_paths=paths, depth_intrinsics=INTR)
    views = list(frame_depths(frames))
    assert len(views) == len(paths) and np.isnan(views[0][2][:, 0]).all()
    pose = frames.poses[0]
    # A point 1 m in front of the first camera, on the left (unmeasured) and right halves.
    left = pose[:3, :3] @ np.array([-0.5, 0.0, 1.0]) + pose[:3, 3]
    right = pose[:3, :3] @ np.array([0.5, 0.0, 1.0]) + pose[:3, 3]
    free = seen_free(np.stack([left, right]), views[:1])
    assert free.tolist() == [0, 1]
