"""Trimmed point-to-plane ICP refinement on a synthetic room with changed objects."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from addon.core.align import refine_alignment
from addon.core.errors import InputError
from addon.core.geometry import transform_points

ROOM = (5.0, 4.0, 2.5)


def sample_box_faces(lo, hi, n, rng, faces=("x0", "x1", "y0", "y1", "z1")):
    """n random points (and outward normals) on the chosen faces of an axis-aligned box."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    spec = {"x0": (0, lo), "x1": (0, hi), "y0": (1, lo), "y1": (1, hi), "z0": (2, lo), "z1": (2, hi)}
    areas = []
    for f in faces:
        ax = spec[f][0]
        o = [a for a in range(3) if a != ax]
        areas.append(np.prod(hi[o] - lo[o]))
    which = rng.choice(len(faces), n, p=np.array(areas) / np.sum(areas))
    pts = lo + rng.random((n, 3)) * (hi - lo)
    nrm = np.zeros((n, 3))
    for k, f in enumerate(faces):
        ax, plane = spec[f]
        sel = which == k
        pts[sel, ax] = plane[ax]
        nrm[sel, ax] = 1.0 if plane is hi else -1.0
    return pts, nrm


def room(n, rng, walls=("x0", "y1", "x1"), extent=None):
    """Floor + walls of the room (inner surfaces), normals pointing into the room."""
    X, Y, Z = ROOM if extent is None else extent
    parts = []
    area = {"z": X * Y, "x0": Y * Z, "x1": Y * Z, "y1": X * Z}
    total = sum(area[k] for k in ("z",) + walls)
    for k in ("z",) + walls:
        m = int(n * area[k] / total)
        p = rng.random((m, 3)) * (X, Y, Z)
        q = np.zeros((m, 3))
        if k == "z":
            p[:, 2], q[:, 2] = 0.0, 1.0
        elif k == "x0":
            p[:, 0], q[:, 0] = 0.0, 1.0
        elif k == "x1":
            p[:, 0], q[:, 0] = X, -1.0
        else:
            p[:, 1], q[:, 1] = Y, -1.0
        parts.append((p, q))
    return np.concatenate([p for p, _ in parts]), np.concatenate([q for _, q in parts])


TABLE = ((1.0, 1.0, 0.0), (2.2, 1.8, 0.75))
SHELF = ((3.8, 3.4, 0.0), (4.8, 4.0, 1.8))
REMOVED = ((0.4, 2.6, 0.0), (1.0, 3.2, 0.5))  # only in the reference
ADDED = ((2.8, 0.8, 0.0), (3.6, 1.6, 0.9))  # only in the rescan


def scan_pair(seed=0, n_ref=60000, n_mov=40000, noise=0.002, extent=None, walls=None):
    rng = np.random.default_rng(seed)
    kw = {} if walls is None else {"walls": walls}
    ref_parts = [room(n_ref, rng, extent=extent, **kw)]
    ref_parts += [sample_box_faces(*b, 3000, rng) for b in (TABLE, SHELF, REMOVED)]
    ref = np.concatenate([p for p, _ in ref_parts])
    nrm = np.concatenate([q for _, q in ref_parts])
    # The rescan samples the same static surfaces independently (other points, noise),
    # misses the removed box and holds an added one: ~10 % of its points changed.
    mov_static = [room(n_mov, rng, extent=extent, **kw)[0]]
    mov_static += [sample_box_faces(*b, 2000, rng)[0] for b in (TABLE, SHELF)]
    static = np.concatenate(mov_static)
    added = sample_box_faces(*ADDED, int(0.11 * len(static)), rng)[0]
    mov = np.concatenate([static, added]) + rng.normal(0, noise, (len(static) + len(added), 3))
    return ref, nrm, mov, len(added) / (len(static) + len(added))


def perturbation(t=(0.012, -0.014, 0.008), axis=(0.3, -0.5, 1.0), deg=0.5, pivot=(2.5, 2, 1)):
    """4x4 rigid perturbation: rotate deg about axis through pivot, then translate."""
    axis = np.asarray(axis) / np.linalg.norm(axis)
    R = Rotation.from_rotvec(np.radians(deg) * axis).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(pivot) - R @ np.asarray(pivot) + np.asarray(t)
    return T


def residual_error(T):
    """(max displacement over the room's corners in metres, rotation angle in degrees)."""
    corners = np.array([[x, y, z] for x in (0, ROOM[0]) for y in (0, ROOM[1]) for z in (0, ROOM[2])])
    disp = np.linalg.norm(transform_points(T, corners) - corners, axis=1).max()
    return disp, np.degrees(Rotation.from_matrix(T[:3, :3]).magnitude())


