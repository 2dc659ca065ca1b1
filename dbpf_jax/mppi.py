"""Model Predictive Path Integral control over a double integrator, robot-agnostic.

The decision variables are joint accelerations U (H, n) over the horizon; states follow Eq. 6-7 of the paper,
qd_{t+1} = qd_t + qdd_{t+1} dt_t and q_{t+1} = q_t + qd_{t+1} dt_t, in closed form (cumulative sums) for all
K samples and H steps at once. The step schedule dt_t is a parameter (STORM: 0.02 s for the first half of the
horizon, then rising linearly to 0.2 s). One iteration, as STORM:

    U_k = clip(mu + eps_k),  eps smooth (Gaussian noise at knots, linearly interpolated over the horizon)
    c_k = sum_t gamma^t cost(q_k, qd_k, qdd_k)_t
    w = softmax(-(c - min c) / beta)
    mu <- (1 - step) mu + step * sum_k w_k U_k

Sample 0 is the mean itself (zero noise), so the mean trajectory is always evaluated. Between ticks the mean
shifts by one step (the last action repeated) and is reused as the hot start.
This module knows nothing of the robot: the cost function receives the sampled trajectories.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class MPPIConfig:
    """Static MPPI settings; defaults reproduce STORM's (FACTS.md).

    Attributes:
        num_samples: K sampled sequences (the mean is one of them).
        horizon: H steps.
        dt_first: step of the first half of the horizon (s); also the control period.
        dt_last: step at the end of the horizon (s); steps rise linearly over the second half.
        iterations: MPPI iterations per control tick.
        beta: temperature of the softmax over trajectory costs. STORM's 1 (the default here) makes it an argmin
            wherever samples differ by tens of cost units, as in DBPF's Approach; DBPF's config uses 10
            (agent.DBPFConfig says why, with the A/B record).
        gamma: discount of step costs along the horizon.
        step_size: mean update step (STORM 0.98).
        sigma: standard deviation of the acceleration noise (rad/s^2); STORM: init_cov 0.005.
        knots: number of noise knots over the horizon (smooth, correlated noise).
    """

    num_samples: int = 500
    horizon: int = 30
    dt_first: float = 0.02
    dt_last: float = 0.2
    iterations: int = 1
    beta: float = 1.0
    gamma: float = 0.98
    step_size: float = 0.98
    sigma: float = 0.0707  # sqrt of STORM's init_cov 0.005
    knots: int = 8

    def __post_init__(self):
        if self.num_samples < 2:
            raise ValueError(f"MPPIConfig.num_samples must be >= 2, got {self.num_samples}")
        if self.horizon < 2:
            raise ValueError(f"MPPIConfig.horizon must be >= 2, got {self.horizon}")
        if not 0 < self.dt_first <= self.dt_last:
            raise ValueError(f"MPPIConfig needs 0 < dt_first <= dt_last, got {self.dt_first}, {self.dt_last}")
        if self.iterations < 1:
            raise ValueError(f"MPPIConfig.iterations must be >= 1, got {self.iterations}")
        if self.beta <= 0:
            raise ValueError(f"MPPIConfig.beta must be > 0, got {self.beta}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"MPPIConfig.gamma must be in (0, 1], got {self.gamma}")
        if not 0 < self.step_size <= 1:
            raise ValueError(f"MPPIConfig.step_size must be in (0, 1], got {self.step_size}")
        if self.sigma <= 0:
            raise ValueError(f"MPPIConfig.sigma must be > 0, got {self.sigma}")
        if not 2 <= self.knots <= self.horizon:
            raise ValueError(f"MPPIConfig.knots must be in [2, horizon={self.horizon}], got {self.knots}")


def dt_schedule(cfg: MPPIConfig) -> np.ndarray:
    """Step lengths (H,): dt_first over the first half, then linear from dt_first to dt_last (STORM)."""
    h1 = cfg.horizon // 2
    return np.concatenate([np.full(h1, cfg.dt_first), np.linspace(cfg.dt_first, cfg.dt_last, cfg.horizon - h1)])


def knot_basis(cfg: MPPIConfig) -> np.ndarray:
    """Noise basis (H, knots): linear interpolation from knot values to horizon steps."""
    t = np.linspace(0.0, cfg.knots - 1, cfg.horizon)
    B = np.maximum(0.0, 1.0 - np.abs(t[:, None] - np.arange(cfg.knots)[None]))
    return B


@flax.struct.dataclass
class MPPIState:
    """mean: (H, n) mean accelerations; key: PRNG key."""

    mean: jax.Array
    key: jax.Array


@flax.struct.dataclass
class Rollout:
    """Sampled trajectories: q, qd, qdd (K, H, n) for steps 1..H, t (H,) time of each state from now (s)."""

    q: jax.Array
    qd: jax.Array
    qdd: jax.Array
    t: jax.Array


def init(n: int, cfg: MPPIConfig, key: jax.Array) -> MPPIState:
    """Zero-acceleration mean for n degrees of freedom."""
    return MPPIState(mean=jnp.zeros((cfg.horizon, n)), key=key)


def integrate(q0: jax.Array, qd0: jax.Array, qdd: jax.Array, dt: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Eq. 6-7 in closed form.

    Args:
        q0, qd0: (n,) current state; qdd: (..., H, n) accelerations; dt: (H,) step lengths.
    Returns:
        q, qd: (..., H, n) states after each step.
    """
    qd = qd0 + jnp.cumsum(qdd * dt[:, None], axis=-2)
    q = q0 + jnp.cumsum(qd * dt[:, None], axis=-2)
    return q, qd


