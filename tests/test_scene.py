"""The cell model: validation, geometry, kinematics against dbpf_jax.robot, stability, cameras and marker."""

import math

import mujoco
import numpy as np
import pytest

from dbpf_jax import bins, robot, scene


@pytest.fixture(scope="module")
def middle11():
    return scene.build_scene(scene.Scenario(bin="middle", n_objects=11, arrangement="cluttered", n_layouts=1))


@pytest.mark.parametrize("kw, field", [
    (dict(bin="huge"), "bin"), (dict(bin=(0.05, 0.3, 0.1)), "bin"), (dict(n_objects=0), "n_objects"),
    (dict(n_objects=40), "n_objects"), (dict(arrangement="messy"), "arrangement"), (dict(motion="fast"), "motion"),
    (dict(motion="varying", speed=0.06), "speed"), (dict(motion="constant", speed=(0.06, 0.1)), "speed"),
    (dict(speed=-1.0), "speed"), (dict(n_layouts=0), "n_layouts"),
])
def test_scenario_rejects_bad_values(kw, field):
    with pytest.raises(ValueError, match=field):
        scene.Scenario(**kw)


def test_model_loads_with_primitive_collision_geometry(middle11):
    from mujoco import mjx

    m = middle11.model
    colliding = (m.geom_contype | m.geom_conaffinity) != 0
    allowed = {mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE}
    assert colliding.sum() >= 11 + 5 + 2
    assert all(mujoco.mjtGeom(t) in allowed for t in m.geom_type[colliding])
    assert not np.any(m.geom_type == mujoco.mjtGeom.mjGEOM_MESH)
    assert not np.any(m.geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER)
    assert m.nmat > 0 and m.neq == 11 and not np.any(m.eq_active0)
    mjx.put_model(m)


def test_joint_limits_are_the_urdf_limits_in_radians(middle11, panda):
    m = middle11.model
    r = np.array([m.jnt_range[m.joint(j).id] for j in robot.ARM_JOINTS])
    np.testing.assert_allclose(r[:, 0], panda.q_min, atol=1e-6)
    np.testing.assert_allclose(r[:, 1], panda.q_max, atol=1e-6)


def test_tool_site_and_wrist_camera_match_robot_kinematics(middle11, panda):
    m, ids = middle11.model, middle11.ids
    d = mujoco.MjData(m)
    rng = np.random.default_rng(3)
    cam = m.camera("wrist").id
    for _ in range(5):
        q = rng.uniform(np.asarray(panda.q_min), np.asarray(panda.q_max))
        d.qpos[ids["arm_qpos"]] = q
        mujoco.mj_forward(m, d)
        T = np.asarray(robot.tool_pose(panda, q), np.float64)
        np.testing.assert_allclose(d.site_xpos[ids["tool_site"]], T[:3, 3], atol=1e-5)
        np.testing.assert_allclose(d.site_xmat[ids["tool_site"]].reshape(3, 3), T[:3, :3], atol=1e-5)
        Tc = np.asarray(robot.camera_pose(panda, q), np.float64)
        np.testing.assert_allclose(d.cam_xpos[cam], Tc[:3, 3], atol=1e-5)
        np.testing.assert_allclose(d.cam_xmat[cam].reshape(3, 3), Tc[:3, :3] @ scene.OPTICAL_TO_MUJOCO, atol=1e-5)


def test_wrist_camera_has_the_d435_depth_field_of_view():
    K, c = scene.WRIST_CAMERA.K(), scene.WRIST_CAMERA
    assert math.degrees(2 * math.atan(c.width / 2 / K[0, 0])) == pytest.approx(87.0, abs=1.0)
    assert math.degrees(2 * math.atan(c.height / 2 / K[1, 1])) == pytest.approx(58.0, abs=0.01)


def test_exported_cell_matches_the_model(middle11):
    m, info = middle11.model, middle11.info
    for k, name in enumerate(info["static_names"]):
        g = m.geom(name).id
        np.testing.assert_allclose(m.geom_size[g], info["static_half"][k])
        np.testing.assert_allclose(m.geom_pos[g], info["static_centres"][k])
    c, h = bins.bin_cuboids(info["bin_size"])
    for k in range(5):
        g = m.geom(f"bin_{k}").id
        np.testing.assert_allclose(m.geom_size[g], h[k])
        np.testing.assert_allclose(m.geom_pos[g], c[k])
    np.testing.assert_allclose(m.body_pos[m.body("bin").id][:2], info["bin_start"][:2])