def test_recovers_2cm_half_degree_with_10_percent_changed():
    ref, nrm, mov, changed = scan_pair()
    assert 0.09 < changed < 0.11
    P = perturbation()
    disp0, rot0 = residual_error(P)
    pivot = np.array([[2.5, 2.0, 1.0]])
    shift = np.linalg.norm(transform_points(P, pivot) - pivot)
    assert shift == pytest.approx(0.020, abs=1e-4)  # 2 cm at the room centre, 0.5 deg
    assert disp0 > 0.03  # up to 3.6 cm at the room's corners
    assert rot0 == pytest.approx(0.5)
    T, stats = refine_alignment(ref, nrm, transform_points(P, mov))
    disp, rot = residual_error(T @ P)
    assert stats["accepted"], stats["reason"]
    assert disp < 0.003 and rot < 0.05
    assert stats["rmse_after"] < 0.5 * stats["rmse_before"]
    assert stats["rmse_after"] < 0.003  # noise is 2 mm per axis
    assert stats["inlier_fraction"] > stats["inlier_fraction_before"]
    assert stats["inlier_fraction"] > 0.8  # the added box is the outlier share
    assert stats["rotation_deg"] == pytest.approx(0.5, abs=0.05)
    assert stats["degenerate_dims"] == 0
    assert stats["iterations"] <= 30


def test_partial_overlap_rescan_covers_half_the_room():
    ref, nrm, _, _ = scan_pair(seed=1)
    rng = np.random.default_rng(2)
    # The rescan sees only the left half (x < 2.6): floor, left and back walls, the table.
    half = room(25000, rng, walls=("x0", "y1"), extent=(2.6, 4.0, 2.5))[0]
    table = sample_box_faces(*TABLE, 2500, rng)[0]
    mov = np.concatenate([half, table]) + rng.normal(0, 0.002, (len(half) + len(table), 3))
    P = perturbation(t=(-0.015, 0.01, -0.01), deg=0.4)
    T, stats = refine_alignment(ref, nrm, transform_points(P, mov))
    disp, rot = residual_error(T @ P)
    assert stats["accepted"], stats["reason"]
    assert disp < 0.003 and rot < 0.05


def test_unconstrained_direction_is_left_alone():
    # Only a floor: x, y and yaw are unconstrained; ICP must fix z, roll, pitch without
    # sliding along the floor.
    rng = np.random.default_rng(3)
    ref = np.c_[rng.random((20000, 2)) * 4, np.zeros(20000)]
    nrm = np.tile([0.0, 0.0, 1.0], (20000, 1))
    mov = np.c_[rng.random((15000, 2)) * 4, np.zeros(15000)]
    P = perturbation(t=(0.0, 0.0, 0.02), axis=(1.0, 0.0, 0.0), deg=0.3, pivot=(2, 2, 0))
    T, stats = refine_alignment(ref, nrm, transform_points(P, mov))
    assert stats["accepted"], stats["reason"]
    assert stats["degenerate_dims"] == 3
    out = transform_points(T @ P, mov)
    assert np.abs(out[:, 2]).max() < 1e-4  # back on the floor
    slide = np.linalg.norm(out[:, :2] - mov[:, :2], axis=1).max()
    assert slide < 0.01  # tilt-only motion, no drift in x, y


def test_guard_rejects_an_implausible_correction():
    ref, nrm, mov, _ = scan_pair(seed=4, n_ref=30000, n_mov=20000)
    P = perturbation(t=(0.0, 0.0, 0.0), axis=(0, 0, 1), deg=8.0)  # beyond the 5 deg limit
    T, stats = refine_alignment(ref, nrm, transform_points(P, mov), max_dist=0.4)
    assert not stats["accepted"]
    assert "too large" in stats["reason"]
    assert np.array_equal(T, np.eye(4))
    assert stats["rotation_deg"] > 5.0
    assert stats["rmse_after"] == stats["rmse_before"]


def test_guard_rejects_when_nothing_overlaps():
    ref, nrm, mov, _ = scan_pair(seed=5, n_ref=20000, n_mov=10000)
    T, stats = refine_alignment(ref, nrm, mov + [30.0, 0.0, 0.0])
    assert not stats["accepted"] and "too few correspondences" in stats["reason"]
    assert np.array_equal(T, np.eye(4))


def test_bad_inputs_raise_input_error():
    with pytest.raises(InputError, match=r"\(n, 3\)"):
        refine_alignment(np.zeros((10, 2)), np.zeros((10, 3)), np.zeros((10, 3)))
    with pytest.raises(InputError, match="normals"):
        refine_alignment(np.zeros((10, 3)), np.zeros((9, 3)), np.zeros((10, 3)))
    with pytest.raises(InputError, match="trim"):
        refine_alignment(np.zeros((10, 3)), np.zeros((10, 3)), np.zeros((10, 3)), trim=0)
