"""The environment: geometry query, motion profiles, suction pick, collision metric, NaN masking, and the
MJX back end against the C MuJoCo back end."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dbpf_jax import robot, scene, sim

PICK = scene.Scenario(n_objects=1, motion="static", n_layouts=1)


@pytest.fixture(scope="module")
def cpu_env():
    return sim.make_env(PICK, "cpu")


@pytest.fixture(scope="module")
def cpu_pick(cpu_env):
    """The scripted picker on the C MuJoCo back end: final state, commands, per-tick observations."""
    cmds, obs = [], []
    st = sim.scripted_pick(cpu_env, jax.random.split(jax.random.PRNGKey(0), 2), n_ticks=250, commands_out=cmds,
                           on_tick=lambda t, s: obs.append(cpu_env.observe_batch(s)))
    return st, cmds, obs


def test_capsule_box_distance_matches_dense_sampling():
    rng = np.random.default_rng(0)
    a, b = rng.uniform(-0.3, 0.3, (6, 3)), rng.uniform(-0.3, 0.3, (6, 3))
    r = rng.uniform(0.01, 0.05, 6)
    c, h = rng.uniform(-0.2, 0.2, (4, 3)), rng.uniform(0.02, 0.15, (4, 3))
    R = np.stack([np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(4)])
    got = np.asarray(sim.capsule_box_distance(*(jnp.asarray(x, jnp.float32) for x in (a, b, r, c, R, h))))
    t = np.linspace(0, 1, 4001)
    for i in range(6):
        pts = a[i] + t[:, None] * (b[i] - a[i])
        for j in range(4):
            q = np.abs((pts - c[j]) @ R[j]) - h[j]
            sdf = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)
            assert got[i, j] == pytest.approx(sdf.min() - r[i], abs=2e-4)


def test_box_sdf_is_float32_exact_and_lowers_without_a_matmul():
    """sim.box_sdf against the float64 NumPy SDF at random boxes and points (within float32 rounding), and the
    contact check's points in the box SDF lowered for CUDA (no GPU needed) with no dot_general: the rotations
    are multiply-adds, not K = 3 matmuls (a GPU runs those in TF32 by default, and as kernels of their own)."""
    rng = np.random.default_rng(3)
    p = rng.uniform(-1.0, 1.0, (500, 3))
    for _ in range(8):
        c, h = rng.uniform(-0.5, 0.5, 3), rng.uniform(0.01, 0.4, 3)
        R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        q = np.abs((p - c) @ R) - h
        ref = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)
        got = np.asarray(sim.box_sdf(*(jnp.asarray(x, jnp.float32) for x in (p, c, R, h))))
        np.testing.assert_allclose(got, ref, atol=1e-6)
    sdf = lambda x, c, R, h: jax.vmap(lambda c, R, h: sim.box_sdf(x, c, R, h))(c, R, h)  # noqa: E731
    args = (jnp.zeros((64, 3)), jnp.zeros((5, 3)), jnp.zeros((5, 3, 3)), jnp.ones((5, 3)))
    assert "dot_general" not in jax.jit(sdf).trace(*args).lower(lowering_platforms=("cuda",)).as_text()


def test_robot_env_distances_match_c_mujoco_on_the_link_meshes(monkeypatch):
    """The arm links' distances to the bin and static boxes against C MuJoCo's mj_geomDistance on the links'
    collision meshes (sim_cpu.MeshProbe), at random arm configurations; the camera, tool and cup rows against
    mj_geomDistance on the scene's own geoms. The GPU's form of the links' reductions (a scan over chunks of the
    points) gives the CPU's floats, and each platform's program holds only its own form."""
    import mujoco

    from dbpf_jax import sim_cpu

    sc = scene.build_scene(scene.Scenario(bin="large", n_objects=1, motion="static", n_layouts=1))
    p = sim.make_params(sc)
    m, ids = sc.model, sc.ids
    d = mujoco.MjData(m)
    bg = np.asarray(ids["bin_geoms"])
    probe = sim_cpu.MeshProbe(m, p)
    static = [m.geom(n).id for n in scene.STATIC_BOXES]
    tool = np.asarray(ids["robot_geoms"])[7:]
    f = jax.jit(lambda gx, gm: sim.robot_env_distances(p, gx, gm))
    rng = np.random.default_rng(0)
    ref_all, got_all = [], []
    for _ in range(120):
        d.qpos[ids["arm_qpos"]] = rng.uniform(np.asarray(p.q_min), np.asarray(p.q_max))
        mujoco.mj_forward(m, d)
        got = np.asarray(f(jnp.asarray(d.geom_xpos), jnp.asarray(d.geom_xmat.reshape(-1, 3, 3))))
        ref = probe(d, distmax=0.3)
        near = np.abs(ref) < 0.1
        ref_all += list(ref[near])
        got_all += list(got[:7][near])
        # camera housing, tool and cup: their own geoms, against the bin and the static boxes
        boxes = list(bg) + static
        ref_t = np.array([[mujoco.mj_geomDistance(m, d, int(a), int(b), 0.3, None) for b in boxes] for a in tool])
        sep_t = (ref_t > 0) & (ref_t < 0.1)  # in contact, MuJoCo reports a penetration depth, the SDF a deepest point
        np.testing.assert_allclose(got[7:][sep_t], ref_t[sep_t], atol=5e-4)
        assert np.all(got[7:][ref_t < -1e-3] < 0)
    ref_all, got_all = np.array(ref_all), np.array(got_all)
    assert len(ref_all) >= 50 and np.sum(ref_all < 0) >= 10  # near pairs and contacts both occur
    sep = ref_all > 0
    # points on the surface: never nearer than the mesh, and at this spacing within 3 mm of it
    assert np.all(got_all[sep] >= ref_all[sep] - 1e-4) and np.all(got_all[sep] <= ref_all[sep] + 3e-3)
    # a contact is reported as one, and a clearance as one
    assert np.all(got_all[ref_all < -3e-3] < 0) and np.all(got_all[ref_all > 3e-3] > 0)
    # the check writes nothing per point: XLA's scratch for 4 episodes is under one float per point per episode
    # (the points' (P, B) distances alone were 8 a point, their (P, B, 3) offsets 24), and lowered for CUDA it
    # has no K = 3 matmul
    gx = jnp.asarray(np.repeat(d.geom_xpos[None], 4, axis=0), jnp.float32)
    gm = jnp.asarray(np.repeat(d.geom_xmat.reshape(1, -1, 3, 3), 4, axis=0), jnp.float32)
    vf = jax.jit(jax.vmap(lambda gx, gm: sim.robot_env_distances(p, gx, gm)))
    assert vf.lower(gx, gm).compile().memory_analysis().temp_size_in_bytes < 4 * 4 * p.link_pts.shape[0]
    cuda = vf.trace(gx, gm).lower(lowering_platforms=("cuda",)).as_text()
    assert "dot_general" not in cuda
    # the GPU's form: one loop a link more than the CPU's (its scan over the chunks), the same floats bit for bit
    cpu = vf.trace(gx, gm).lower(lowering_platforms=("cpu",)).as_text()
    assert cuda.count("stablehlo.while") == cpu.count("stablehlo.while") + 7
    gx = gx + jnp.asarray(rng.normal(0.0, 0.05, gx.shape), jnp.float32)  # 4 different poses
    fused = np.asarray(vf(gx, gm))
    monkeypatch.setattr(sim, "_links_to_boxes", sim._links_to_boxes_chunks)
    chunks = np.asarray(jax.jit(jax.vmap(lambda gx, gm: sim.robot_env_distances(p, gx, gm)))(gx, gm))
    assert sim.LINK_CHUNK < np.diff((0, *p.link_ends)).max()  # some link's points take several chunks
    np.testing.assert_array_equal(chunks, fused)


def test_cup_contact_matches_c_mujoco_contacts():
    """The closed-form cup-object distance and normal against C MuJoCo's contacts (sphere-box, sphere-capsule,
    sphere-sphere), with the cup's margin widened so MuJoCo also reports pairs 0-5 mm apart."""
    import mujoco

    sc = scene.build_scene(scene.Scenario(n_objects=3, n_layouts=1))  # one box, one capsule, one sphere
    p = sim.make_params(sc)
    m = sc.model
    ids = sc.ids
    types = {int(t) for t in m.geom_type[ids["obj_geom"]]}
    assert types == {int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_CAPSULE),
                     int(mujoco.mjtGeom.mjGEOM_SPHERE)}
    margin = 0.006
    m.geom_margin[ids["cup_geom"]] = margin
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    cup = d.geom_xpos[ids["cup_geom"]].copy()
    rng = np.random.default_rng(3)
    f = jax.jit(lambda xp, xm: sim.cup_contact(p, xp, xm))
    checked = dict.fromkeys(types, 0)
    for trial in range(300):
        k = trial % len(ids["obj_qpos"])  # one object a trial near the cup, the others parked far away
        d.qpos[:] = m.qpos0
        for j, adr in enumerate(ids["obj_qpos"]):
            u, quat = rng.normal(size=3), rng.normal(size=4)
            pos = cup + u / np.linalg.norm(u) * rng.uniform(0.0, 0.09) if j == k else [5.0 + j, 5.0, 5.0]
            d.qpos[adr:adr + 7] = np.concatenate([pos, quat / np.linalg.norm(quat)])
        mujoco.mj_forward(m, d)
        dist, normal = (np.asarray(x) for x in f(d.geom_xpos.astype(np.float32), d.geom_xmat.astype(np.float32)))
        cons = [c for c in range(d.ncon) if set(d.contact.geom[c]) == {ids["cup_geom"], ids["obj_geom"][k]}]
        if not cons:  # MuJoCo reports the pair within the margin: none means farther
            assert dist[k] > margin - 2e-5
        for c in cons:
            sign = 1.0 if d.contact.geom[c][0] == ids["cup_geom"] else -1.0
            assert dist[k] == pytest.approx(d.contact.dist[c], abs=2e-5)
            np.testing.assert_allclose(normal[k], sign * d.contact.frame[c, :3], atol=2e-3)
            checked[int(m.geom_type[ids["obj_geom"][k]])] += 1
    assert min(checked.values()) >= 10, checked


