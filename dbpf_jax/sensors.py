"""Simulated sensors (simulator side): the wrist depth camera and the bin-marker detector.

Depth camera: one ray per pixel cast into the scene, by `mjx.ray` vmapped over pixels (batched MJX back end)
or by C MuJoCo's `mj_multiRay` (CPU back end) on the same model; both give the same clean image. Intrinsics are
the D435's (perception.d435_depth), noise follows the stereo error model sigma(z) = z^2 * subpixel / (f * b)
of the D435 (f the native focal length, b = 50 mm), beyond-range pixels read 0, and a fraction of pixels has no
return (0), as on the real camera.

Marker detector: a pure-JAX observation model of the OpenCV pipeline in dbpf_jax.marker at 30 Hz: the true
bin pose plus Gaussian noise calibrated from that pipeline on rendered images, a fixed latency, and dropouts
when the line of sight from the environment camera to the marker is blocked (ray test) or at random.

Note (FACTS.md): `mjx.ray` skips cylinders, height fields and alpha-0 geoms, and needs a model with at least
one material; the scene uses boxes, spheres and capsules only.
"""

from __future__ import annotations

import dataclasses
import math

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from dbpf_jax import bins
from dbpf_jax.perception import D435_FOV_DEG, D435_NATIVE, Intrinsics, d435_depth, pixel_rays

OPTICAL_TO_MUJOCO = np.diag([1.0, -1.0, -1.0])  # a MuJoCo camera looks along its -z with y up


@dataclasses.dataclass(frozen=True)
class DepthNoise:
    """D435 depth error model.

    Attributes:
        baseline: stereo baseline (m); D435: 50 mm.
        subpixel: disparity RMS error (px); Intel's figure for a textured target is ~0.08 px.
        focal_native: focal length of the native 848 x 480 depth stream (px); the error is a property of the
            sensor, not of the simulated resolution.
        p_missing: probability that a pixel has no return.
    """

    baseline: float = 0.05
    subpixel: float = 0.08
    focal_native: float = (D435_NATIVE[0] / 2) / math.tan(math.radians(D435_FOV_DEG[0] / 2))
    p_missing: float = 0.01

    def __post_init__(self):
        if not 0.0 <= self.p_missing < 1.0:
            raise ValueError(f"DepthNoise.p_missing must be in [0, 1), got {self.p_missing}")
        if self.baseline <= 0 or self.subpixel < 0 or self.focal_native <= 0:
            raise ValueError("DepthNoise needs baseline > 0, subpixel >= 0, focal_native > 0")

    def sigma(self, z: jax.Array) -> jax.Array:
        return z * z * self.subpixel / (self.focal_native * self.baseline)


def camera_pose_from_data(cam_xpos: np.ndarray, cam_xmat: np.ndarray) -> np.ndarray:
    """T_world_camera (4, 4) of the optical frame (z forward, y down) of a MuJoCo camera (data.cam_x*)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(cam_xmat).reshape(3, 3) @ OPTICAL_TO_MUJOCO
    T[:3, 3] = cam_xpos
    return T


def intrinsics_from_mujoco(fovy_deg: float, width: int, height: int, min_range: float = 0.11,
                           max_range: float = 3.0) -> Intrinsics:
    """Intrinsics of a MuJoCo camera (square pixels) in OpenCV's convention (pixel centres at integers)."""
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2)
    return Intrinsics(width, height, f, f, width / 2 - 0.5, height / 2 - 0.5, min_range, max_range)


