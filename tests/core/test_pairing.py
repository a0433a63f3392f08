"""Moved-object pairing: shape + colour matching, a rigid fit, and a global assignment.

Objects are meshes built from boxes / cylinders (trimesh), subdivided to a few-centimetre
vertex spacing and coloured by a texture of their local coordinates, so each scan
samples the same coloured surface. The rescan side is sampled at another spacing and
carries 2 mm of noise: its vertices never coincide with the reference's, as in real
scans. Each scan also holds a floor, so object vertex indices are offset as in a room.
"""

import numpy as np
import pytest
import trimesh
from trimesh.remesh import subdivide_to_size

from addon.core.detection_result import ChangeObject
from addon.core.errors import InputError
from addon.core.pairing import PairingParams, fit_pair, pair_objects
from addon.core.scan import Scan

REF_EDGE, RES_EDGE, NOISE = 0.02, 0.027, 0.002


def yaw_move(t, yaw_deg):
    """(4, 4) turn about +Z by ``yaw_deg`` then shift by ``t``."""
    a = np.radians(yaw_deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T[:3, 3] = t
    return T


def box(extents, centre):
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(centre))


def chair():
    """Seat, four legs and a back: 0.45 x 0.45 footprint, 0.9 m tall, bottom at z = 0."""
    parts = [box([0.45, 0.45, 0.05], [0, 0, 0.45])]
    parts += [box([0.04, 0.04, 0.43], [sx * 0.2, sy * 0.2, 0.215]) for sx in (-1, 1) for sy in (-1, 1)]
    parts.append(box([0.45, 0.05, 0.42], [0, 0.2, 0.68]))
    return trimesh.util.concatenate(parts)


def lamp():
    """A tall thin lamp: a 1.5 m pole on a small foot, a shade on top."""
    pole = trimesh.creation.cylinder(radius=0.02, height=1.5, sections=16)
    pole.apply_translation([0, 0, 0.75])
    foot = trimesh.creation.cylinder(radius=0.12, height=0.03, sections=24)
    foot.apply_translation([0, 0, 0.015])
    shade = trimesh.creation.cylinder(radius=0.15, height=0.25, sections=24)
    shade.apply_translation([0, 0, 1.5])
    return trimesh.util.concatenate([pole, foot, shade])


def wood(p):
    """Brown with stripes along local x and a darker back (y > 0.17): not symmetric."""
    c = np.array([0.55, 0.35, 0.2]) + 0.2 * np.sin(2 * np.pi * p[:, :1] / 0.15)
    c[p[:, 1] > 0.17] *= 0.5
    return c


def pattern(phase=0.0, base=(0.5, 0.5, 0.5)):
    """Smooth colour waves of the local coordinates; a 180 deg turn changes them."""

    def f(p):
        w = np.stack(
            [
                np.sin(2 * np.pi * p[:, 0] / 0.25 + phase),
                np.sin(2 * np.pi * p[:, 1] / 0.2 + phase),
                np.sin(2 * np.pi * p[:, 2] / 0.3 + phase),
            ],
            1,
        )
        return np.asarray(base) + 0.3 * w

    return f


def red(p):
    return np.array([0.75, 0.15, 0.12]) + 0.1 * np.sin(2 * np.pi * p[:, :1] / 0.2)


def blue(p):
    return np.array([0.12, 0.2, 0.75]) + 0.1 * np.sin(2 * np.pi * p[:, :1] / 0.2)


