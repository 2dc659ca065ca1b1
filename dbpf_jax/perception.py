"""Suction pose generation from a depth image (paper Section III-A), as a real cell runs it.

Controller side: inputs are plain arrays (a depth image, the camera pose from FK, the estimated bin pose), so
the same code runs on a real D435 and on the simulator's ray-cast camera; nothing here imports the scene.

Pipeline of one depth frame (all fixed shapes, jittable, vmappable over episodes):
  1. back-project the depth image to a world-frame cloud (H*W, 3) with a validity mask;
  2. keep the objects only: crop to the bin interior at the *estimated* bin pose (floor and walls removed);
  3. normals by PCA over image-space neighbours, oriented toward the camera;
  4. sample N candidate points; score each with the analytic SuctionNet-1Billion seal score and wrench
     score (../shared/docs/FACTS.md); U(s) = seal * wrench;
  5. suction NMS (radius 2 cm) and a fixed-shape `Candidates` output, best first.

The seal score needs the surface on the cup's ring at sub-millimetre spacing, which a low-resolution cloud
does not have: the ring and disc sample points are read off the range image by interpolating inverse depth
(exact for planes), along the suction axis (score_candidates), then scored with the formula unchanged. The
wrench score needs the object's centroid: without object models, the centroid of the candidate's surface segment
(connected components of the depth image, split at depth jumps) stands in for it; gravity torque only depends on
its offset across the gravity direction, so the visible surface's centroid is exact for a top face.
"""

from __future__ import annotations

import dataclasses
import math

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from dbpf_jax import bins
from dbpf_jax.poses import Candidates

D435_NATIVE = (848, 480)  # depth stream resolution (px)
D435_FOV_DEG = (87.0, 58.0)  # depth field of view H x V (Intel RealSense D400 datasheet)
GRAVITY = 9.81


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole depth camera; optical frame x right, y down, z forward; depth = z distance (m)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    min_range: float = 0.11
    max_range: float = 3.0

    def __post_init__(self):
        if not (4 <= self.width <= 4096 and 4 <= self.height <= 4096):
            raise ValueError(f"Intrinsics width/height must be in [4, 4096] px, got {self.width}x{self.height}")
        if not 0 < self.min_range < self.max_range:
            raise ValueError(f"Intrinsics needs 0 < min_range < max_range, got {self.min_range}, {self.max_range}")


def d435_depth(width: int = 96, height: int = 54) -> Intrinsics:
    """The D435 depth camera (87 x 58 deg) scaled to width x height; the field of view is kept.

    The native 848 x 480 intrinsics (fx = 424 / tan(43.5 deg), fy = 240 / tan(29 deg)) are scaled per axis,
    so another aspect ratio gives non-square pixels rather than a different field of view.
    """
    W0, H0 = D435_NATIVE
    fx0 = (W0 / 2) / math.tan(math.radians(D435_FOV_DEG[0] / 2))
    fy0 = (H0 / 2) / math.tan(math.radians(D435_FOV_DEG[1] / 2))
    sx, sy = width / W0, height / H0
    return Intrinsics(width, height, fx0 * sx, fy0 * sy, width / 2 - 0.5, height / 2 - 0.5)


@dataclasses.dataclass(frozen=True)
class SuctionConfig:
    """Analytic SuctionNet-1Billion scores (FACTS.md); defaults are theirs."""

    cup_radius: float = 0.01
    n_bins: int = 72
    ring_tol: float = 1e-3
    collision_height: float = 0.005
    fit_gain: float = 1e5
    wrench_k: float = 15.6
    nms_radius: float = 0.02

    def __post_init__(self):
        if not 0.003 <= self.cup_radius <= 0.05:
            raise ValueError(f"SuctionConfig.cup_radius must be in [0.003, 0.05] m, got {self.cup_radius}")
        if self.n_bins < 8:
            raise ValueError(f"SuctionConfig.n_bins must be >= 8, got {self.n_bins}")