def _unit_rays(intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame unit rays (H*W, 3) and their z components (H*W,) (depth = distance * z)."""
    r = pixel_rays(intr).reshape(-1, 3)
    r = r / np.linalg.norm(r, axis=-1, keepdims=True)
    return r, r[:, 2].copy()


def depth_image_mjx(mx, dx, T_world_camera: jax.Array, intr: Intrinsics, bodyexclude=-1) -> jax.Array:
    """Clean depth image (H, W) by `mjx.ray`, vmapped over pixels; 0 where nothing is hit within range.

    Args:
        mx, dx: MJX model and data (after kinematics: geom_xpos / geom_xmat current).
        T_world_camera: (4, 4) optical frame of the camera.
        intr: static intrinsics.
        bodyexclude: static body id(s) whose geoms the rays ignore (the camera's own housing).
    """
    from mujoco import mjx

    rays, cz = _unit_rays(intr)
    dirs = jnp.asarray(rays, jnp.float32) @ T_world_camera[:3, :3].T  # (P, 3)
    origin = T_world_camera[:3, 3]
    dist, _ = jax.vmap(lambda v: mjx.ray(mx, dx, origin, v, bodyexclude=bodyexclude))(dirs)
    depth = dist * jnp.asarray(cz, jnp.float32)
    hit = (dist >= 0) & (depth >= intr.min_range) & (depth <= intr.max_range)
    return jnp.where(hit, depth, 0.0).reshape(intr.height, intr.width)


def depth_image_mujoco(m, d, T_world_camera: np.ndarray, intr: Intrinsics, bodyexclude: int = -1) -> np.ndarray:
    """Clean depth image (H, W) by C MuJoCo's `mj_multiRay` on an MjModel / MjData (after mj_kinematics)."""
    import mujoco

    rays, cz = _unit_rays(intr)
    T = np.asarray(T_world_camera, np.float64)
    dirs = np.ascontiguousarray((rays @ T[:3, :3].T).reshape(-1), np.float64)
    n = rays.shape[0]
    geomid = np.zeros(n, np.int32)
    dist = np.zeros(n, np.float64)
    cutoff = intr.max_range / float(cz.min())
    mujoco.mj_multiRay(m, d, np.ascontiguousarray(T[:3, 3]), dirs, None, 1, int(bodyexclude), geomid, dist, None,
                       n, cutoff)
    depth = dist * cz
    hit = (geomid >= 0) & (dist >= 0) & (depth >= intr.min_range) & (depth <= intr.max_range)
    return np.where(hit, depth, 0.0).reshape(intr.height, intr.width).astype(np.float32)


def add_depth_noise(depth: jax.Array, key: jax.Array, intr: Intrinsics,
                    noise: DepthNoise = DepthNoise()) -> jax.Array:
    """Noisy depth (H, W): z + N(0, sigma(z)^2); no return (0) at random, beyond range, or where clean is 0."""
    k1, k2 = jax.random.split(key)
    z = depth + noise.sigma(depth) * jax.random.normal(k1, depth.shape)
    keep = (depth > 0) & (jax.random.uniform(k2, depth.shape) >= noise.p_missing)
    keep &= (z >= intr.min_range) & (z <= intr.max_range)
    return jnp.where(keep, z, 0.0)


def wrist_depth(mx, dx, T_world_camera: jax.Array, key: jax.Array, intr: Intrinsics = d435_depth(),
                noise: DepthNoise = DepthNoise(), bodyexclude=-1) -> jax.Array:
    """One 10 Hz frame of the wrist camera in the MJX back end: ray-cast depth (H, W) with D435 noise."""
    return add_depth_noise(depth_image_mjx(mx, dx, T_world_camera, intr, bodyexclude), key, intr, noise)


# ------------------------------------------------------------------------------------------------ marker


@dataclasses.dataclass(frozen=True)
class MarkerConfig:
    """Observation model of the marker detector (dbpf_jax.marker) on the environment camera.

    Noise std of the bin pose it reports, world frame, measured with that pipeline (MarkerDetector, upright
    bin) on MuJoCo renderings of the default cell from the environment camera (1280 x 720, 42 deg, ~0.9 m to
    the marker), over 9 bin poses x in {-0.28, 0, 0.28} m, y in {-0.05, 0, 0.05} m around the conveyor centre
    line: std x 0.49, y 0.72, z 0.55 mm, yaw 0.106 deg; mean error (0.08, -0.43, -0.41) mm, 0.11 mrad.
    tests/test_marker.py::test_noise_calibration re-measures them (pytest -s prints them) and checks these
    defaults against the measurement. Rendered images carry no sensor noise: the spread is the detector's
    pose-dependent error, modelled here as white noise.

    Attributes:
        rate_hz: detector rate (the paper's environment camera runs at 30 Hz).
        latency_frames: frames between exposure and result (assumed: 2 frames = 67 ms, not measured here).
        sigma_xy, sigma_z: position noise std (m); sigma_yaw: yaw noise std (rad).
        p_drop: probability of a missed detection with a clear line of sight (assumed, not measured).
        occlusion_slack: a ray hit closer than the marker by more than this blocks the view (m).
    """

    rate_hz: float = 30.0
    latency_frames: int = 2
    sigma_xy: float = 0.0007
    sigma_z: float = 0.0006
    sigma_yaw: float = 0.0019
    p_drop: float = 0.02
    occlusion_slack: float = 0.01

    def __post_init__(self):
        if not 0 <= self.latency_frames <= 30:
            raise ValueError(f"MarkerConfig.latency_frames must be in [0, 30], got {self.latency_frames}")
        if not 0.0 <= self.p_drop < 1.0:
            raise ValueError(f"MarkerConfig.p_drop must be in [0, 1), got {self.p_drop}")
        if self.rate_hz <= 0:
            raise ValueError(f"MarkerConfig.rate_hz must be > 0, got {self.rate_hz}")


@flax.struct.dataclass
class MarkerState:
    """Latency line of the detector: the last latency_frames+1 results, oldest first.

    pose: (L, 4) noisy bin pose (x, y, z, yaw); seen: (L,) bool.
    """

    pose: jax.Array
    seen: jax.Array
    cfg: MarkerConfig = flax.struct.field(pytree_node=False, default=MarkerConfig())


def marker_init(cfg: MarkerConfig = MarkerConfig()) -> MarkerState:
    L = cfg.latency_frames + 1
    return MarkerState(pose=jnp.zeros((L, 4)), seen=jnp.zeros(L, bool), cfg=cfg)


def marker_frame_due(t: jax.Array, dt: jax.Array, rate_hz: float) -> jax.Array:
    """() bool: a detector frame falls in the control tick [t, t + dt)."""
    return jnp.floor((t + dt) * rate_hz + 1e-6) > jnp.floor(t * rate_hz + 1e-6)


def marker_points(T_world_bin: jax.Array, bin_size, n: int = 5, margin: float = 0.3) -> jax.Array:
    """(n*n, 3) world points on an n x n grid over the marker and a `margin` of its quiet zone.

    The detector needs the whole black square and a white rim around it, so the line-of-sight test samples
    the square and its rim rather than the centre alone.
    """
    Tm = jnp.asarray(bins.T_bin_marker(bin_size), jnp.float32)
    s = jnp.linspace(-1.0, 1.0, n) * (1 + margin) * bins.MARKER_SIZE / 2
    gx, gy = jnp.meshgrid(s, s)
    local = jnp.stack([gx.ravel(), gy.ravel(), jnp.zeros(n * n), jnp.ones(n * n)], -1)
    return (local @ (T_world_bin @ Tm).T)[:, :3]


def marker_line_of_sight(mx, dx, p_world_camera: jax.Array, T_world_bin: jax.Array, bin_size, bin_body: int,
                         cfg: MarkerConfig = MarkerConfig()) -> jax.Array:
    """() bool: the environment camera sees the whole marker (`marker_points`) unblocked and from the front.

    `mjx.ray` from the camera to each marker point, ignoring the bin body (static id) that carries the
    marker; any geom hit short of a point by more than `occlusion_slack` (the arm) blocks the view.
    """
    from mujoco import mjx

    pts = marker_points(T_world_bin, bin_size)  # (25, 3), centre at index 12
    vec = pts - p_world_camera
    dist = jnp.linalg.norm(vec, axis=-1)
    hit, _ = jax.vmap(lambda v: mjx.ray(mx, dx, p_world_camera, v, bodyexclude=bin_body))(vec / dist[:, None])
    clear = (hit < 0) | (hit > dist - cfg.occlusion_slack)
    z_marker = T_world_bin[:3, :3] @ jnp.asarray(bins.T_bin_marker(bin_size)[:3, 2], jnp.float32)
    facing = jnp.dot(z_marker, p_world_camera - pts[12]) > 0
    return jnp.all(clear) & facing


def marker_line_of_sight_mujoco(m, d, p_world_camera, T_world_bin, bin_size, bin_body: int,
                                cfg: MarkerConfig = MarkerConfig()) -> bool:
    """The same test in C MuJoCo (mj_ray), for the CPU back end."""
    import mujoco

    pts = np.asarray(marker_points(jnp.asarray(T_world_bin, jnp.float32), bin_size), np.float64)
    cam = np.asarray(p_world_camera, np.float64)
    gid = np.zeros(1, np.int32)
    for p in pts:
        v = p - cam
        dist = np.linalg.norm(v)
        hit = mujoco.mj_ray(m, d, cam, v / dist, None, 1, int(bin_body), gid)
        if hit >= 0 and hit < dist - cfg.occlusion_slack:
            return False
    z_marker = np.asarray(T_world_bin)[:3, :3] @ bins.T_bin_marker(bin_size)[:3, 2]
    return bool(np.dot(z_marker, cam - pts[12]) > 0)


def marker_observe(state: MarkerState, bin_pose: jax.Array, visible: jax.Array,
                   key: jax.Array) -> tuple[MarkerState, jax.Array, jax.Array]:
    """One detector frame (call when `marker_frame_due`).

    Args:
        state: latency line.
        bin_pose: (4,) true bin pose (x, y, z, yaw) at exposure time.
        visible: () bool line of sight (`marker_line_of_sight`).
        key: PRNG key.

    Returns:
        (state, pose (4,), seen ()) where pose is the result exposed latency_frames frames ago.
    """
    c = state.cfg
    k1, k2 = jax.random.split(key)
    sigma = jnp.array([c.sigma_xy, c.sigma_xy, c.sigma_z, c.sigma_yaw])
    noisy = bin_pose + sigma * jax.random.normal(k1, (4,))
    noisy = noisy.at[3].set((noisy[3] + jnp.pi) % (2 * jnp.pi) - jnp.pi)
    seen = jnp.asarray(visible) & (jax.random.uniform(k2) >= c.p_drop) & jnp.all(jnp.isfinite(bin_pose))
    pose = jnp.concatenate([state.pose[1:], jnp.where(seen, noisy, 0.0)[None]])
    seen_line = jnp.concatenate([state.seen[1:], seen[None]])
    return state.replace(pose=pose, seen=seen_line), pose[0], seen_line[0]