class Room:
    """Builds a reference and a rescan mesh (floor + placed objects) and their objects."""

    def __init__(self, seed=0):
        self.rng = np.random.default_rng(seed)
        self.parts = {"reference": [], "rescan": []}
        self.n = {"reference": 0, "rescan": 0}
        self.objects = []
        self.full_count = {}  # object id -> vertices before a partial view's cut
        g = np.linspace(-3, 3, 61)
        xx, yy = np.meshgrid(g, g)
        floor = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], 1)
        k = np.arange(61 * 61).reshape(61, 61)[:-1, :-1].ravel()
        faces = np.concatenate([np.stack([k, k + 1, k + 62], 1), np.stack([k, k + 62, k + 61], 1)])
        for side in self.parts:
            self._append(side, floor, faces, np.full((len(floor), 3), 0.4))

    def _append(self, side, v, f, c):
        idx = np.arange(self.n[side], self.n[side] + len(v))
        self.parts[side].append((v, f + self.n[side], c))
        self.n[side] += len(v)
        return idx

    def place(self, side, mesh, colour, T, keep=None, score=0.5):
        """Add ``mesh`` (local frame) coloured by ``colour(local points)`` at pose ``T``.

        ``keep(local points) -> bool mask`` drops the vertices a partial view misses.
        Returns the new ChangeObject.
        """
        edge = REF_EDGE if side == "reference" else RES_EDGE
        v, f = subdivide_to_size(mesh.vertices, mesh.faces, max_edge=edge)
        c = np.clip(colour(v), 0, 1)
        world = v @ T[:3, :3].T + T[:3, 3]
        if side == "rescan":
            world = world + self.rng.normal(0, NOISE, world.shape)
        idx = self._append(side, world, f, c)
        seen = np.ones(len(v), bool) if keep is None else keep(v)
        idx, pts = idx[seen], world[seen]
        obj = ChangeObject(
            id=len(self.objects) + 1,
            scan=side,
            type="removed" if side == "reference" else "added",
            vertex_indices=np.sort(idx),
            score=score,
            bbox_min=pts.min(0),
            bbox_max=pts.max(0),
            centroid=pts.mean(0),
        )
        self.objects.append(obj)
        self.full_count[obj.id] = len(v)
        return obj

    def scans(self):
        out = []
        for side in ("reference", "rescan"):
            v, f, c = (np.concatenate([p[i] for p in self.parts[side]]) for i in range(3))
            out.append(Scan(id=side, vertices=v, faces=f, colors=c, path=f"/data/{side}.ply"))
        return out

    def move(self, mesh, colour, T_old, T_move, keep_ref=None, keep_res=None):
        """Place ``mesh`` at T_old on the reference and at T_move @ T_old on the rescan."""
        a = self.place("reference", mesh, colour, T_old, keep_ref)
        b = self.place("rescan", mesh, colour, T_move @ T_old, keep_res)
        return a, b


def about(c, t, yaw_deg):
    """(4, 4) turn by ``yaw_deg`` about the vertical through ``c``, then shift by ``t``."""
    return yaw_move(np.asarray(c) + t, yaw_deg) @ yaw_move(-np.asarray(c), 0.0)


def errors(T_est, T_true, point):
    """(translation error at ``point`` in metres, rotation angle of R_est^T R_true in deg)."""
    p = np.append(point, 1.0)
    dt = float(np.linalg.norm((T_est @ p - T_true @ p)[:3]))
    R = T_est[:3, :3].T @ T_true[:3, :3]
    ang = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    return dt, ang


def full_centroid(mesh, T):
    v, _ = subdivide_to_size(mesh.vertices, mesh.faces, max_edge=REF_EDGE)
    return (v @ T[:3, :3].T + T[:3, 3]).mean(0)


def check_moved(out, a, b, T_true, centroid):
    oa = next(o for o in out if o.id == a.id)
    ob = next(o for o in out if o.id == b.id)
    assert (oa.type, ob.type) == ("moved", "moved")
    assert (oa.match, ob.match) == (b.id, a.id)
    np.testing.assert_array_equal(oa.transform, ob.transform)
    dt, ang = errors(oa.transform, T_true, centroid)
    assert dt < 0.02 and ang < 2.0, (dt, ang)
    return dt, ang


OBJECTS = {"chair": (chair, wood), "box": (lambda: box([0.6, 0.4, 0.5], [0, 0, 0.25]), pattern())}
MOVES = {"large": ([1.0, 0.6, 0.0], 40.0), "small": ([0.08, -0.06, 0.0], 15.0)}


