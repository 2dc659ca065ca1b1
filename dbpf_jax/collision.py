"""Analytic signed distances for the planner: oriented cuboids, spheres, the robot's sphere model.

Section III-C of the paper: static obstacles (table, conveyor, robot base) are cuboids fixed when the controller
is made; the bin is five cuboids placed at its observed planar pose every tick (the dynamic SDF). The robot is a
set of spheres, so every distance is a point-to-cuboid SDF minus a radius. Self-collision (Eq. 15's d_links) is the
exact sphere-pair distance over the link pairs the SRDF does not disable, instead of STORM's learned network.

Sign convention: positive outside, negative inside (penetration depth), metres.
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from dbpf_jax import bins
from dbpf_jax.robot import Panda, link_poses

FAR = 10.0  # distance reported when a scene has no obstacle (m)


@flax.struct.dataclass
class Cuboids:
    """N oriented cuboids in one frame.

    centre: (N, 3) box centres.
    half: (N, 3) half extents along the box axes.
    R: (N, 3, 3) rotations, columns = box axes in the frame (R_frame_box).
    """

    centre: jax.Array
    half: jax.Array
    R: jax.Array

    @property
    def n(self) -> int:
        return self.centre.shape[0]


def make_cuboids(centres, halves, rotations=None) -> Cuboids:
    """Host-side constructor with validation.

    Args:
        centres: (N, 3) centres (m).
        halves: (N, 3) half extents (m), all > 0.
        rotations: (N, 3, 3) rotation matrices, identity if None.
    """
    c = np.asarray(centres, np.float64).reshape(-1, 3)
    h = np.asarray(halves, np.float64).reshape(-1, 3)
    if c.shape != h.shape:
        raise ValueError(f"cuboid centres {c.shape} and half sizes {h.shape} must both be (N, 3)")
    if np.any(h <= 0):
        raise ValueError("cuboid half sizes must all be > 0 m")
    R = np.broadcast_to(np.eye(3), (len(c), 3, 3)) if rotations is None else np.asarray(rotations, np.float64)
    if R.shape != (len(c), 3, 3):
        raise ValueError(f"cuboid rotations must be (N, 3, 3) = {(len(c), 3, 3)}, got {R.shape}")
    if len(c) and np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max() > 1e-4:
        raise ValueError("cuboid rotations must be orthonormal (R^T R = I)")
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return Cuboids(centre=f(c), half=f(h), R=f(R))


def _safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
    """Euclidean norm whose gradient is 0 (not NaN) at x = 0."""
    s = jnp.sum(x * x, axis=axis)
    return jnp.sqrt(jnp.maximum(s, 1e-20))


def box_sdf_local(p_box: jax.Array, half: jax.Array) -> jax.Array:
    """SDF of an axis-aligned box centred at the origin: ||max(q, 0)|| + min(max_i q_i, 0), q = |p| - half.

    Args:
        p_box: (..., 3) points in the box frame.
        half: (..., 3) half extents (broadcast with p_box).
    Returns:
        (...) signed distances.
    """
    q = jnp.abs(p_box) - half
    outside = _safe_norm(jnp.maximum(q, 0.0))
    outside = jnp.where(jnp.all(q <= 0.0, axis=-1), 0.0, outside)
    return outside + jnp.minimum(jnp.max(q, axis=-1), 0.0)


def cuboids_sdf(boxes: Cuboids, p: jax.Array) -> jax.Array:
    """Signed distance of points to every cuboid.

    Args:
        boxes: N cuboids.
        p: (..., 3) points in the boxes' frame.
    Returns:
        (..., N) signed distances.
    """
    rel = p[..., None, :] - boxes.centre  # (..., N, 3)
    p_box = jnp.einsum("nji,...nj->...ni", boxes.R, rel)  # R^T (p - c)
    return box_sdf_local(p_box, boxes.half)


def scene_sdf(boxes: Cuboids, p: jax.Array) -> jax.Array:
    """min over the cuboids of a scene: (..., 3) -> (...); FAR for an empty scene."""
    if boxes.n == 0:
        return jnp.full(p.shape[:-1], FAR, p.dtype)
    return jnp.min(cuboids_sdf(boxes, p), axis=-1)


def sphere_sdf(centre: jax.Array, radius: jax.Array, p: jax.Array) -> jax.Array:
    """Signed distance of points p (..., 3) to spheres (centre (..., 3), radius (...)), broadcast."""
    return jnp.linalg.norm(p - centre, axis=-1) - radius


def sphere_distances(boxes: Cuboids, x: jax.Array, r: jax.Array) -> jax.Array:
    """Signed distance of each robot sphere to a scene: scene_sdf(centre) - radius.

    Args:
        x: (..., S, 3) sphere centres; r: (S,) radii.
    Returns:
        (..., S).
    """
    return scene_sdf(boxes, x) - r


# ----------------------------------------------------------------------------------------- the bin


def bin_local(size) -> Cuboids:
    """The bin's five cuboids (floor, -x, +x, -y, +y walls) in the bin frame (origin: floor underside centre)."""
    c, h = bins.bin_cuboids(size)
    return make_cuboids(c, h)


