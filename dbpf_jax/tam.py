"""Exact Tendency-Aware Manipulability (TAM), Eq. 1-3 of the paper, in batched JAX.

    C(p)    = 1 / cond(J(q))  if some q in IK(p) exists, else -1           (Eq. 1)
    I(q, n) = |J(q)^T n|                                                    (Eq. 2)
    T(p, n) = I(IK(p), n) C(p)                                              (Eq. 3)

Choices made here (the paper leaves them open):

- IK is damped least squares with a null-space pull toward a preferred posture, several seeds, joint limits
  enforced by clipping every iterate; the reported solution is the converged seed closest to the posture.
- The suction cup's rotation about its own axis is free, so by default IK matches the tool position and the
  approach (z) axis only (5 DOF; ``free_yaw=True``). The tool point lies on joint 7's axis, so J(q) and hence T
  do not depend on that rotation: TAM is a function of position and approach axis.
- cond(J) uses the full 6 x 7 geometric Jacobian (linear and angular rows, Pinocchio's LOCAL_WORLD_ALIGNED);
  I(q, n) uses its linear 3 x 7 part, because n is a Cartesian moving direction (a unit 3-vector).
- Scale: raw I * C is small (about 0.01-0.1 over the picking workspace of dbpf_jax/tamn.py; 99.9th percentile
  0.096, measured), so T is divided by ``TamConfig.t_scale`` = 0.1 and clipped to [0, 1]. An unreachable pose gets
  T = -1 in every direction (C = -1 with I taken as 1, since no q exists to evaluate I at).
- Directions: 128 points of a Fibonacci sphere (``directions``).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from dbpf_jax.robot import Q_HOME, Panda, jacobian, link_poses

N_DIRECTIONS = 128


def directions(n: int = N_DIRECTIONS) -> jax.Array:
    """n unit vectors (n, 3) spread uniformly over the sphere: the Fibonacci (golden-angle) lattice,
    z_i = 1 - (2 i + 1) / n, azimuth_i = i * pi * (3 - sqrt 5)."""
    i = np.arange(n, dtype=np.float64)
    z = 1.0 - (2.0 * i + 1.0) / n
    r = np.sqrt(1.0 - z * z)
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return jnp.asarray(np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1), jnp.float32)


@dataclasses.dataclass(frozen=True)
class TamConfig:
    """Exact TAM: IK solver settings and score scale.

    Attributes:
        n_seeds: IK seeds per pose (the first is Q_HOME, the others fixed random configurations).
        iters: damped least-squares iterations (fixed count, so the solver vmaps).
        damping: lambda of dq = J^T (J J^T + lambda^2 I)^-1 e.
        max_step: largest joint step per iteration (rad, infinity norm).
        posture_gain: null-space pull toward Q_HOME per iteration ...
        posture_frac: ... during this first fraction of the iterations (the rest converge on the task alone).
        pos_tol: IK success when the tool position error is below this (m) ...
        rot_tol: ... and the approach-axis (or full rotation) error below this (rad).
        free_yaw: match the approach axis only (suction) instead of the full tool orientation.
        t_scale: divide I * C by this so that T lies in [0, 1] (see module docstring).
        seed: PRNG seed of the fixed IK seeds.
    """

    n_seeds: int = 6
    iters: int = 80
    damping: float = 0.01
    max_step: float = 0.4
    posture_gain: float = 0.1
    posture_frac: float = 0.6
    pos_tol: float = 5e-4
    rot_tol: float = 5e-3
    free_yaw: bool = True
    t_scale: float = 0.1
    seed: int = 0

    def __post_init__(self):
        if self.n_seeds < 1:
            raise ValueError(f"TamConfig.n_seeds must be >= 1, got {self.n_seeds}")
        if self.iters < 1:
            raise ValueError(f"TamConfig.iters must be >= 1, got {self.iters}")
        if not self.damping > 0:
            raise ValueError(f"TamConfig.damping must be > 0, got {self.damping}")
        if not self.t_scale > 0:
            raise ValueError(f"TamConfig.t_scale must be > 0, got {self.t_scale}")


def ik_seeds(panda: Panda, cfg: TamConfig) -> jax.Array:
    """Fixed IK seeds (n_seeds, 7): Q_HOME, then uniform draws inside the middle 80 % of each joint range."""
    lo, hi = np.asarray(panda.q_min), np.asarray(panda.q_max)
    mid, half = (lo + hi) / 2, (hi - lo) / 2 * 0.8
    rng = np.random.default_rng(cfg.seed)
    rand = rng.uniform(mid - half, mid + half, size=(max(cfg.n_seeds - 1, 0), 7))
    return jnp.asarray(np.concatenate([np.asarray(Q_HOME)[None], rand])[: cfg.n_seeds], jnp.float32)


def _pose_error(T: jax.Array, T_target: jax.Array, free_yaw: bool) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Task error (6,) in world axes, position error norm (m) and rotation error angle (rad)."""
    e_pos = T_target[:3, 3] - T[:3, 3]
    R, R_t = T[:3, :3], T_target[:3, :3]
    if free_yaw:
        z, z_t = R[:, 2], R_t[:, 2]
        e_rot = jnp.cross(z, z_t)  # axis * sin(angle) turning z onto z_t
        ang = jnp.arctan2(jnp.linalg.norm(e_rot), jnp.dot(z, z_t))
    else:
        e_rot = 0.5 * jnp.sum(jnp.cross(R.T, R_t.T), axis=0)  # small-angle rotation vector
        cos = jnp.clip((jnp.trace(R.T @ R_t) - 1.0) / 2.0, -1.0, 1.0)
        ang = jnp.arccos(cos)
    return jnp.concatenate([e_pos, e_rot]), jnp.linalg.norm(e_pos), ang