@pytest.mark.parametrize("shape", OBJECTS)
@pytest.mark.parametrize("move", MOVES)
def test_moved_object_is_recovered(shape, move):
    make, colour = OBJECTS[shape]
    mesh = make()
    T_old = yaw_move([-1.0, 0.5, 0.0], 10.0)
    # The move is a shift of the object's centroid and a turn about it.
    c = full_centroid(mesh, T_old)
    T_true = about(c, *MOVES[move])
    room = Room()
    a, b = room.move(mesh, colour, T_old, T_true)
    ref, res = room.scans()
    fits = {}
    out = pair_objects(ref, res, room.objects, fits=fits)
    dt, ang = check_moved(out, a, b, T_true, c)
    fit = fits[a.id, b.id]
    print(
        f"{shape} {move}: {dt * 100:.2f} cm, {ang:.2f} deg, q {fit.quality:.3f}, "
        f"overlap {fit.overlap:.3f}, rmse {fit.rmse * 1000:.2f} mm"
    )
    # 2 mm noise, different sampling: a tight fit, most points inliers both ways.
    assert fit.rmse < 0.005 and min(fit.overlap_reference, fit.overlap_rescan) > 0.9
    # Pairing types the objects; it leaves their detection scores (0.5) alone.
    for o, before in zip(out, room.objects):
        assert o.score == before.score


@pytest.mark.parametrize("side", ["reference", "rescan"])
def test_partial_view_still_pairs(side):
    mesh, colour = chair(), wood
    T_old = yaw_move([0.5, -1.0, 0.0], -20.0)
    c = full_centroid(mesh, T_old)
    T_true = about(c, [-0.9, 0.7, 0.0], 40.0)
    # One side misses the 30 % of its vertices with the largest local x (one flank unseen).
    cut = lambda v: v[:, 0] < np.quantile(v[:, 0], 0.7)  # noqa: E731
    room = Room()
    a, b = room.move(mesh, colour, T_old, T_true, **{"keep_ref" if side == "reference" else "keep_res": cut})
    partial = a if side == "reference" else b
    assert 0.62 < len(partial.vertex_indices) / room.full_count[partial.id] < 0.72
    ref, res = room.scans()
    fits = {}
    out = pair_objects(ref, res, room.objects, fits=fits)
    dt, ang = check_moved(out, a, b, T_true, c)
    fit = fits[a.id, b.id]
    print(
        f"partial {side}: {dt * 100:.2f} cm, {ang:.2f} deg, q {fit.quality:.3f}, "
        f"overlaps {fit.overlap_reference:.3f}/{fit.overlap_rescan:.3f}"
    )
    # The partial side is covered; the whole side only where the partial one saw it.
    other = fit.overlap_rescan if side == "reference" else fit.overlap_reference
    assert fit.overlap > 0.9 and other < 0.85


def test_different_shapes_are_not_paired():
    room = Room()
    a = room.place("reference", lamp(), pattern(base=(0.6, 0.6, 0.55)), yaw_move([-1, 0, 0], 0))
    b = room.place(
        "rescan", box([1.0, 0.6, 0.35], [0, 0, 0.175]), pattern(base=(0.6, 0.6, 0.55)), yaw_move([1, 0.5, 0], 30)
    )
    ref, res = room.scans()
    fits = {}
    out = pair_objects(ref, res, room.objects, fits=fits)
    assert [o.type for o in out] == ["removed", "added"]
    assert all(o.match is None and o.transform is None and o.score == 0.5 for o in out)
    assert "sizes differ" in fits[a.id, b.id].reason
    # Without the size gate the fit itself rejects them: a pole does not lie on a box.
    fit = fit_pair(ref, res, a, b, PairingParams(min_size_ratio=0.0))
    print(
        f"lamp vs box: extent ratio {fits[a.id, b.id].size_ratio:.2f}, fit overlap "
        f"{fit.overlap:.3f}, rmse {fit.rmse * 1000:.1f} mm"
    )
    assert not fit.accepted and fit.overlap < 0.6


