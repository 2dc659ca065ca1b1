"""The bin Kalman filter against a NumPy reference, and its velocity accuracy on a conveyor run."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dbpf_jax import predict
from dbpf_jax.predict import KalmanConfig

LATE = 2.0 / 30.0  # the simulated marker's delay (sensors.MarkerConfig: 2 frames at 30 Hz)


def _np_filter(zs, has, dts, cfg: KalmanConfig):
    """Textbook constant-velocity KF in NumPy (float64), same model as dbpf_jax.predict: a measurement is of the
    pose cfg.latency seconds ago (H = [I, -latency I]); on a measurement whose predicted innovation has
    NIS > maneuver_nis, the velocity covariance one step before the exposure grows by maneuver_vel_std^2."""
    x, P, init, since = np.zeros(6), np.eye(6), False, np.inf
    R = np.diag([cfg.sigma_pos**2, cfg.sigma_pos**2, cfg.sigma_yaw**2])
    q = np.diag([cfg.accel_pos, cfg.accel_pos, cfg.accel_yaw])
    H = np.hstack([np.eye(3), -cfg.latency * np.eye(3)])
    J = np.block([[np.eye(3), cfg.latency * np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])
    out = []
    for z, h, dt in zip(zs, has, dts):
        since += dt
        if init:
            F = np.eye(6)
            F[:3, 3:] = dt * np.eye(3)
            Q = np.block([[dt**3 / 3 * q, dt**2 / 2 * q], [dt**2 / 2 * q, dt * q]])
            x = F @ x
            P = F @ P @ F.T + Q
            if h and since <= cfg.reset_after and cfg.maneuver_nis > 0:
                e = z[:2] - (H @ x)[:2]
                if e @ np.linalg.inv((H @ P @ H.T)[:2, :2] + cfg.sigma_pos**2 * np.eye(2)) @ e > cfg.maneuver_nis:
                    Fb = np.eye(6)  # the velocity change placed one step before the exposure, carried to now
                    Fb[:3, 3:] = (dt + cfg.latency) * np.eye(3)
                    P = P + Fb @ np.diag([0, 0, 0, 1, 1, 0]) * cfg.maneuver_vel_std**2 @ Fb.T
        if h:
            if not init or since > cfg.reset_after:
                x = np.concatenate([z, np.zeros(3)])
                P = J @ np.diag([cfg.sigma_pos**2] * 2 + [cfg.sigma_yaw**2] + [cfg.init_vel_std**2] * 2
                                + [cfg.init_yaw_rate_std**2]) @ J.T
            else:
                y = z - H @ x
                y[2] = (y[2] + np.pi) % (2 * np.pi) - np.pi
                S = H @ P @ H.T + R
                K = P @ H.T @ np.linalg.inv(S)
                x = x + K @ y
                P = (np.eye(6) - K @ H) @ P
            init, since = True, 0.0
        out.append(x.copy())
    return np.array(out)


def _run(zs, has, dts, cfg=KalmanConfig()):
    def step(s, inp):
        z, h, dt = inp
        s = predict.update(s, z, h, dt)
        return s, s.x

    s, xs = jax.lax.scan(step, predict.init(cfg), (jnp.asarray(zs, jnp.float32), jnp.asarray(has),
                                                    jnp.asarray(dts, jnp.float32)))
    return s, np.asarray(xs)


def test_matches_numpy_reference_with_gaps_and_reset():
    rng = np.random.default_rng(0)
    n = 120
    t = np.arange(n) / 30.0
    truth = np.stack([0.3 + 0.08 * t, -0.1 + 0.02 * np.sin(t), 0.1 + 0.05 * t], 1)
    zs = truth + rng.normal(0, [0.002, 0.002, 0.01], (n, 3))
    has = rng.random(n) > 0.3
    has[:5] = False  # not seen at first
    has[60:100] = False  # lost for 1.33 s > reset_after: the next measurement resets
    dts = np.full(n, 1 / 30.0)
    for cfg in (KalmanConfig(), KalmanConfig(latency=LATE)):
        ref = _np_filter(zs, has, dts, cfg)
        _, xs = _run(zs, has, dts, cfg)
        np.testing.assert_allclose(xs, ref, atol=2e-4)


def test_velocity_after_one_second_of_conveyor_motion():
    """6 cm/s for 1 s, 2 mm noise, marker at 30 Hz: velocity error < 5 mm/s on every seed."""
    errs = []
    for seed in range(5):
        rng = np.random.default_rng(seed)
        t = np.arange(31) / 30.0
        truth = np.stack([0.2 + 0.06 * t, 0.05 + 0 * t, 0 * t], 1)
        zs = truth + np.concatenate([rng.normal(0, 0.002, (31, 2)), rng.normal(0, 0.01, (31, 1))], 1)
        s, _ = _run(zs, np.ones(31, bool), np.full(31, 1 / 30.0))
        r, v = predict.predict(s, 0.5)
        errs.append(np.linalg.norm(np.asarray(v)[:2] - [0.06, 0.0]))
        np.testing.assert_allclose(np.asarray(r), np.asarray(v) * 0.5, atol=1e-7)
        assert float(v[2]) == 0.0
    assert max(errs) < 0.005, errs


def _push_run(cfg, v0, push, seed=0, n=600, latency=LATE):
    """x(t) at v0 (m/s), plus a 15 cm/s step push over 0.6-1.1 s when `push`; measured `latency` s late with 2 mm
    noise at 30 Hz. Returns the state and the errors of the filter's current-time position and velocity."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 30.0
    v = v0 + np.where(push & (t >= 0.6) & (t < 1.1), 0.15, 0.0)
    x = np.cumsum(v) / 30.0
    seen = np.interp(t - latency, t, x, left=x[0] - latency * v0)  # the pose at exposure
    zs = np.stack([seen + rng.normal(0, 0.002, n), rng.normal(0, 0.002, n), np.zeros(n)], 1)
    s, xs = _run(zs, np.ones(n, bool), np.full(n, 1 / 30.0), cfg)
    return s, np.abs(xs[:, 0] - x), np.abs(xs[:, 3] - v), zs