def planar_pose_matrix(pose: jax.Array, z: jax.Array | float) -> jax.Array:
    """T_world_bin (..., 4, 4) from a planar pose (..., 3) = (x, y, yaw) at height z."""
    x, y, yaw = pose[..., 0], pose[..., 1], pose[..., 2]
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    zero, one = jnp.zeros_like(x), jnp.ones_like(x)
    zz = jnp.broadcast_to(jnp.asarray(z, x.dtype), x.shape)
    rows = [[c, -s, zero, x], [s, c, zero, y], [zero, zero, one, zz], [zero, zero, zero, one]]
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def bin_distances(local: Cuboids, pose: jax.Array, z: jax.Array | float, x: jax.Array,
                  r: jax.Array) -> jax.Array:
    """Signed distance of robot spheres to the bin at a planar pose (the dynamic SDF).

    The spheres are moved into the bin frame (one rotation about z) instead of moving the five cuboids.

    Args:
        local: the bin's cuboids in the bin frame (bin_local).
        pose: (..., 3) planar bin pose (x, y, yaw) in the world, broadcast against x's leading dims.
        z: height of the bin frame origin in the world (m).
        x: (..., S, 3) world sphere centres; r: (S,) radii.
    Returns:
        (..., S).
    """
    c, s = jnp.cos(pose[..., 2])[..., None], jnp.sin(pose[..., 2])[..., None]  # (..., 1)
    dx = x[..., 0] - pose[..., 0, None]
    dy = x[..., 1] - pose[..., 1, None]
    p_bin = jnp.stack([c * dx + s * dy, -s * dx + c * dy, x[..., 2] - z], -1)  # R_z(yaw)^T (x - t)
    return scene_sdf(local, p_bin) - r


def wrist_spheres(panda: Panda) -> tuple[jax.Array, jax.Array]:
    """The spheres of link 7, the flange, the tool and the camera in the tool (cup tip) frame: (M, 3), (M,).

    They are rigid with the tool frame (joint 8 is fixed), so a tool pose alone places them, whatever the joints.
    Compute once per model; grasp_clearance takes them.
    """
    link = np.asarray(panda.sphere_link)  # static (concrete), as in pair_blocks
    sel = np.flatnonzero(link >= 7)
    Ls = link_poses(panda, jnp.zeros(7, panda.sphere_center.dtype))
    T_tool_7 = jnp.linalg.inv(Ls[8] @ panda.T_flange_tool) @ Ls[7]
    T_tool_8 = jnp.linalg.inv(panda.T_flange_tool)
    T = jnp.where(jnp.asarray(link[sel] == 7)[:, None, None], T_tool_7, T_tool_8)  # (M, 4, 4)
    c = jnp.einsum("mij,mj->mi", T[:, :3, :3], panda.sphere_center[sel]) + T[:, :3, 3]
    return c, panda.sphere_radius[sel]


def grasp_clearance(wrist: tuple[jax.Array, jax.Array], local: Cuboids, pose: jax.Array, z: jax.Array | float,
                    T_tool: jax.Array, offsets: jax.Array) -> jax.Array:
    """Smallest bin distance of the wrist spheres with the tool at candidate poses, moved along their approach
    axes: the planner's own collision model says, before planning, whether the wrist fits where the cup must go.

    Args:
        wrist: (centres (M, 3) in the tool frame, radii (M,)), from wrist_spheres.
        local, pose, z: the bin (bin_local), its planar pose (3,) and frame height, as in bin_distances.
        T_tool: (N, 4, 4) tool (cup tip) poses; their z axis is the approach direction.
        offsets: (D,) shifts along the approach axis (m; + = deeper, past the pose; - = backed off).
    Returns:
        (N,) min over the D shifts and the spheres of (bin SDF - radius) (m).
    """
    c, r = wrist
    x = jnp.einsum("nij,mj->nmi", T_tool[:, :3, :3], c) + T_tool[:, None, :3, 3]  # (N, M, 3)
    x = x[:, None] + offsets[None, :, None, None] * T_tool[:, None, None, :3, 2]  # (N, D, M, 3)
    return jnp.min(bin_distances(local, pose, z, x, r), axis=(1, 2))