def test_different_colours_are_not_paired():
    room = Room()
    a = room.place("reference", box([0.5, 0.4, 0.45], [0, 0, 0.225]), red, yaw_move([-1, 0, 0], 0))
    b = room.place("rescan", box([0.52, 0.4, 0.45], [0, 0, 0.225]), blue, yaw_move([1, 0.5, 0], 30))
    ref, res = room.scans()
    fits = {}
    out = pair_objects(ref, res, room.objects, fits=fits)
    assert [o.type for o in out] == ["removed", "added"]
    assert "colours differ" in fits[a.id, b.id].reason
    # Without the histogram gate the matched points' colours still disagree everywhere.
    fit = fit_pair(ref, res, a, b, PairingParams(min_color_similarity=0.0))
    print(f"red vs blue: histogram similarity {fit.color_similarity:.3f}, fit overlap {fit.overlap:.3f}")
    assert not fit.accepted and fit.overlap < 0.1 and fit.color_similarity < 0.1


def test_white_and_black_boxes_are_not_paired():
    room = Room()
    shape = box([0.5, 0.4, 0.45], [0, 0, 0.225])
    a = room.place("reference", shape, pattern(base=(0.8, 0.8, 0.8)), yaw_move([-1, 0, 0], 0))
    b = room.place("rescan", shape, lambda p: 0.25 * pattern(base=(0.8, 0.8, 0.8))(p), yaw_move([1, 0.5, 0], 30))
    ref, res = room.scans()
    fits = {}
    out = pair_objects(ref, res, room.objects, fits=fits)
    assert [o.type for o in out] == ["removed", "added"]
    # Normalised colours (and so the histograms) are alike: brightness tells them apart.
    assert fits[a.id, b.id].color_similarity > 0.9
    assert "brightness differs" in fits[a.id, b.id].reason
    assert fits[a.id, b.id].brightness_ratio == pytest.approx(4.0, rel=0.05)
    fit = fit_pair(ref, res, a, b, PairingParams(max_brightness_ratio=10.0))
    assert fit.accepted  # only that gate stood between them


def test_two_moves_and_a_distractor_are_assigned_right():
    room = Room(seed=1)
    box_mesh = box([0.6, 0.4, 0.5], [0, 0, 0.25])
    ch_old, box_old = yaw_move([-1.5, -1.0, 0], 0), yaw_move([1.0, -1.5, 0], 75)
    ch_move = about(full_centroid(chair(), ch_old), [2.0, 1.6, 0], 40)
    box_move = about(full_centroid(box_mesh, box_old), [-0.5, 2.0, 0], -120)
    # The rescan was captured darker (exposure): its colours are 80 % of the reference's.
    dim = lambda f: lambda p: 0.8 * f(p)  # noqa: E731
    a1 = room.place("reference", chair(), wood, ch_old)
    a2 = room.place("reference", box_mesh, pattern(), box_old)
    # Distractor: an added box of the same size and palette but its own texture, listed
    # first so that a greedy first-come pairing would take it.
    d = room.place("rescan", box_mesh, dim(pattern(phase=2.0)), yaw_move([0.2, 0.3, 0], 10))
    b2 = room.place("rescan", box_mesh, dim(pattern()), box_move @ box_old)
    b1 = room.place("rescan", chair(), dim(wood), ch_move @ ch_old)
    ref, res = room.scans()
    fits = {}
    out = pair_objects(ref, res, room.objects, fits=fits)
    e1 = check_moved(out, a1, b1, ch_move, full_centroid(chair(), ch_old))
    e2 = check_moved(out, a2, b2, box_move, full_centroid(box_mesh, box_old))
    od = next(o for o in out if o.id == d.id)
    assert od.type == "added" and od.match is None and od.score == 0.5
    true, distractor = fits[a2.id, b2.id], fits[a2.id, d.id]
    print(
        f"assignment: chair {e1[0] * 100:.2f} cm {e1[1]:.2f} deg, box {e2[0] * 100:.2f} cm "
        f"{e2[1]:.2f} deg; box overlap true {true.overlap:.3f} vs distractor "
        f"{distractor.overlap:.3f} (histogram similarity {distractor.color_similarity:.2f})"
    )
    # The distractor passes the histogram gate; the texture of the fitted points rejects it.
    assert distractor.color_similarity > 0.5 and "overlap" in distractor.reason
    assert true.overlap > 0.9 and distractor.overlap < 0.4
    # Chair against box is rejected as well.
    assert not fits[a1.id, b2.id].accepted and not fits[a2.id, b1.id].accepted


