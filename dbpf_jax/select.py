"""The pose selection metric M (Eq. 4) and s_opt = argmax M over the valid candidates.

    M(s) = w1 T(p_t, (r(s) - r(p_t)) / |r(s) - r(p_t)|) + w2 T(s, v_ref(s) / |v_ref(s)|)
         + w3 / pd(s, s_{t-1}) + w4 Z(s) / mean Z(S) + w5 U(s)                              (Eq. 4)
    v_ref(s) = v_bin + alpha_v N_z(s)                                                     (Eq. 10)

T comes from a *scorer*: any function of tool poses (B, 4, 4) -> scores (B, 128) over the Fibonacci directions
of ``dbpf_jax.tam.directions`` (TAMN: ``dbpf_jax.tamn.make_tamn_scorer``; exact IK: ``tam.make_exact_scorer``).
T in an arbitrary direction n is the soft interpolation sum_k w_k T_k with w = softmax(kappa n . n_k): smooth in n,
and for a pose the scorer calls unreachable (all 128 scores -1) it is -1 in every direction.

Choices: candidate tool poses are ``suction_pose(position, normal, x_ref = x axis of p_t)``; pd has a floor
(1/pd stays finite when s = s_{t-1}); mean Z(S) is taken over valid candidates and has a floor; with the gate on,
candidates the scorer calls unreachable are excluded, so an unreachable pose never wins even when other terms
favour it. Weights and these constants are arrays (``SelectParams``), so ablations such as no-TAM
(w1 = w2 = 0, gate 0) reuse the compiled program.
"""

from __future__ import annotations

import dataclasses
import math

import flax.struct
import jax
import jax.numpy as jnp

from dbpf_jax import tam
from dbpf_jax.poses import Candidates, pose_distance, suction_pose

_NEG = -1e9  # M of a candidate that may not win (finite: no inf or NaN leaves this module)


