"""The benchmark's realistic tier: every scan reconstructed from simulated depth frames.

``headless/benchmark/rooms.py`` builds the rooms, their changes and the trajectories and
ray casts the *exact* state. With ``realism="sensor"`` each scan is instead made the way a
real 3RScan scan is made, with the errors real sensors and real fusion make: random ones,
which fusion averages away, and structured ones (``SensorModel``), which it does not and
which differ between two scans of the same room, so they make false changes. Each
structured error is measured in ``tests/core/test_sensor_errors.py``.

1. **A depth camera along the scan's own path.** The trajectory's key poses plus the
   poses halfway between them (the sweep), the phone held sideways (a 90° roll on every
   pose, so the stored images look turned, as in 3RScan). Depth ``DEPTH_INTR`` (224x172)
   and colour ``COLOR_INTR`` (960x540) share the pose, with their own intrinsics. Each
   depth pixel is ray cast against the true room state, then degraded
   (``simulate_depth``):

   * **structured bias** (``SensorModel.bias``): range (2.5 mm/m plus a 1.5 mm
     "wiggling", 3.5 mm at 1 m, 8.5 mm at 3 m), incidence (6 mm * (1 - cos), 3 mm at
     60°), material (up to 8 mm deeper on dark albedo, 5 mm on glass/screens/glazed
     things ``SHINY_LABELS``, 3 mm on textiles ``SOFT_LABELS``);
   * **multipath** (``multipath_bias``): one Lambertian bounce between the frame's own
     surfaces, phase-summed at the 80 MHz modulation, scaled by ``multipath`` = 0.25 and
     capped at 3 cm: 3-10 mm deeper within ~0.6 m of a room corner 2 m away, nothing on a
     plane or a convex shape;
   * axial noise ``sigma(z, theta) = 1.2 mm + 1.9 mm/m^2 (z - 0.4 m)^2 + 0.1 mm/sqrt(z) *
     theta^2 / (pi/2 - theta)^2`` (Nguyen, Izadi, Lovell 2012, the structured-light/ToF
     depth noise model), inverse-depth quantisation (steps of ``quant * z^2``), storage
     in whole millimetres;
   * missing returns in coherent blobs: at grazing angles, on dark or shiny materials,
     beyond ~4 m, and at depth edges (mixed pixels a real sensor filters), except
     **flying pixels**: a quarter of the edge pixels (``flying_keep``) survive with a
     depth interpolated between the foreground and the background.
2. **Tracking error** (``tracked_poses``). The poses the reconstruction uses (and that
   are written) are the true ones with a slow random-walk drift and a small per-frame
   jitter (millimetres), then the **loop-closure warp** (``loop_warp``): a smooth
   deformation over the room (wavelengths 1.5-3 room diagonals, its largest non-rigid
   displacement 1-4 cm) moves each frame rigidly with the displacement and local
   rotation at the point it looks at, so the scan agrees with itself to millimetres
   locally and is bent by centimetres across the room (the rigid part over what the
   scan saw is taken out: the scan's own frame absorbs it).
3. **TSDF fusion** (``TSDF``): voxel-hashed in blocks of 4^3 voxels of ``voxel`` m; every
   frame updates the blocks around its points, each voxel centre projected into the
   depth image (projective signed distance, truncated at ``trunc``), running weighted
   average. **Marching cubes** (``skimage.measure.marching_cubes``) on cubes whose eight
   corners were observed; components under ``MIN_COMPONENT_FACES`` dropped. What the
   camera never saw stays a hole; behind a removed object the rescan holds only what the
   sensor saw there. Projective fusion has its own artefacts, kept as real pipelines
   have them: a surface thinner than the truncation band seen from both sides comes out
   as two sheets up to ~2 ``trunc`` apart (measured in the tests).
4. **Colour from the frames**: each vertex averages the colour pixels it projects to in
   the frames where it is visible (depth test against that frame's sensor depth),
   weighted by view angle and distance. The colour camera has its session's **auto
   exposure and white balance** (a gain in 0.85-1.15, red and blue within ±8 % of green)
   and a slow exposure wander from frame to frame, so two scans of one room state differ
   in colour by ~10-20 %.
5. **Decimation** to real densities: some scans keep the dense marching-cubes mesh
   (~1.5 cm edges), others are vertex-clustered to 3-5 cm cells (3-6 cm edges).
6. **Ground truth transferred from the source instances**: each reconstructed vertex takes
   the ``objectId`` of the nearest point of the true state's surface within
   ``GT_RADIUS``, else 0 (unlabelled).

The frames written are the simulated sensor's (biased, noisy, holed depth; colour from the
true state under the scan's lighting and camera gains) with the tracked poses.
Everything is deterministic for a seed. The defaults of ``TSDF``, ``color_vertices``,
``decimate`` and the other helpers the HoloLens tier imports are unchanged by the error
model (it lives in ``simulate_depth``, ``tracked_poses`` and ``reconstruct``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from addon.core.geometry import transform_points
from addon.core.scan import Intrinsics

#: Colour camera (3RScan: 960x540) and depth camera (3RScan: 224x172), same pose.
COLOR_INTR = Intrinsics(fx=756.0, fy=756.0, cx=479.5, cy=269.5, width=960, height=540)
DEPTH_INTR = Intrinsics(fx=177.0, fy=177.0, cx=111.5, cy=85.5, width=224, height=172)
#: TSDF voxel and truncation (metres).
VOXEL, TRUNC = 0.02, 0.06
BLOCK = 4
#: A reconstructed vertex takes the id of the true surface within this distance (metres).
GT_RADIUS = 0.05
#: Connected pieces of the reconstruction with fewer faces are dropped (sensor speckle).
MIN_COMPONENT_FACES = 60
#: Things whose surfaces return little or no depth (glass, screens, glazed ceramics).
SHINY_LABELS = ("window", "monitor", "vase")
SENSOR_NAME = "simulated hand-held RGB-D (sensor tier)"


#: Labels whose surfaces scatter the sensor's light under the surface (textiles): ToF
#: depth on them reads a few mm deep (``SensorModel.soft_bias``).
SOFT_LABELS = ("sofa", "bed", "pillow", "curtain")
#: Multipath is computed on a coarse grid: the receiving pixels every
#: ``MULTIPATH_STRIDE`` pixels (then interpolated), the reflecting ones every twice that.
MULTIPATH_STRIDE = 6
#: The ToF modulation wavelength c / f (80 MHz, as pmd and Kinect v2 sensors use): a
#: bounce's extra path shifts the return's phase by 2 pi extra / MODULATION_WAVELENGTH.
MODULATION_WAVELENGTH = 3.75


@dataclass(frozen=True)
class SensorModel:
    """The depth camera's error model (metres, radians).

    Random errors (``sigma``, dropout) average out over the frames a TSDF fuses; the
    *structured* ones below do not, because they depend on where the camera was (range,
    incidence, what else it saw, when in the sweep) and so differ between two scans of the
    same room. Each is measured in ``tests/core/test_sensor_errors.py``. The magnitudes
    are those published for hand-held time-of-flight depth cameras such as the Tango
    phone's pmd sensor that 3RScan used (224x172), and for Kinect v2; no single sensor's
    calibration is copied.
    """

    sigma0: float = 0.0012  # axial noise at 0.4 m
    sigma2: float = 0.0019  # growth per m^2 of (z - 0.4 m)
    sigma_angle: float = 0.0001  # angle term's scale (times 1/sqrt(z))
    quant: float = 0.0015  # inverse-depth step: depth steps of quant * z^2
    min_range: float = 0.25
    max_range: float = 4.0  # half the returns are lost here, none beyond +0.5 m
    range_ramp: float = 0.5
    grazing: tuple = (0.12, 0.35)  # |cos incidence|: no return below, all above
    dark: tuple = (0.06, 0.25)  # albedo luminance: no return below, all above
    shiny_keep: float = 0.15  # share of returns kept on shiny things off-normal
    edge_jump: float = 0.04  # relative depth jump that marks a mixed pixel
    blob: int = 6  # dropout blobs are about this many pixels across
    drift_m: float = 0.0006  # random-walk tracking drift per frame
    drift_deg: float = 0.02
    jitter_m: float = 0.0015  # independent per-frame pose error
    jitter_deg: float = 0.05
    # --- structured depth bias (added to the measured depth, metres) -------------------
    # Range: ToF distance error grows with range, ~2-3 mm at 1 m to ~1 cm at 4 m, with a
    # periodic "wiggling" of a few mm from the non-sinusoidal modulation (Lindner & Kolb
    # 2006; Fuchs & Hirzinger 2008; Lachat et al. 2015 and Fuersattel et al. 2016 for
    # Kinect v2). bias = bias_per_m * z + wiggle_m * sin(2 pi z / wiggle_period + phase).
    bias_per_m: float = 0.0025
    wiggle_m: float = 0.0015
    wiggle_period: float = 1.0
    wiggle_phase: float = 0.7
    # Incidence: oblique surfaces read deeper, a few mm at 60-80 degrees (Lachat et al.
    # 2015; Fuersattel et al. 2016): bias = angle_bias * (1 - cos incidence).
    angle_bias: float = 0.006
    # Material: weak (dark) returns read deeper, the amplitude-dependent ToF error of
    # several mm (Lindner & Kolb 2006; Fuersattel et al. 2016): dark_bias * (1 - lum /
    # dark_bias_lum) for albedo luminance below dark_bias_lum; glass, screens and glazed
    # ceramics (``SHINY_LABELS``) a few mm more from inter-reflection and transmission;
    # textiles (``SOFT_LABELS``) ~3 mm from subsurface scattering.
    dark_bias: float = 0.008
    dark_bias_lum: float = 0.5
    shiny_bias: float = 0.005
    soft_bias: float = 0.003
    # --- flying pixels --------------------------------------------------------------
    # A pixel whose footprint straddles a depth edge mixes the foreground's and the
    # background's returns and reads a depth between them (Reynolds et al. 2011; Sabov &
    # Krueger 2008). Most are filtered; this share of the edge pixels survives, its depth
    # interpolated at a uniform random fraction between the two.
    flying_keep: float = 0.25
    # --- multipath --------------------------------------------------------------------
    # Light reaching a pixel's surface after one bounce off another surface travels
    # further, so concave corners read deeper: mm to cm in room corners (Fuchs 2010;
    # Freedman et al. 2014; Jimenez et al. 2014). Computed from the frame's own geometry
    # as one Lambertian bounce (see ``multipath_bias``); ``multipath`` scales it (1 = the
    # one-bounce estimate, 0 = off); the bias is capped at ``multipath_max``.
    multipath: float = 0.25
    multipath_max: float = 0.03
    # --- loop-closure warp ------------------------------------------------------------
    # After loop closure a hand-held scan is locally consistent (mm) but bent over the
    # room by a smooth low-frequency deformation of 1-5 cm (ElasticFusion, Whelan et al.
    # 2016; BundleFusion, Dai et al. 2017; 3RScan's own rescans need non-rigid
    # alignment for this): each frame's pose is moved with the deformation of the point
    # it looks at. ``loop_warp`` is the range of the scan's largest displacement over the
    # room (mean displacement removed); the field's wavelengths are ``loop_wavelength``
    # times the room's diagonal.
    loop_warp: tuple = (0.01, 0.04)
    loop_wavelength: tuple = (1.5, 3.0)
    # --- colour camera ------------------------------------------------------------------
    # Auto exposure and auto white balance settle differently in every session: per-scan
    # exposure gain within ``exposure`` and red/blue gains within +-``white_balance`` of
    # green (differences of ~10-20 % between two scans of a room are common on phone
    # cameras), plus a slow per-frame exposure wander of ``exposure_wander`` (log sd per
    # frame, a random walk pulled back to the scan's gain).
    exposure: tuple = (0.85, 1.15)
    white_balance: float = 0.08
    exposure_wander: float = 0.015

    def sigma(self, z: np.ndarray, cos_inc: np.ndarray) -> np.ndarray:
        theta = np.arccos(np.clip(cos_inc, 0.0, 1.0))
        ang = theta**2 / np.maximum(math.pi / 2 - theta, 0.05) ** 2
        return self.sigma0 + self.sigma2 * (z - 0.4) ** 2 + self.sigma_angle / np.sqrt(np.maximum(z, 0.1)) * ang

    def range_bias(self, z: np.ndarray) -> np.ndarray:
        """(n,) metres the sensor adds at depth ``z`` (m) on a bright frontal surface."""
        return self.bias_per_m * z + self.wiggle_m * np.sin(2 * math.pi * z / self.wiggle_period + self.wiggle_phase)

    def bias(self, z, cos_inc, lum, shiny=None, soft=None) -> np.ndarray:
        """(n,) metres of structured depth bias: range + incidence + material (no multipath)."""
        b = self.range_bias(z) + self.angle_bias * (1.0 - np.clip(cos_inc, 0.0, 1.0))
        b = b + self.dark_bias * np.clip(1.0 - lum / self.dark_bias_lum, 0.0, 1.0)
        if shiny is not None:
            b = b + self.shiny_bias * shiny
        if soft is not None:
            b = b + self.soft_bias * soft
        return b


def _ramp(x, lo, hi):
    return np.clip((x - lo) / (hi - lo), 0.0, 1.0)


def _axis_angle(axis, angle: float) -> np.ndarray:
    a = np.asarray(axis, float)
    a = a / max(np.linalg.norm(a), 1e-12)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def sensor_poses(eyes, targets, rng) -> np.ndarray:
    """(2n-1, 4, 4) true camera->world poses of the sweep: the key poses and the ones
    halfway between, with a small hand roll plus the 90° roll of a phone held sideways."""
    from .rooms import poses_from

    eyes, targets = np.asarray(eyes, float), np.asarray(targets, float)
    n = len(eyes)
    t = np.arange(2 * n - 1) / 2.0
    e = np.stack([np.interp(t, np.arange(n), eyes[:, j]) for j in range(3)], 1)
    g = np.stack([np.interp(t, np.arange(n), targets[:, j]) for j in range(3)], 1)
    roll = math.pi / 2 + np.cumsum(rng.normal(0, np.radians(0.8), len(t)))
    return poses_from(e, g, roll)


def _skew(r: np.ndarray) -> np.ndarray:
    """(n, 3, 3) matrices with skew(r) @ w = r x w."""
    z = np.zeros(len(r))
    return np.stack(
        [np.stack([z, -r[:, 2], r[:, 1]], 1), np.stack([r[:, 2], z, -r[:, 0]], 1), np.stack([-r[:, 1], r[:, 0], z], 1)],
        1,
    )


def rigid_part(points, disp):
    """The small rigid motion closest to the displacements ``disp`` (n, 3) at ``points``
    (n, 3): ``(t (3,), w (3,), centre (3,))`` with ``disp ~ t + w x (points - centre)``."""
    c = np.asarray(points, float).mean(0)
    r = np.asarray(points, float) - c
    M = np.concatenate([np.broadcast_to(np.eye(3), (len(r), 3, 3)), -_skew(r)], 2).reshape(-1, 6)
    x = np.linalg.lstsq(M, np.asarray(disp, float).reshape(-1), rcond=None)[0]
    return x[:3], x[3:], c


def loop_warp(extent, model: SensorModel, rng):
    """A scan's loop-closure deformation over the box ``extent`` = (lo (3,), hi (3,)) m.

    Three plane waves ``sum_k a_k sin(k_k . p + phi_k)`` with wavelengths of
    ``model.loop_wavelength`` times the box's diagonal, their rigid part over the box (a
    20 cm grid) taken out, scaled so that the largest displacement left on that grid is
    ``A`` drawn from ``model.loop_warp``. Returns ``(warp, A)``: ``warp(points (n, 3)) ->
    (displacement (n, 3), rotation (n, 3) axis-angle vectors)``, the rotation being the
    field's local rotation (half its curl)."""
    lo, hi = np.asarray(extent[0], float), np.asarray(extent[1], float)
    diag = float(np.linalg.norm(hi - lo))
    k = rng.normal(size=(3, 3))
    k *= (2 * math.pi / (diag * rng.uniform(*model.loop_wavelength, (3, 1)))) / np.linalg.norm(k, axis=1, keepdims=True)
    a = rng.normal(size=(3, 3))
    phase = rng.uniform(0, 2 * math.pi, 3)
    amp = float(rng.uniform(*model.loop_warp))
    axes = [np.arange(lo[j], hi[j] + 0.1, 0.2) for j in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    raw = np.sin(grid @ k.T + phase) @ a
    t, w, c = rigid_part(grid, raw)
    res = raw - t - np.cross(w, grid - c)
    scale = amp / max(float(np.linalg.norm(res, axis=1).max()), 1e-12)
    curl = np.cross(k, a)  # curl of a sin(k.p + phi) is cos(k.p + phi) k x a

    def warp(points):
        p = np.asarray(points, float)
        arg = p @ k.T + phase
        d = np.sin(arg) @ a - t - np.cross(w, p - c)
        return d * scale, (0.5 * (np.cos(arg) @ curl) - w) * scale

    return warp, amp


def tracked_poses(poses: np.ndarray, model: SensorModel, rng, anchors=None, extent=None):
    """The poses a tracker would estimate after loop closure.

    A random-walk drift plus independent jitter (right-multiplied, i.e. in the camera's
    frame; the first pose without them), then, with ``anchors`` (n, 3) (the point each
    frame looks at, room frame) and ``extent`` (the room's box), the loop-closure warp
    (:func:`loop_warp`): frame i is moved rigidly by the warp's displacement and local
    rotation at its anchor, so frames that see the same place agree to millimetres while
    the scan is bent by centimetres across the room. Returns (n, 4, 4), or with anchors
    ``(poses, info)`` where ``info`` = {"loop_warp_m": the drawn amplitude over the room,
    "anchor_displacement": (n, 3) each frame's displacement at its anchor, the rigid part
    over the anchors taken out (the scan's own frame absorbs it)}."""
    out = np.empty_like(poses)
    drift = np.eye(4)
    for i, P in enumerate(poses):
        if i:
            step = np.eye(4)
            step[:3, :3] = _axis_angle(rng.normal(size=3), np.radians(rng.normal(0, model.drift_deg)))
            step[:3, 3] = rng.normal(0, model.drift_m, 3)
            drift = drift @ step
        jit = np.eye(4)
        jit[:3, :3] = _axis_angle(rng.normal(size=3), np.radians(rng.normal(0, model.jitter_deg)))
        jit[:3, 3] = rng.normal(0, model.jitter_m, 3)
        out[i] = P @ drift @ jit if i else P
    if anchors is None:
        return out
    anchors = np.asarray(anchors, float)
    if extent is None:
        extent = (anchors.min(0) - 1.0, anchors.max(0) + 1.0)
    warp, amp = loop_warp(extent, model, rng)
    disp, rot = warp(anchors)
    # The scan's own frame absorbs the rigid part of the warp over what it saw.
    t, w, c = rigid_part(anchors, disp)
    disp, rot = disp - t - np.cross(w, anchors - c), rot - w
    for i, (a, d, w) in enumerate(zip(anchors, disp, rot)):
        M = np.eye(4)  # x -> R (x - a) + a + d
        M[:3, :3] = _axis_angle(w, float(np.linalg.norm(w)))
        M[:3, 3] = a + d - M[:3, :3] @ a
        out[i] = M @ out[i]
    return out, {"loop_warp_m": amp, "anchor_displacement": disp}


def _blobs(rng, shape, size: int) -> np.ndarray:
    """(H, W) uniform-ish [0, 1) noise that is coherent over ~``size`` pixels."""
    import cv2

    h, w = shape
    low = rng.random((max(2, h // size + 2), max(2, w // size + 2))).astype(np.float32)
    up = cv2.resize(low, (w + 2 * size, h + 2 * size), interpolation=cv2.INTER_CUBIC)[size : size + h, size : size + w]
    # Re-rank to a uniform distribution so that "drop where blob > keep" drops a share
    # ``1 - keep`` of the pixels.
    r = np.empty(up.size, np.float32)
    r[np.argsort(up, axis=None, kind="stable")] = (np.arange(up.size) + 0.5) / up.size
    return r.reshape(h, w)


def multipath_bias(
    X: np.ndarray, n: np.ndarray, lum: np.ndarray, intr: Intrinsics, stride: int = MULTIPATH_STRIDE
) -> np.ndarray:
    """(H, W) metres of camera depth that one-bounce multipath adds, unscaled and uncapped.

    ``X`` (H, W, 3) camera-frame surface points (NaN = no surface), ``n`` (H, W, 3) their
    unit normals facing the camera, ``lum`` (H, W) albedo luminance. The camera's light
    source lights every pixel's cone alike, so a reflecting patch ``q`` of the frame (a
    block of ``2 * stride`` pixels, solid angle ``Omega_q``) sends ``rho_q Omega_q cos_q
    cos_p / (pi d^2)`` to the receiving point ``p`` against ``cos_pc / |X_p|^2`` straight
    from the camera. A time-of-flight pixel reads the phase of the sum of the direct
    return (1) and every bounce's phasor ``r_q exp(2 pi i L_q / MODULATION_WAVELENGTH)``,
    ``L_q = |X_q| + d - |X_p|`` the bounce's extra path; half its path length is the
    distance error (along the ray, returned as camera z). Occlusion between the two
    surfaces is ignored; a plane (cos    = 0 between its own points) and convex shapes get
    nothing, concave corners the most.
    """
    import cv2

    H, W = lum.shape
    src = (slice(stride, None, 2 * stride), slice(stride, None, 2 * stride))
    dst = (slice(stride // 2, None, stride), slice(stride // 2, None, stride))
    Xq, nq, rq = X[src].reshape(-1, 3), n[src].reshape(-1, 3), lum[src].reshape(-1)
    okq = np.isfinite(Xq[:, 2])
    Xq, nq, rq = Xq[okq], nq[okq], rq[okq]
    Xp, np_ = X[dst], n[dst]
    gh, gw = Xp.shape[:2]
    Xp, np_ = Xp.reshape(-1, 3), np_.reshape(-1, 3)
    okp = np.isfinite(Xp[:, 2])
    out = np.zeros(gh * gw)
    if okq.any() and okp.any():
        P, Np = Xp[okp], np_[okp]
        lq = np.linalg.norm(Xq, axis=1)
        omega = (2 * stride) ** 2 / (intr.fx * intr.fy) * (Xq[:, 2] / lq) ** 3
        lp = np.linalg.norm(P, axis=1)
        cos_pc = np.maximum(-np.einsum("ij,ij->i", Np, P) / lp, 0.1)
        re = np.zeros(len(P), np.float32)
        im = np.zeros(len(P), np.float32)
        k = np.float32(2 * math.pi / MODULATION_WAVELENGTH)
        Xq32, nq32 = Xq.astype(np.float32), nq.astype(np.float32)
        wq = (rq * omega / math.pi).astype(np.float32)
        for i in range(0, len(P), 1024):
            Pi, Ni = P[i : i + 1024].astype(np.float32), Np[i : i + 1024].astype(np.float32)
            Dx, Dy, Dz = (Xq32[None, :, j] - Pi[:, None, j] for j in range(3))  # p -> q
            d = np.maximum(np.sqrt(Dx * Dx + Dy * Dy + Dz * Dz), np.float32(0.02))
            cp = np.maximum(Dx * Ni[:, 0, None] + Dy * Ni[:, 1, None] + Dz * Ni[:, 2, None], 0)
            cq = np.maximum(-(Dx * nq32[None, :, 0] + Dy * nq32[None, :, 1] + Dz * nq32[None, :, 2]), 0)
            r = wq[None] * cp * cq / (d * d * d * d)
            r *= (lp[i : i + 1024] ** 2 / cos_pc[i : i + 1024]).astype(np.float32)[:, None]
            phase = k * (lq.astype(np.float32)[None] + d - lp[i : i + 1024, None].astype(np.float32))
            re[i : i + 1024] = (r * np.cos(phase)).sum(1)
            im[i : i + 1024] = (r * np.sin(phase)).sum(1)
        # The pixel's phase is that of the direct return (1) plus every bounce's phasor.
        excess = np.arctan2(im, 1 + re) / k / 2
        out[np.nonzero(okp)[0]] = excess * P[:, 2] / lp
    coarse = out.reshape(gh, gw).astype(np.float32)
    full = cv2.resize(coarse, (gw * stride, gh * stride), interpolation=cv2.INTER_LINEAR)
    res = np.zeros((H, W), np.float32)
    res[: min(H, full.shape[0]), : min(W, full.shape[1])] = full[:H, :W]
    return res


def simulate_depth(
    caster,
    pose,
    face_normals,
    albedo_lum,
    shiny,
    faces,
    model: SensorModel,
    rng,
    intr: Intrinsics = DEPTH_INTR,
    soft=None,
):
    """One sensor depth frame from the true ``pose``.

    Parameters
    ----------
    caster : rooms._Caster of the true state; face_normals (m, 3) unit; albedo_lum (n,)
        vertex albedo luminance; shiny (n,) bool per vertex; faces (m, 3); soft (n,) bool
        per vertex (textiles) or None.

    Returns
    -------
    depth : (H, W) float32 metres after bias, noise, quantisation and flying pixels,
        0 = no return
    exact : (H, W) float32 metres of the true surface along the pixel ray (NaN = miss)
    """
    prim, dep, u, v = caster.view(pose, intr)
    H, W = intr.height, intr.width
    hit = prim >= 0
    p = np.where(hit, prim, 0)
    from addon.core.geometry import pixel_rays

    cam_rays = pixel_rays(intr).reshape(-1, 3)
    rays = cam_rays @ pose[:3, :3].T
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    dots = np.einsum("ij,ij->i", face_normals[p], rays)
    cos_inc = np.abs(dots)
    f = faces[p]
    w = np.stack([1 - u - v, u, v], 1)
    lum = (albedo_lum[f] * w).sum(1)
    shiny_hit = shiny[f].any(1)
    soft_hit = soft[f].any(1) if soft is not None else None
    z = np.where(hit, dep, np.nan)
    keep = _ramp(cos_inc, *model.grazing) * _ramp(lum, *model.dark)
    keep *= 1.0 - _ramp(z, model.max_range - model.range_ramp, model.max_range + model.range_ramp)
    keep *= np.where(shiny_hit & (cos_inc < 0.97), model.shiny_keep, 1.0)
    keep = np.where(hit & (z > model.min_range), keep, 0.0)
    drop = _blobs(rng, (H, W), model.blob).reshape(-1) >= keep
    z1 = np.nan_to_num(z, nan=1.0)
    bias = model.bias(z1, cos_inc, lum, shiny_hit, soft_hit)
    if model.multipath > 0:
        X = np.where(hit[:, None], cam_rays * z1[:, None], np.nan).reshape(H, W, 3)
        # Normals in the camera frame, turned to face the camera.
        n_cam = (face_normals[p] @ pose[:3, :3]) * -np.sign(dots + 1e-12)[:, None]
        mp = multipath_bias(X, n_cam.reshape(H, W, 3), lum.reshape(H, W), intr)
        bias = bias + np.minimum(model.multipath * mp.reshape(-1), model.multipath_max)
    noisy = z + bias + rng.normal(0, 1, z.shape) * model.sigma(z1, cos_inc)
    inv = 1.0 / np.maximum(noisy, 1e-3)
    noisy = 1.0 / np.maximum(np.round(inv / model.quant) * model.quant, 1e-6)
    noisy = np.round(noisy * 1000.0) / 1000.0  # stored in mm
    depth = np.where(drop | ~np.isfinite(noisy), 0.0, noisy).reshape(H, W).astype(np.float32)
    # Mixed pixels at depth discontinuities. A jump is a change of slope (the step to one
    # neighbour differs from the step to the opposite one), so steep but smooth surfaces
    # such as a floor seen at a grazing angle stay. The sensor's filter removes most; a
    # share ``flying_keep`` survives as flying pixels between the nearest and the
    # farthest surface of its 3x3 neighbourhood.
    from scipy.ndimage import maximum_filter, minimum_filter

    zz = np.where(np.isfinite(z), z, 0.0).reshape(H, W)
    pad = np.pad(zz, 1, mode="edge")
    c = pad[1:-1, 1:-1]
    bend = np.maximum(np.abs(pad[1:-1, 2:] + pad[1:-1, :-2] - 2 * c), np.abs(pad[2:, 1:-1] + pad[:-2, 1:-1] - 2 * c))
    edge = bend > model.edge_jump * np.maximum(zz, 0.3)
    depth[edge] = 0.0
    if model.flying_keep > 0:
        zf = np.where(zz > 0, zz, np.inf)
        near = minimum_filter(zf, size=3, mode="nearest")
        far = maximum_filter(zz, size=3, mode="nearest")  # misses (0) never win
        t = rng.random((H, W))
        fly = edge & (rng.random((H, W)) < model.flying_keep) & np.isfinite(near) & (far > near)
        fly &= (far - near) > model.edge_jump * np.maximum(near, 0.3)
        mixed = near[fly] + t[fly] * (far[fly] - near[fly])
        depth[fly] = (np.round(mixed * 1000.0) / 1000.0).astype(np.float32)
    return depth, z.reshape(H, W).astype(np.float32)


class TSDF:
    """A truncated signed distance volume over ``lo``..``hi`` (metres), updated block-wise.

    ``tsdf`` (X, Y, Z) float32 in [-1, 1] (units of ``trunc``; 1 = free or unseen),
    ``weight`` (X, Y, Z) float32 (0 = never observed).
    """

    def __init__(self, lo, hi, voxel: float = VOXEL, trunc: float = TRUNC, max_weight: float = 64.0):
        self.voxel, self.trunc, self.max_weight = float(voxel), float(trunc), float(max_weight)
        self.lo = np.asarray(lo, float)
        n = np.ceil((np.asarray(hi, float) - self.lo) / voxel / BLOCK).astype(int)
        self.nblocks = n
        self.shape = tuple(int(x) for x in n * BLOCK)
        self.tsdf = np.ones(self.shape, np.float32)
        self.weight = np.zeros(self.shape, np.float32)
        g = np.stack(np.meshgrid(*[np.arange(BLOCK)] * 3, indexing="ij"), -1).reshape(-1, 3)
        self._inblock = g  # (512, 3) voxel offsets inside a block
        self._inflat = (g[:, 0] * self.shape[1] + g[:, 1]) * self.shape[2] + g[:, 2]
        self.updates = 0  # voxel updates so far (a cost figure)
        a = self.trunc + self.voxel
        if a > self.voxel * BLOCK:
            raise ValueError(f"truncation {trunc} m must be at most {BLOCK - 1} voxels")
        self._reach = np.array([[dx, dy, dz] for dx in (-a, 0, a) for dy in (-a, 0, a) for dz in (-a, 0, a)])

    def integrate(self, depth: np.ndarray, intr: Intrinsics, pose: np.ndarray) -> None:
        """Fuse one (H, W) depth image (metres, 0 = none) taken from camera->world ``pose``."""
        H, W = depth.shape
        vv, uu = np.nonzero(depth > 0)
        if len(vv) == 0:
            return
        z = depth[vv, uu].astype(np.float64)
        cam = np.stack([(uu - intr.cx) / intr.fx * z, (vv - intr.cy) / intr.fy * z, z], 1)
        pts = transform_points(pose, cam)
        # Blocks the truncation band around every point reaches. Points are first merged per
        # voxel; then the offsets {-a, 0, a}^3 with a = trunc + voxel <= the block size reach
        # every block within trunc of the point (no block is skipped between two offsets).
        q = np.floor((pts - self.lo) / self.voxel).astype(np.int64)
        q = q[np.all((q >= -BLOCK) & (q < np.array(self.shape) + BLOCK), 1)] + BLOCK
        span = np.array(self.shape, np.int64) + 2 * BLOCK
        qk = np.unique((q[:, 0] * span[1] + q[:, 1]) * span[2] + q[:, 2])
        q = np.stack([qk // (span[1] * span[2]), (qk // span[2]) % span[1], qk % span[2]], 1) - BLOCK
        centres = self.lo + (q + 0.5) * self.voxel
        b = (
            np.floor((centres[None] + self._reach[:, None] - self.lo) / (self.voxel * BLOCK))
            .astype(np.int64)
            .reshape(-1, 3)
        )
        ok = np.all((b >= 0) & (b < self.nblocks), 1)
        b = b[ok]
        key = np.unique((b[:, 0] * self.nblocks[1] + b[:, 1]) * self.nblocks[2] + b[:, 2])
        bz = key % self.nblocks[2]
        by = (key // self.nblocks[2]) % self.nblocks[1]
        bx = key // (self.nblocks[1] * self.nblocks[2])
        X, Y, Z = self.shape
        inv = np.linalg.inv(pose)
        R, t = inv[:3, :3], inv[:3, 3]
        # Camera coordinates of every voxel centre = block part + in-block part.
        first = self.lo + (np.stack([bx, by, bz], 1) * BLOCK + 0.5) * self.voxel
        c = (
            (first @ R.T + t).astype(np.float32)[:, None, :]
            + (self._inblock * self.voxel @ R.T).astype(np.float32)[None]
        ).reshape(-1, 3)
        flat = ((((bx * BLOCK) * Y + by * BLOCK) * Z + bz * BLOCK)[:, None] + self._inflat[None]).reshape(-1)
        zc = c[:, 2]
        front = zc > 1e-3
        zs = np.where(front, zc, np.float32(1))
        u = np.rint(c[:, 0] / zs * np.float32(intr.fx) + np.float32(intr.cx)).astype(np.int32)
        v = np.rint(c[:, 1] / zs * np.float32(intr.fy) + np.float32(intr.cy)).astype(np.int32)
        inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        sel = np.nonzero(inside)[0]
        d = depth[v[sel], u[sel]]
        sdf = d - zc[sel]
        upd = (d > 0) & (sdf > -self.trunc)
        sel, t_new = flat[sel[upd]], np.minimum(np.float32(1), sdf[upd] / np.float32(self.trunc))
        tsdf, weight = self.tsdf.reshape(-1), self.weight.reshape(-1)
        w = weight[sel]
        tsdf[sel] = (tsdf[sel] * w + t_new) / (w + 1)
        weight[sel] = np.minimum(w + 1, self.max_weight)
        self.updates += len(sel)

    def mesh(self):
        """Marching cubes on the observed cubes.

        Returns (vertices (n, 3) float64 metres, faces (m, 3) int64), faces wound so their
        normals point out of the surface (towards where the sensor was)."""
        from scipy.ndimage import binary_erosion
        from skimage.measure import marching_cubes

        obs = self.weight > 0
        idx = np.nonzero(obs.any((1, 2)))[0], np.nonzero(obs.any((0, 2)))[0], np.nonzero(obs.any((0, 1)))[0]
        if any(len(i) == 0 for i in idx):
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
        sl = tuple(slice(i[0], i[-1] + 1) for i in idx)
        t, m = self.tsdf[sl], obs[sl].copy()
        if min(t.shape) < 2:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
        # A cube is meshed only where its whole 3x3x3 neighbourhood was observed: an
        # unobserved corner (tsdf 1) next to a voxel behind a surface would otherwise make
        # a second, false surface at the back of the truncation band (whichever corner the
        # mask is checked at).
        m = binary_erosion(m, structure=np.ones((3, 3, 3), bool), border_value=0)
        if not m.any():
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
        verts, faces, _, _ = marching_cubes(
            t, level=0.0, spacing=(self.voxel,) * 3, mask=m, gradient_direction="descent", allow_degenerate=False
        )
        origin = self.lo + (np.array([s.start for s in sl]) + 0.5) * self.voxel
        return verts.astype(np.float64) + origin, faces.astype(np.int64)


def drop_small_components(vertices, faces, min_faces: int = MIN_COMPONENT_FACES):
    """The mesh without connected pieces of fewer than ``min_faces`` faces (unused
    vertices removed; vertex order otherwise kept). Returns (vertices, faces, kept_vertex_index)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(vertices)
    if len(faces) == 0:
        return vertices[:0], faces, np.zeros(0, np.int64)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    size = np.bincount(lab[faces[:, 0]], minlength=lab.max() + 1)
    faces = faces[size[lab[faces[:, 0]]] >= min_faces]
    return _compact(vertices, faces)


def _compact(vertices, faces):
    used = np.unique(faces)
    remap = np.full(len(vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[faces], used


def vertex_normals(vertices, faces) -> np.ndarray:
    """(n, 3) area-weighted unit vertex normals."""
    fn = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def decimate(vertices, faces, colors, cell: float, offset=(0.0, 0.0, 0.0)):
    """Vertex clustering on a ``cell`` m grid shifted by ``offset`` (3,) m: each occupied
    cell becomes one vertex (the mean of its vertices, colour likewise); degenerate and
    duplicate triangles dropped. (A plane lying on a cell boundary comes out doubled where
    noise puts its vertices on both sides: callers shift the grid off the room's planes.)

    Returns (vertices (k, 3), faces (l, 3), colors (k, 3))."""
    keys = np.floor((vertices - np.asarray(offset, float)) / cell).astype(np.int64)
    _, first, inv = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    order = np.argsort(first)  # keep the cells in first-occurrence order: deterministic, local
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    cid = rank[inv]
    k = len(order)
    cnt = np.bincount(cid, minlength=k)[:, None]
    v = np.stack([np.bincount(cid, vertices[:, j], k) for j in range(3)], 1) / cnt
    c = np.stack([np.bincount(cid, colors[:, j], k) for j in range(3)], 1) / cnt
    f = cid[faces]
    good = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[good]
    # One triangle per vertex triple: clustering folds neighbouring triangles (and the two
    # sides of thin parts) onto the same triple, in either orientation; the first is kept.
    _, keep = np.unique(np.sort(f, 1), axis=0, return_index=True)
    f = f[np.sort(keep)]
    v, f, used = _compact(v, f)
    return v, f, c[used].astype(np.float32)


def color_vertices(
    vertices,
    normals,
    colors_frames,
    depth_frames,
    poses,
    color_intr: Intrinsics = COLOR_INTR,
    depth_intr: Intrinsics = DEPTH_INTR,
    tol: float = 0.04,
):
    """(n, 3) float32 vertex colours averaged over the colour frames that see each vertex.

    A vertex is visible in a frame when it projects inside both images and its camera
    depth agrees with that frame's sensor depth within ``tol`` (+2 % of the depth).
    Weights favour frontal, close views. Vertices no frame colours get the mean colour.
    Also returns the number of frames that coloured each vertex."""
    n = len(vertices)
    acc = np.zeros((n, 3))
    wsum = np.zeros(n)
    hits = np.zeros(n, np.int32)
    for img, dep, P in zip(colors_frames, depth_frames, poses):
        inv = np.linalg.inv(P)
        c = vertices @ inv[:3, :3].T + inv[:3, 3]
        z = c[:, 2]
        front = z > 0.1
        zs = np.where(front, z, 1.0)
        ud = np.round(c[:, 0] / zs * depth_intr.fx + depth_intr.cx).astype(np.int64)
        vd = np.round(c[:, 1] / zs * depth_intr.fy + depth_intr.cy).astype(np.int64)
        uc = np.round(c[:, 0] / zs * color_intr.fx + color_intr.cx).astype(np.int64)
        vc = np.round(c[:, 1] / zs * color_intr.fy + color_intr.cy).astype(np.int64)
        ok = (
            front
            & (ud >= 0)
            & (ud < depth_intr.width)
            & (vd >= 0)
            & (vd < depth_intr.height)
            & (uc >= 0)
            & (uc < color_intr.width)
            & (vc >= 0)
            & (vc < color_intr.height)
        )
        d = np.zeros(n)
        d[ok] = dep[vd[ok], ud[ok]]
        ok &= (d > 0) & (np.abs(d - z) < tol + 0.02 * z)
        view = -(c / np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-9)) @ inv[:3, :3]  # camera dir, world
        # view is the unit vector from the vertex towards the camera, in world axes.
        cosv = np.einsum("ij,ij->i", normals, view)
        w = np.where(ok, np.clip(cosv, 0.05, 1.0) / np.maximum(z, 0.3) ** 2, 0.0)
        idx = np.nonzero(w > 0)[0]
        acc[idx] += img[vc[idx], uc[idx]].astype(np.float64) / 255.0 * w[idx, None]
        wsum[idx] += w[idx]
        hits[idx] += 1
    out = np.empty((n, 3), np.float32)
    seen = wsum > 0
    out[seen] = acc[seen] / wsum[seen, None]
    out[~seen] = out[seen].mean(0) if seen.any() else 0.5
    return out, hits


def surface_samples(vertices, faces, ids, spacing: float = 0.01):
    """Points on a triangle mesh about ``spacing`` m apart (a barycentric grid on each
    triangle fine enough for its longest edge, the centroid of small ones) with the id of
    their triangle's first vertex. Returns (points (k, 3), ids (k,), area weights (k,) m^2)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    edge = np.max(
        np.stack([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1), np.linalg.norm(a - c, axis=1)]), 0
    )
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    pts, pid, pw = [], [], []
    steps = np.clip(np.ceil(edge / spacing).astype(int), 1, 12)
    for s in np.unique(steps):
        sel = np.nonzero(steps == s)[0]
        if s == 1:
            ij = np.array([[1 / 3, 1 / 3]])
        else:  # a barycentric grid (points on shared edges repeat: harmless for nearest queries)
            ij = np.array([(i, j) for i in range(s + 1) for j in range(s + 1 - i)], float) / s
        w0 = 1 - ij.sum(1)
        p = a[sel, None] * w0[None, :, None] + b[sel, None] * ij[None, :, 0, None] + c[sel, None] * ij[None, :, 1, None]
        pts.append(p.reshape(-1, 3))
        pid.append(np.repeat(ids[faces[sel, 0]], len(ij)))
        pw.append(np.repeat(area[sel] / len(ij), len(ij)))
    return np.concatenate(pts), np.concatenate(pid), np.concatenate(pw)


@dataclass
class Reconstruction:
    """A reconstructed scan in the room frame (tracking drift included).

    vertices (n, 3), faces (m, 3), colors (n, 3) float32, ids (n,) int32, poses (k, 4, 4)
    the *tracked* camera->world poses written with the frames, depth (k, 172, 224) float32
    sensor metres (0 = none), color (k, 540, 960, 3) uint8, stats dict."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    ids: np.ndarray
    poses: np.ndarray
    depth: np.ndarray
    color: np.ndarray
    stats: dict
    poses_true: Optional[np.ndarray] = None


def reconstruct(
    room,
    layout,
    eyes,
    targets,
    lighting,
    rng,
    model: SensorModel = SensorModel(),
    voxel: float = VOXEL,
    cell: Optional[float] = None,
) -> Reconstruction:
    """Scan the room state ``layout`` with the simulated sensor along the trajectory and
    reconstruct it (see the module docstring). ``cell`` = None keeps the dense mesh, else
    vertex clustering to ``cell`` m."""
    import time

    import cv2
    from scipy.spatial import cKDTree

    from .rooms import ROOM_HEIGHT, _Caster, assemble

    clock, seconds = time.perf_counter(), {}

    def lap(name):
        nonlocal clock
        now = time.perf_counter()
        seconds[name] = round(now - clock, 2)
        clock = now

    mesh, src_ids = assemble(room, layout)
    shaded = lighting.shade(mesh.albedo, mesh.vertices, mesh.normals)
    caster = _Caster(mesh.vertices, mesh.faces)
    fv = mesh.vertices[mesh.faces]
    fn = np.cross(fv[:, 1] - fv[:, 0], fv[:, 2] - fv[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    lum = mesh.albedo @ np.array([0.3, 0.59, 0.11], np.float32)
    shiny_things = np.array([t for t, th in room.things.items() if th.label in SHINY_LABELS] or [-1])
    shiny = np.isin(src_ids, shiny_things)
    soft_things = np.array([t for t, th in room.things.items() if th.label in SOFT_LABELS] or [-1])
    soft = np.isin(src_ids, soft_things)

    true_poses = sensor_poses(eyes, targets, rng)
    W, D = room.size
    depths = np.empty((len(true_poses), DEPTH_INTR.height, DEPTH_INTR.width), np.float32)
    anchors = np.empty((len(true_poses), 3))
    exact_valid = 0
    from addon.core.geometry import pixel_rays

    rays = pixel_rays(DEPTH_INTR).reshape(-1, 3)
    for i, T in enumerate(true_poses):
        depths[i], exact = simulate_depth(caster, T, fn, lum, shiny, mesh.faces, model, rng, soft=soft)
        ok = np.isfinite(exact.reshape(-1))
        exact_valid += int(ok.sum())
        # The frame's anchor for the loop-closure warp: the median point it sees.
        pts = rays[ok] * exact.reshape(-1)[ok, None] if ok.any() else np.array([[0.0, 0.0, 2.0]])
        anchors[i] = transform_points(T, np.median(pts, 0)[None])[0]
    poses, warp_info = tracked_poses(
        true_poses, model, rng, anchors=anchors, extent=((0.0, 0.0, 0.0), (W, D, ROOM_HEIGHT))
    )
    # The colour camera's auto exposure and white balance for this session, and the
    # exposure's slow wander from frame to frame.
    gain = float(rng.uniform(*model.exposure))
    wb = np.array(
        [
            1 + rng.uniform(-model.white_balance, model.white_balance),
            1.0,
            1 + rng.uniform(-model.white_balance, model.white_balance),
        ],
        np.float32,
    )
    wander = np.zeros(len(poses))
    for i in range(1, len(poses)):
        wander[i] = 0.9 * wander[i - 1] + rng.normal(0, model.exposure_wander)
    frame_gain = gain * np.exp(wander)
    vol = TSDF((-0.3, -0.3, -0.3), (W + 0.3, D + 0.3, ROOM_HEIGHT + 0.3), voxel=voxel, trunc=3 * voxel)
    colors = np.empty((len(poses), COLOR_INTR.height, COLOR_INTR.width, 3), np.uint8)
    half = COLOR_INTR.scaled(COLOR_INTR.width // 2, COLOR_INTR.height // 2)
    for i, (T, P) in enumerate(zip(true_poses, poses)):
        vol.integrate(depths[i], DEPTH_INTR, P)
        # Colour is cast at half resolution and upsampled: the source's vertex colours
        # (1.5-3 cm apart) hold no finer detail, and it saves three quarters of the rays.
        prim, _, u, v = caster.view(T, half)
        hit = prim >= 0
        f = mesh.faces[np.where(hit, prim, 0)]
        rgb = shaded[f[:, 0]] * (1 - u - v)[:, None] + shaded[f[:, 1]] * u[:, None] + shaded[f[:, 2]] * v[:, None]
        rgb = rgb * (wb * np.float32(frame_gain[i]))
        rgb = np.where(hit[:, None], rgb + rng.normal(0, 0.01, rgb.shape).astype(np.float32), 0.0)
        img = np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8).reshape(half.height, half.width, 3)
        colors[i] = cv2.resize(img, (COLOR_INTR.width, COLOR_INTR.height), interpolation=cv2.INTER_LINEAR)
    returns = float((depths > 0).sum() / max(exact_valid, 1))
    lap("frames_and_fusion")

    verts, faces = vol.mesh()
    verts, faces, _ = drop_small_components(verts, faces)
    normals = vertex_normals(verts, faces)
    col, hits = color_vertices(verts, normals, colors, depths, poses)
    dense_n = len(verts)
    lap("mesh_and_colour")
    if cell is not None:
        verts, faces, col = decimate(verts, faces, col, cell, offset=rng.uniform(0.2, 0.8, 3) * cell)
        verts, faces, kept = drop_small_components(verts, faces, min_faces=max(4, MIN_COMPONENT_FACES // 10))
        col = col[kept]

    # Ground truth from the source instances: the nearest true surface within GT_RADIUS.
    sp, sid, sw = surface_samples(mesh.vertices, mesh.faces, src_ids, spacing=0.015)
    tree = cKDTree(sp, balanced_tree=False, compact_nodes=False)
    dist, near = tree.query(verts, distance_upper_bound=GT_RADIUS)
    ids = np.where(np.isfinite(dist), sid[np.minimum(near, len(sid) - 1)], 0).astype(np.int32)
    lap("decimation_and_labels")
    # How the reconstruction differs from the truth: surface error and holes.
    err = dist[np.isfinite(dist)]
    rtree = cKDTree(verts, balanced_tree=False, compact_nodes=False)
    cover = max(GT_RADIUS, 0.75 * (cell or voxel))
    dsrc, _ = rtree.query(sp, distance_upper_bound=cover)
    e = (
        np.linalg.norm(np.diff(verts[faces][:, [0, 1, 2, 0]], axis=1), axis=2).reshape(-1)
        if len(faces)
        else np.zeros(1)
    )
    stats = {
        "frames": int(len(poses)),
        "voxel_m": voxel,
        "decimation_cell_m": cell,
        "dense_vertices": int(dense_n),
        "vertices": int(len(verts)),
        "faces": int(len(faces)),
        "median_edge_m": float(np.median(e)),
        "tsdf_updates": int(vol.updates),
        "returns_share": returns,
        "uncolored_share": float((hits == 0).mean()) if len(hits) else 0.0,
        "surface_error_median_m": float(np.median(err)) if len(err) else None,
        "surface_error_p90_m": float(np.percentile(err, 90)) if len(err) else None,
        "unlabelled_share": float((ids == 0).mean()) if len(ids) else 0.0,
        "true_surface_missing_share": float(sw[~np.isfinite(dsrc)].sum() / sw.sum()),
        "loop_warp_m": warp_info["loop_warp_m"],
        "exposure_gain": gain,
        "white_balance": [float(x) for x in wb],
    }
    lap("statistics")
    stats["seconds"] = seconds
    return Reconstruction(verts, faces, col, ids, poses, depths, colors, stats, true_poses)
