import jax.numpy as jnp
import numpy as np

from dbpf_jax.poses import pose_distance, suction_pose


def test_suction_pose_is_a_rotation_approaching_against_the_normal():
    n = jnp.array([0.3, -0.2, 0.9]) / jnp.linalg.norm(jnp.array([0.3, -0.2, 0.9]))
    T = np.asarray(suction_pose(jnp.array([0.1, 0.2, 0.3]), n))
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-6)
    assert np.linalg.det(R) > 0.999
    np.testing.assert_allclose(R[:, 2], -np.asarray(n), atol=1e-6)
    np.testing.assert_allclose(T[:3, 3], [0.1, 0.2, 0.3])


def test_pose_distance_closed_form():
    a = np.eye(4)
    b = np.eye(4)
    b[:3, 3] = [0.3, 0.0, 0.4]
    assert abs(float(pose_distance(jnp.asarray(a), jnp.asarray(b), 1.0, 2.0)) - 1.0) < 1e-6
    # rotation by theta about z: ||I - R||_F = 2 sqrt(1 - cos theta)
    th = 0.7
    c = np.eye(4)
    c[:2, :2] = [[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]
    assert abs(float(pose_distance(jnp.asarray(c), jnp.asarray(a), 1.0, 1.0)) - 2 * np.sqrt(1 - np.cos(th))) < 1e-6
