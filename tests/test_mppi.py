"""The robot-agnostic MPPI against closed-form references (NumPy integration, a double-integrator goal)."""

import jax
import jax.numpy as jnp
import numpy as np

from dbpf_jax import mppi


def test_dt_schedule_is_storms():
    dt = mppi.dt_schedule(mppi.MPPIConfig())
    assert dt.shape == (30,)
    np.testing.assert_allclose(dt[:15], 0.02)
    np.testing.assert_allclose(dt[-1], 0.2)
    assert np.all(np.diff(dt) >= -1e-12)
    np.testing.assert_allclose(dt.sum(), 1.95, atol=1e-9)  # STORM's ~1.95 s look-ahead


def test_closed_form_integration_matches_euler_loop():
    rng = np.random.default_rng(0)
    cfg = mppi.MPPIConfig(horizon=12)
    dt = mppi.dt_schedule(cfg)
    q0, qd0, U = rng.normal(size=3), rng.normal(size=3), rng.normal(size=(5, 12, 3))
    q, qd = mppi.integrate(jnp.asarray(q0), jnp.asarray(qd0), jnp.asarray(U), jnp.asarray(dt))
    for k in range(5):  # Eq. 6-7: qd_{t+1} = qd_t + qdd_{t+1} dt, q_{t+1} = q_t + qd_{t+1} dt
        x, v = q0.copy(), qd0.copy()
        for t in range(12):
            v = v + U[k, t] * dt[t]
            x = x + v * dt[t]
            np.testing.assert_allclose(np.asarray(qd[k, t]), v, atol=1e-5)
            np.testing.assert_allclose(np.asarray(q[k, t]), x, atol=1e-5)


def test_weights_softmax_and_nonfinite_costs():
    cfg = mppi.MPPIConfig(horizon=4, knots=2, beta=2.0, gamma=0.9)
    c = np.array([[1.0, 2, 3, 4], [0, 0, 0, 0], [np.nan, 1, 1, 1], [5, 5, 5, np.inf]])
    w = np.asarray(mppi.weights(jnp.asarray(c, jnp.float32), cfg))
    disc = 0.9 ** np.arange(4)
    tot = np.array([c[0] @ disc, 0.0])
    ref = np.exp(-(tot - tot.min()) / 2.0)
    np.testing.assert_allclose(w[:2], ref / ref.sum(), rtol=1e-5)
    assert w[2] == 0 and w[3] == 0


def test_sample_zero_is_the_mean_and_samples_are_bounded():
    cfg = mppi.MPPIConfig(num_samples=64, horizon=10, knots=4, sigma=3.0)
    st = mppi.MPPIState(mean=jnp.linspace(-1, 1, 20).reshape(10, 2), key=jax.random.PRNGKey(0))
    U = np.asarray(mppi.sample(st, cfg, jax.random.PRNGKey(1), -jnp.ones(2) * 2, jnp.ones(2) * 2))
    np.testing.assert_allclose(U[0], np.asarray(st.mean))
    assert U.min() >= -2 and U.max() <= 2 and U.std() > 0.5
    # smooth noise: neighbouring steps are strongly correlated
    e = U[1:] - np.asarray(st.mean)
    assert np.corrcoef(e[:, :-1].ravel(), e[:, 1:].ravel())[0, 1] > 0.8


def test_shift_repeats_the_last_action():
    st = mppi.MPPIState(mean=jnp.arange(8.0).reshape(4, 2), key=jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(mppi.shift(st).mean), [[2, 3], [4, 5], [6, 7], [6, 7]])


def test_mppi_drives_a_double_integrator_to_a_goal():
    """Robot-agnostic use: 2-DOF point mass, cost |q - goal|^2 + 0.1 |qd|^2, receding horizon with hot start."""
    cfg = mppi.MPPIConfig(num_samples=256, horizon=20, sigma=0.5)
    goal = jnp.array([0.3, -0.2])

    def cost(r: mppi.Rollout):
        return 100 * jnp.sum((r.q - goal) ** 2, -1) + 10 * jnp.sum(r.qd ** 2, -1), {"x": r.q[..., 0, 0]}

    u = jnp.full(2, 3.0)

    @jax.jit
    def tick(carry, _):
        st, q, qd = carry
        st, _, aux = mppi.iterate(st, q, qd, cost, cfg, -u, u)
        qd = qd + st.mean[0] * cfg.dt_first
        q = q + qd * cfg.dt_first
        return (mppi.shift(st), q, qd), q

    (_, q, qd), traj = jax.lax.scan(tick, (mppi.init(2, cfg, jax.random.PRNGKey(0)), jnp.zeros(2), jnp.zeros(2)),
                                    None, length=200)
    assert float(jnp.linalg.norm(q - goal)) < 0.01
    assert float(jnp.linalg.norm(qd)) < 0.05


def test_shaped_noise_has_the_mapped_covariance():
    """With a noise map M the knot noise is sigma M e, e ~ N(0, I): its covariance is sigma^2 M M^T (NumPy)."""
    cfg = mppi.MPPIConfig(num_samples=20000, horizon=4, knots=4, sigma=0.5)  # knots == steps: B is I
    M = np.array([[1.0, 0.5, 0.0, 0.2, 0.0], [0.0, 2.0, -1.0, 0.0, 0.3], [0.4, 0.0, 0.0, 0.0, 1.0]], np.float32)
    st = mppi.MPPIState(mean=jnp.zeros((4, 3)), key=jax.random.PRNGKey(0))
    U = np.asarray(mppi.sample(st, cfg, jax.random.PRNGKey(3), -jnp.full(3, 1e3), jnp.full(3, 1e3), jnp.asarray(M)))
    ref = 0.25 * M @ M.T
    for h in range(4):
        cov = np.cov(U[1:, h].T)
        assert np.abs(cov - ref).max() < 0.05 * np.abs(ref).max(), (h, cov, ref)
    np.testing.assert_allclose(U[0], 0.0)  # sample 0 stays the mean