@dataclasses.dataclass(frozen=True)
class SelectConfig:
    """Weights of Eq. 4 and the constants around them.

    The paper gives no weight values; these put every term on a comparable scale: T in [0, 1] (normalised, see
    dbpf_jax/tam.py), 1/pd up to 1/pd_floor = 50, Z ratio near 1, U in [0, 1]. With w1 = w2 = 0.5 the TAM part
    w1 T1 + w2 T2 lies in [0, 1], which is the scale of Alg. 1's threshold M_min = 0.3.

    Attributes:
        w_access: w1, TAM of the current pose toward the candidate (goal pose accessibility).
        w_tam: w2, TAM of the candidate in its reference velocity direction.
        w_consistency: w3, weight of 1 / pd(s, s_{t-1}).
        w_height: w4, weight of Z(s) / mean Z(S).
        w_suction: w5, weight of the suction score U(s).
        pd_floor: pd below this counts as this (so 1 / pd <= 1 / pd_floor).
        z_floor: mean Z(S) below this counts as this (m).
        alpha_rot, alpha_pos: alpha_1, alpha_2 of Eq. 8.
        kappa: sharpness of the direction interpolation (128 directions are ~18 deg apart).
        gate_unreachable: exclude candidates the scorer calls unreachable (mean score < -0.5).
        u_min: exclude candidates whose suction score U(s) is below this (0: none excluded). Without it the
            consistency term (up to w3 / pd_floor) can keep a target that cannot seal (U = 0) ahead of sealable ones.
        m_min: Alg. 1's threshold on the TAM part (used by the resight policy, not here).
    """

    w_access: float = 0.5
    w_tam: float = 0.5
    w_consistency: float = 0.01
    w_height: float = 0.2
    w_suction: float = 1.0
    pd_floor: float = 0.02
    z_floor: float = 0.01
    alpha_rot: float = 1.0
    alpha_pos: float = 1.0
    kappa: float = 20.0
    gate_unreachable: bool = True
    u_min: float = 0.0
    m_min: float = 0.3

    def __post_init__(self):
        if not 0.0 <= self.u_min <= 1.0:
            raise ValueError(f"SelectConfig.u_min must be in [0, 1] (U(s) is a score in [0, 1]), got {self.u_min}")
        for name in ("pd_floor", "z_floor", "kappa"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SelectConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("w_access", "w_tam", "w_consistency", "w_height", "w_suction", "alpha_rot", "alpha_pos"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"SelectConfig.{name} must be >= 0, got {getattr(self, name)}")

    def params(self) -> SelectParams:
        f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
        return SelectParams(
            w=f([self.w_access, self.w_tam, self.w_consistency, self.w_height, self.w_suction]),
            pd_floor=f(self.pd_floor), z_floor=f(self.z_floor), alpha_rot=f(self.alpha_rot),
            alpha_pos=f(self.alpha_pos), kappa=f(self.kappa), gate=f(float(self.gate_unreachable)),
            u_min=f(self.u_min), m_min=f(self.m_min))


@flax.struct.dataclass
class SelectParams:
    """SelectConfig as arrays (pytree leaves): changing a weight never recompiles."""

    w: jax.Array  # (5,) w1 .. w5
    pd_floor: jax.Array
    z_floor: jax.Array
    alpha_rot: jax.Array
    alpha_pos: jax.Array
    kappa: jax.Array
    gate: jax.Array  # 1.0: unreachable candidates excluded; 0.0: not
    u_min: jax.Array  # candidates with U(s) below this are excluded
    m_min: jax.Array


@flax.struct.dataclass
class Selection:
    """Outcome of one selection. N = number of candidates."""

    T_opt: jax.Array  # (4, 4) s_opt as T_world_tool; the current tool pose when nothing was found
    index: jax.Array  # () int, index of s_opt in the candidate set (0 when nothing was found)
    found: jax.Array  # () bool, some valid, reachable candidate existed
    M: jax.Array  # (N,) Eq. 4; -1e9 for candidates that may not win
    M_tam: jax.Array  # (N,) w1 T(p_t, ...) + w2 T(s, ...): the part Alg. 1 compares with M_min
    M_tam_opt: jax.Array  # () M_tam of s_opt (-1e9 when nothing was found)
    T_access: jax.Array  # (N,) T(p_t, direction to s)
    T_goal: jax.Array  # (N,) T(s, v_ref(s) / |v_ref(s)|)
    usable: jax.Array  # (N,) bool, valid, finite and (with the gate) reachable


def lookup(scores: jax.Array, n: jax.Array, kappa: jax.Array, dirs: jax.Array | None = None) -> jax.Array:
    """T in direction n by soft interpolation of the 128-direction scores.

    Args:
        scores: (..., D) scores over dirs (D, 3).
        n: (..., 3) directions (need not be unit).
        kappa: sharpness; weights softmax(kappa * n_hat . dirs).
    Returns:
        (...,) interpolated score.
    """
    if dirs is None:
        dirs = tam.directions(scores.shape[-1])
    n_hat = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
    w = jax.nn.softmax(kappa * jnp.einsum("...a,da->...d", n_hat, dirs), axis=-1)
    return jnp.sum(w * scores, axis=-1)


def yaw_turn_angles(n: int) -> list[float]:
    """n turns about the tool axis, evenly spaced, smallest |angle| first, + before - (rad): 4 -> 0, +90, -90, 180
    deg."""
    if n < 1:
        raise ValueError(f"yaw_options must be >= 1, got {n}")
    a = [math.remainder(2.0 * math.pi * k / n, 2.0 * math.pi) for k in range(n)]
    return sorted(a, key=lambda x: (round(abs(x), 9), -x))


def _yaw_turns(n: int) -> jax.Array:
    """(n, 4, 4) rotations about z by yaw_turn_angles(n), to right-multiply a tool pose."""
    T = [[[math.cos(a), -math.sin(a), 0, 0], [math.sin(a), math.cos(a), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
         for a in yaw_turn_angles(n)]
    return jnp.asarray(T, jnp.float32)


def _check_shapes(cands: Candidates, T_t, T_prev, v_bin) -> None:
    """Shapes are static: a wrong one is a caller's bug, reported at trace time with the field's name."""
    n = cands.position.shape[0] if cands.position.ndim == 2 else -1
    want = {"cands.position": (cands.position.shape, (n, 3)), "cands.normal": (cands.normal.shape, (n, 3)),
            "cands.score": (cands.score.shape, (n,)), "cands.valid": (cands.valid.shape, (n,)),
            "T_world_tool_t": (jnp.shape(T_t), (4, 4)), "T_prev": (jnp.shape(T_prev), (4, 4)),
            "v_bin": (jnp.shape(v_bin), (3,))}
    for name, (got, shape) in want.items():
        if tuple(got) != shape or n < 1:
            raise ValueError(f"select_pose: {name} must have shape {shape} (N >= 1 candidates), got {tuple(got)}")


def select_pose(params: SelectParams, scorer, cands: Candidates, T_world_tool_t: jax.Array,
                T_prev: jax.Array, has_prev: jax.Array, v_bin: jax.Array, alpha_v: jax.Array,
                pose_ok=None, yaw_options: int = 1) -> Selection:
    """Eq. 4 over a candidate set and its argmax. Pure and jittable; vmap it over episodes.

    Args:
        params: SelectConfig(...).params().
        scorer: tool poses (B, 4, 4) -> TAM scores (B, 128) (TAMN or exact).
        cands: N candidates (position, outward normal, score U, valid).
        T_world_tool_t: (4, 4) current tool pose p_t = FK(q_t).
        T_prev: (4, 4) previous target s_{t-1}; ignored unless has_prev.
        has_prev: () bool, an s_{t-1} exists (else the consistency term is 0).
        v_bin: (3,) bin velocity (m/s); alpha_v: () approach speed of Eq. 10 (m/s).
        pose_ok: optional candidate tool poses (N, 4, 4) -> (N,) bool; False rows count as invalid (e.g. the
            agent's grasp-clearance test).
        yaw_options: (static) with pose_ok, how many rotations of the tool about a candidate's approach axis to
            try, evenly spaced, in the order of the turn they ask of the wrist (4: 0, +90, -90, 180 deg from the
            x axis of p_t): a candidate takes the first that pose_ok accepts, and is invalid only when none is.
            The suction cup is round, so only the wrist (its camera, off the tool axis) tells them apart. 1: the
            x axis of p_t alone, as Eq. 4's candidates are written.
    """
    _check_shapes(cands, T_world_tool_t, T_prev, v_bin)
    finite = (jnp.all(jnp.isfinite(cands.position), -1) & jnp.all(jnp.isfinite(cands.normal), -1)
              & jnp.isfinite(cands.score))
    valid = cands.valid & finite
    pos = jnp.where(finite[:, None], cands.position, T_world_tool_t[:3, 3])  # (N, 3), NaN rows parked
    nrm = jnp.where(finite[:, None], cands.normal, jnp.array([0.0, 0.0, 1.0]))
    U = jnp.where(finite, cands.score, 0.0)
    x_ref = T_world_tool_t[:3, 0]
    S = jax.vmap(lambda p, nn: suction_pose(p, nn, x_ref))(pos, nrm)  # (N, 4, 4)
    if pose_ok is not None:  # (N, Y, 4, 4): turned about tool z (Y = 1: S itself, no product)
        S_y = jnp.einsum("nij,yjk->nyik", S, _yaw_turns(yaw_options)) if yaw_options > 1 else S[:, None]
        ok = pose_ok(S_y.reshape(-1, 4, 4)).reshape(S_y.shape[:2])  # (N, Y)
        S = S_y[jnp.arange(S.shape[0]), jnp.argmax(ok, axis=1)]  # the first accepted turn (or no turn)
        valid = valid & jnp.any(ok, axis=1)

    scores = scorer(jnp.concatenate([T_world_tool_t[None], S], axis=0))  # (N + 1, 128)
    dirs = tam.directions(scores.shape[-1])
    scores_t, scores_s = scores[0], scores[1:]

    d = pos - T_world_tool_t[:3, 3]  # (N, 3) direction from p_t to s
    d = jnp.where(jnp.linalg.norm(d, axis=-1, keepdims=True) < 1e-6, T_world_tool_t[:3, 2], d)
    T_access = lookup(jnp.broadcast_to(scores_t, scores_s.shape), d, params.kappa, dirs)  # (N,)
    Nz = S[:, :3, 2]  # (N, 3)
    v_ref = v_bin[None] + alpha_v * Nz  # Eq. 10
    v_ref = jnp.where(jnp.linalg.norm(v_ref, axis=-1, keepdims=True) < 1e-9, Nz, v_ref)
    T_goal = lookup(scores_s, v_ref, params.kappa, dirs)  # (N,)

    pd = pose_distance(S, T_prev[None], params.alpha_rot, params.alpha_pos)  # (N,)
    consistency = jnp.where(has_prev, 1.0 / jnp.maximum(pd, params.pd_floor), 0.0)
    Z = pos[:, 2]
    Z_mean = jnp.sum(jnp.where(valid, Z, 0.0)) / jnp.maximum(jnp.sum(valid), 1)
    height = Z / jnp.maximum(Z_mean, params.z_floor)

    w = params.w
    M_tam = w[0] * T_access + w[1] * T_goal
    M = M_tam + w[2] * consistency + w[3] * height + w[4] * U
    reachable = jnp.mean(scores_s, axis=-1) > -0.5
    usable = valid & (reachable | (params.gate < 0.5)) & (U >= params.u_min) & jnp.isfinite(M)
    M = jnp.where(usable, M, _NEG)
    index = jnp.argmax(M)
    found = jnp.any(usable)
    index = jnp.where(found, index, 0)
    return Selection(
        T_opt=jnp.where(found, S[index], T_world_tool_t), index=index, found=found, M=M,
        M_tam=jnp.where(usable, M_tam, _NEG), M_tam_opt=jnp.where(found, M_tam[index], _NEG),
        T_access=T_access, T_goal=T_goal, usable=usable)
