"""The jitted controller in closed loop with a kinematic stand-in robot (q <- commanded q, qd <- commanded qd).

References are closed-form: the target pose, its velocity, the Franka limits, the bin wall's analytic SDF.
One compiled controller serves every test (weights are arrays, so changing them never recompiles).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dbpf_jax import bins, collision, controller as C, costs, mppi, robot
from dbpf_jax.costs import CostWeights

K = 128  # samples: passes every closed-loop test here; K = 96 tracks but is too slow over the bin wall
DT = 0.02
BIN_POSE = np.array([0.5, 0.05, 0.0])
TABLE = (np.array([[0.55, 0.0, -0.05]]), np.array([[0.3, 0.4, 0.05]]))  # top at z = 0, clear of the base


@pytest.fixture(scope="module")
def ctrl(panda):
    cfg = C.ControllerConfig(mppi=mppi.MPPIConfig(num_samples=K))
    params = C.make_params(panda, "middle", 0.0, *TABLE)
    init, step = C.make_controller(cfg, params)

    def simulate(state, q0, T_targets, v_bin, bin_poses, weights, alpha_v):
        """Closed loop over len(T_targets) ticks; returns the final state, joint states and commands."""
        def tick(carry, x):
            s, q, qd = carry
            T, bp = x
            obs = C.Observation(q=q, qd=qd, T_target=T, v_bin=v_bin, bin_pose=bp, weights=weights, alpha_v=alpha_v)
            s, cmd = step(s, obs)
            return (s, cmd.q, cmd.qd), (cmd.q, cmd.qd, cmd.safe_stop, cmd.d_dynamic)

        (s, _, _), out = jax.lax.scan(tick, (state, q0, jnp.zeros(7)), (T_targets, bin_poses))
        return s, out

    return init, jax.jit(jax.vmap(step)), jax.jit(simulate), params


def tool(panda, qs):
    return np.asarray(jax.jit(jax.vmap(lambda q: robot.tool_pose(panda, q)))(jnp.asarray(qs)))


def tool_velocity(panda, qs, qds):
    J = np.asarray(jax.jit(jax.vmap(lambda q: robot.jacobian(panda, q)))(jnp.asarray(qs)))
    return np.einsum("nij,nj->ni", J[:, :3], np.asarray(qds))


def rot_err(R_a, R_b):
    c = (np.trace(np.swapaxes(R_b, -1, -2) @ R_a, axis1=-2, axis2=-1) - 1) / 2
    return np.arccos(np.clip(c, -1, 1))


def ik(panda, T_goal, q0, iters=300):
    """Damped least squares on the tool pose (test set-up only)."""
    f = jax.jit(lambda q: (robot.tool_pose(panda, q), robot.jacobian(panda, q)))
    q = np.array(q0, np.float64)
    for _ in range(iters):
        T, J = (np.asarray(v, np.float64) for v in f(jnp.asarray(q, jnp.float32)))
        dR = T_goal[:3, :3] @ T[:3, :3].T
        w = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / 2
        e = np.concatenate([T_goal[:3, 3] - T[:3, 3], w])
        q = q + J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), e)
        q = np.clip(q, np.asarray(panda.q_min), np.asarray(panda.q_max))
    return q.astype(np.float32)


def down_pose(p):
    T = np.eye(4, dtype=np.float32)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # tool z axis pointing down
    T[:3, 3] = p
    return T


def run(ctrl, q0, T_targets, v_bin=np.zeros(3), bin_pose=(10.0, 0.0, 0.0), weights=None, key=0):
    init, _, simulate, _ = ctrl
    n = len(T_targets)
    w = weights if weights is not None else CostWeights.default()
    _, (q, qd, stop, d_dyn) = simulate(init(q0, jax.random.PRNGKey(key)), jnp.asarray(q0),
                                       jnp.asarray(T_targets, jnp.float32), jnp.asarray(v_bin, jnp.float32),
                                       jnp.broadcast_to(jnp.asarray(bin_pose, jnp.float32), (n, 3)), w,
                                       jnp.float32(0.0))
    return np.asarray(q), np.asarray(qd), np.asarray(stop)


def test_reaches_static_pose(panda, ctrl):
    """A reachable pose (forward kinematics of a known posture) held over the last 10 of 200 ticks, four noise
    keys: the largest position error of each key within 8 mm and their median within 5 mm, orientation within
    0.05 rad. Measured: 1.1-4.5 mm, median 2.9 mm, 0.012-0.015 rad on an AVX-512 CPU, 1.1-4.7 mm with XLA held to
    AVX2; key 0 alone (4.5 / 4.7 mm) was too near the old one-key bound of 5 mm for a test other CPUs run."""
    q0 = np.array(robot.Q_HOME, np.float32)
    q_goal = q0 + np.array([0.4, 0.3, -0.2, 0.3, 0.2, -0.3, 0.3], np.float32)
    T_goal = tool(panda, q_goal[None])[0]
    pos_max = []
    for key in range(4):
        q, qd, stop = run(ctrl, q0, np.broadcast_to(T_goal, (N_TICKS, 4, 4)), key=key)
        T = tool(panda, q[-10:])
        pos_max.append(np.linalg.norm(T[:, :3, 3] - T_goal[:3, 3], axis=-1).max())
        assert not stop.any()
        assert rot_err(T[:, :3, :3], T_goal[:3, :3]).max() < 0.05, key
    assert max(pos_max) < 0.008 and np.median(pos_max) < 0.005, np.round(pos_max, 4)


N_TICKS = 200  # every closed-loop run has this length: one compiled scan


def track(panda, ctrl, weights, n=N_TICKS):
    q0 = np.array(robot.Q_HOME, np.float32) + np.array([-0.4, 0, 0, 0, 0, 0, 0], np.float32)
    T0 = tool(panda, q0[None])[0]
    v = np.array([0.0, 0.1, 0.0], np.float32)  # 10 cm/s
    T_targets = np.repeat(T0[None], n, 0)
    T_targets[:, :3, 3] += v * DT * np.arange(n)[:, None]
    q, qd, _ = run(ctrl, q0, T_targets, v_bin=v, weights=weights)
    T = tool(panda, q)
    pos = np.linalg.norm(T[:, :3, 3] - (T_targets[:, :3, 3] + v * DT), axis=-1)  # command reaches t + dt
    vel = np.linalg.norm(tool_velocity(panda, q, qd) - v, axis=-1)
    return pos[n // 2:], vel[n // 2:]  # steady state: the last 2 s


def test_tracks_moving_target(panda, ctrl):
    pos, vel = track(panda, ctrl, CostWeights.default())
    assert pos.mean() < 0.01 and pos.max() < 0.015, (pos.mean(), pos.max())
    assert np.sqrt(np.mean(vel ** 2)) < 0.01, np.sqrt(np.mean(vel ** 2))


def test_velocity_matching_drives_the_tool(panda, ctrl):
    """Eq. 10-11 alone (pose term off): the tool moves at v_ref = v_bin; with the term off it does not."""
    on = CostWeights.default(pose_rot=0.0, pose_pos=0.0, vel=20.0)
    off = CostWeights.default(pose_rot=0.0, pose_pos=0.0, vel=0.0)
    _, vel_on = track(panda, ctrl, on)
    _, vel_off = track(panda, ctrl, off)
    assert np.sqrt(np.mean(vel_on ** 2)) < 0.01, np.sqrt(np.mean(vel_on ** 2))
    assert np.sqrt(np.mean(vel_off ** 2)) > 3 * np.sqrt(np.mean(vel_on ** 2))
    assert ctrl[2]._cache_size() == 1  # other weights, same compiled program


def test_goes_over_a_bin_wall(panda, ctrl):
    """From outside the bin's -y wall, below its rim, to a point inside: the straight tool path cuts the wall
    (the wall's analytic SDF), the controller's paths never do. Eight noise keys: at K = 128 with STORM's settings
    the detour is a near-chaotic search (a debug callback in the step, or another CPU's vector width, moves a key
    from arriving to stuck), so the detour is asserted over the keys, the clearance for every key. Measured, 4 s
    each: no sphere ever inside the bin (clearance 49.7-50.3 mm) on both CPUs tried; tool past the wall at the end
    in 7 of 8 keys on an AVX-512 CPU and 6 of 8 with XLA held to AVX2 (the others held in front of the wall, a
    local minimum of the pose cost); closest approach to the goal under 15 mm in 6 of 8 and 2 of 8."""
    local = collision.bin_local("middle")
    A = np.array([0.5, -0.25, 0.09], np.float32)  # outside the bin's -y wall (y = -0.10), below its rim
    B = np.array([0.5, 0.05, 0.09], np.float32)  # inside the bin, above its floor
    y_wall = BIN_POSE[1] - bins.resolve_bin("middle")[1] / 2
    q0 = ik(panda, down_pose(A), robot.Q_HOME)
    assert np.linalg.norm(tool(panda, q0[None])[0, :3, 3] - A) < 1e-3
    # the straight tool path from A to B would cut the wall with the tool's spheres
    seg = A + np.linspace(0, 1, 200)[:, None] * (B - A)
    r_tool = float(np.asarray(panda.sphere_radius)[-3])
    d_seg = np.asarray(collision.bin_distances(local, jnp.asarray(BIN_POSE, jnp.float32), 0.0, jnp.asarray(seg),
                                               jnp.full(200, r_tool)))
    assert d_seg.min() < -0.01
    spheres = jax.jit(jax.vmap(lambda a: robot.sphere_positions(panda, a)))
    past, closest = [], []
    for key in range(8):
        q, qd, stop = run(ctrl, q0, np.broadcast_to(down_pose(B), (N_TICKS, 4, 4)), bin_pose=BIN_POSE, key=key)
        d = np.asarray(collision.bin_distances(local, jnp.asarray(BIN_POSE, jnp.float32), 0.0,
                                               spheres(jnp.asarray(q)), panda.sphere_radius))  # (T, S) all
        assert d.min() > 0.0 and not stop.any(), (key, d.min(), stop.any())
        p = tool(panda, q)[:, :3, 3]
        past.append(p[-1, 1] > y_wall + 0.01)
        closest.append(np.linalg.norm(p - B, axis=-1).min())
    assert sum(past) >= 4 and min(closest) < 0.015, (past, np.round(closest, 4))


N_EP = 4  # episodes of the vmapped step


def batch_obs(q, qd, targets):
    n = len(q)
    w = jax.tree.map(lambda a: jnp.broadcast_to(a, (n,)), CostWeights.default())
    return C.Observation(q=jnp.asarray(q), qd=jnp.asarray(qd), T_target=jnp.asarray(targets, jnp.float32),
                         v_bin=jnp.zeros((n, 3)), bin_pose=jnp.tile(jnp.asarray(BIN_POSE, jnp.float32), (n, 1)),
                         weights=w, alpha_v=jnp.zeros(n))


def test_commands_within_limits_for_random_targets(panda, ctrl):
    init, vstep, _, _ = ctrl
    rng = np.random.default_rng(0)
    n_ep, n_tick = N_EP, 25
    lo, hi = np.asarray(panda.q_min), np.asarray(panda.q_max)
    q = rng.uniform(lo, hi, (n_ep, 7)).astype(np.float32)
    qd = (rng.uniform(-1, 1, (n_ep, 7)) * 0.5 * np.asarray(panda.qd_max)).astype(np.float32)
    targets = np.stack([down_pose(p) for p in rng.uniform([-2, -2, -1], [2, 2, 2], (n_ep, 3))])  # many unreachable
    states = jax.vmap(init)(jnp.asarray(q), jax.random.split(jax.random.PRNGKey(1), n_ep))
    for t in range(n_tick):
        states, cmd = vstep(states, batch_obs(q, qd, targets))
        qc, qdc = np.asarray(cmd.q), np.asarray(cmd.qd)
        assert np.all(np.isfinite(qc)) and np.all(np.isfinite(qdc))
        assert np.all(qc >= lo - 1e-6) and np.all(qc <= hi + 1e-6)
        assert np.all(np.abs(qdc) <= np.asarray(panda.qd_max) + 1e-5)
        assert np.all(np.abs(qdc - qd) <= np.asarray(panda.qdd_max) * DT + 1e-4)
        q, qd = qc, qdc


def test_nan_observation_gives_a_flagged_safe_stop(panda, ctrl):
    init, vstep, _, _ = ctrl
    q = np.tile(np.asarray(robot.Q_HOME, np.float32), (N_EP, 1))
    qd = np.full((N_EP, 7), 0.5, np.float32)
    targets = np.tile(down_pose([0.5, 0.0, 0.3]), (N_EP, 1, 1))
    targets[0] = np.nan  # episode 0: NaN target; episode 1: NaN joint reading; the others are fine
    states = jax.vmap(init)(jnp.asarray(q), jax.random.split(jax.random.PRNGKey(0), N_EP))
    q[1, 3] = np.nan
    states, cmd = vstep(states, batch_obs(q, qd, targets))
    stop = np.asarray(cmd.safe_stop)
    assert stop[0] and stop[1] and not stop[2:].any()
    assert np.all(np.isfinite(np.asarray(cmd.q))) and np.all(np.isfinite(np.asarray(cmd.qd)))
    assert np.all(np.isfinite(np.asarray(states.mppi.mean)))
    # episode 0 decelerates as hard as the limits allow, towards zero velocity
    np.testing.assert_allclose(np.asarray(cmd.qd[0]), np.maximum(0.5 - np.asarray(panda.qdd_max) * DT, 0.0),
                               atol=1e-6)
    # episode 1 falls back to its last command (q0 at rest) and stays there
    np.testing.assert_allclose(np.asarray(cmd.q[1]), np.asarray(robot.Q_HOME), atol=1e-6)


def test_pen_frac_and_t_dynamic_against_the_wall_sdf(panda, ctrl):
    """Episodes 0-1: the tool inside the bin's -y wall at rest (the wall's analytic SDF says a sphere is in it), so
    the first step of every sample is too: pen_frac 1. Episodes 2-3: the bin 10 m away: pen_frac 0. t_dynamic is
    always one of the horizon's state times (mppi.dt_schedule's cumulative sums)."""
    init, vstep, _, params = ctrl
    y_wall = BIN_POSE[1] - bins.resolve_bin("middle")[1] / 2
    q_in = ik(panda, down_pose([0.5, y_wall, 0.06]), robot.Q_HOME)
    d0 = np.asarray(collision.bin_distances(collision.bin_local("middle"), jnp.asarray(BIN_POSE, jnp.float32), 0.0,
                                            robot.sphere_positions(panda, jnp.asarray(q_in)), panda.sphere_radius))
    assert d0.min() < -0.005  # the reference: a sphere 5 mm or more inside the wall
    q = np.tile(q_in, (N_EP, 1))
    obs = batch_obs(q, np.zeros_like(q), np.tile(down_pose([0.5, 0.05, 0.09]), (N_EP, 1, 1)))
    obs = obs.replace(bin_pose=obs.bin_pose.at[2:].set(jnp.asarray([10.0, 0.0, 0.0])))
    states = jax.vmap(init)(jnp.asarray(q), jax.random.split(jax.random.PRNGKey(2), N_EP))
    _, cmd = vstep(states, obs)
    pen, t_dyn, d_dyn = (np.asarray(x) for x in (cmd.pen_frac, cmd.t_dynamic, cmd.d_dynamic))
    np.testing.assert_array_equal(pen, [1.0, 1.0, 0.0, 0.0])
    assert np.all(d_dyn[:2] < 0) and np.all(d_dyn[2:] > 1.0)
    times = np.cumsum(mppi.dt_schedule(mppi.MPPIConfig(num_samples=K)))
    assert all(np.isclose(times, t).any() for t in t_dyn), t_dyn


def test_env_brake_zero_is_the_plain_margin_and_positive_adds_cost(panda, ctrl):
    """The tool moving at 0.3 m/s towards the bin's -y wall from 6 cm outside it: env_brake 0 plans exactly as
    no brake (the threshold is eps + 0); env_brake 0.2 s charges the same plan (the reported cost is sample 0's,
    the mean before its update) more, as its spheres close on the wall and their threshold grows."""
    init, vstep, _, _ = ctrl
    y_wall = BIN_POSE[1] - bins.resolve_bin("middle")[1] / 2
    q0 = ik(panda, down_pose([0.5, y_wall - 0.06, 0.06]), robot.Q_HOME)
    J = np.asarray(robot.jacobian(panda, jnp.asarray(q0)))
    qd0 = (np.linalg.pinv(J) @ np.array([0.0, 0.3, 0.0, 0.0, 0.0, 0.0])).astype(np.float32)  # tool at +y 0.3 m/s
    q, qd = np.tile(q0, (N_EP, 1)), np.tile(qd0, (N_EP, 1))
    targets = np.tile(down_pose([0.5, 0.05, 0.09]), (N_EP, 1, 1))
    states = jax.vmap(init)(jnp.asarray(q), jax.random.split(jax.random.PRNGKey(3), N_EP))
    obs = batch_obs(q, qd, targets)
    cmds = {}
    for brake in (None, 0.0, 0.2):
        w = CostWeights.default(env_brake=brake)
        o = obs.replace(weights=jax.tree.map(lambda a: jnp.broadcast_to(a, (N_EP,)), w))
        cmds[brake] = vstep(states, o)[1]
    np.testing.assert_array_equal(np.asarray(cmds[0.0].q), np.asarray(cmds[None].q))
    np.testing.assert_array_equal(np.asarray(cmds[0.0].cost), np.asarray(cmds[None].cost))
    env = lambda c: np.asarray(c.cost)[:, costs.TERMS.index("env")]  # noqa: E731
    assert np.all(env(cmds[0.2]) > env(cmds[None]) + 1.0), (env(cmds[0.2]), env(cmds[None]))


def test_ruckig_adapter_stays_within_franka_limits(panda):
    from dbpf_jax.realtime import JointInterpolator

    q0 = np.asarray(robot.Q_HOME)
    it = JointInterpolator(panda, q0, scale=0.9)
    rng = np.random.default_rng(4)
    qs = [q0]
    for tick in range(40):  # 50 Hz targets, some far away and some outside the limits
        it.set_target(q0 + rng.normal(0, 0.3, 7) + (tick == 5) * 10.0, rng.normal(0, 0.5, 7))
        for _ in range(20):
            qs.append(it.step()[0])
    q = np.array(qs)
    dt = 0.001
    v, a, j = (np.diff(q, n, axis=0) / dt ** n for n in (1, 2, 3))
    tol = 1.02  # finite differences of a 1 kHz sampled jerk-limited profile
    assert it.errors == 0
    assert np.all(q >= np.asarray(panda.q_min) - 1e-9) and np.all(q <= np.asarray(panda.q_max) + 1e-9)
    assert np.all(np.abs(v) <= 0.9 * np.asarray(panda.qd_max) * tol)
    assert np.all(np.abs(a) <= 0.9 * np.asarray(panda.qdd_max) * tol)
    assert np.all(np.abs(j) <= 0.9 * np.asarray(panda.qddd_max) * tol)
    # it actually moves toward the targets (not a frozen command)
    assert np.abs(q[-1] - q0).max() > 0.05


def test_task_noise_map_against_pinocchio(panda, pin_model):
    """ControllerConfig.task_noise's map [J^+ S, null N]: J maps the first block to S = diag(lin x3, 1 x3) and
    the null block to zero, with J Pinocchio's tool Jacobian (the damping's share stays under 2 % where the
    arm is well conditioned)."""
    import pinocchio as pin

    model, data, frame = pin_model
    rng = np.random.default_rng(5)
    lo, hi = np.asarray(panda.q_min), np.asarray(panda.q_max)
    f = jax.jit(lambda q: C.task_noise_map(panda, q, 0.5, 0.7))
    n = 0
    while n < 20:
        q = rng.uniform(lo, hi)
        J = pin.computeFrameJacobian(model, data, q, frame, pin.LOCAL_WORLD_ALIGNED)
        if np.linalg.svd(J, compute_uv=False).min() < 0.2:
            continue  # near a singularity the damped inverse is meant to fall short
        M = np.asarray(f(jnp.asarray(q, jnp.float32)), np.float64)
        assert M.shape == (7, 13)
        np.testing.assert_allclose(J @ M[:, :6], np.diag([0.5] * 3 + [1.0] * 3), atol=0.02)
        assert np.abs(J @ M[:, 6:]).max() < 0.02
        N = M[:, 6:] / 0.7
        assert np.abs(N @ N - N).max() < 0.02  # a projector
        n += 1


def test_task_noise_damping_against_numpy(panda, pin_model):
    """ControllerConfig.task_noise_damping is the lambda^2 of J^+ = J^T (J J^T + lambda^2 I)^-1: the map's first
    block against NumPy's closed form with Pinocchio's J at eight random postures, near singular ones included
    (their smallest singular values 0.02-0.22 m/rad), where a larger damping shrinks the joint noise along the
    weak direction as s / (s^2 + lambda^2)."""
    import pinocchio as pin

    model, data, frame = pin_model
    rng = np.random.default_rng(7)
    lo, hi = np.asarray(panda.q_min), np.asarray(panda.q_max)
    f = jax.jit(lambda q, d: C.task_noise_map(panda, q, 0.5, 1.0, d))
    S = np.diag([0.5] * 3 + [1.0] * 3)
    for _ in range(8):
        q = rng.uniform(lo, hi)
        J = pin.computeFrameJacobian(model, data, q, frame, pin.LOCAL_WORLD_ALIGNED)
        for lam2 in (1e-3, 1e-2):
            ref = J.T @ np.linalg.inv(J @ J.T + lam2 * np.eye(6)) @ S
            M = np.asarray(f(jnp.asarray(q, jnp.float32), lam2), np.float64)
            np.testing.assert_allclose(M[:, :6], ref, atol=2e-3 * max(1.0, np.abs(ref).max()))
    # the config's default is the map's own, so the default controller's compiled step is the one before the field
    import inspect

    assert C.ControllerConfig().task_noise_damping == inspect.signature(C.task_noise_map).parameters["damping"].default


def test_task_noise_descends_where_joint_noise_stalls(panda):
    """A 12 cm descent along the tool axis from a posture that moves the cup badly along it (the smallest
    singular value of the tool's linear Jacobian 0.10 m/rad, its direction mostly the axis; from Table III's
    small cluttered cell), six noise keys each: DBPF's MPPI (sigma 0.5, beta 10) with isotropic joint noise drifts
    sideways and does not arrive in 2 s; with task-space noise (task_noise=0.5) it arrives (within 10 mm) in
    1.6 s and stays near the line. Reference: the target pose and the straight line to it. Statistics over the keys,
    not one key's numbers: at K = 128 one trajectory's end point moves by millimetres with the CPU's rounding
    (one key ended 12.4 mm off on one machine and under 10 mm on another)."""
    q0 = np.array([0.26, -0.14, -1.73, -2.4, -0.15, 2.34, -0.55], np.float32)
    T0 = tool(panda, q0[None])[0]
    T_goal = T0.copy()
    T_goal[:3, 3] += 0.12 * T0[:3, 2]
    params = C.make_params(panda, "middle", 0.0)
    keys = jax.random.split(jax.random.PRNGKey(0), 6)
    res = {}
    for tn in (None, 0.5):
        cfg = C.ControllerConfig(mppi=mppi.MPPIConfig(num_samples=K, sigma=0.5, beta=10.0), task_noise=tn)
        init, step = C.make_controller(cfg, params)

        def sim(key):
            def tick(c, _):
                s, q, qd = c
                obs = C.make_observation(q, qd, T_goal)
                s, cmd = step(s, obs)
                return (s, cmd.q, cmd.qd), cmd.q
            return jax.lax.scan(tick, (init(jnp.asarray(q0), key), jnp.asarray(q0), jnp.zeros(7)), None,
                                length=100)[1]

        Q = np.asarray(jax.jit(jax.vmap(sim))(keys))  # (6, 100, 7)
        p = tool(panda, Q.reshape(-1, 7)).reshape(6, 100, 4, 4)[..., :3, 3]
        d = p - T0[:3, 3]
        lateral = np.linalg.norm(d - (d @ T0[:3, 2])[..., None] * T0[:3, 2], axis=-1).max(axis=1)  # (6,)
        err = np.linalg.norm(p - T_goal[:3, 3], axis=-1)  # (6, 100)
        arrive = np.where((err < 0.01).any(axis=1), np.argmax(err < 0.01, axis=1), 10**6)
        res[tn] = dict(lateral=np.median(lateral), final=np.median(err[:, -1]), arrived=int(np.sum(arrive <= 80)),
                       arrived_2s=int(np.sum(arrive < 100)))
    joint, task = res[None], res[0.5]
    # the drift the option removes (measured: no key arrives, final 28-57 mm, lateral 26-36 mm)
    assert joint["arrived_2s"] <= 1 and joint["final"] > 0.02 and joint["lateral"] > 0.02, res
    # measured: every key arrives by tick 72, final 2-11 mm, lateral 7-18 mm
    assert task["arrived"] >= 5 and task["final"] < 0.5 * joint["final"] and task["lateral"] < 0.02, res


@pytest.mark.parametrize("kw, field", [(dict(task_noise=0.0), "task_noise"), (dict(task_noise=-1.0), "task_noise"),
                                       (dict(task_noise_null=-0.5), "task_noise_null"),
                                       (dict(task_noise_damping=0.0), "task_noise_damping")])
def test_task_noise_settings_are_checked(kw, field):
    with pytest.raises(ValueError, match=f"ControllerConfig.{field} must"):
        C.ControllerConfig(**kw)


@pytest.mark.parametrize("donate, io_memory", [(False, "device"), (True, "pinned_host")])
def test_packed_step_is_the_pytree_step(panda, donate, io_memory):
    """PackedStep (one array each way) against the step it wraps, called as make_controller returns it: the state
    round-trips bit for bit (PRNG key and tick counter included); a tick's command and next state agree to float32
    rounding (XLA fuses the two programs differently) and a NaN reading still gives a flagged safe stop."""
    init, step = C.make_controller(C.ControllerConfig(mppi=mppi.MPPIConfig(num_samples=32)),
                                   C.make_params(panda, "middle", 0.0, *TABLE))
    q0 = np.asarray(robot.Q_HOME, np.float32)
    T = down_pose([0.5, 0.1, 0.3])
    w = CostWeights.default()
    s0 = init(q0, jax.random.PRNGKey(3))
    obs = C.make_observation(q0, np.zeros(7), T, v_bin=(0.0, 0.1, 0.0), bin_pose=BIN_POSE, weights=w)
    ps = C.PackedStep(step, s0, obs, donate=donate, io_memory=io_memory)
    sv = ps.state(s0)
    assert sv.dtype == jnp.uint32 and sv.ndim == 1
    for a, b in zip(jax.tree.leaves(s0), jax.tree.leaves(ps.ctrl_state(sv))):
        assert a.dtype == b.dtype and np.array_equal(np.asarray(a), np.asarray(b))
    ov = ps.observation(q0, np.zeros(7), T, v_bin=(0.0, 0.1, 0.0), bin_pose=BIN_POSE, weights=w)
    assert ov.dtype == np.float32 and ov.shape == (sum(np.size(a) for a in jax.tree.leaves(obs)),)

    s_ref, c_ref = jax.jit(step)(s0, obs)
    sv1, cv1 = ps(sv, ps.put(ov))
    assert cv1.sharding.memory_kind == io_memory and sv1.sharding.memory_kind == "device"
    cmd, s1 = ps.command(cv1), ps.ctrl_state(sv1)
    for name in ("q", "qd", "cost", "d_static", "d_dynamic", "d_self", "t_dynamic", "pen_frac"):
        np.testing.assert_allclose(getattr(cmd, name), np.asarray(getattr(c_ref, name)), rtol=1e-5, atol=1e-6,
                                   err_msg=name)
    assert cmd.safe_stop.dtype == np.bool_ and not cmd.safe_stop and int(cmd.n_bad) == int(c_ref.n_bad)
    assert np.array_equal(np.asarray(s1.mppi.key), np.asarray(s_ref.mppi.key)) and int(s1.tick) == 1
    np.testing.assert_allclose(np.asarray(s1.mppi.mean), np.asarray(s_ref.mppi.mean), rtol=1e-5, atol=1e-6)

    q_bad = q0.copy()
    q_bad[2] = np.nan
    _, cv2 = ps(sv1, ps.put(ps.observation(q_bad, np.zeros(7), T, weights=w)))
    cmd2 = ps.command(cv2)
    assert cmd2.safe_stop and np.all(np.isfinite(cmd2.q)) and np.all(np.isfinite(cmd2.qd))
    np.testing.assert_allclose(cmd2.q, cmd.q, atol=1e-6)  # held at the last command


def test_packed_step_observation_is_checked(panda):
    init, step = C.make_controller(C.ControllerConfig(mppi=mppi.MPPIConfig(num_samples=8)),
                                   C.make_params(panda, "middle", 0.0))
    q0 = np.asarray(robot.Q_HOME, np.float32)
    ps = C.PackedStep(step, init(q0, jax.random.PRNGKey(0)), C.make_observation(q0, np.zeros(7), np.eye(4)))
    a, b = ps.observation(q0, np.zeros(7), np.eye(4)), ps.observation(q0, np.zeros(7), np.eye(4))
    assert np.array_equal(a, b) and ps._weights[0] is ps._default_weights  # weights=None: read back once
    with pytest.raises(ValueError, match=r"Observation\.q must have shape \(7,\)"):
        ps.observation(q0[:6], np.zeros(7), np.eye(4))
    with pytest.raises(ValueError, match="PackedStep io_memory: allowed device, pinned_host, got 'host'"):
        C.PackedStep(step, init(q0, jax.random.PRNGKey(0)), C.make_observation(q0, np.zeros(7), np.eye(4)),
                     io_memory="host")
    with pytest.raises(ValueError, match="PackedStep.observation weights"):
        ps.observation(q0, np.zeros(7), np.eye(4), weights=CostWeights.default().replace(pose_lateral=1.0))