def test_inputs_are_not_modified_and_small_objects_skipped():
    room = Room()
    a, b = room.move(chair(), wood, yaw_move([0, 0, 0], 0), yaw_move([1, 0, 0], 20))
    ref, res = room.scans()
    before = [(o.type, o.score, o.match) for o in room.objects]
    out = pair_objects(ref, res, room.objects)
    assert [o.type for o in out] == ["moved", "moved"]
    assert [(o.type, o.score, o.match) for o in room.objects] == before
    # Objects under min_vertices are never paired.
    out = pair_objects(ref, res, room.objects, min_vertices=len(a.vertex_indices) + 1)
    assert [o.type for o in out] == ["removed", "added"]


def test_bad_objects_raise_input_error():
    room = Room()
    a, b = room.move(box([0.4, 0.4, 0.4], [0, 0, 0.2]), pattern(), yaw_move([0, 0, 0], 0), yaw_move([1, 0, 0], 20))
    ref, res = room.scans()
    b.vertex_indices = np.append(b.vertex_indices, res.n_vertices + 5)
    with pytest.raises(InputError, match=r"/data/rescan.ply: object 2: vertex indices outside"):
        pair_objects(ref, res, [a, b])
    b.vertex_indices = b.vertex_indices[:-1]
    b.scan = "other"
    with pytest.raises(InputError, match="scan must be 'reference' or 'rescan'"):
        pair_objects(ref, res, [a, b])
    with pytest.raises(InputError, match="min_overlap"):
        pair_objects(ref, res, [a], min_overlap=0.0)


def test_faces_inside_an_object_found_from_its_own_vertices():
    from addon.core.pairing import _faces_inside, _vertex_faces

    rng = np.random.default_rng(0)
    room = Room()
    room.place("reference", chair(), wood, yaw_move([0, 0, 0], 0))
    ref, _ = room.scans()
    inc = _vertex_faces(ref)
    for size in (3, 200, ref.n_vertices // 3):
        idx = rng.choice(ref.n_vertices, size, replace=False)  # unsorted, as objects may be
        inside = np.zeros(ref.n_vertices, bool)
        inside[idx] = True
        local = np.full(ref.n_vertices, -1)
        local[idx] = np.arange(size)
        want = local[ref.faces[inside[ref.faces].all(1)]]
        np.testing.assert_array_equal(_faces_inside(ref, idx, inc), want)


def test_candidates_bound_the_fits_and_keep_the_true_partner():
    """Eight look-alike boxes moved among eight more: every pair passes the cheap gates,
    but only the few most similar partners of each object are fitted."""
    room = Room(seed=3)
    truth = []
    for k in range(8):
        ext = [0.5 + 0.03 * k, 0.4, 0.45 + 0.02 * (k % 3)]
        mesh = box(ext, [0, 0, ext[2] / 2])
        colour = pattern(phase=0.7 * k)
        old = yaw_move([-2.5 + 0.7 * k, -2.0, 0], 30 * k)
        a, b = room.move(mesh, colour, old, about(old[:3, 3], [0.3, 3.0, 0], 25 * k))
        truth.append((a.id, b.id))
    ref, res = room.scans()
    fits_all, fits_few = {}, {}
    everything = pair_objects(ref, res, room.objects, fits=fits_all, max_candidates=0)
    few = pair_objects(ref, res, room.objects, fits=fits_few, max_candidates=1)
    fitted = lambda fits: sum(f.transform is not None for f in fits.values())  # noqa: E731
    assert len(fits_few) == len(fits_all) == 64
    assert fitted(fits_all) >= 30 and fitted(fits_few) <= 2 * 8
    for out in (everything, few):
        assert {(o.id, o.match) for o in out if o.scan == "reference"} == set(truth)
    skipped = [f for f in fits_few.values() if f.transform is None and "most similar" in f.reason]
    assert skipped and all(not f.accepted for f in skipped)
    # The distance gate: nothing travels farther than max_move.
    far = pair_objects(ref, res, room.objects, max_move=1.0)
    assert all(o.type != "moved" for o in far)
