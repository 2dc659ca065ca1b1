"""Motion prediction of the bin (paper Section III-C): a linear constant-velocity Kalman filter.

The filter runs on the bin's planar pose z = (x, y, yaw) in the world frame, with state
x = (x, y, yaw, vx, vy, vyaw) and the discrete white-noise-acceleration model

    x_{k+1} = F x_k + w,   F = [[I, dt I], [0, I]],   Q = q [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]],
    z_k = H x_k + v,       H = [I, 0],                R = diag(sigma_x^2, sigma_y^2, sigma_yaw^2).

It gives the displacement r over a look-ahead and the bin velocity v_bin that advance the selected suction
pose (s_tar = s_opt + r, Eq. 2). Pure JAX: jittable and vmappable over episodes. Missing or bad (NaN)
measurements only predict; the filter resets on the first measurement after it was never or long not seen.
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp

from dbpf_jax import linalg


@dataclasses.dataclass(frozen=True)
class KalmanConfig:
    """Noise model of the bin filter.

    Attributes:
        sigma_pos: marker measurement noise, position std (m). 2 mm is conservative against the 0.5-0.7 mm
            that the OpenCV pipeline shows on noise-free renderings (dbpf_jax.sensors.MarkerConfig), to cover
            a real camera's image noise, blur and calibration error.
        sigma_yaw: marker measurement noise, yaw std (rad); 0.01 against 0.002 measured on renderings.
        accel_pos: white-noise acceleration spectral density of x, y (m^2/s^3). 1e-5 lets the velocity
            drift by ~3 mm/s over a second: a conveyor's near-constant speed. It gives a 2.2 mm/s velocity std
            after 1 s of 30 Hz measurements with 2 mm noise; larger values follow speed changes and pushes
            faster at the price of a noisier v_bin (1e-3: 12 mm/s).
        accel_yaw: same for yaw (rad^2/s^3).
        init_vel_std: prior std of the velocity at reset (m/s); the conveyor's top speed is 0.1 m/s.
        init_yaw_rate_std: prior std of the yaw rate at reset (rad/s).
        reset_after: a measurement after this long without one resets the filter (s).
        maneuver_nis: a push or a speed step is detected when the position innovation's normalised squared
            size (NIS, chi-square with 2 degrees of freedom for a steady bin) exceeds this; 0 turns the test off.
            20 is its 0.005 % tail: a false alarm about every 12 min at 30 Hz on a steady bin.
        maneuver_vel_std: on a detection the velocity's covariance grows by this std (m/s) before the fusion, so
            the filter follows the new velocity within a few frames instead of seconds (the low accel_pos that
            keeps a conveyor's v_bin smooth would otherwise lag a 15 cm/s push by ~17 mm).
        latency: age of a measurement when it is fused (s): exposure to result. The filter's mean is the bin's
            pose *now*; a measurement is of the pose `latency` seconds ago, so it is modelled as
            z = p - latency * v (the constant-velocity model run backwards). Without it the estimate trails the
            bin by v * latency: 4 mm at 6 cm/s, 13 mm during a 20 cm/s push. 1/15 s is the simulated marker's
            delay (sensors.MarkerConfig: 2 frames at 30 Hz); on a robot, the camera's measured delay. Off (0) by
            default: on a conveyor it cuts the estimate's median error tenfold (4 mm to 0.35 mm), yet paired
            closed-loop A/Bs picked 42 of 48 trials with it against 47 of 48 without, and more slowly (Fully
            dynamic 32, Disturbed static 16; benchmarks/README.md): something downstream depends on the lag.
    """

    sigma_pos: float = 0.002
    sigma_yaw: float = 0.01
    accel_pos: float = 1e-5
    accel_yaw: float = 1e-4
    init_vel_std: float = 0.1
    init_yaw_rate_std: float = 0.1
    reset_after: float = 1.0
    maneuver_nis: float = 20.0
    maneuver_vel_std: float = 0.1
    latency: float = 0.0

    def __post_init__(self):
        for name in ("sigma_pos", "sigma_yaw", "accel_pos", "accel_yaw", "init_vel_std", "init_yaw_rate_std",
                     "reset_after"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0):
                raise ValueError(f"KalmanConfig.{name} must be a positive number, got {v!r}")
        for name in ("maneuver_nis", "maneuver_vel_std"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v >= 0):
                raise ValueError(f"KalmanConfig.{name} must be a number >= 0 (0: no maneuver test), got {v!r}")
        if not (isinstance(self.latency, (int, float)) and 0 <= self.latency <= self.reset_after):
            raise ValueError(f"KalmanConfig.latency must be a number in [0, reset_after={self.reset_after}] s, "
                             f"got {self.latency!r}")


@flax.struct.dataclass
class KFState:
    """Filter state of one bin. Batch it with jax.vmap over episodes.

    x: (6,) mean (x, y, yaw, vx, vy, vyaw) in the world frame.
    P: (6, 6) covariance.
    initialized: () bool, a measurement has been fused since the last reset.
    since_seen: () time since the last fused measurement (s).
    n_updates: () int, measurements fused.
    n_bad: () int, measurements flagged present but rejected for NaN/inf.
    n_maneuvers: () int, measurements whose innovation passed KalmanConfig.maneuver_nis.
    cfg: static noise model.
    """

    x: jax.Array
    P: jax.Array
    initialized: jax.Array
    since_seen: jax.Array
    n_updates: jax.Array
    n_bad: jax.Array
    n_maneuvers: jax.Array
    cfg: KalmanConfig = flax.struct.field(pytree_node=False, default=KalmanConfig())


def init(cfg: KalmanConfig = KalmanConfig()) -> KFState:
    """An empty filter: never seen the bin."""
    return KFState(x=jnp.zeros(6), P=jnp.eye(6), initialized=jnp.array(False), since_seen=jnp.array(jnp.inf),
                   n_updates=jnp.array(0, jnp.int32), n_bad=jnp.array(0, jnp.int32),
                   n_maneuvers=jnp.array(0, jnp.int32), cfg=cfg)


def wrap_angle(a: jax.Array) -> jax.Array:
    """Angle(s) wrapped to [-pi, pi)."""
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def transition(dt: jax.Array, cfg: KalmanConfig) -> tuple[jax.Array, jax.Array]:
    """F (6, 6) and Q (6, 6) of the constant-velocity model over dt seconds."""
    I3 = jnp.eye(3)
    F = jnp.block([[I3, dt * I3], [jnp.zeros((3, 3)), I3]])
    q = jnp.diag(jnp.array([cfg.accel_pos, cfg.accel_pos, cfg.accel_yaw]))
    Q = jnp.block([[dt**3 / 3 * q, dt**2 / 2 * q], [dt**2 / 2 * q, dt * q]])
    return F, Q


def measurement_matrix(cfg: KalmanConfig) -> jax.Array:
    """H (3, 6): a measurement of the pose `cfg.latency` seconds ago, z = p - latency * v."""
    return jnp.hstack([jnp.eye(3), -cfg.latency * jnp.eye(3)])


def _reset(state: KFState, z: jax.Array) -> KFState:
    # the prior at the measurement's time (pose z, velocity 0 +- init_vel_std) carried forward by the latency
    c = state.cfg
    P0 = jnp.diag(jnp.array([c.sigma_pos**2, c.sigma_pos**2, c.sigma_yaw**2,
                             c.init_vel_std**2, c.init_vel_std**2, c.init_yaw_rate_std**2]))
    J, _ = transition(jnp.asarray(c.latency), c)
    return state.replace(x=jnp.concatenate([z, jnp.zeros(3)]), P=J @ P0 @ J.T)


def _fuse(state: KFState, z: jax.Array) -> KFState:
    c = state.cfg
    R = jnp.diag(jnp.array([c.sigma_pos**2, c.sigma_pos**2, c.sigma_yaw**2]))
    H = measurement_matrix(c)
    innov = z - H @ state.x
    innov = innov.at[2].set(wrap_angle(innov[2]))
    S = H @ state.P @ H.T + R  # (3, 3)
    K = linalg.solve(S, H @ state.P).T  # (6, 3), P symmetric
    x = state.x + K @ innov
    IKH = jnp.eye(6) - K @ H
    P = IKH @ state.P @ IKH.T + K @ R @ K.T  # Joseph form
    return state.replace(x=x.at[2].set(wrap_angle(x[2])), P=0.5 * (P + P.T))


def update(state: KFState, z: jax.Array, has_measurement: jax.Array, dt: jax.Array) -> KFState:
    """Advance the filter by dt and fuse the measurement z if there is one.

    Args:
        state: filter state.
        z: (3,) measured planar bin pose (x, y, yaw) in the world frame, exposed `cfg.latency` seconds before
            this call; ignored without a measurement.
        has_measurement: () bool, the marker was detected this tick. A flagged measurement with NaN/inf
            entries is rejected and counted in n_bad.
        dt: () time since the previous call (s).

    Returns:
        The new state. The first good measurement, and the first after `reset_after` seconds without one,
        resets the mean to (z, 0) with the prior covariance (carried forward by the latency).
    """
    z = jnp.asarray(z, jnp.float32)
    finite = jnp.all(jnp.isfinite(z))
    good = jnp.asarray(has_measurement) & finite
    bad = jnp.asarray(has_measurement) & ~finite
    z = jnp.where(finite, z, 0.0)

    c = state.cfg
    F, Q = transition(dt, c)
    x_pred = F @ state.x
    P_pred = F @ state.P @ F.T + Q
    # maneuver test: the predicted position innovation against its covariance. On a detection the velocity's
    # covariance grows one step before the measurement's exposure (dt + latency ago), so the transition carries it
    # into the position-velocity cross terms that let this measurement correct the velocity at once (placed after
    # the exposure, the change could not have moved the measured pose, and the fusion would reverse the velocity).
    H = measurement_matrix(c)[:2]
    e = z[:2] - H @ x_pred
    S_xy = H @ P_pred @ H.T + c.sigma_pos**2 * jnp.eye(2)
    nis = e @ linalg.solve(S_xy, e)
    maneuver = good & state.initialized & (c.maneuver_nis > 0) & (nis > c.maneuver_nis)
    F_b, _ = transition(dt + c.latency, c)
    bump = F_b @ jnp.diag(jnp.array([0.0, 0.0, 0.0, 1.0, 1.0, 0.0]) * c.maneuver_vel_std**2) @ F_b.T
    P_pred = P_pred + jnp.where(maneuver, bump, 0.0)
    pred = state.replace(x=x_pred.at[2].set(wrap_angle(x_pred[2])), P=P_pred)
    pred = jax.tree.map(lambda a, b: jnp.where(state.initialized, a, b), pred, state)  # no motion before seen

    since = state.since_seen + dt
    reset = good & (~state.initialized | (since > state.cfg.reset_after))
    fused = jax.tree.map(lambda a, b: jnp.where(reset, a, b), _reset(pred, z), _fuse(pred, z))
    new = jax.tree.map(lambda a, b: jnp.where(good, a, b), fused, pred)
    return new.replace(initialized=state.initialized | good, since_seen=jnp.where(good, 0.0, since),
                       n_updates=state.n_updates + good.astype(jnp.int32),
                       n_bad=state.n_bad + bad.astype(jnp.int32),
                       n_maneuvers=state.n_maneuvers + (maneuver & ~reset).astype(jnp.int32))


def predict(state: KFState, lookahead: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Displacement and velocity of the bin (Eq. 2 inputs).

    Args:
        state: filter state.
        lookahead: () time ahead of the filter's current time (s); include the perception latency and the
            age of the point cloud the suction pose came from.

    Returns:
        r: (3,) world-frame displacement of the bin over the look-ahead (z = 0: the conveyor is planar).
        v_bin: (3,) world-frame linear velocity of the bin. Both are zero until the bin has been seen.
    """
    v = jnp.where(state.initialized, state.x[3:5], 0.0)
    v_bin = jnp.concatenate([v, jnp.zeros(1)])
    return v_bin * lookahead, v_bin


def predict_pose(state: KFState, lookahead: jax.Array) -> jax.Array:
    """Predicted planar bin pose (x, y, yaw) (3,) after the look-ahead (s), for placing the bin cuboids."""
    p = state.x[:3] + lookahead * state.x[3:]
    return p.at[2].set(wrap_angle(p[2]))
