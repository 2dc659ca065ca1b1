"""Simulated sensors: ray-cast depth against closed-form distances, mjx.ray against C MuJoCo, noise, marker model."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from dbpf_jax import sensors
from dbpf_jax.perception import d435_depth

# floor at z = 0, a box (top z = 0.1) and a sphere (r = 0.05) under a camera 0.6 m up; a wall blocks one side
XML = """<mujoco><asset><material name="m" rgba="0.5 0.5 0.5 1"/></asset><worldbody>
<geom name="floor" type="plane" size="2 2 0.1" material="m"/>
<geom name="box" type="box" pos="0.1 0 0.05" size="0.05 0.04 0.05" material="m"/>
<geom name="ball" type="sphere" pos="-0.12 0.05 0.05" size="0.05" material="m"/>
<body name="wallbody" pos="0 -0.15 0.2"><geom name="wall" type="box" size="0.3 0.005 0.2" material="m"/></body>
<body name="cam" pos="0 0 0.6"><geom name="housing" type="sphere" size="0.03" material="m"/></body>
</worldbody></mujoco>"""

INTR = d435_depth(32, 18)


@pytest.fixture(scope="module")
def world():
    m = mujoco.MjModel.from_xml_string(XML)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d


def _T_down(z=0.6):
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # optical z = world -z, x = world x, y = world -y
    T[2, 3] = z
    return T


def _closed_form(T):
    """Per-pixel depth from analytic ray-plane, ray-box (slab) and ray-sphere intersections, in NumPy."""
    rays = sensors.pixel_rays(INTR).reshape(-1, 3)
    u = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    o, v = T[:3, 3], u @ T[:3, :3].T
    t_best = np.full(len(v), np.inf)
    t = -o[2] / v[:, 2]  # floor z = 0
    t_best = np.where(t > 0, np.minimum(t_best, t), t_best)
    for c, h in (((0.1, 0, 0.05), (0.05, 0.04, 0.05)), ((0, -0.15, 0.2), (0.3, 0.005, 0.2))):
        lo, hi = np.array(c) - h, np.array(c) + h
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - o) / v, (hi - o) / v
        tn, tf = np.minimum(t1, t2).max(1), np.maximum(t1, t2).min(1)
        t_best = np.where((tn <= tf) & (tn > 0), np.minimum(t_best, tn), t_best)
    c, r = np.array([-0.12, 0.05, 0.05]), 0.05
    oc = o - c
    b = v @ oc
    disc = b**2 - (oc @ oc - r**2)
    ts = -b - np.sqrt(np.maximum(disc, 0))
    t_best = np.where((disc > 0) & (ts > 0), np.minimum(t_best, ts), t_best)
    return (t_best * u[:, 2]).reshape(INTR.height, INTR.width)


def test_depth_matches_closed_form_and_mjx_matches_c_mujoco(world):
    m, d = world
    cam_body = m.body("cam").id
    T = _T_down()
    ref = _closed_form(T)
    c_img = sensors.depth_image_mujoco(m, d, T, INTR, bodyexclude=cam_body)
    np.testing.assert_allclose(c_img, ref, atol=1e-5)
    mx, dx = mjx.put_model(m), mjx.put_data(m, d)  # d after mj_forward: geom poses are current
    j_img = np.asarray(jax.jit(lambda dx, T: sensors.depth_image_mjx(mx, dx, T, INTR, cam_body))(
        dx, jnp.asarray(T, jnp.float32)))
    np.testing.assert_allclose(j_img, c_img, atol=2e-4)
    # the scene shows up: floor at 0.6, box top at 0.5, sphere top at 0.5, wall top at 0.2
    assert np.isclose(ref.max(), 0.6, atol=1e-6) and np.sum(np.abs(ref - 0.5) < 1e-3) >= 4
    # without excluding the camera's own housing every ray ends inside it (depth < min range -> 0)
    assert np.all(sensors.depth_image_mujoco(m, d, T, INTR) == 0)


def test_occlusion_by_a_wall(world):
    """Looking sideways through the wall at the box: the wall's distance, not the box's, comes back."""
    m, d = world
    T = np.eye(4)
    T[:3, :3] = np.column_stack([[1, 0, 0], [0, 0, -1], [0, 1, 0]])  # optical z = world +y
    T[:3, 3] = [0.1, -0.5, 0.05]
    img = sensors.depth_image_mujoco(m, d, T, INTR, bodyexclude=m.body("cam").id)
    centre = img[INTR.height // 2, INTR.width // 2]
    assert abs(centre - (0.5 - 0.155)) < 1e-5  # wall face at y = -0.155, box face would be at y = -0.04
    m2 = mujoco.MjModel.from_xml_string(XML.replace('pos="0 -0.15 0.2"', 'pos="0 -0.15 5"'))  # wall moved away
    d2 = mujoco.MjData(m2)
    mujoco.mj_forward(m2, d2)
    img2 = sensors.depth_image_mujoco(m2, d2, T, INTR, bodyexclude=m2.body("cam").id)
    assert abs(img2[INTR.height // 2, INTR.width // 2] - (0.5 - 0.04)) < 1e-5


def test_depth_noise_statistics_and_missing_returns():
    intr = d435_depth(64, 36)
    noise = sensors.DepthNoise(p_missing=0.05)
    clean = jnp.full((intr.height, intr.width), 0.8).at[0, :].set(0.0).at[1, :].set(5.0)
    out = np.asarray(jax.jit(lambda k: sensors.add_depth_noise(clean, k, intr, noise))(jax.random.key(0)))
    assert np.all(out[0] == 0) and np.all(out[1] == 0)  # no hit, beyond range
    body = out[2:]
    frac_missing = np.mean(body == 0)
    assert 0.03 < frac_missing < 0.07
    sig = np.std(body[body > 0])
    expect = 0.8**2 * 0.08 / (noise.focal_native * 0.05)  # 0.57 mm at 0.8 m
    assert abs(sig / expect - 1) < 0.1, (sig, expect)
    assert float(noise.sigma(2.0)) > 6 * float(noise.sigma(0.8))  # grows with distance (z^2)


def test_marker_latency_dropout_and_line_of_sight(world):
    m, d = world
    cfg = sensors.MarkerConfig(latency_frames=2, p_drop=0.0)
    st = sensors.marker_init(cfg)
    outs = []
    for k in range(5):
        st, pose, seen = sensors.marker_observe(st, jnp.array([0.1 * k, 0, 0, 0]), k != 3, jax.random.key(k))
        outs.append((float(pose[0]), bool(seen)))
    assert [s for _, s in outs] == [False, False, True, True, True]  # first results arrive 2 frames late
    assert abs(outs[2][0] - 0.0) < 0.01 and abs(outs[4][0] - 0.2) < 0.01
    # frame schedule: 30 Hz from 50 Hz ticks gives 3 frames in 5 ticks
    t = jnp.arange(50) * 0.02
    assert int(jnp.sum(sensors.marker_frame_due(t, 0.02, 30.0))) == 30
    # line of sight: a marker on a "bin" at the origin seen from -y, blocked by the wall at y = -0.15
    T_bin = jnp.eye(4).at[:3, 3].set(jnp.array([0.0, 0.0, 0.0]))
    mx = mjx.put_model(m)
    dx = mjx.put_data(m, d)
    wall_body = m.body("wallbody").id
    size = "small"  # marker at y = -0.1, z = 0.06 in the bin frame
    low = jnp.array([0.0, -1.0, 0.06])  # level with the marker: through the wall
    high = jnp.array([0.0, -0.3, 3.0])  # steeply above the wall's top (z = 0.4)
    assert not bool(sensors.marker_line_of_sight(mx, dx, low, T_bin, size, bin_body=0))
    assert bool(sensors.marker_line_of_sight(mx, dx, high, T_bin, size, bin_body=0))
    assert not sensors.marker_line_of_sight_mujoco(m, d, np.asarray(low), np.eye(4), size, 0)
    assert sensors.marker_line_of_sight_mujoco(m, d, np.asarray(high), np.eye(4), size, 0)
    # from behind (+y) the marker faces away
    assert not bool(sensors.marker_line_of_sight(mx, dx, jnp.array([0.0, 1.0, 3.0]), T_bin, size, 0))
    assert wall_body > 0


def test_wrist_camera_on_the_cell_mjx_equals_c_mujoco_and_fk():
    """The real cell: the wrist camera's FK pose is MuJoCo's camera, and both ray casters give one image."""
    from dbpf_jax import robot, scene

    sc = scene.Scenario(n_layouts=1)
    cell = scene.build_scene(sc)
    m, ids = cell.model, cell.ids
    d = mujoco.MjData(m)
    d.qpos[:] = cell.layouts[0]
    q = np.array([-1.57, -0.2, 0.0, -2.3, 0.0, 2.1, 0.785])  # looking down into the bin at x = 0
    d.qpos[ids["arm_qpos"]] = q
    d.qpos[ids["bin_qpos"]] = [-scene.BIN_START_X, 0.0]
    for a in ids["obj_qpos"]:
        d.qpos[a] -= scene.BIN_START_X
    mujoco.mj_forward(m, d)
    cid = m.camera("wrist").id
    T_mj = sensors.camera_pose_from_data(d.cam_xpos[cid], d.cam_xmat[cid])
    T_fk = np.asarray(robot.camera_pose(robot.load_panda(sc.tool), jnp.asarray(q, jnp.float32)))
    np.testing.assert_allclose(T_fk, T_mj, atol=1e-5)
    intr = d435_depth(64, 36)
    flange = m.body("flange").id
    c_img = sensors.depth_image_mujoco(m, d, T_mj, intr, bodyexclude=flange)
    mx = mjx.put_model(m)
    j_img = np.asarray(jax.jit(lambda dx, T: sensors.depth_image_mjx(mx, dx, T, intr, flange))(
        mjx.put_data(m, d), jnp.asarray(T_mj, jnp.float32)))
    assert np.mean(c_img > 0) > 0.8  # the bin fills the view
    np.testing.assert_allclose(j_img, c_img, atol=1e-4)