def _params(motion, speed):
    return sim.make_params(scene.build_scene(scene.Scenario(n_objects=1, motion=motion, speed=speed, n_layouts=1)))


def test_motion_profiles():
    key = jax.random.PRNGKey(1)
    p = _params("constant", 0.08)
    tick = sim.init_tick(p, key, jnp.float32(-0.5))
    np.testing.assert_allclose(sim.bin_velocity(p, tick, 3.0, jnp.array([-0.2, -0.5])), [0.08, 0.0])
    p = _params("varying", (0.06, 0.10))
    tick = sim.init_tick(p, key, jnp.float32(-0.5))
    v = np.array([sim.bin_velocity(p, tick, t, jnp.zeros(2)) for t in np.arange(0, 20, 0.25)])
    assert np.all((v[:, 0] >= 0.06 - 1e-6) & (v[:, 0] <= 0.10 + 1e-6)) and v[:, 0].std() > 0.005
    p = _params("dynamic_to_static", 0.08)
    tick = sim.init_tick(p, key, jnp.float32(-0.5))
    assert float(sim.bin_velocity(p, tick, 1.0, jnp.array([-0.5, -0.5]))[0]) == pytest.approx(0.08)
    assert float(sim.bin_velocity(p, tick, 9.0, jnp.array([0.0, -0.5]))[0]) == 0.0
    p = _params("disturbed", 0.0)
    tick = sim.init_tick(p, key, jnp.float32(0.0))
    ts = np.arange(0, 30, 0.02)
    assert not np.any(np.array([sim.bin_velocity(p, tick, t, jnp.zeros(2)) for t in ts[::25]]))  # robot idle
    tick = tick.replace(t_robot_start=jnp.float32(1.0))
    v = np.array(jax.vmap(lambda t: sim.bin_velocity(p, tick, t, jnp.zeros(2)))(jnp.asarray(ts)))
    assert not np.any(v[ts < 1.0 + p.cfg.push_delay[0]]) and np.abs(v).max() > 0.02
    offset = np.cumsum(v * 0.02, axis=0)
    assert np.abs(offset[:, 1]).max() <= p.cfg.push_y_max + 0.005