@dataclasses.dataclass(frozen=True)
class PerceptionConfig:
    """Candidate generation.

    Attributes:
        n_candidates: fixed number N of candidates sampled per frame.
        wall_margin: crop margin inside the bin walls (m), absorbs bin pose error.
        floor_margin: points lower than this above the bin floor are dropped (m).
        normal_window: half width of the image window for PCA normals (px).
        normal_radius: neighbours farther than this from the centre point are ignored (m).
        min_neighbours: PCA needs at least this many valid neighbours.
        segment_jump: neighbouring pixels farther apart than max(this, 2.5 px footprints) split segments (m).
        segment_iters: label-propagation rounds (each with pointer jumping) of the segmentation.
        disc_rings: inner rings sampled for the seal's collision test.
        corridor_length, corridor_radius: the approach corridor, a cylinder of this radius along the outward
            normal from the contact point, as long as the cup and the flange with its camera (m); a candidate
            whose corridor meets a bin wall below the rim is dropped (the wrist could not reach it).
        max_tilt_deg: largest angle between a candidate's outward normal and the bin's up axis; steeper faces
            put the wrist and its camera onto neighbouring objects before the cup touches (measured: the cup
            stopped 4-5 cm short of 45-degree faces in the closed loop).
        n_focus: of the N candidates, how many are drawn from the points within focus_radius of a focus point
            (the tracked target, when there is one); the rest are drawn from the whole cloud. Without a focus
            (or with no point near it) these are ordinary draws. Uniform draws over the whole bin give a small
            tracked object one or two candidates a frame, often none that passes the filters, so the choice
            jumps to another object and Alg. 1's shift test answers Surpass.
        focus_radius: radius of the focus region (m).
        surface_reads: reads of the depth image per seal sample point, each on the camera ray through
            the point's tangent-plane offset lifted to the surface height of the read before, so the height
            is taken along the suction axis (exact for planes after one read; see score_candidates). 0: the
            earlier single read along the camera ray, scored where it lands (kept for A/B comparisons;
            max_drop applies to it too).
        read_tol: a sample whose last read lands farther than this (m) across the axis from its offset has
            not converged onto the surface there (a side face seen past an edge, a drop) and counts as not seen.
        max_drop: a seal sample point more than this (m) below the tangent plane is no surface of the
            candidate's (an 8 mm ball under a 10 mm cup: its ring reads the floor 26 mm down, level, which the
            formula alone would call a seal); it counts as not seen, and an empty ring bin scores 0.
    """

    n_candidates: int = 64
    suction: SuctionConfig = SuctionConfig()
    wall_margin: float = 0.005
    floor_margin: float = 0.006
    normal_window: int = 1
    normal_radius: float = 0.02
    min_neighbours: int = 5
    segment_jump: float = 0.01
    segment_iters: int = 12
    disc_rings: int = 3
    corridor_length: float = 0.15
    corridor_radius: float = 0.035
    max_tilt_deg: float = 35.0
    n_focus: int = 0
    focus_radius: float = 0.03
    surface_reads: int = 3
    max_drop: float = 0.005
    read_tol: float = 0.001

    def __post_init__(self):
        if not 1 <= self.n_candidates <= 4096:
            raise ValueError(f"PerceptionConfig.n_candidates must be in [1, 4096], got {self.n_candidates}")
        if not 0.0 < self.read_tol <= 0.01:
            raise ValueError(f"PerceptionConfig.read_tol must be in (0, 0.01] m, got {self.read_tol}")
        if not 0.0 < self.max_drop <= 0.05:
            raise ValueError(f"PerceptionConfig.max_drop must be in (0, 0.05] m, got {self.max_drop}")
        if not 0 <= self.surface_reads <= 8:
            raise ValueError(f"PerceptionConfig.surface_reads must be in [0, 8], got {self.surface_reads}")
        if not 0 <= self.n_focus < self.n_candidates:
            raise ValueError(f"PerceptionConfig.n_focus must be in [0, n_candidates), got {self.n_focus} "
                             f"(n_candidates {self.n_candidates})")
        if not self.focus_radius > 0:
            raise ValueError(f"PerceptionConfig.focus_radius must be > 0 m, got {self.focus_radius}")
        if not 0.0 < self.max_tilt_deg <= 90.0:
            raise ValueError(f"PerceptionConfig.max_tilt_deg must be in (0, 90], got {self.max_tilt_deg}")
        if self.normal_window < 1:
            raise ValueError(f"PerceptionConfig.normal_window must be >= 1 px, got {self.normal_window}")