def test_maneuver_test_follows_a_push_and_leaves_a_steady_bin_alone():
    """A 15 cm/s push (a step in the bin's velocity, as the Disturbed static scene's), measured 1/15 s late: over
    the push's last 0.27 s the filter trails the bin by > 20 mm without the maneuver test and by < 6 mm with it;
    a steady 8 cm/s conveyor for 20 s triggers no detection and keeps its velocity error. The NumPy reference
    implements the same test."""
    on, off = KalmanConfig(latency=LATE), KalmanConfig(latency=LATE, maneuver_nis=0.0)
    s_on, pos_on, _, zs = _push_run(on, 0.0, True)
    _, pos_off, _, _ = _push_run(off, 0.0, True)
    late = slice(26, 34)  # t = 0.87 .. 1.1 s, the push from 0.6 s
    assert pos_off[late].mean() > 0.020 and pos_on[late].mean() < 0.006, (pos_off[late].mean(), pos_on[late].mean())
    assert 1 <= int(s_on.n_maneuvers) <= 4
    ref = _np_filter(zs, np.ones(len(zs), bool), np.full(len(zs), 1 / 30.0), on)
    np.testing.assert_allclose(_run(zs, np.ones(len(zs), bool), np.full(len(zs), 1 / 30.0), on)[1], ref, atol=3e-4)
    s_on, _, vel_on, _ = _push_run(on, 0.08, False)
    _, _, vel_off, _ = _push_run(off, 0.08, False)
    assert int(s_on.n_maneuvers) == 0
    np.testing.assert_allclose(vel_on[90:], vel_off[90:], atol=1e-6)
    assert vel_on[90:].max() < 0.005