def _ride(sc: scene.Scene, seconds: float, vx: float):
    """Run the conveyor at vx with the arm held; return worst penetration, finite flag, final data."""
    m = sc.model
    d = mujoco.MjData(m)
    d.qpos[:] = sc.layouts[0]
    d.ctrl[:7] = np.asarray(sc.scenario.physics.kp) * np.asarray(robot.Q_HOME)
    d.ctrl[7] = vx
    worst = 0.0
    for _ in range(int(seconds / m.opt.timestep)):
        mujoco.mj_step(m, d)
        worst = max(worst, scene.max_penetration(m, d))
    return worst, bool(np.all(np.isfinite(d.qpos))), d


@pytest.mark.parametrize("arrangement", ["neat", "cluttered"])
def test_objects_settle_and_ride_along_for_20_s(arrangement):
    sc = scene.build_scene(scene.Scenario(bin="middle", n_objects=11, arrangement=arrangement, n_layouts=1))
    worst, finite, d = _ride(sc, 20.0, 0.08)
    assert finite and worst <= 0.002
    ids = sc.ids
    bin_x = d.qpos[ids["bin_qpos"][0]]
    assert bin_x == pytest.approx(0.08 * 20.0, rel=0.02)
    lo, hi = bins.bin_interior(sc.scenario.bin_size)
    rel = np.array([d.qpos[a:a + 3] for a in ids["obj_qpos"]]) - d.xpos[ids["bin_body"]]
    assert np.all(rel[:, :2] > lo[:2]) and np.all(rel[:, :2] < hi[:2]) and np.all(rel[:, 2] > 0)
    v = np.array([d.qvel[a:a + 3] for a in ids["obj_dof"]])
    np.testing.assert_allclose(v[:, 0], 0.08, atol=5e-3)


@pytest.mark.parametrize("bin_name", ["small", "large"])
def test_eleven_objects_fit_every_bin(bin_name):
    sc = scene.build_scene(scene.Scenario(bin=bin_name, n_objects=11, arrangement="neat", n_layouts=1))
    d = mujoco.MjData(sc.model)
    d.qpos[:] = sc.layouts[0]
    mujoco.mj_forward(sc.model, d)
    assert scene.max_penetration(sc.model, d) <= 0.002


def _footprint_half(o, q):
    """Half extents (2,) in the bin's x, y of an object lying flat with yaw 0 or 90 deg (quaternion q)."""
    import mujoco

    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, q)
    x_axis = R.reshape(3, 3)[:, 0] if o["shape"] != "capsule" else R.reshape(3, 3)[:, 2]  # the long axis
    along_x = abs(x_axis[0]) > 0.99
    assert along_x or abs(x_axis[1]) > 0.99  # aligned with the bin
    return o["half"][:2] if along_x else o["half"][1::-1]


@pytest.mark.parametrize("bin_name,n", [("middle", 11), ("small", 5), ("small", 11), ("large", 5)])
def test_neat_objects_do_not_overlap_and_are_seeded(bin_name, n):
    """Neat (the paper: "minimal rotations and negligible overlap"): every footprint aligned with the bin, inside
    it and NEAT_GAP from the walls and from every other footprint, for every layout; the sizes are the cluttered
    ones unless the objects cannot all lie so, and then shrunk by one factor as little as needed."""
    s = scene.Scenario(bin=bin_name, n_objects=n, arrangement="neat", seed=5)
    objs = scene.objects_fixed(s)
    drawn = scene.draw_objects(s)
    ratio = {float(a["half"][0] / b["half"][0]) for a, b in zip(objs, drawn)}
    (k,) = {round(r, 6) for r in ratio}  # one factor for all
    lo, hi = bins.bin_interior(s.bin_size)
    for layout in range(3):
        poses = scene.initial_object_poses(s, objs, layout)
        half = np.array([_footprint_half(o, p[3:]) for o, p in zip(objs, poses)])
        assert np.all(poses[:, :2] - half >= lo[:2] + scene.NEAT_GAP - 1e-9)
        assert np.all(poses[:, :2] + half <= hi[:2] - scene.NEAT_GAP + 1e-9)
        np.testing.assert_allclose(poses[:, 2], lo[2] + np.array([o["half"][2] for o in objs]) + 0.001)
        for i in range(n):
            for j in range(i + 1, n):
                gap = np.abs(poses[i, :2] - poses[j, :2]) - half[i] - half[j]
                assert np.max(gap) >= scene.NEAT_GAP - 1e-9  # separated along x or y
    grown = [{**o, "half": o["half"] * 1.01} for o in objs]
    assert scene.neat_packing(grown, (hi - lo)[:2]) is None or k == 1.0  # shrunk no more than needed
    assert (k == 1.0) == (scene.neat_packing(drawn, (hi - lo)[:2]) is not None)
    again = scene.objects_fixed(scene.Scenario(bin=bin_name, n_objects=n, arrangement="neat", seed=5))
    assert all(np.allclose(a["half"], b["half"]) for a, b in zip(objs, again))
    other = scene.objects_fixed(scene.Scenario(bin=bin_name, n_objects=n, arrangement="neat", seed=6))
    assert not all(np.allclose(a["half"], b["half"]) for a, b in zip(objs, other))