def test_conveyor_carries_bin_and_objects_and_records_entry():
    env = sim.make_env(scene.Scenario(n_objects=3, motion="constant", speed=0.08, n_layouts=1), "cpu")
    st = env.reset_batch(jax.random.split(jax.random.PRNGKey(2), 1))
    x0 = env.observe_batch(st)["bin_pose"][0, 0]
    hold = sim.Command(q=jnp.asarray(robot.Q_HOME)[None], qd=jnp.zeros((1, 7)), vacuum=jnp.zeros(1, bool))
    for _ in range(170):
        st = env.step_batch(st, hold)
    obs = env.observe_batch(st)
    assert obs["bin_vel"][0, 0] == pytest.approx(0.08, abs=1e-3)
    v_obj = np.array([st.datas[0].qvel[a] for a in env.ids["obj_dof"]])  # x velocity of each free joint
    assert v_obj[0] == pytest.approx(0.08, abs=2e-3)  # the box rides; the capsule and sphere may roll a little
    rel = np.array([st.datas[0].qpos[a:a + 3] for a in env.ids["obj_qpos"]]) - st.datas[0].xpos[env.ids["bin_body"]]
    lo, hi = scene.bins.bin_interior(env.scene.scenario.bin_size)
    assert np.all(rel[:, :2] > lo[:2]) and np.all(rel[:, :2] < hi[:2])
    t_enter = float(env.metrics(st).t_enter[0])
    assert t_enter == pytest.approx((-scene.PICK_HALF_X - x0) / 0.08, abs=0.05)