def test_latency_compensation_removes_the_lag_of_a_late_measurement():
    """Measurements of the pose 1/15 s ago (the simulated marker's delay). Fused as if current, the estimate
    trails a steady 8 cm/s bin by v * latency = 5.3 mm (closed form); modelled as z = p - latency * v, by < 1 mm.
    During a 15 cm/s push the compensated filter trails by less than half as much."""
    late, naive = LATE, KalmanConfig()  # the default fuses a measurement as current (latency 0)
    assert naive.latency == 0.0
    _, pos, _, _ = _push_run(KalmanConfig(latency=late), 0.08, False, latency=late)
    _, pos_naive, _, _ = _push_run(naive, 0.08, False, latency=late)
    assert pos[90:].mean() < 0.001, pos[90:].mean()
    assert abs(pos_naive[90:].mean() - 0.08 * late) < 0.0005, pos_naive[90:].mean()
    _, pos, _, _ = _push_run(KalmanConfig(latency=late), 0.0, True, latency=late)
    _, pos_naive, _, _ = _push_run(naive, 0.0, True, latency=late)
    assert pos[26:34].mean() < 0.5 * pos_naive[26:34].mean(), (pos[26:34].mean(), pos_naive[26:34].mean())
    from dbpf_jax.sensors import MarkerConfig

    assert late == pytest.approx(MarkerConfig().latency_frames / MarkerConfig().rate_hz)


def test_missing_and_nan_measurements_only_predict_and_are_counted():
    cfg = KalmanConfig()
    s = predict.update(predict.init(cfg), jnp.array([0.1, 0.2, 0.0]), True, 1 / 30)
    s = s.replace(x=s.x.at[3].set(0.1))  # moving at 10 cm/s in x
    s2 = predict.update(s, jnp.array([jnp.nan, 0.0, 0.0]), True, 0.1)
    s3 = predict.update(s, jnp.zeros(3), False, 0.1)
    assert int(s2.n_bad) == 1 and int(s3.n_bad) == 0
    np.testing.assert_allclose(np.asarray(s2.x), np.asarray(s3.x), atol=1e-7)
    np.testing.assert_allclose(float(s3.x[0]), 0.11, atol=1e-6)
    assert int(s2.n_updates) == 1 and bool(jnp.all(jnp.isfinite(s2.P)))
    # never seen: nothing is predicted
    r, v = predict.predict(predict.init(cfg), 1.0)
    assert float(jnp.abs(r).max()) == 0.0 and float(jnp.abs(v).max()) == 0.0


def test_yaw_wraps_across_pi():
    cfg = KalmanConfig()
    n = 30
    yaw = np.pi - 0.05 + 0.1 * np.arange(n) / 30.0  # crosses +pi
    zs = np.stack([np.zeros(n), np.zeros(n), (yaw + np.pi) % (2 * np.pi) - np.pi], 1)
    s, _ = _run(zs, np.ones(n, bool), np.full(n, 1 / 30.0), cfg)
    assert abs(float(s.x[5]) - 0.1) < 0.05  # yaw rate ~0.1 rad/s, not a 2 pi jump


def test_vmaps_over_episodes():
    cfg = KalmanConfig()
    batch = jax.vmap(lambda _: predict.init(cfg))(jnp.arange(4))
    zs = jnp.arange(12, dtype=jnp.float32).reshape(4, 3) * 0.01
    has = jnp.array([True, False, True, True])
    out = jax.jit(jax.vmap(predict.update, in_axes=(0, 0, 0, None)))(batch, zs, has, 1 / 30)
    np.testing.assert_array_equal(np.asarray(out.initialized), np.asarray(has))
    np.testing.assert_allclose(np.asarray(out.x[2, :3]), np.asarray(zs[2]), atol=1e-7)


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="sigma_pos"):
        KalmanConfig(sigma_pos=-1.0)
    with pytest.raises(ValueError, match="maneuver_nis"):
        KalmanConfig(maneuver_nis=-1.0)
    with pytest.raises(ValueError, match="latency"):
        KalmanConfig(latency=2.0)