# ----------------------------------------------------------------------------------------- self-collision


def self_distances(panda: Panda, x: jax.Array) -> jax.Array:
    """Signed distances of all checked sphere pairs (the SRDF's enabled link pairs).

    Args:
        x: (..., S, 3) world sphere centres (robot.sphere_positions).
    Returns:
        (..., P) |x_i - x_j| - r_i - r_j.
    """
    i, j = panda.self_pairs[:, 0], panda.self_pairs[:, 1]
    d = x[..., i, :] - x[..., j, :]
    return _safe_norm(d) - panda.sphere_radius[i] - panda.sphere_radius[j]


def self_distance(panda: Panda, x: jax.Array) -> jax.Array:
    """Eq. 15's d_links: the smallest self-collision pair distance, (..., S, 3) -> (...)."""
    return jnp.min(self_distances(panda, x), axis=-1)


# ----------------------------------------------------------------------------------------- coordinate-array form
# The planner's kernel keeps points as three coordinate arrays (x, y, z) of one shape, e.g. (S, H, K) with the
# sample axis last, so every box is a few elementwise operations that vectorise along the samples.


def concrete(a: jax.Array) -> np.ndarray | None:
    """a's values where they are known while tracing (a constant, not an argument of the traced function)."""
    try:
        return np.asarray(a)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def _axis_coord(R: jax.Array, R_np: np.ndarray | None, i: int, d: tuple) -> jax.Array:
    """(R^T d)_i = sum_j R[j, i] d_j, left to right. With R known while tracing, the terms of a zero R[j, i] are
    left out and a one's product is d_j itself: for finite d the same floats up to the sign of a zero (which the
    |.| of the box SDF drops), and an axis-aligned box costs no multiply (XLA cannot drop x * 0 itself: inf * 0 is
    NaN)."""
    known = R_np is not None
    terms = [d[j] if known and R_np[j, i] == 1.0 else R[j, i] * d[j]
             for j in range(3) if not known or R_np[j, i] != 0.0]
    return sum(terms[1:], terms[0])


def scene_sdf_xyz(boxes: Cuboids, x: jax.Array, y: jax.Array, z: jax.Array) -> jax.Array:
    """scene_sdf for points given as coordinate arrays x, y, z (one shape) -> that shape; FAR if empty."""
    if boxes.n == 0:
        return jnp.full(jnp.shape(x), FAR, jnp.result_type(x))
    R_all = concrete(boxes.R)
    out = None
    for k in range(boxes.n):  # unrolled over the (few) boxes
        c, h, R = boxes.centre[k], boxes.half[k], boxes.R[k]
        rel = (x - c[0], y - c[1], z - c[2])
        R_np = None if R_all is None else R_all[k]
        qx = jnp.abs(_axis_coord(R, R_np, 0, rel)) - h[0]  # |R^T (p - c)| - half
        qy = jnp.abs(_axis_coord(R, R_np, 1, rel)) - h[1]
        qz = jnp.abs(_axis_coord(R, R_np, 2, rel)) - h[2]
        ox, oy, oz = jnp.maximum(qx, 0.0), jnp.maximum(qy, 0.0), jnp.maximum(qz, 0.0)
        d = jnp.sqrt(ox * ox + oy * oy + oz * oz) + jnp.minimum(jnp.maximum(jnp.maximum(qx, qy), qz), 0.0)
        out = d if out is None else jnp.minimum(out, d)
    return out


def bin_sdf_xyz(local: Cuboids, pose: jax.Array, z0: jax.Array | float, x: jax.Array, y: jax.Array,
                z: jax.Array) -> jax.Array:
    """The bin's SDF at planar pose(s) for coordinate arrays; pose[..., i] broadcast against x (e.g. (H, 1))."""
    c, s = jnp.cos(pose[..., 2]), jnp.sin(pose[..., 2])
    dx, dy = x - pose[..., 0], y - pose[..., 1]
    return scene_sdf_xyz(local, c * dx + s * dy, -s * dx + c * dy, z - z0)


