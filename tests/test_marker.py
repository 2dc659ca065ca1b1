"""ArUco bin pose on MuJoCo renderings of the cell from the environment camera; calibrates sensors.MarkerConfig."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from dbpf_jax import robot, scene, sensors  # noqa: E402
from dbpf_jax.marker import MarkerDetector, planar_pose  # noqa: E402

W, H = 1280, 720  # the D435 colour stream's 1280 x 720 mode, same 42 deg field of view as the scene's env camera
Q_CLEAR = np.array([-1.57, 0.6, 0, -1.6, 0, 1.8, 0.785])
Q_BLOCK = np.array([-1.57, 0.9, 0, -1.6, 0, 1.8, 0.785])  # the tool hangs in front of the marker
POSES = [(x, y) for x in (-0.28, 0.0, 0.28) for y in (-0.05, 0.0, 0.05)]  # bin frame x, y in the world


@pytest.fixture(scope="module")
def cell():
    sc = scene.Scenario()
    m = scene.compile_model(sc, scene.objects_fixed(sc))
    ids = scene._ids(m)
    info = scene.cell_info(sc)
    intr = sensors.intrinsics_from_mujoco(m.cam_fovy[m.camera("env").id], W, H)
    K = np.array([[intr.fx, 0, intr.cx], [0, intr.fy, intr.cy], [0, 0, 1.0]])
    T_base_cam = np.linalg.inv(info["T_world_base"]) @ info["T_world_envcam"]
    det = MarkerDetector(K, T_base_cam, sc.bin)
    r = mujoco.Renderer(m, height=H, width=W)
    yield sc, m, ids, info, det, r
    r.close()


def _place(m, ids, q, x, y):
    d = mujoco.MjData(m)
    d.qpos[ids["arm_qpos"]] = q
    d.qpos[ids["bin_qpos"]] = [x - scene.BIN_START_X, y]
    mujoco.mj_forward(m, d)
    T = np.eye(4)
    T[:3, :3] = d.xmat[ids["bin_body"]].reshape(3, 3)
    T[:3, 3] = d.xpos[ids["bin_body"]]
    return d, T


@pytest.fixture(scope="module")
def errors(cell):
    sc, m, ids, info, det, r = cell
    out = []
    for x, y in POSES:
        d, T_true = _place(m, ids, robot.Q_HOME, x, y)
        res = det(scene.render(m, d, "env", W, H, renderer=r))
        assert res.found, (x, y, res.reason)
        assert res.reprojection_error < 1.0
        e = res.pose - planar_pose(np.linalg.inv(info["T_world_base"]) @ T_true)
        e[3] = (e[3] + np.pi) % (2 * np.pi) - np.pi
        out.append(e)
    return np.array(out)  # (P, 4) x, y, z (m), yaw (rad)


def test_bin_pose_from_marker_within_5mm_and_2deg(errors):
    assert np.abs(errors[:, :2]).max() < 0.005, errors
    assert np.linalg.norm(errors[:, :3], axis=1).max() < 0.005
    assert np.degrees(np.abs(errors[:, 3])).max() < 2.0


def test_noise_calibration(errors):
    """The observation model's noise (sensors.MarkerConfig defaults) is what this pipeline measures here."""
    sd = errors.std(0)
    print(f"\nmarker error std over {len(errors)} poses: x {sd[0] * 1e3:.2f} mm, y {sd[1] * 1e3:.2f} mm, "
          f"z {sd[2] * 1e3:.2f} mm, yaw {np.degrees(sd[3]):.3f} deg; mean {np.round(errors.mean(0) * 1e3, 2)}")
    c = sensors.MarkerConfig()
    assert 0.5 < c.sigma_xy / max(sd[0], sd[1]) < 2.0
    assert 0.5 < c.sigma_z / sd[2] < 2.0
    assert 0.5 < c.sigma_yaw / sd[3] < 2.0


def test_hidden_marker_is_not_detected_and_the_ray_test_agrees(cell):
    sc, m, ids, info, det, r = cell
    cam = info["T_world_envcam"][:3, 3]
    mx = None
    for q, visible in ((Q_BLOCK, False), (Q_CLEAR, True)):
        d, T_bin = _place(m, ids, q, 0.0, 0.0)
        res = det(scene.render(m, d, "env", W, H, renderer=r))
        assert res.found == visible
        if not visible:
            assert res.reason == "not detected" and np.all(np.isnan(res.pose)) and np.all(np.isnan(res.T_base_bin))
        assert sensors.marker_line_of_sight_mujoco(m, d, cam, T_bin, sc.bin, ids["bin_body"]) == visible
        from mujoco import mjx

        mx = mx or mjx.put_model(m)
        los = jax.jit(lambda dx, T: sensors.marker_line_of_sight(mx, dx, jnp.asarray(cam, jnp.float32), T, sc.bin,
                                                                 ids["bin_body"]))
        assert bool(los(mjx.put_data(m, d), jnp.asarray(T_bin, jnp.float32))) == visible
    # the bin upstream, out of the camera's view
    d, _ = _place(m, ids, Q_CLEAR, -1.4, 0.0)
    assert det(scene.render(m, d, "env", W, H, renderer=r)).reason == "not detected"


def test_input_validation(cell):
    det = cell[4]
    with pytest.raises(ValueError, match="image must be uint8"):
        det(np.zeros((10, 10, 3), np.float32))
    with pytest.raises(ValueError, match="K must be"):
        MarkerDetector(np.eye(2), np.eye(4), "middle")
    with pytest.raises(ValueError, match="bin must be one of"):
        MarkerDetector(np.eye(3), np.eye(4), "huge")