def sample(state: MPPIState, cfg: MPPIConfig, key: jax.Array, u_min: jax.Array, u_max: jax.Array,
           noise_map: jax.Array | None = None) -> jax.Array:
    """K control sequences (K, H, n) around the mean; sample 0 is the (clipped) mean.

    noise_map: optional (n, m) matrix M: the knot noise is sigma M e with e ~ N(0, I_m) (covariance sigma^2 M M^T)
    instead of sigma e with e ~ N(0, I_n); None: isotropic, as STORM.
    """
    n = state.mean.shape[-1]
    B = jnp.asarray(knot_basis(cfg), state.mean.dtype)  # (H, knots)
    m = n if noise_map is None else noise_map.shape[1]
    eps_knots = jax.random.normal(key, (cfg.num_samples, cfg.knots, m), state.mean.dtype)
    if noise_map is not None:
        eps_knots = jnp.einsum("nm,bkm->bkn", noise_map.astype(state.mean.dtype), eps_knots)
    eps = cfg.sigma * jnp.einsum("hk,bkn->bhn", B, eps_knots)  # (K, H, n)
    eps = eps.at[0].set(0.0)
    return jnp.clip(state.mean + eps, u_min, u_max)


def weights(costs: jax.Array, cfg: MPPIConfig) -> jax.Array:
    """Softmax weights (K,) of discounted trajectory costs (K, H); non-finite costs get weight 0."""
    disc = jnp.asarray(cfg.gamma ** np.arange(cfg.horizon), costs.dtype)
    total = jnp.sum(costs * disc, axis=-1)  # (K,)
    total = jnp.where(jnp.isfinite(total), total, jnp.inf)
    lo = jnp.min(total)
    return jax.nn.softmax(-(total - lo) / cfg.beta)


def iterate(state: MPPIState, q0: jax.Array, qd0: jax.Array, cost_fn: Callable, cfg: MPPIConfig,
            u_min: jax.Array, u_max: jax.Array,
            noise_map: jax.Array | None = None) -> tuple[MPPIState, jax.Array, object]:
    """One or more MPPI iterations from the current state (q0, qd0).

    Args:
        cost_fn: Rollout -> (costs (K, H), aux), aux a pytree with leading axis K.
        u_min, u_max: (n,) acceleration bounds of the samples.
        noise_map: optional (n, m) shaping of the sampling noise (see `sample`).
    Returns:
        (new state, costs of the last iteration (K, H), aux of sample 0 (the mean before its update)).
    """
    dt = jnp.asarray(dt_schedule(cfg), state.mean.dtype)
    t = jnp.cumsum(dt)

    def one(carry, _):
        st = carry
        key, sub = jax.random.split(st.key)
        U = sample(st, cfg, sub, u_min, u_max, noise_map)  # (K, H, n)
        q, qd = integrate(q0, qd0, U, dt)
        costs, aux = cost_fn(Rollout(q=q, qd=qd, qdd=U, t=t))
        w = weights(costs, cfg)
        new_mean = (1 - cfg.step_size) * st.mean + cfg.step_size * jnp.einsum("k,khn->hn", w, U)
        return MPPIState(mean=new_mean, key=key), (costs, jax.tree.map(lambda a: a[0], aux))

    state, (costs, aux) = jax.lax.scan(one, state, None, length=cfg.iterations)
    return state, costs[-1], jax.tree.map(lambda a: a[-1], aux)


def shift(state: MPPIState, steps: int = 1) -> MPPIState:
    """Drop the first `steps` actions and repeat the last one (hot start for the next tick)."""
    m = state.mean
    tail = jnp.repeat(m[-1:], steps, axis=0)
    return state.replace(mean=jnp.concatenate([m[steps:], tail], axis=0))