def test_neat_packing_closed_form():
    """Two 10 x 4 cm footprints with 1 cm gaps: side by side they need 12 x 11 cm (one shelf each, 1 + 4 + 1 + 4 + 1
    deep), so they fit 12 x 11 cm and not 12 x 10.5 cm, where no shelf takes a 10 cm side; 11 x 12 cm takes them
    side by side in one shelf."""
    objs = [{"half": np.array([0.05, 0.02, 0.02])} for _ in range(2)]
    ax, shelves, ext = scene.neat_packing(objs, np.array([0.12, 0.11]))
    assert (ax, sorted(map(len, shelves))) == (0, [1, 1])
    np.testing.assert_allclose(ext, [[0.10, 0.04], [0.10, 0.04]])
    assert scene.neat_packing(objs, np.array([0.12, 0.105])) is None
    ax, shelves, ext = scene.neat_packing(objs, np.array([0.11, 0.12]))  # the same bin turned: both in one shelf,
    assert [len(sh) for sh in shelves] == [2]                             # their long sides along y
    np.testing.assert_allclose(ext, [[0.04, 0.10], [0.04, 0.10]])


def test_neat_keeps_the_sizes_where_they_fit():
    """Five objects lie neatly in every bin at their cluttered sizes (the old grid shrank them by a third in the
    small bin); eleven need shrinking only in the small and middle bins."""
    for bin_name in ("small", "middle", "large"):
        s = scene.Scenario(bin=bin_name, n_objects=5, arrangement="neat")
        assert all(np.allclose(a["half"], b["half"]) for a, b in zip(scene.objects_fixed(s), scene.draw_objects(s)))
    with pytest.raises(ValueError, match="do not fit"):
        s = scene.Scenario(bin="small", n_objects=11, arrangement="neat")
        scene.initial_object_poses(s, scene.draw_objects(s), 0)


def test_environment_camera_sees_the_marker_at_its_pose():
    import cv2

    sc = scene.build_scene(scene.Scenario(n_objects=3, n_layouts=1))
    m = sc.model
    d = mujoco.MjData(m)
    d.qpos[:] = sc.layouts[0]
    d.qpos[sc.ids["bin_qpos"][0]] = 0.5  # bin frame at world x = -0.05, in the picking region
    mujoco.mj_forward(m, d)
    img = scene.render(m, d, "env", 2 * scene.ENV_CAMERA.width, 2 * scene.ENV_CAMERA.height)  # K doubles
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, bins.MARKER_DICT)), params)
    corners, found, _ = det.detectMarkers(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))
    assert found is not None and list(found.ravel()) == [bins.MARKER_ID]
    L = bins.MARKER_SIZE
    obj = np.array([[-L / 2, L / 2, 0], [L / 2, L / 2, 0], [L / 2, -L / 2, 0], [-L / 2, -L / 2, 0]])
    info = sc.info
    K = np.diag([2.0, 2.0, 1.0]) @ info["K_env"]
    ok, rvec, tvec = cv2.solvePnP(obj, corners[0][0], K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    T_cam_marker = np.eye(4)
    T_cam_marker[:3, :3] = cv2.Rodrigues(rvec)[0]
    T_cam_marker[:3, 3] = tvec.ravel()
    T_est = info["T_world_envcam"] @ T_cam_marker
    T_world_bin = np.eye(4)
    T_world_bin[:3, 3] = d.xpos[sc.ids["bin_body"]]
    T_true = T_world_bin @ bins.T_bin_marker(sc.scenario.bin_size)
    assert np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) < 0.01
    cos = (np.trace(T_est[:3, :3].T @ T_true[:3, :3]) - 1) / 2
    assert math.degrees(math.acos(min(1.0, cos))) < 5.0