def _task_jacobian(J: jax.Array, T: jax.Array, free_yaw: bool) -> jax.Array:
    """(6, 7) Jacobian of the task; with a free yaw the angular rows lose their component along the tool z."""
    if not free_yaw:
        return J
    z = T[:3, 2]
    P = jnp.eye(3) - jnp.outer(z, z)
    return jnp.concatenate([J[:3], P @ J[3:]], axis=0)


def _ik_one_seed(panda: Panda, T_target: jax.Array, q0: jax.Array, cfg: TamConfig):
    q_pref = jnp.asarray(Q_HOME, jnp.float32)
    lam2 = cfg.damping ** 2

    n_posture = int(cfg.iters * cfg.posture_frac)

    def body(i, q):
        gain = jnp.where(i < n_posture, cfg.posture_gain, 0.0)
        T_links = link_poses(panda, q)
        T = T_links[8] @ panda.T_flange_tool
        e, _, _ = _pose_error(T, T_target, cfg.free_yaw)
        Jt = _task_jacobian(jacobian(panda, q, T_links), T, cfg.free_yaw)  # (6, 7)
        A = Jt @ Jt.T + lam2 * jnp.eye(6)
        Jpinv = Jt.T @ jnp.linalg.inv(A)  # (7, 6) damped pseudo-inverse
        dq = Jpinv @ e + (jnp.eye(7) - Jpinv @ Jt) @ (gain * (q_pref - q))
        dq = dq * jnp.minimum(1.0, cfg.max_step / (jnp.max(jnp.abs(dq)) + 1e-12))
        return jnp.clip(q + dq, panda.q_min, panda.q_max)

    q = jax.lax.fori_loop(0, cfg.iters, body, q0)
    T = link_poses(panda, q)[8] @ panda.T_flange_tool
    _, pos_err, rot_err = _pose_error(T, T_target, cfg.free_yaw)
    ok = (pos_err < cfg.pos_tol) & (rot_err < cfg.rot_tol) & jnp.all(jnp.isfinite(q))
    return q, ok, pos_err, rot_err


def solve_ik(panda: Panda, T_target: jax.Array, cfg: TamConfig = TamConfig(), seeds: jax.Array | None = None):
    """Inverse kinematics of the tool pose by damped least squares from several seeds.

    Args:
        T_target: (4, 4) asked tool pose T_world_tool.
        seeds: (S, 7) start configurations; ``ik_seeds(panda, cfg)`` if None.
    Returns:
        q (7,) the converged solution closest to Q_HOME (the best-effort one when none converged),
        ok () bool success flag, pos_err () m, rot_err () rad.
    """
    if seeds is None:
        seeds = ik_seeds(panda, cfg)
    q, ok, pe, re = jax.vmap(lambda s: _ik_one_seed(panda, T_target, s, cfg))(seeds)  # (S, 7), (S,) ...
    posture = jnp.sum((q - jnp.asarray(Q_HOME, jnp.float32)) ** 2, axis=-1)
    # converged seeds first (by posture), then the rest by task error
    key = jnp.where(ok, posture, 1e6 + pe + 0.1 * re)
    best = jnp.argmin(key)
    return q[best], ok[best], pe[best], re[best]


def inverse_condition(J: jax.Array) -> jax.Array:
    """1 / cond(J) = sigma_min / sigma_max of a (6, 7) Jacobian, in [0, 1] (Eq. 1, reachable case)."""
    s = jnp.linalg.svd(J, compute_uv=False)
    return s[-1] / jnp.maximum(s[0], 1e-12)


def quality_index(J: jax.Array, n: jax.Array) -> jax.Array:
    """I(q, n) = |J_v(q)^T n| (Eq. 2) with the linear rows J_v (3, 7) and unit directions n (..., 3) -> (...)."""
    return jnp.linalg.norm(jnp.einsum("aj,...a->...j", J[:3], n), axis=-1)


def tam_from_q(panda: Panda, q: jax.Array, ok: jax.Array, dirs: jax.Array, cfg: TamConfig = TamConfig()):
    """Normalised TAM scores (D,) of configuration q (7,) in directions dirs (D, 3) (Eq. 3); -1 if not ok."""
    J = jacobian(panda, q)
    raw = quality_index(J, dirs) * inverse_condition(J)  # (D,)
    return jnp.where(ok, jnp.clip(raw / cfg.t_scale, 0.0, 1.0), -1.0)


def tam_scores(panda: Panda, T_world_tool: jax.Array, dirs: jax.Array | None = None,
               cfg: TamConfig = TamConfig()) -> tuple[jax.Array, jax.Array]:
    """Exact TAM T(p, n) (Eq. 1-3) for one tool pose.

    Args:
        T_world_tool: (4, 4) tool pose p.
        dirs: (D, 3) unit moving directions; the 128 Fibonacci directions if None.
    Returns:
        scores (D,) in [0, 1], or -1 everywhere when IK finds no solution; ok () bool.
    """
    if dirs is None:
        dirs = directions()
    q, ok, _, _ = solve_ik(panda, T_world_tool, cfg)
    return tam_from_q(panda, q, ok, dirs, cfg), ok


def make_exact_scorer(panda: Panda, cfg: TamConfig = TamConfig()):
    """A scorer for ``dbpf_jax.select``: tool poses (B, 4, 4) -> TAM scores (B, 128) by IK (exact, slow)."""
    dirs = directions()

    def scorer(T_world_tool: jax.Array) -> jax.Array:
        return jax.vmap(lambda T: tam_scores(panda, T, dirs, cfg)[0])(T_world_tool)

    return scorer
