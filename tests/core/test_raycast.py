"""Embree renderer and ray caster against analytic scenes (no bpy).

The analytic scene and the ``check_*`` functions are shared with
``tests/blender/test_render_cycles.py``, which runs the same checks on Cycles.

Scene (metres, +Z up): a 16 x 16 m grey floor at z = 0; a cube on it with six flat face
colours; a vertical square at x = -3 facing +x, rotated 7 degrees in its plane. Every
expected value comes from closed-form ray / plane / box intersections through the pixel
centres (OpenCV: integer pixel coordinates are centres).
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from addon.core.errors import InputError
from addon.core.geometry import look_at, pixel_rays, project
from addon.core.rendering import make_renderer
from addon.core.scan import Intrinsics, Scan

raycast = pytest.importorskip("addon.core.raycast")

FLOOR_HALF = 8.0
FLOOR_RGB = (0.5, 0.5, 0.5)
CUBE_LO, CUBE_HI = np.array([2.6, -0.45, 0.0]), np.array([3.4, 0.35, 0.8])
# One colour per cube face, in slab order (-x, +x, -y, +y, -z, +z); values near 0 and 1
# exercise the sRGB transfer function of the Cycles path.
CUBE_RGB = [(0.02, 0.5, 0.98), (0.9, 0.1, 0.3), (0.2, 0.7, 0.04), (0.75, 0.75, 0.1), (0.3, 0.3, 0.3), (0.1, 0.35, 0.8)]
SQUARE_X, SQUARE_CENTRE, SQUARE_HALF, SQUARE_ANGLE = -3.0, np.array([0.05, 1.35]), 0.55, 7.0
SQUARE_RGB = (0.85, 0.2, 0.6)
# Surface labels of analytic renders.
MISS, FLOOR, SQUARE = -1, 0, 1  # cube faces are 2 + slab index (0..5)

INTRINSICS = {
    "square-pixels": Intrinsics(fx=256.0, fy=256.0, cx=159.5, cy=119.5, width=320, height=240),
    # fx != fy and a principal point well off the image centre.
    "fx!=fy-offcentre": Intrinsics(fx=300.0, fy=240.0, cx=141.3, cy=131.8, width=320, height=240),
}


def _roll(pose: np.ndarray, degrees: float) -> np.ndarray:
    """``pose`` rotated about its own optical axis."""
    a = np.radians(degrees)
    R = np.eye(4)
    R[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return pose @ R


POSES = {
    # Straight down at the floor far from the objects: depth = eye height everywhere.
    "fronto": look_at((-5.0, 5.0, 1.7), (-5.0, 5.0, 0.0)),
    # Oblique view of the floor with a 20 degree roll; every pixel still sees the floor.
    "tilted": _roll(look_at((-4.0, -2.5, 1.5), (-3.0, -3.5, 0.0)), 20.0),
    "cube": look_at((0.8, -2.2, 1.6), (3.0, -0.05, 0.4)),
    "square": look_at((-1.0, 0.05, 1.35), (-3.0, 0.05, 1.35)),
}


def _square_corners() -> np.ndarray:
    """(4, 3) corners of the rotated square, counter-clockwise in its (y, z) plane."""
    a = np.radians(SQUARE_ANGLE)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    local = SQUARE_HALF * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
    yz = local @ R.T + SQUARE_CENTRE
    return np.column_stack([np.full(4, SQUARE_X), yz])


def _quad(corners, rgb):
    """A quad with its own 4 vertices: (vertices, faces (2, 3), colours)."""
    return (np.asarray(corners, float), np.array([[0, 1, 2], [0, 2, 3]]), np.tile(np.asarray(rgb, np.float32), (4, 1)))


def _cube_quads():
    lo, hi = CUBE_LO, CUBE_HI
    quads = []
    for axis in range(3):
        for side, value in enumerate((lo[axis], hi[axis])):
            a, b = [i for i in range(3) if i != axis]
            corners = np.empty((4, 3))
            corners[:, axis] = value
            corners[:, a] = [lo[a], hi[a], hi[a], lo[a]]
            corners[:, b] = [lo[b], lo[b], hi[b], hi[b]]
            quads.append(_quad(corners, CUBE_RGB[2 * axis + side]))
    return quads


def scene_parts():
    """[(label, vertices, faces, colours)] of the analytic scene, in scan order."""
    f = FLOOR_HALF
    parts = [
        (FLOOR, *_quad([[-f, -f, 0], [f, -f, 0], [f, f, 0], [-f, f, 0]], FLOOR_RGB)),
        (SQUARE, *_quad(_square_corners(), SQUARE_RGB)),
    ]
    parts += [(2 + i, *q) for i, q in enumerate(_cube_quads())]
    return parts


def analytic_scan(offset=(0.0, 0.0, 0.0)) -> Scan:
    """The scene as one Scan (moved by ``offset``), with (m,) per-face labels in ``.labels``."""
    verts, faces, colors, labels, base = [], [], [], [], 0
    for label, v, fc, c in scene_parts():
        verts.append(v + offset)
        faces.append(fc + base)
        colors.append(c)
        labels.append(np.full(len(fc), label))
        base += len(v)
    scan = Scan(
        id="analytic", vertices=np.concatenate(verts), faces=np.concatenate(faces), colors=np.concatenate(colors)
    )
    scan.labels = np.concatenate(labels)
    return scan


def analytic_render(pose: np.ndarray, intr: Intrinsics):
    """Closed-form depth (H, W) float64 (NaN = miss) and surface label (H, W) int."""
    pose = np.asarray(pose, float)
    rays = pixel_rays(intr).reshape(-1, 3) @ pose[:3, :3].T  # world dirs, camera z = 1
    o = pose[:3, 3]
    best = np.full(len(rays), np.inf)
    label = np.full(len(rays), MISS)

    def offer(t, ok, lab):
        better = ok & (t > 1e-9) & (t < best)
        best[better] = t[better]
        label[better] = lab if np.isscalar(lab) else lab[better]

    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[2] / rays[:, 2]  # floor z = 0
        p = o + t[:, None] * rays
        offer(t, (np.abs(p[:, 0]) <= FLOOR_HALF) & (np.abs(p[:, 1]) <= FLOOR_HALF), FLOOR)

        t = (SQUARE_X - o[0]) / rays[:, 0]  # square plane x = SQUARE_X
        p = o + t[:, None] * rays
        a = np.radians(SQUARE_ANGLE)
        d = p[:, 1:] - SQUARE_CENTRE
        local = d @ np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])  # R^T d
        offer(t, (np.abs(local) <= SQUARE_HALF).all(1), SQUARE)

        t0, t1 = (CUBE_LO - o) / rays, (CUBE_HI - o) / rays  # slabs
        near = np.minimum(t0, t1)
        t_in, t_out = near.max(1), np.maximum(t0, t1).min(1)
        axis = near.argmax(1)
        side = (rays[np.arange(len(rays)), axis] < 0).astype(int)  # entering the hi face
        offer(t_in, t_in <= t_out, 2 + 2 * axis + side)

    depth = np.where(np.isfinite(best), best, np.nan)
    return depth.reshape(intr.height, intr.width), label.reshape(intr.height, intr.width)


def interior(label: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels whose 8 neighbours show the same surface as they do."""
    p = np.pad(label, 1, mode="edge")
    h, w = label.shape
    same = np.ones(label.shape, bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            same &= p[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w] == label
    return same


# ---------------------------------------------------------------- shared checks
# Each takes a renderer built on analytic_scan() with intrinsics ``intr``.


def check_planes(renderer, intr: Intrinsics) -> dict:
    """Fronto-parallel and tilted floor views: every pixel hit, depth error < 1 mm."""
    errors = {}
    for name in ("fronto", "tilted"):
        expected, label = analytic_render(POSES[name], intr)
        assert (label == FLOOR).all(), "test setup: the view must see only the floor"
        view = renderer.render(POSES[name])
        assert view.depth.shape == (intr.height, intr.width) and view.depth.dtype == np.float32
        assert view.valid.all()
        errors[name] = float(np.abs(view.depth - expected).max())
        assert errors[name] < 1e-3, (name, errors[name])
    np.testing.assert_allclose(analytic_render(POSES["fronto"], intr)[0], 1.7, atol=1e-9)
    return errors


def check_cube(renderer, intr: Intrinsics) -> float:
    """Cube on the floor: same hit mask away from silhouettes, depth error < 1 mm."""
    expected, label = analytic_render(POSES["cube"], intr)
    assert (label >= 2).sum() > 2000 and (label == FLOOR).sum() > 2000 and (label == MISS).any()
    view = renderer.render(POSES["cube"])
    inner = interior(label)
    assert (view.valid == (label != MISS))[inner].all()
    both = view.valid & (label != MISS) & inner
    err = float(np.abs(view.depth - expected)[both].max())
    assert err < 1e-3, err
    return err


def _edge_distance_px(corners_uv: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(H, W) distance in pixels from each pixel centre to the nearest edge of a polygon."""
    v, u = np.mgrid[: intr.height, : intr.width]
    pts = np.stack([u, v], -1).astype(float)
    dist = np.full(u.shape, np.inf)
    for a, b in zip(corners_uv, np.roll(corners_uv, -1, 0)):
        ab = b - a
        s = np.clip(((pts - a) @ ab) / (ab @ ab), 0.0, 1.0)
        dist = np.minimum(dist, np.linalg.norm(pts - (a + s[..., None] * ab), axis=-1))
    return dist


def check_silhouette(renderer, intr: Intrinsics, jitter_px: float) -> dict:
    """Edges of the rotated square land where the pixel-centre projection puts them.

    The square's pixels must equal the analytic mask, except where a pixel centre lies
    within ``jitter_px`` of an edge (the backend's sample may sit that far from the
    centre). Per row crossing the left edge, the edge position measured from the render
    is ``first square column - 0.5``; against the analytic edge it must be within
    0.5 px on every row and unbiased on average (a half-pixel convention error would
    shift the mean by 0.5 px).
    """
    pose = POSES["square"]
    _, label = analytic_render(pose, intr)
    view = renderer.render(pose)
    square_depth = 2.0  # camera 2 m in front of the fronto-parallel square
    on_square = view.valid & (np.abs(view.depth - square_depth) < 1e-3)
    uv, _ = project(_square_corners(), intr, pose)
    wrong = on_square != (label == SQUARE)
    flipped = int(wrong.sum())
    if flipped:
        closest = float(_edge_distance_px(uv, intr)[wrong].max())
        assert closest < jitter_px, (flipped, closest)

    left = uv[np.argsort(uv[:, 0])[:2]]  # the two leftmost corners: the left edge
    (u0, v0), (u1, v1) = left[np.argsort(left[:, 1])]
    rows = np.arange(int(np.ceil(v0)), int(np.floor(v1)) + 1)
    rows = rows[on_square[rows].any(1)]
    u_edge = u0 + (rows - v0) * (u1 - u0) / (v1 - v0)
    measured = on_square[rows].argmax(1) - 0.5
    err = measured - u_edge
    assert len(rows) > 80
    assert np.abs(err).max() <= 0.5 + jitter_px, np.abs(err).max()
    assert abs(err.mean()) < 0.1, err.mean()
    return {"rows": len(rows), "max_abs": float(np.abs(err).max()), "mean": float(err.mean()), "flipped": flipped}


def check_colors(renderer, intr: Intrinsics, tol: int) -> int:
    """Flat-coloured faces come back as round(rgb * 255) within ``tol`` levels."""
    rgb_of = {FLOOR: FLOOR_RGB, SQUARE: SQUARE_RGB}
    rgb_of.update({2 + i: c for i, c in enumerate(CUBE_RGB)})
    worst, seen = 0, set()
    for name in ("cube", "square"):
        _, label = analytic_render(POSES[name], intr)
        view = renderer.render(POSES[name])
        inner = interior(label)
        assert (view.color[(label == MISS) & inner] == 0).all()
        for lab, rgb in rgb_of.items():
            mask = (label == lab) & inner
            if mask.sum() < 20:
                continue
            seen.add(lab)
            want = np.round(np.asarray(rgb) * 255).astype(int)
            diff = np.abs(view.color[mask].astype(int) - want).max()
            worst = max(worst, int(diff))
            assert diff <= tol, (lab, rgb, diff)
    assert len(seen) >= 5  # floor, square and at least three cube faces were checked
    return worst


# ---------------------------------------------------------------- embree tests


@pytest.fixture(scope="module", params=sorted(INTRINSICS))
def embree(request):
    intr = INTRINSICS[request.param]
    scan = analytic_scan()
    with make_renderer("embree", scan, intr) as renderer:
        yield renderer, intr, scan


def test_planes(embree):
    renderer, intr, _ = embree
    errors = check_planes(renderer, intr)
    assert max(errors.values()) < 1e-4  # float32 rays: far below the 1 mm requirement


def test_cube(embree):
    renderer, intr, _ = embree
    check_cube(renderer, intr)


def test_silhouette(embree):
    renderer, intr, _ = embree
    assert check_silhouette(renderer, intr, jitter_px=1e-4)["flipped"] == 0


def test_colors_exact(embree):
    renderer, intr, _ = embree
    assert check_colors(renderer, intr, tol=0) == 0  # interpolating equal colours is exact


def test_tri_id_is_the_face_hit(embree):
    renderer, intr, scan = embree
    for name in ("cube", "square", "tilted"):
        _, label = analytic_render(POSES[name], intr)
        view = renderer.render(POSES[name])
        assert view.tri_id.dtype == np.int32
        assert (view.tri_id[~view.valid] == -1).all() and (view.tri_id[view.valid] >= 0).all()
        inner = interior(label) & (label != MISS)
        assert (scan.labels[view.tri_id[inner]] == label[inner]).all()


def test_cast_rays_barycentrics_reconstruct_the_hit():
    # One triangle with red, green and blue corners: u weights vertex 1, v vertex 2.
    V = np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 2.5], [0.0, 1.0, 3.0]])
    scan = Scan("tri", V, [[0, 1, 2]], np.eye(3, dtype=np.float32))
    rng = np.random.default_rng(1)
    w = rng.dirichlet([1, 1, 1], 500)
    target = w @ V
    origins = rng.uniform(-1, 1, (500, 3)) * [1, 1, 0.2]
    caster = raycast.RayCaster(scan.vertices, scan.faces)
    t, tri, u, v = caster.cast_rays(origins, target - origins)
    inside = (w > 1e-3).all(1)  # rays aimed well inside the triangle
    assert (tri[inside] == 0).all()
    np.testing.assert_allclose(t[inside], 1.0, atol=1e-5)
    np.testing.assert_allclose(np.stack([u, v], 1)[inside], w[inside, 1:], atol=1e-5)

    miss_t, miss_tri, miss_u, _ = caster.cast_rays([[5.0, 5.0, 0.0]], [[0.0, 0.0, 1.0]])
    assert miss_tri[0] == -1 and np.isinf(miss_t[0]) and miss_u[0] == 0.0

    # The renderer's colour is the same barycentric blend of the vertex colours.
    intr = Intrinsics(200.0, 200.0, 31.5, 31.5, 64, 64)
    pose = look_at((0.3, 0.3, 0.0), (0.3, 0.3, 2.5), up=(0, -1, 0))
    view = raycast.EmbreeRenderer(scan, intr).render(pose)
    rays = pixel_rays(intr).reshape(-1, 3) @ pose[:3, :3].T
    t, tri, u, v = caster.cast_rays(np.broadcast_to(pose[:3, 3], rays.shape), rays)
    hit = tri >= 0
    assert hit.sum() > 500
    want = np.round(np.stack([1 - u - v, u, v], 1)[hit] * 255)
    assert np.abs(view.color.reshape(-1, 3)[hit] - want).max() <= 1
    np.testing.assert_allclose(view.depth.ravel()[hit], (t * rays[:, 2])[hit], atol=1e-5)


def test_far_from_origin_keeps_millimetre_depth():
    # At 1e5 m float32 spacing is 8 mm; the renderer shifts the mesh to its centre.
    offset = np.array([1e5, -2e5, 50.0])
    intr = INTRINSICS["fx!=fy-offcentre"]
    scan = analytic_scan(offset)
    pose = POSES["cube"].copy()
    pose[:3, 3] += offset
    expected, label = analytic_render(POSES["cube"], intr)
    with make_renderer("embree", scan, intr) as renderer:
        view = renderer.render(pose)
    both = view.valid & (label != MISS) & interior(label)
    assert both.sum() > 10000
    assert np.abs(view.depth - expected)[both].max() < 1e-3


def test_bad_input_raises_input_error():
    intr = INTRINSICS["square-pixels"]
    scan = analytic_scan()
    with pytest.raises(InputError, match="unknown renderer"):
        make_renderer("povray", scan, intr)
    with pytest.raises(InputError, match="no faces"):
        make_renderer("embree", Scan("empty", np.zeros((3, 3)), np.zeros((0, 3)), np.zeros((3, 3))), intr)
    with pytest.raises(InputError, match="outside the 4 vertices"):
        make_renderer("embree", Scan("bad", np.zeros((4, 3)), [[0, 1, 4]], np.zeros((4, 3))), intr)
    nan_scan = analytic_scan()
    nan_scan.vertices[3, 1] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        make_renderer("embree", nan_scan, intr)
    with pytest.raises(InputError, match="focal"):
        make_renderer("embree", scan, Intrinsics(0.0, 1.0, 1.0, 1.0, 4, 4))
    with make_renderer("embree", scan, intr) as renderer:
        with pytest.raises(InputError, match="rigid"):
            renderer.render(np.diag([2.0, 1.0, 1.0, 1.0]))


@pytest.mark.parametrize(
    "backend, package, module",
    [
        ("embree", "embreex", "addon.core.raycast"),
        ("cycles", "bpy", "addon.blender.render_cycles"),
    ],
)
def test_missing_package_is_named(monkeypatch, backend, package, module):
    from addon import blender
    from addon.core import rendering

    monkeypatch.setitem(sys.modules, package, None)  # makes `import package` fail
    monkeypatch.delitem(sys.modules, module, raising=False)
    parent, _, child = module.rpartition(".")
    if parent in sys.modules:  # `from . import x` would find an earlier import's attribute
        monkeypatch.delattr(sys.modules[parent], child, raising=False)
    monkeypatch.setattr(rendering, "_REGISTERED", {})  # as in a process that never had bpy
    if backend == "cycles":
        assert blender.register_renderers() is False  # the bridge cannot provide Cycles
    with pytest.raises(InputError, match=f"'{package}'"):
        make_renderer(backend, analytic_scan(), INTRINSICS["square-pixels"])