def test_scripted_pick_succeeds_on_cpu(cpu_pick):
    st, _, obs = cpu_pick
    m = st.tick.metrics
    assert np.all(m.success) and np.all(m.picked == 0) and not np.any(m.collision) and not np.any(m.unstable)
    assert np.all(np.isfinite(m.t_lift)) and np.all(m.t_enter == 0.0)
    attached = np.array([o["attached"] for o in obs])  # (T, B)
    first = np.argmax(attached[:, 0] >= 0)
    force = np.array([o["contact_force"][0] for o in obs])
    assert force[first - 3:first + 1].max() > 1.0  # the cup pressed on the object before it attached
    assert np.all(force[: first - 10] < 0.5)


def test_no_attachment_without_vacuum(cpu_env, cpu_pick):
    _, cmds, _ = cpu_pick
    st = cpu_env.reset_batch(jax.random.split(jax.random.PRNGKey(0), 2))
    for c in cmds[:140]:
        st = cpu_env.step_batch(st, c.replace(vacuum=jnp.zeros_like(c.vacuum)))
    assert np.all(np.asarray(st.tick.attached) == -1)


def test_driving_into_the_bin_wall_is_a_collision(cpu_env, panda):
    st = cpu_env.reset_batch(jax.random.split(jax.random.PRNGKey(3), 1))
    bin_xy = cpu_env.observe_batch(st)["bin_pose"][0, :2]
    l, w, h = PICK.bin_size
    target = jnp.array([bin_xy[0] + l / 2, bin_xy[1], scene.BIN_Z + h / 2], jnp.float32)  # inside the +x wall
    R_down = jnp.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    ik = jax.jit(lambda q, p: sim._ik_step(panda, q, p, R_down))
    q = jnp.asarray(robot.Q_HOME, jnp.float32)
    for t in range(150):
        q_new = ik(q, q.dtype.type(1.0) * target)
        q_new = q + jnp.clip(q_new - q, -0.02, 0.02)
        cmd = sim.Command(q=q_new[None], qd=((q_new - q) / 0.02)[None], vacuum=jnp.zeros(1, bool))
        st = cpu_env.step_batch(st, cmd)
        q = q_new
    m = cpu_env.metrics(st)
    assert bool(m.collision[0]) and np.isfinite(m.t_collision[0]) and not bool(m.success[0])