def pair_blocks(panda: Panda) -> list[tuple[slice, slice]]:
    """The self-collision pairs as dense blocks: (spheres of link a, spheres of link b) for every link pair
    whose sphere pairs are all checked. Needs a concrete model with sphere_link sorted."""
    link = np.asarray(panda.sphere_link)
    pairs = np.asarray(panda.self_pairs)
    if np.any(np.diff(link) < 0):
        raise ValueError("Panda.sphere_link must be sorted by link")
    span = {int(l): (int(np.searchsorted(link, l)), int(np.searchsorted(link, l, side="right"))) for l in link}
    blocks, covered = [], 0
    for la, lb in sorted({(int(link[i]), int(link[j])) for i, j in pairs}):
        (a0, a1), (b0, b1) = span[la], span[lb]
        n = np.sum((link[pairs[:, 0]] == la) & (link[pairs[:, 1]] == lb))
        if n != (a1 - a0) * (b1 - b0):
            raise ValueError(f"self_pairs of links {la}, {lb} are not a full block")
        blocks.append((slice(a0, a1), slice(b0, b1)))
        covered += n
    if covered != len(pairs):
        raise ValueError("self_pairs must pair spheres of different links, lower sphere index first")
    return blocks


def self_distance_xyz(panda: Panda, x: jax.Array, y: jax.Array, z: jax.Array) -> jax.Array:
    """self_distance for sphere centres as coordinate arrays (S, ...) -> (...), in the form that is fastest on the
    platform it is lowered for (`lax.platform_dependent`: only that platform's form reaches XLA): the CPU's is
    self_distance_rows, every other's (the GPU's) self_distance_chain. Both give the same floats (the minimum is
    exact; up to the sign of a zero distance).

    On the GPU the chain took the controller step at 500 episodes 36.8 -> 28.8 ms (H100) and the closed loop at
    1,024 episodes, with the unrolled joint chain, 12,657 -> 17,511 episode-ticks/s (H200); on the CPU, whose
    fusion splits the chain into hundreds of loops, the rows compile the controller step 2-3x faster and run one
    episode's step as fast or faster (benchmarks/README.md, 2026-12-23 20:25 and 23:15).
    """
    return jax.lax.platform_dependent(x, y, z, cpu=functools.partial(self_distance_rows, panda),
                                      default=functools.partial(self_distance_chain, panda))


def self_distance_chain(panda: Panda, x: jax.Array, y: jax.Array, z: jax.Array) -> jax.Array:
    """self_distance_xyz as one chain of elementwise operations over the batch: a running minimum over the
    link-pair blocks' sphere pairs one pair at a time (static indices), no gather of the P pairs and no reduction
    over a block of spheres. On the GPU the rows' reductions (self_distance_rows) were six fusions that each read
    the wrist spheres' centres again (1.56 GB a coordinate at 500 episodes); the chain is one or two."""
    r = np.asarray(panda.sphere_radius)
    out = None
    for sa, sb in pair_blocks(panda):
        for a in range(sa.start, sa.stop):
            for b in range(sb.start, sb.stop):
                dx, dy, dz = x[a] - x[b], y[a] - y[b], z[a] - z[b]
                d = jnp.sqrt(dx * dx + dy * dy + dz * dz) - (r[a] + r[b])
                out = d if out is None else jnp.minimum(out, d)
    return out


def self_distance_rows(panda: Panda, x: jax.Array, y: jax.Array, z: jax.Array) -> jax.Array:
    """self_distance_xyz with each row of a link-pair block (sphere a of link A against link B's spheres) reduced
    with a `min`, then a running minimum over the rows: the same floats as self_distance_chain in a program that
    XLA's CPU fusion keeps to a few loops."""
    r = np.asarray(panda.sphere_radius)
    out = None
    for sa, sb in pair_blocks(panda):
        for a in range(sa.start, sa.stop):
            dx, dy, dz = x[a][None] - x[sb], y[a][None] - y[sb], z[a][None] - z[sb]  # (m_b, ...)
            rr = (r[a] + r[sb]).reshape((-1,) + (1,) * (x.ndim - 1))
            d = jnp.min(jnp.sqrt(dx * dx + dy * dy + dz * dz) - rr, axis=0)
            out = d if out is None else jnp.minimum(out, d)
    return out
