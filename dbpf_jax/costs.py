"""DBPF rollout costs (Section III-D, Eq. 5 and 8-15): one small pure function per term.

Every weight and threshold is an array inside `CostWeights`, so a term is switched off by weight 0 and task modes
or ablations change values, never shapes (no recompilation). All functions broadcast over leading axes, e.g. the
(K, H) samples x horizon steps of an MPPI rollout.
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from dbpf_jax import collision
from dbpf_jax.robot import Panda


@flax.struct.dataclass
class CostWeights:
    """Weights and thresholds of the rollout costs (all arrays; defaults follow STORM and the paper's fork).

    pose_rot, pose_pos: alpha_1, alpha_2 of Eq. 8 (STORM orientation 15, position 100).
    pose_lateral: an extra weight on the part of the position error across the target's approach axis (its z),
        i.e. alpha_2 of Eq. 8 made anisotropic in the target frame, where Eq. 8 already expresses the error
        (None: Eq. 8 as written, and the term is not traced at all, so the compiled step is the one without it).
        Far above the target, ||d|| hardly sees a lateral error (30 mm beside a point
        100 mm below adds 4.4 mm), so a descending cup may drift sideways; this term sees it at its size.
    vel: weight of velocity matching, Eq. 11 (the authors' fork: 5).
    bounds: soft joint position/velocity/acceleration bounds, Eq. 5 (STORM 1000).
    env: environment collision, Eq. 14 (STORM 5000); phi_static, phi_dynamic: phi_1, phi_2 of Eq. 14.
    eps_env: env-collision threshold (STORM's activation distance 0.05 m).
    env_brake: a braking margin on the bin's walls (s; None: not traced, the compiled step is the one without it):
        each sphere's bin threshold grows by env_brake times the speed at which the sphere closes on the bin
        (-d d_dynamic / dt along the rollout, in the bin's predicted frame, 0 when it moves away or along a wall),
        so a tool coming fast at a wall pays for it early, and one descending beside it pays nothing more.
    self_col, eps_self: self-collision weight and threshold, Eq. 15.
    predict: 1 places the bin (and the target it carries) at its predicted pose x + v_bin t for every horizon
        step; 0 keeps both where they were observed (the paper's formulation).
    """

    pose_rot: jax.Array = 15.0
    pose_pos: jax.Array = 100.0
    pose_lateral: jax.Array | None = None
    vel: jax.Array = 5.0
    bounds: jax.Array = 1000.0
    env: jax.Array = 5000.0
    phi_static: jax.Array = 1.0
    phi_dynamic: jax.Array = 1.0
    eps_env: jax.Array = 0.05
    env_brake: jax.Array | None = None
    self_col: jax.Array = 5000.0
    eps_self: jax.Array = 0.01
    predict: jax.Array = 1.0

    @classmethod
    def default(cls, **overrides) -> "CostWeights":
        """Float32 array leaves, with any field overridden by keyword."""
        vals = {f: getattr(cls(), f) for f in cls.__dataclass_fields__}
        unknown = set(overrides) - set(vals)
        if unknown:
            raise ValueError(f"unknown CostWeights fields {sorted(unknown)}; allowed: {sorted(vals)}")
        vals.update(overrides)
        return cls(**{k: None if v is None else jnp.asarray(v, jnp.float32) for k, v in vals.items()})


# ----------------------------------------------------------------------------------------- kinematics


@flax.struct.dataclass
class ArmState:
    """Task-space quantities of a batch of joint states, as coordinate arrays with the batch axes (...) last.

    R_tool: (3, 3, ...) tool rotation; p_tool: (3, ...) tool position; v_tool: (3, ...) J_lin(q) qd;
    spheres: (3, S, ...) world sphere centres.
    """

    R_tool: jax.Array
    p_tool: jax.Array
    v_tool: jax.Array
    spheres: jax.Array


def _rotate(R: jax.Array, M: jax.Array) -> jax.Array:
    """R @ M for R (3, 3, N) and a small M (3, 3): three broadcast multiply-adds (no batched dot)."""
    return sum(R[:, c, None, :] * M[c, :, None] for c in range(3))


def _apply(R: jax.Array, v: jax.Array) -> jax.Array:
    """R @ v for R (3, 3, N) and v (3,) or (3, N)."""
    v = v if v.ndim == 2 else v[:, None]
    return sum(R[:, c, :] * v[c] for c in range(3))


def sphere_centres(link: np.ndarray, C: jax.Array, R_all: jax.Array, p_all: jax.Array) -> jax.Array:
    """The collision spheres' centres in the world: x_s = R_l(s) c_s + p_l(s) for sphere s on link l(s).

    One formula for all spheres, each one's link frame gathered by the constant index `link`: the per-link loop
    joined by a concatenate along the spheres (the minor axis of the bin SDF's fused GPU kernel) that it replaced
    gives the same floats and took 22 % more of the GPU's controller step (H200, 500 episodes, benchmarks/README.md).

    Args:
        link: (S,) each sphere's link, a concrete index into the frames; C: (S, 3) the centres in their link's frame.
        R_all, p_all: (L, 3, 3, N), (L, 3, N) the link frames.
    Returns:
        (3, S, N).
    """
    R_s, p_s = R_all[link], p_all[link]  # (S, 3, 3, N), (S, 3, N)
    return jnp.stack([sum(R_s[:, a, k] * C[:, k, None] for k in range(3)) + p_s[:, a] for a in range(3)])


def joint_axes(R: jax.Array, u: jax.Array) -> jax.Array:
    """z_j = R_j u_j, each joint's axis in the world, for frames R (J, 3, 3, N) and axes u (J, 3) -> (J, 3, N).

    A left-to-right sum of R's columns scaled by u's entries. With u known while tracing, a column whose entries of
    u are all zero is left out and one whose entries are all one is the column itself, so the Panda's axes (all z)
    make z_j R_j's third column, with no arithmetic; for finite R the same floats as the product (up to the sign
    of a zero). The einsum it replaced was a GEMM kernel of its own on the GPU (gemm_fusion_dot.107, 3.0 ms of the
    H100's 53.6 ms controller step, benchmarks/README.md), which wrote z for the cross products to read back.
    """
    u_np = collision.concrete(u)
    terms = []
    for b in range(3):
        if u_np is not None and np.all(u_np[:, b] == 0.0):
            continue
        col = R[:, :, b, :]
        terms.append(col if u_np is not None and np.all(u_np[:, b] == 1.0) else col * u[:, b, None, None])
    if not terms:
        raise ValueError("u: allowed joint axes with a nonzero entry; got all zero")
    return sum(terms[1:], terms[0])


def _lincomb(terms):
    """A left-to-right sum of value * factor over (value, factor) terms, None if none is left: a factor None or a
    known 0 (a NumPy scalar while tracing) leaves its term out, a known 1 or -1 gives the value or its negation,
    any other factor (known or traced) multiplies: the same floats as the products, up to the sign of a zero."""
    out = []
    for v, k in terms:
        known = isinstance(k, (float, np.floating))
        if k is None or (known and k == 0.0):
            continue
        out.append(v if known and k == 1.0 else -v if known and k == -1.0 else v * k)
    return sum(out[1:], out[0]) if out else None


def _rodrigues(u, c: jax.Array, s: jax.Array):
    """R_j = c I + s [u]x + (1 - c) u u^T for axis u (known NumPy entries or traced) as a 3 x 3 nested list, None
    for an entry known to be zero: each entry a `_lincomb` of c, (1 - c) and s with factors from u."""
    v = 1.0 - c

    def diag(a):  # c + u_a u_a v
        return _lincomb([(c, 1.0), (v, u[a] * u[a])])

    def off(a, b, k, sign):  # u_a u_b v + sign u_k s (a != b)
        return _lincomb([(v, u[a] * u[b]), (s, sign * u[k])])

    return [[diag(0), off(0, 1, 2, -1), off(0, 2, 1, 1)],
            [off(1, 0, 2, 1), diag(1), off(1, 2, 0, -1)],
            [off(2, 0, 1, -1), off(2, 1, 0, 1), diag(2)]]


def link_frames(panda: Panda, qf: jax.Array, R0: jax.Array, p0: jax.Array):
    """The 7 joints' link frames from the base frame R0 (3, 3, N), p0 (3, N) at joint positions qf (7, N) ->
    ((R7, p7), (Rs (7, 3, 3, N), ps (7, 3, N))): the last frame, and all seven stacked.

    In the form that is fastest on the platform it is lowered for (`lax.platform_dependent`: only that platform's
    form reaches XLA): the CPU's is link_frames_scan, every other's (the GPU's) link_frames_unrolled. The two agree
    to the last bit or two (where the compiler contracts a multiply-add, FMA, in another place). On the GPU the
    unrolled chain took the controller step at 500 episodes 36.8 -> 31.2 ms (H100); on the CPU the scan compiles
    the step faster and runs one episode's step as fast or faster (benchmarks/README.md, 2026-12-23 20:25 and 23:15).
    """
    return jax.lax.platform_dependent(qf, R0, p0, cpu=functools.partial(link_frames_scan, panda),
                                      default=functools.partial(link_frames_unrolled, panda))


def link_frames_unrolled(panda: Panda, qf: jax.Array, R0: jax.Array, p0: jax.Array):
    """link_frames as the chain unrolled, each joint's fixed transform and axis folded in while tracing where the
    model is known (a model passed traced, e.g. as a jit argument, multiplies every term instead): the Panda's
    joint rotations are signed permutations (but for 6e-17 terms from cos(pi/2), kept) and its axes all z, so most
    terms drop and the whole chain is one fusion. One optimization barrier on the stacked frames makes their
    consumers (sphere centres, tool frame, joint axes) read them rather than fuse the chain into each (10-30x slower
    on the CPU). The scan (link_frames_scan) ran on the GPU as a while loop that copied its carry and sliced each
    joint's transform out of a stacked constant, none of its zeros known to XLA: 5.2 ms + 1.2 ms of transposes of
    the H100's 54 ms step (2026-12-23 12:12).
    """
    dtype = qf.dtype
    T_np, u_np = collision.concrete(panda.T_parent_joint), collision.concrete(panda.axis)
    T = T_np.astype(dtype) if T_np is not None else panda.T_parent_joint.astype(dtype)
    u_all = u_np.astype(dtype) if u_np is not None else panda.axis.astype(dtype)
    cq, sq = jnp.cos(qf), jnp.sin(qf)
    R = [[R0[a, b] for b in range(3)] for a in range(3)]
    p = [p0[a] for a in range(3)]
    Rs, ps = [], []
    for j in range(7):
        M, t = T[j, :3, :3], T[j, :3, 3]
        moved = [_lincomb([(R[a][k], t[k]) for k in range(3)]) for a in range(3)]
        p = [p[a] if moved[a] is None else moved[a] + p[a] for a in range(3)]
        RA = [[_lincomb([(R[a][k], M[k, b]) for k in range(3)]) for b in range(3)] for a in range(3)]
        Rj = _rodrigues(u_all[j], cq[j], sq[j])
        R = [[_lincomb([(RA[a][k], Rj[k][b]) for k in range(3)]) for b in range(3)] for a in range(3)]
        Rs.append(jnp.stack([jnp.stack(row) for row in R]))
        ps.append(jnp.stack(p))
    Rs, ps = jax.lax.optimization_barrier((jnp.stack(Rs), jnp.stack(ps)))
    return (Rs[6], ps[6]), (Rs, ps)


def link_frames_scan(panda: Panda, qf: jax.Array, R0: jax.Array, p0: jax.Array):
    """link_frames as a `lax.scan` over the joints, the link frame as its carry, each joint's transform and axis
    sliced from the stacked model (which may be traced)."""
    dtype = qf.dtype

    def joint(carry, xs):
        R, p = carry
        Tj, u, c, s = xs  # (4, 4), (3,), (N,), (N,)
        p = _apply(R, Tj[:3, 3]) + p
        RA = _rotate(R, Tj[:3, :3])
        v = 1.0 - c
        Rj = [[c + u[0] * u[0] * v, u[0] * u[1] * v - u[2] * s, u[0] * u[2] * v + u[1] * s],
              [u[1] * u[0] * v + u[2] * s, c + u[1] * u[1] * v, u[1] * u[2] * v - u[0] * s],
              [u[2] * u[0] * v - u[1] * s, u[2] * u[1] * v + u[0] * s, c + u[2] * u[2] * v]]
        R = jnp.stack([sum(RA[:, k, :] * Rj[k][b] for k in range(3)) for b in range(3)], axis=1)
        return (R, p), (R, p)

    xs = (panda.T_parent_joint[:7].astype(dtype), panda.axis.astype(dtype), jnp.cos(qf), jnp.sin(qf))
    return jax.lax.scan(joint, (R0, p0), xs)


def arm_state(panda: Panda, q: jax.Array, qd: jax.Array) -> ArmState:
    """Forward kinematics, tool velocity J_lin(q) qd and sphere centres, batch axes last.

    The joint chain is link_frames' (the scan on the CPU, the unrolled chain elsewhere).

    Args:
        panda: the model.
        q, qd: (7, ...) joint positions and velocities (joint axis first).
    """
    shape = q.shape[1:]
    qf, qdf = q.reshape(7, -1), qd.reshape(7, -1)  # (7, N)
    n = qf.shape[1]
    dtype = qf.dtype
    R0 = jnp.broadcast_to(panda.T_world_base[:3, :3, None].astype(dtype), (3, 3, n))
    p0 = jnp.broadcast_to(panda.T_world_base[:3, 3, None].astype(dtype), (3, n))
    (R7, p7), (Rs, ps) = link_frames(panda, qf, R0, p0)  # Rs (7, 3, 3, N), ps (7, 3, N)
    Tf, Tt = panda.T_parent_joint[7].astype(dtype), panda.T_flange_tool.astype(dtype)
    R8, p8 = _rotate(R7, Tf[:3, :3]), _apply(R7, Tf[:3, 3]) + p7
    R_tool, p_tool = _rotate(R8, Tt[:3, :3]), _apply(R8, Tt[:3, 3]) + p8
    # J_lin qd = sum_i qd_i z_i x (p_tool - o_i), z_i = R_i u_i the world axis of joint i
    z = joint_axes(Rs, panda.axis.astype(dtype))  # (7, 3, N)
    r = p_tool[None] - ps  # (7, 3, N)
    v_tool = jnp.sum(jnp.cross(z, r, axis=1) * qdf[:, None, :], axis=0)  # (3, N)
    R_all = jnp.concatenate([R0[None], Rs, R8[None]])  # (9, 3, 3, N)
    p_all = jnp.concatenate([p0[None], ps, p8[None]])  # (9, 3, N)
    spheres = sphere_centres(np.asarray(panda.sphere_link), panda.sphere_center.astype(dtype), R_all, p_all)
    return ArmState(R_tool=R_tool.reshape((3, 3) + shape), p_tool=p_tool.reshape((3,) + shape),
                    v_tool=v_tool.reshape((3,) + shape), spheres=spheres.reshape((3, -1) + shape))


# ----------------------------------------------------------------------------------------- terms
# Coordinate (or joint, or sphere) axis first, batch axes (...) after it.


def _col(v: jax.Array, ndim: int) -> jax.Array:
    """(n,) -> (n, 1, ..., 1) to broadcast against (n, ...) with `ndim` batch axes."""
    return jnp.reshape(v, (-1,) + (1,) * ndim)


def pose_cost(R_tool: jax.Array, p_tool: jax.Array, R_target: jax.Array, p_target: jax.Array, w_rot: jax.Array,
              w_pos: jax.Array, w_lat: jax.Array | None = None) -> jax.Array:
    """Eq. 9: f_pose = pd(FK(q), s_tar), pd of Eq. 8 with alpha_1 = w_rot, alpha_2 = w_pos (Frobenius norm),
    plus w_lat times the norm of the position error's part across the target's z axis (CostWeights.pose_lateral;
    None: no such term).

    ||R_g^T (d_a - d_b)|| = ||d_a - d_b|| since R_g is a rotation.

    Args:
        R_tool: (3, 3, ...); p_tool: (3, ...); R_target: (3, 3); p_target: (3, ...) broadcast against p_tool.
    Returns:
        (...).
    """
    rot2 = 0.0
    for a in range(3):
        for b in range(3):
            m = sum(R_target[c, a] * R_tool[c, b] for c in range(3))  # (R_g^T R)_ab
            rot2 = rot2 + ((1.0 if a == b else 0.0) - m) ** 2
    d = p_tool - p_target
    f = w_rot * jnp.sqrt(rot2) + w_pos * jnp.sqrt(jnp.sum(d * d, axis=0))
    if w_lat is None:  # the jaxpr of Eq. 8 as before the term existed
        return f
    along = sum(R_target[c, 2] * d[c] for c in range(3))
    return f + w_lat * jnp.sqrt(jnp.maximum(jnp.sum(d * d, axis=0) - along * along, 0.0))


def reference_velocity(v_bin: jax.Array, T_world_target: jax.Array, alpha_v: jax.Array) -> jax.Array:
    """Eq. 10: v_ref = v_sync + v_appr = v_bin + alpha_v N_z(s_tar), N_z the target's z axis. -> (3,)."""
    return v_bin + alpha_v * T_world_target[:3, 2]


def velocity_cost(v_tool: jax.Array, v_ref: jax.Array, w: jax.Array) -> jax.Array:
    """Eq. 11: f_vel = w || J_lin(q) qd - v_ref ||_1. v_tool (3, ...), v_ref (3,) -> (...)."""
    return w * jnp.sum(jnp.abs(v_tool - _col(v_ref, v_tool.ndim - 1)), axis=0)


def bound_cost(x: jax.Array, lo: jax.Array, hi: jax.Array, w: jax.Array, shrink: float = 0.05) -> jax.Array:
    """Soft box of Eq. 5 (STORM): w sum_j hinge outside [lo, hi] shrunk by `shrink` of the half range each side.

    x: (n, ...); lo, hi: (n,). Returns (...).
    """
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * (1.0 - shrink)
    nd = x.ndim - 1
    return w * jnp.sum(jax.nn.relu(jnp.abs(x - _col(mid, nd)) - _col(half, nd)), axis=0)


def env_collision_cost(d_static: jax.Array, d_dynamic: jax.Array, phi_static: jax.Array, phi_dynamic: jax.Array,
                       eps: jax.Array, w: jax.Array, eps_dynamic: jax.Array | None = None) -> jax.Array:
    """Eq. 14 as a penalty: w sum_spheres [phi_1 hinge(eps - d_static) + phi_2 hinge(eps_dynamic - d_dynamic)].

    The constraint phi_1 d_static + phi_2 d_dynamic - eps_env > 0 is read per distance (a linear sum of the two
    distances would let a far static scene hide a bin penetration). d_*: (S, ...) sphere distances -> (...).
    eps_dynamic: the bin's threshold, eps (default) or per distance (braking_threshold).
    """
    eps_d = eps if eps_dynamic is None else eps_dynamic
    return w * jnp.sum(phi_static * jax.nn.relu(eps - d_static) + phi_dynamic * jax.nn.relu(eps_d - d_dynamic), 0)


def braking_threshold(d: jax.Array, t: jax.Array, eps: jax.Array, brake: jax.Array) -> jax.Array:
    """eps + brake * closing speed of each distance d (S, H, ...) along the horizon's state times t (H,): the
    closing speed is -(d_h - d_(h-1)) / (t_h - t_(h-1)) where positive, else 0; the first state takes the first
    difference's (the rollout has no distance at t = 0)."""
    rate = jnp.diff(d, axis=1) / jnp.diff(t).reshape((1, -1) + (1,) * (d.ndim - 2))
    rate = jnp.concatenate([rate[:, :1], rate], axis=1)
    return eps + brake * jax.nn.relu(-rate)


def self_collision_cost(d_links: jax.Array, eps: jax.Array, w: jax.Array) -> jax.Array:
    """Eq. 15 as a penalty: w hinge(eps_self - d_links), d_links (...) the smallest pair distance."""
    return w * jax.nn.relu(eps - d_links)


# ----------------------------------------------------------------------------------------- the sum


TERMS = ("pose", "vel", "bounds", "env", "self")


def env_terms(static: collision.Cuboids, bin_cuboids: collision.Cuboids, bin_z: jax.Array, pose_h: jax.Array,
              x: jax.Array, y: jax.Array, z: jax.Array, r: jax.Array, t: jax.Array, w: CostWeights):
    """Eq. 14 over the spheres: (f_env, d_static, d_dynamic), each (H, K), the last two the smallest distance over
    the spheres. x, y, z: (S, H, K) sphere centres; r: (S, 1, 1) radii; pose_h: (H, 1, 3) the bin's planar pose at
    each state; t: (H,) the states' times."""
    d_static = collision.scene_sdf_xyz(static, x, y, z) - r
    d_dynamic = collision.bin_sdf_xyz(bin_cuboids, pose_h, bin_z, x, y, z) - r
    eps_dyn = None if w.env_brake is None else braking_threshold(d_dynamic, t, w.eps_env, w.env_brake)
    f_env = env_collision_cost(d_static, d_dynamic, w.phi_static, w.phi_dynamic, w.eps_env, w.env, eps_dyn)
    return f_env, d_static.min(0), d_dynamic.min(0)


def stage_costs(panda: Panda, static: collision.Cuboids, bin_cuboids: collision.Cuboids, bin_z: jax.Array,
                q: jax.Array, qd: jax.Array, qdd: jax.Array, t: jax.Array, T_world_target: jax.Array,
                bin_pose: jax.Array, v_bin: jax.Array, alpha_v: jax.Array, w: CostWeights):
    """All DBPF terms for trajectories (Eq. 5, 9, 11, 14, 15).

    Args:
        q, qd, qdd: (K, H, 7) states and accelerations; t: (H,) time of each state from now (s).
        T_world_target: (4, 4) target tool pose s_tar; bin_pose: (3,) planar bin pose; v_bin: (3,) bin velocity.
    Returns:
        (costs (K, H), dict of the terms and the smallest distances d_static, d_dynamic, d_self, each (K, H)).
    """
    qT, qdT, qddT = (jnp.moveaxis(a, -1, 0).swapaxes(1, 2) for a in (q, qd, qdd))  # (7, H, K)
    arm = arm_state(panda, qT, qdT)
    shift = (w.predict * t)[:, None] * v_bin  # (H, 3) bin (and target) displacement along the horizon
    p_target = (T_world_target[:3, 3] + shift).T[:, :, None]  # (3, H, 1)
    f_pose = pose_cost(arm.R_tool, arm.p_tool, T_world_target[:3, :3], p_target, w.pose_rot, w.pose_pos,
                       w.pose_lateral)
    f_vel = velocity_cost(arm.v_tool, reference_velocity(v_bin, T_world_target, alpha_v), w.vel)
    f_bounds = (bound_cost(qT, panda.q_min, panda.q_max, w.bounds)
                + bound_cost(qdT, -panda.qd_max, panda.qd_max, w.bounds)
                + bound_cost(qddT, -panda.qdd_max, panda.qdd_max, w.bounds))
    r = panda.sphere_radius[:, None, None]  # (S, 1, 1)
    x, y, z = arm.spheres  # (S, H, K) each
    pose_h = (bin_pose + jnp.concatenate([shift[:, :2], jnp.zeros_like(t)[:, None]], -1))[:, None, :]  # (H, 1, 3)
    f_env, d_static, d_dynamic = env_terms(static, bin_cuboids, bin_z, pose_h, x, y, z, r, t, w)
    d_self = collision.self_distance_xyz(panda, x, y, z)  # (H, K)
    f_self = self_collision_cost(d_self, w.eps_self, w.self_col)
    terms = {"pose": f_pose, "vel": f_vel, "bounds": f_bounds, "env": f_env, "self": f_self,
             "d_static": d_static, "d_dynamic": d_dynamic, "d_self": d_self}
    total = f_pose + f_vel + f_bounds + f_env + f_self
    return total.T, {k: v.T for k, v in terms.items()}