@flax.struct.dataclass
class DepthPerception:
    """What one depth frame gives the controller.

    candidates: Candidates with N rows, sorted by score (best first).
    n_points: () int32, valid points of the cloud cropped to the bin (Alg. 1's N_pcl). One point per pixel:
        compare with Alg. 1's N_min = 1024 (a 640 x 480 D435 image) scaled by the pixel ratio,
        dbpf_jax.task.scaled_n_min(width, height): 32 at the default 128 x 75.
    n_bad_pixels: () int32, NaN/inf pixels in the input (masked, counted).
    points: (H*W, 3) world-frame cloud; valid: (H*W,) bool, in the bin crop.
    """

    candidates: Candidates
    n_points: jax.Array
    n_bad_pixels: jax.Array
    points: jax.Array
    valid: jax.Array


# --------------------------------------------------------------------------------------------- geometry


def pixel_rays(intr: Intrinsics) -> np.ndarray:
    """(H, W, 3) camera-frame rays through the pixel centres, scaled to unit z (depth 1)."""
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    return np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(u.shape)], -1)


def depth_valid(depth: jax.Array, intr: Intrinsics) -> jax.Array:
    """(H, W) bool: finite and within [min_range, max_range]; 0 is the D435's 'no return'."""
    return jnp.isfinite(depth) & (depth >= intr.min_range) & (depth <= intr.max_range)