def test_blow_up_is_masked_per_episode(cpu_env, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo logs its NaN warning to MUJOCO_LOG.TXT in the working directory
    st = cpu_env.reset_batch(jax.random.split(jax.random.PRNGKey(4), 2))
    st.datas[1].qvel[:] = np.nan
    hold = sim.Command(q=jnp.tile(jnp.asarray(robot.Q_HOME), (2, 1)), qd=jnp.zeros((2, 7)), vacuum=jnp.zeros(2, bool))
    st = cpu_env.step_batch(st, hold)
    st = cpu_env.step_batch(st, hold)
    m = cpu_env.metrics(st)
    assert list(np.asarray(m.unstable)) == [False, True]
    assert np.all(np.isfinite(st.datas[0].qpos)) and float(st.datas[0].time) == pytest.approx(0.04, abs=1e-6)


def test_stack_params_batches_only_what_differs():
    a = sim.make_params(scene.build_scene(scene.Scenario(bin="middle", n_objects=2, n_layouts=1)))
    b = sim.make_params(scene.build_scene(scene.Scenario(bin="large", n_objects=2, n_layouts=1)))
    batch, axes = sim.stack_params([a, b])
    assert axes.mx.geom_size == 0 and batch.mx.geom_size.shape[0] == 2 and axes.kp is None
    assert axes.rim_z == 0 and axes.motion is None
    with pytest.raises(ValueError, match="structure"):
        sim.stack_params([a, sim.make_params(scene.build_scene(scene.Scenario(n_objects=3, n_layouts=1)))])


def test_mjx_agrees_with_cpu_and_masks_nan(cpu_pick):
    """Replay the first ticks of the CPU pick on MJX (batch 2; episode 1 gets a NaN target at tick 2)."""
    _, cmds, obs = cpu_pick
    T = 4
    env = sim.make_env(PICK, "mjx")
    C = jax.tree_util.tree_map(lambda *x: jnp.stack(x, 1), *cmds[:T])  # (B, T, ...)
    C = C.replace(q=C.q.at[1, 2].set(jnp.nan))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    st, q = jax.jit(jax.vmap(lambda k, c: sim.replay(env.params, k, c)))(keys, C)
    q_cpu = np.array([o["q"][0] for o in obs[:T]])
    np.testing.assert_allclose(np.asarray(q[0]), q_cpu, atol=1e-3)
    m = st.tick.metrics
    assert list(np.asarray(m.unstable)) == [False, True]
    np.testing.assert_allclose(np.asarray(q[1, 3]), np.asarray(q[1, 1]))  # frozen after the blow-up


@pytest.mark.skipif(not os.environ.get("DBPF_SLOW_TESTS"),
                    reason="MJX on a CPU: ~200 ticks, minutes; set DBPF_SLOW_TESTS=1")
def test_scripted_pick_same_outcome_on_mjx(cpu_pick):
    st_cpu, cmds, _ = cpu_pick
    env = sim.make_env(PICK, "mjx")
    C = jax.tree_util.tree_map(lambda *x: jnp.stack(x)[:, 0], *cmds)
    st, _ = jax.jit(lambda k, c: sim.replay(env.params, k, c))(jax.random.PRNGKey(0), C)
    st = jax.tree_util.tree_map(lambda x: x, st)
    m, mc = st.tick.metrics, st_cpu.tick.metrics
    assert bool(m.success) and int(m.picked) == int(mc.picked[0]) and not bool(m.collision)
    assert float(m.t_lift) == pytest.approx(float(mc.t_lift[0]), abs=0.1)


def test_fixed_camera_poses_match_c_mujoco():
    """loop_mjx._fixed_cameras (the camera poses on MJX's Warp implementation, which has no camlight) against
    C MuJoCo's mj_camlight at random arm configurations."""
    import mujoco
    from mujoco import mjx

    from dbpf_jax.loop_mjx import _fixed_cameras

    sc = scene.build_scene(PICK)
    m = sc.model
    mx = mjx.put_model(m)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    f = jax.jit(lambda qpos: _fixed_cameras(mx, mjx.kinematics(mx, mjx.make_data(mx).replace(qpos=qpos))))
    for _ in range(3):
        d.qpos[:] = m.qpos0
        d.qpos[sc.ids["arm_qpos"]] = robot.Q_HOME + rng.uniform(-0.5, 0.5, 7)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        dx = f(jnp.asarray(d.qpos, jnp.float32))
        np.testing.assert_allclose(np.asarray(dx.cam_xpos), d.cam_xpos, atol=1e-5)
        np.testing.assert_allclose(np.asarray(dx.cam_xmat).reshape(-1, 9), d.cam_xmat, atol=1e-5)


def test_scripted_pick_same_outcome_on_mjx_warp(cpu_pick):
    """MJX's Warp implementation (warp-lang, here on the CPU) replays the C MuJoCo pick: same object picked, lift
    time within 0.1 s; a second episode gets a NaN target at tick 2 and is masked and frozen, not propagated."""
    pytest.importorskip("warp", reason="warp-lang is not installed (pip install -e '.[test]' installs it)")
    st_cpu, cmds, _ = cpu_pick
    env = sim.make_env(PICK, "mjx", impl="warp")
    C = jax.tree_util.tree_map(lambda *x: jnp.stack(x, 1), *cmds)  # (B, T, ...)
    C = C.replace(q=C.q.at[1, 2].set(jnp.nan))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    st, q = jax.jit(jax.vmap(lambda k, c: sim.replay(env.params, k, c, n_worlds=2)))(keys, C)
    m, mc = st.tick.metrics, st_cpu.tick.metrics
    assert bool(m.success[0]) and int(m.picked[0]) == int(mc.picked[0]) and not bool(m.collision[0])
    assert float(m.t_lift[0]) == pytest.approx(float(mc.t_lift[0]), abs=0.1)
    assert list(np.asarray(m.unstable)) == [False, True] and not bool(m.success[1])
    np.testing.assert_allclose(np.asarray(q[1, -1]), np.asarray(q[1, 1]))  # frozen after the blow-up


DETERMINISTIC_CHECK = """
import os, sys
import mujoco.mjx  # MJX's Warp modules exist before the call, as in a sweep process
import warp as wp
from warp._src.context import user_modules
from dbpf_jax import sim

from mujoco.mjx.warp.types import GraphMode
from dbpf_jax import scene
sc = scene.build_scene(scene.Scenario(n_objects=2))  # host side only: JAX has not started
n = sim.make_deterministic("run_to_run")
assert n > 20, n  # mujoco_warp's modules, made at import
assert wp.config.deterministic == wp.DeterministicMode.RUN_TO_RUN
assert all(m.options["deterministic"] == wp.DeterministicMode.RUN_TO_RUN for m in user_modules.values())
assert sim.XLA_DETERMINISTIC_FLAG in os.environ["XLA_FLAGS"].split()
assert sim.make_deterministic("run_to_run") == 0  # nothing left to change; the flag not added twice
assert os.environ["XLA_FLAGS"].split().count(sim.XLA_DETERMINISTIC_FLAG) == 1
# in the mode, Warp models without graph capture (where Warp checks its record buffers for overflow)
assert sim.mjx_model(sc, "warp").opt._impl.graph_mode == GraphMode.NONE
assert sim.MjxEnv(sc, impl="warp").params.mx.opt._impl.graph_mode == GraphMode.NONE
assert sim.make_deterministic("run_to_run", max_records=6, graph_capture=True) == n  # every module again
assert wp.config.deterministic_max_records == 6
assert all(m.options["deterministic_max_records"] == 6 for m in user_modules.values())
assert sim.mjx_model(sc, "warp").opt._impl.graph_mode != GraphMode.NONE  # graph_capture keeps MJX's capture
@wp.kernel(module="unique")
def later2(x: wp.array(dtype=float)):  # a module made after the call takes the bound from warp.config
    x[0] = 2.0
assert later2.module.options["deterministic_max_records"] == 6
import numpy as np
assert sim.make_deterministic("run_to_run", max_records=np.int64(6), graph_capture=True) == 0  # as Warp takes it
for bad in (-1, 2.5, True, "3"):
    try:
        sim.make_deterministic("run_to_run", max_records=bad)
    except ValueError as e:
        assert "max_records: allowed an integer >= 0" in str(e), e
    else:
        raise AssertionError(f"max_records {bad!r} was taken")

@wp.kernel(module="unique")
def later(x: wp.array(dtype=float)):  # a module made after the call (mujoco_warp makes some on first use)
    x[0] = 1.0
assert later.module.options["deterministic"] == wp.DeterministicMode.RUN_TO_RUN
try:
    sim.make_deterministic("always")
except ValueError as e:
    assert "mode: allowed one of ('run_to_run', 'gpu_to_gpu')" in str(e), e
else:
    raise AssertionError("a bad mode was taken")
import jax.numpy as jnp
assert float(jnp.ones(3).sum()) == 3.0  # XLA starts with the flag (an unknown flag would abort it)
print("ok")
"""

LATE_CHECK = """
import jax.numpy as jnp
from dbpf_jax import sim
jnp.ones(1).block_until_ready()  # JAX's backend has started: XLA has read its flags
try:
    sim.make_deterministic()
except RuntimeError as e:
    assert "call it before JAX's first computation" in str(e), e
    print("ok")
"""


def test_make_deterministic_sets_warp_modules_and_xla_flag(tmp_path):
    """sim.make_deterministic gives every Warp module, those made before the call and after, Warp's
    deterministic mode and record bound, adds XLA's flag (which this XLA accepts), makes MJX Warp's models
    without CUDA-graph capture (unless asked to keep it), refuses a bad mode or bound by name, and refuses once
    JAX's backend runs without the flag (too late for XLA to read it). In child processes: both are
    process-wide. (That the mode and the capture's absence leave a CPU run bit-equal was checked with
    benchmarks/determinism.py, benchmarks/README.md.)"""
    pytest.importorskip("warp", reason="warp-lang is not installed (pip install -e '.[test]' installs it)")
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    for name, code in (("det.py", DETERMINISTIC_CHECK), ("late.py", LATE_CHECK)):
        (tmp_path / name).write_text(code)  # a file: Warp reads a kernel's source from it
        out = subprocess.run([sys.executable, str(tmp_path / name)], capture_output=True, text=True, timeout=300,
                             env=env)
        assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-2000:]