def back_project(depth: jax.Array, intr: Intrinsics, T_world_camera: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Depth image (H, W) -> world cloud (H*W, 3) and validity (H*W,); invalid points are set to the camera."""
    ok = depth_valid(depth, intr)
    d = jnp.where(ok, depth, 0.0)
    p_cam = jnp.asarray(pixel_rays(intr), jnp.float32) * d[..., None]  # (H, W, 3)
    p_world = p_cam.reshape(-1, 3) @ T_world_camera[:3, :3].T + T_world_camera[:3, 3]
    return p_world, ok.reshape(-1)


def bin_box(size, wall: float = bins.WALL) -> tuple[jax.Array, jax.Array]:
    """Interior box (lower (3,), upper (3,)) of a bin in its frame, from dbpf_jax.bins.bin_interior."""
    lo, hi = bins.bin_interior(size, wall)
    return jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32)


def planar_pose_matrix(x: jax.Array, y: jax.Array, z: jax.Array, yaw: jax.Array) -> jax.Array:
    """T_world_bin (4, 4) from the planar pose (x, y, yaw) and the bin frame's height z."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.array([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]])


def crop_to_bin(points: jax.Array, valid: jax.Array, T_world_bin: jax.Array, lo: jax.Array, hi: jax.Array,
                cfg: PerceptionConfig = PerceptionConfig()) -> jax.Array:
    """Keep points (M, 3) strictly inside the bin interior [lo, hi] (bin frame) at T_world_bin; -> (M,) bool."""
    p_bin = (points - T_world_bin[:3, 3]) @ T_world_bin[:3, :3]
    m = jnp.array([cfg.wall_margin, cfg.wall_margin, cfg.floor_margin])
    inside = jnp.all((p_bin > lo + m) & (p_bin < hi + jnp.array([-cfg.wall_margin, -cfg.wall_margin, 0.0])), -1)
    return valid & inside


def _shifts(x: jax.Array, w: int, fill) -> jax.Array:
    """(H, W, ...) -> ((2w+1)^2, H, W, ...) copies shifted by every offset of a (2w+1)^2 window."""
    H, W = x.shape[:2]
    pad = [(w, w), (w, w)] + [(0, 0)] * (x.ndim - 2)
    xp = jnp.pad(x, pad, constant_values=fill)
    return jnp.stack([xp[w + i:w + i + H, w + j:w + j + W] for i in range(-w, w + 1) for j in range(-w, w + 1)])


def smallest_eigenvector(C: jax.Array) -> jax.Array:
    """Unit eigenvector (..., 3) of the smallest eigenvalue of symmetric C (..., 3, 3), in closed form.

    Eigenvalues by the trigonometric method (Smith 1961), the eigenvector as the largest cross product of two
    rows of C - lambda_min I; ~10x faster than a batched eigh on a CPU. Where C is isotropic it returns +z.
    """
    q = jnp.trace(C, axis1=-2, axis2=-1) / 3
    B = C - q[..., None, None] * jnp.eye(3)
    p = jnp.sqrt(jnp.sum(B * B, (-2, -1)) / 6)
    ps = jnp.maximum(p, 1e-20)
    Bn = B / ps[..., None, None]
    det = jnp.sum(Bn[..., 0, :] * jnp.cross(Bn[..., 1, :], Bn[..., 2, :]), -1)
    r = jnp.clip(det / 2, -1.0, 1.0)
    lam = q + 2 * p * jnp.cos(jnp.arccos(r) / 3 + 2 * jnp.pi / 3)
    M = C - lam[..., None, None] * jnp.eye(3)
    cands = jnp.stack([jnp.cross(M[..., 0, :], M[..., 1, :]), jnp.cross(M[..., 0, :], M[..., 2, :]),
                       jnp.cross(M[..., 1, :], M[..., 2, :])], -2)  # (..., 3, 3)
    nrm = jnp.linalg.norm(cands, axis=-1)
    best = jnp.take_along_axis(cands, jnp.argmax(nrm, -1)[..., None, None], axis=-2)[..., 0, :]
    bn = jnp.max(nrm, -1)
    return jnp.where((bn > 0)[..., None], best / jnp.maximum(bn, 1e-30)[..., None], jnp.array([0.0, 0.0, 1.0]))


def estimate_normals(p_img: jax.Array, ok: jax.Array, p_world_camera: jax.Array,
                     cfg: PerceptionConfig = PerceptionConfig()) -> tuple[jax.Array, jax.Array]:
    """PCA normals over image neighbours, oriented toward the camera.

    Args:
        p_img: (H, W, 3) world points; ok: (H, W) validity; p_world_camera: (3,) camera centre.

    Returns:
        normals (H, W, 3) unit, and (H, W) bool where at least `min_neighbours` points supported the fit.
    """
    # one pass over the window offsets with elementwise sums on (H, W) planes: XLA on a CPU is ~30x slower
    # reducing a stacked (K, H, W, 3) array over K than numpy
    H, W = ok.shape
    w_ = cfg.normal_window
    pc = [jnp.pad(p_img[..., i], w_) for i in range(3)]
    okp = jnp.pad(ok, w_)
    cnt = jnp.zeros((H, W))
    s1 = [jnp.zeros((H, W)) for _ in range(3)]
    s2 = [[jnp.zeros((H, W)) for _ in range(3)] for _ in range(3)]
    for di in range(-w_, w_ + 1):
        for dj in range(-w_, w_ + 1):
            d = [pc[i][w_ + di:w_ + di + H, w_ + dj:w_ + dj + W] - p_img[..., i] for i in range(3)]
            m = okp[w_ + di:w_ + di + H, w_ + dj:w_ + dj + W] & ok
            m &= d[0] ** 2 + d[1] ** 2 + d[2] ** 2 < cfg.normal_radius ** 2
            wt = m.astype(p_img.dtype)
            cnt = cnt + wt
            for i in range(3):
                s1[i] = s1[i] + wt * d[i]
                for j in range(i, 3):
                    s2[i][j] = s2[i][j] + wt * d[i] * d[j]
    c = jnp.maximum(cnt, 1.0)
    mean = [s1[i] / c for i in range(3)]
    cov_ij = lambda i, j: s2[min(i, j)][max(i, j)] / c - mean[i] * mean[j]  # noqa: E731
    cov = jnp.stack([jnp.stack([cov_ij(i, j) for j in range(3)], -1) for i in range(3)], -2)  # (H, W, 3, 3)
    cnt = cnt[..., None]
    n = smallest_eigenvector(cov)
    to_cam = p_world_camera - p_img
    n = jnp.where((jnp.sum(n * to_cam, -1) < 0)[..., None], -n, n)
    return n, ok & (cnt[..., 0] >= cfg.min_neighbours) & jnp.all(jnp.isfinite(n), -1)


def segment_centroids(p_img: jax.Array, ok: jax.Array, p_world_camera: jax.Array, intr: Intrinsics,
                      cfg: PerceptionConfig = PerceptionConfig()) -> jax.Array:
    """Centroid (H, W, 3) of each pixel's surface segment: 4-connected components split at depth jumps.

    Neighbours link when closer than max(segment_jump, 2.5 pixel footprints at their range). Labels are the
    smallest pixel index of the component, found by min-propagation with pointer jumping.
    """
    H, W = ok.shape
    big = H * W
    idx = jnp.arange(big, dtype=jnp.int32).reshape(H, W)
    foot = 2.5 * jnp.linalg.norm(p_img - p_world_camera, axis=-1) / min(intr.fx, intr.fy)  # (H, W)
    thr = jnp.maximum(cfg.segment_jump, foot)
    shifts = ((1, 0), (-1, 0), (0, 1), (0, -1))

    def linked(shift):  # (H, W) bool: this pixel and its neighbour at -shift are connected
        q = jnp.roll(p_img, shift, axis=(0, 1))
        q_ok = jnp.roll(ok, shift, axis=(0, 1))
        return ok & q_ok & (jnp.linalg.norm(q - p_img, axis=-1) < thr)

    links = [linked(s) for s in shifts]
    # block the wrap-around links of jnp.roll
    rows, cols = jnp.arange(H)[:, None], jnp.arange(W)[None, :]
    edge = [rows > 0, rows < H - 1, cols > 0, cols < W - 1]
    links = [lk & e for lk, e in zip(links, edge)]
    label0 = jnp.where(ok, idx, big)

    def body(_, lab):
        for s, lk in zip(shifts, links):
            lab = jnp.where(lk, jnp.minimum(lab, jnp.roll(lab, s, axis=(0, 1))), lab)
        flat = lab.reshape(-1)
        jumped = jnp.where(flat < big, jnp.concatenate([flat, jnp.array([big], jnp.int32)])[flat], big)
        return jnp.minimum(lab, jumped.reshape(H, W))

    lab = jax.lax.fori_loop(0, cfg.segment_iters, body, label0).reshape(-1)
    w = ok.reshape(-1).astype(p_img.dtype)
    seg = jnp.where(lab < big, lab, 0)
    sums = jax.ops.segment_sum(p_img.reshape(-1, 3) * w[:, None], seg, num_segments=big)
    cnts = jax.ops.segment_sum(w, seg, num_segments=big)
    return (sums[seg] / jnp.maximum(cnts[seg], 1.0)[:, None]).reshape(H, W, 3)


def sample_surface(depth: jax.Array, intr: Intrinsics, T_world_camera: jax.Array,
                   p_world: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Surface points seen along the camera rays through p_world (S, 3), read off the range image.

    Inverse depth is interpolated bilinearly over the valid pixels of the 2 x 2 neighbourhood (exact on a
    plane); a sample needs valid pixels holding at least a quarter of the weight and must lie in the image.

    Returns:
        q_world (S, 3) and ok (S,) bool.
    """
    R, t = T_world_camera[:3, :3], T_world_camera[:3, 3]
    p_cam = (p_world - t) @ R  # (S, 3)
    z = jnp.maximum(p_cam[:, 2], 1e-6)
    u = intr.fx * p_cam[:, 0] / z + intr.cx
    v = intr.fy * p_cam[:, 1] / z + intr.cy
    u0, v0 = jnp.floor(u), jnp.floor(v)
    fu, fv = u - u0, v - v0
    ok_img = depth_valid(depth, intr)
    inv = jnp.where(ok_img, 1.0 / jnp.where(ok_img, depth, 1.0), 0.0)
    acc, wsum = 0.0, 0.0
    for du, dv, wt in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)), (0, 1, (1 - fu) * fv), (1, 1, fu * fv)):
        ui, vi = (u0 + du).astype(jnp.int32), (v0 + dv).astype(jnp.int32)
        inside = (ui >= 0) & (ui < intr.width) & (vi >= 0) & (vi < intr.height)
        uc, vc = jnp.clip(ui, 0, intr.width - 1), jnp.clip(vi, 0, intr.height - 1)
        good = inside & ok_img[vc, uc]
        acc = acc + jnp.where(good, wt * inv[vc, uc], 0.0)
        wsum = wsum + jnp.where(good, wt, 0.0)
    ok = (p_cam[:, 2] > 1e-3) & (wsum > 0.25)
    d = 1.0 / jnp.where(ok, acc / jnp.maximum(wsum, 1e-9), 1.0)
    q_cam = jnp.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, jnp.ones_like(u)], -1) * d[:, None]
    return q_cam @ R.T + t, ok


# --------------------------------------------------------------------------------------------- scores


def tangent_frame(normal: jax.Array) -> jax.Array:
    """R (3, 3) with columns (a, b, n): a right-handed frame whose z axis is the unit `normal` (3,)."""
    n = normal / jnp.maximum(jnp.linalg.norm(normal), 1e-9)
    ref = jnp.where(jnp.abs(n[0]) < 0.9, jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 1.0, 0.0]))
    a = jnp.cross(ref, n)
    a = a / jnp.linalg.norm(a)
    return jnp.stack([a, jnp.cross(n, a), n], 1)


def seal_score(p_local: jax.Array, mask: jax.Array, cfg: SuctionConfig = SuctionConfig()) -> jax.Array:
    """SuctionNet seal score of points (M, 3) in the suction frame (z along the outward normal); mask (M,).

    Collision (any point within the cup radius more than `collision_height` above the contact) -> 0. Ring
    points |rho - r| < ring_tol go to n_bins angular bins (an empty bin -> 0); bin k gives the vertex
    (r cos t_k, r sin t_k, max z); deform = min_k ideal / real edge length, fit = exp(-gain * var(z_k)).
    Returns seal = fit * deform, in [0, 1].
    """
    r, nb = cfg.cup_radius, cfg.n_bins
    rho = jnp.linalg.norm(p_local[:, :2], axis=-1)
    z = p_local[:, 2]
    collide = jnp.any(mask & (rho < r) & (z > cfg.collision_height))
    ring = mask & (jnp.abs(rho - r) < cfg.ring_tol)
    theta = jnp.arctan2(p_local[:, 1], p_local[:, 0]) % (2 * jnp.pi)
    k = jnp.clip(jnp.floor(theta / (2 * jnp.pi / nb)).astype(jnp.int32), 0, nb - 1)
    zmax = jax.ops.segment_max(jnp.where(ring, z, -jnp.inf), jnp.where(ring, k, 0), num_segments=nb)
    full = jnp.all(jnp.isfinite(zmax))
    zk = jnp.where(jnp.isfinite(zmax), zmax, 0.0)  # (nb,)
    t = (jnp.arange(nb) + 0.5) * (2 * jnp.pi / nb)
    verts = jnp.stack([r * jnp.cos(t), r * jnp.sin(t), zk], -1)
    real = jnp.linalg.norm(jnp.roll(verts, -1, axis=0) - verts, axis=-1)
    ideal = 2 * r * jnp.sin(jnp.pi / nb)
    deform = jnp.min(ideal / jnp.maximum(real, 1e-12))
    fit = jnp.exp(-cfg.fit_gain * jnp.mean((zk - zk.mean()) ** 2))
    return jnp.where(full & ~collide, fit * deform, 0.0)


def wrench_score(d_world: jax.Array, R_world_suction: jax.Array, cfg: SuctionConfig = SuctionConfig()) -> jax.Array:
    """SuctionNet wrench score: 1 - min(1, tau / (k r pi sqrt 2)).

    tau = ||(tau_x, tau_y)|| of the torque of gravity on a unit mass at the centroid, about the suction
    point, in the suction frame. d_world: (3,) centroid minus suction point; R_world_suction: (3, 3).
    """
    d = R_world_suction.T @ d_world
    g = R_world_suction.T @ jnp.array([0.0, 0.0, -GRAVITY])
    tau = jnp.cross(d, g)
    thr = cfg.wrench_k * cfg.cup_radius * jnp.pi * jnp.sqrt(2.0)
    return 1.0 - jnp.minimum(1.0, jnp.linalg.norm(tau[:2]) / thr)


def seal_offsets(cfg: PerceptionConfig = PerceptionConfig()) -> np.ndarray:
    """(S, 2) tangent-plane sample offsets: 3 rings within ring_tol of the cup radius plus the inner disc."""
    s = cfg.suction
    t = (np.arange(s.n_bins) + 0.5) * 2 * np.pi / s.n_bins
    rings = [np.stack([rr * np.cos(t), rr * np.sin(t)], -1) for rr in
             (s.cup_radius - 0.5 * s.ring_tol, s.cup_radius, s.cup_radius + 0.5 * s.ring_tol)]
    ti = np.arange(24) * 2 * np.pi / 24
    disc = [np.stack([f * s.cup_radius * np.cos(ti), f * s.cup_radius * np.sin(ti)], -1)
            for f in (np.arange(1, cfg.disc_rings + 1) / (cfg.disc_rings + 1))]
    return np.concatenate(rings + disc + [np.zeros((1, 2))])


def suction_nms(position: jax.Array, score: jax.Array, valid: jax.Array, radius: float) -> jax.Array:
    """Greedy suction NMS: keep (N,) bool; a candidate is dropped if a better kept one lies within radius."""
    order = jnp.argsort(-jnp.where(valid, score, -jnp.inf))
    p, ok = position[order], valid[order]
    close = jnp.linalg.norm(p[:, None] - p[None], axis=-1) < radius  # (N, N)

    def body(i, keep):
        blocked = jnp.any(close[i] & keep & (jnp.arange(p.shape[0]) < i))
        return keep.at[i].set(ok[i] & ~blocked)

    keep_sorted = jax.lax.fori_loop(0, p.shape[0], body, jnp.zeros(p.shape[0], bool))
    return jnp.zeros_like(valid).at[order].set(keep_sorted)


def score_candidates(depth: jax.Array, intr: Intrinsics, T_world_camera: jax.Array, position: jax.Array,
                     normal: jax.Array, centroid: jax.Array,
                     cfg: PerceptionConfig = PerceptionConfig()) -> tuple[jax.Array, jax.Array]:
    """Seal and wrench scores (N,), (N,) of candidates at position (N, 3) with outward normal (N, 3).

    The seal score's ring and disc points are read off the depth image (`sample_surface`) along the suction
    axis, as a cup sees them: a camera ray through a tangent-plane point meets a curved or tilted surface at
    another radius (1 mm off for 1 mm of height at 45 deg), outside the 1 mm ring band, so one read along the
    camera ray emptied ring bins and scored sealable curved patches 0. Each point is read again on the camera
    ray through the tangent-plane offset lifted to the height found (cfg.surface_reads fixed-point reads), and
    scored at its offset. A read that has not converged onto its offset (more than cfg.read_tol across the axis:
    past an edge the camera ray meets the side face or the floor, not the surface under the rim) counts as not
    seen, so a ring hanging over an edge empties its bins there and scores 0. centroid (N, 3) is the object
    centroid used by the wrench score.
    """
    offsets = jnp.asarray(seal_offsets(cfg), jnp.float32)  # (S, 2)

    def one(p, n, cent):
        R = tangent_frame(n)
        off = offsets @ R[:, :2].T  # (S, 3) in the tangent plane
        if cfg.surface_reads == 0:  # one read along the camera ray, scored where it lands (for A/B only)
            q, q_ok = sample_surface(depth, intr, T_world_camera, p + off)
            local = (q - p) @ R
            h = local[:, 2]
        else:
            h = jnp.zeros(offsets.shape[0])  # surface height above the tangent plane at each offset
            for _ in range(cfg.surface_reads):
                q, q_ok = sample_surface(depth, intr, T_world_camera, p + off + h[:, None] * n)
                h = jnp.where(q_ok, (q - p) @ n, h)
            local = jnp.concatenate([offsets, h[:, None]], -1)
            # unconverged (the last read landed away from its offset: a side face or a drop past an edge)
            q_ok = q_ok & (jnp.linalg.norm(((q - p) @ R)[:, :2] - offsets, axis=-1) < cfg.read_tol)
        q_ok = q_ok & (h > -cfg.max_drop)  # farther below, the rim would hang over another surface
        return seal_score(local, q_ok, cfg.suction), wrench_score(cent - p, R, cfg.suction)

    return jax.vmap(one)(position, normal, centroid)


def approach_clear(position: jax.Array, normal: jax.Array, T_world_bin: jax.Array, lo: jax.Array, hi: jax.Array,
                   length: float, radius: float, n_samples: int = 8) -> jax.Array:
    """(N,) bool: the approach corridor of each candidate stays clear of the bin walls.

    Points p + l n (l in [0, length]) in the bin frame must be above the rim (z >= hi_z) or at least `radius`
    inside the walls in x and y.
    """
    R, t = T_world_bin[:3, :3], T_world_bin[:3, 3]
    lam = jnp.linspace(0.0, length, n_samples)
    q = ((position - t) @ R)[:, None, :] + lam[None, :, None] * (normal @ R)[:, None, :]  # (N, S, 3)
    inside = jnp.all((q[..., :2] >= lo[:2] + radius) & (q[..., :2] <= hi[:2] - radius), axis=-1)
    return jnp.all(inside | (q[..., 2] >= hi[2]), axis=-1)


# --------------------------------------------------------------------------------------------- frame


def perceive(depth: jax.Array, T_world_camera: jax.Array, T_world_bin: jax.Array, bin_lo: jax.Array,
             bin_hi: jax.Array, key: jax.Array, intr: Intrinsics,
             cfg: PerceptionConfig = PerceptionConfig(), focus: jax.Array | None = None,
             has_focus: jax.Array | bool = False) -> DepthPerception:
    """One depth frame -> suction candidates (Section III-A).

    Args:
        depth: (H, W) depth image (m); 0, NaN, inf or out of range mark missing pixels.
        T_world_camera: (4, 4) optical frame of the wrist camera (FK at the frame's time).
        T_world_bin: (4, 4) *estimated* bin pose (from the marker / Kalman filter).
        bin_lo, bin_hi: (3,) interior box of the bin in its frame (`bin_box`).
        key: PRNG key for sampling the candidate points.
        intr: camera intrinsics (static).
        cfg: static configuration.
        focus, has_focus: (3,) world point (the tracked target) and () bool; when set, cfg.n_focus of the
            candidates are drawn from the points within cfg.focus_radius of it.

    Returns:
        DepthPerception with N = cfg.n_candidates candidates sorted by U(s) = seal * wrench.
    """
    H, W = intr.height, intr.width
    n_bad = jnp.sum(~jnp.isfinite(depth)).astype(jnp.int32)
    points, ok = back_project(depth, intr, T_world_camera)
    ok = crop_to_bin(points, ok, T_world_bin, bin_lo, bin_hi, cfg)
    p_img, ok_img = points.reshape(H, W, 3), ok.reshape(H, W)
    normals, n_ok = estimate_normals(p_img, ok_img, T_world_camera[:3, 3], cfg)
    centroid = segment_centroids(p_img, ok_img, T_world_camera[:3, 3], intr, cfg)

    N, F = cfg.n_candidates, cfg.n_focus
    k_all, k_focus = jax.random.split(key) if F > 0 else (key, None)
    ok_flat = n_ok.reshape(-1)
    pick = jax.lax.top_k(jnp.where(ok_flat, jax.random.gumbel(k_all, (H * W,)), -jnp.inf), N - F)[1]  # (N - F,)
    if F > 0:
        focus = jnp.zeros(3) if focus is None else jnp.asarray(focus)
        near = jnp.linalg.norm(points - focus, axis=-1) < cfg.focus_radius
        near = jnp.where(jnp.asarray(has_focus) & jnp.any(ok_flat & near), near, True)  # no focus: plain draws
        g_f = jnp.where(ok_flat & near, jax.random.gumbel(k_focus, (H * W,)), -jnp.inf)
        pick = jnp.concatenate([jax.lax.top_k(g_f, F)[1], pick])  # duplicates fall to the NMS below
    c_ok = ok_flat[pick]
    c_pos, c_n = points[pick], normals.reshape(-1, 3)[pick]
    c_cent = centroid.reshape(-1, 3)[pick]
    seal, wrench = score_candidates(depth, intr, T_world_camera, c_pos, c_n, c_cent, cfg)
    score = seal * wrench
    c_ok &= jnp.isfinite(score) & approach_clear(c_pos, c_n, T_world_bin, bin_lo, bin_hi, cfg.corridor_length,
                                                  cfg.corridor_radius)
    c_ok &= c_n @ T_world_bin[:3, 2] >= jnp.cos(jnp.deg2rad(cfg.max_tilt_deg))
    score = jnp.where(c_ok, score, 0.0)
    keep = suction_nms(c_pos, score, c_ok, cfg.suction.nms_radius)
    order = jnp.argsort(-jnp.where(keep, score, -1.0))
    cands = Candidates(position=c_pos[order], normal=c_n[order], score=score[order], valid=keep[order])
    return DepthPerception(candidates=cands, n_points=jnp.sum(ok).astype(jnp.int32), n_bad_pixels=n_bad,
                           points=points, valid=ok)
