"""Panda kinematics against Pinocchio, and the sphere model against the URDF collision meshes."""

import jax
import jax.numpy as jnp
import numpy as np
import pinocchio as pin

from dbpf_jax import robot


def random_q(panda, n, seed):
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(panda.q_min), np.asarray(panda.q_max)
    return rng.uniform(lo, hi, size=(n, 7))


def test_fk_and_jacobian_match_pinocchio(panda, pin_model):
    model, data, tool = pin_model
    qs = random_q(panda, 1000, 0)
    T_j = np.asarray(jax.jit(jax.vmap(lambda q: robot.tool_pose(panda, q)))(jnp.asarray(qs, jnp.float32)))
    J_j = np.asarray(jax.jit(jax.vmap(lambda q: robot.jacobian(panda, q)))(jnp.asarray(qs, jnp.float32)))
    pos_err, rot_err, jac_err = [], [], []
    for q, T, J in zip(qs, T_j, J_j):
        pin.forwardKinematics(model, data, q)
        pin.updateFramePlacements(model, data)
        ref = data.oMf[tool]
        pos_err.append(np.linalg.norm(T[:3, 3] - ref.translation))
        rot_err.append(np.linalg.norm(pin.log3(ref.rotation.T @ T[:3, :3].astype(np.float64))))
        Jr = pin.computeFrameJacobian(model, data, q, tool, pin.LOCAL_WORLD_ALIGNED)
        jac_err.append(np.abs(J - Jr).max())
    # float32 arithmetic: errors are a few 1e-7
    assert max(pos_err) < 1e-6, max(pos_err)
    assert max(rot_err) < 1e-6, max(rot_err)
    assert max(jac_err) < 1e-6, max(jac_err)


def test_jacobian_matches_finite_differences(panda):
    q = jnp.asarray(random_q(panda, 1, 3)[0], jnp.float32)
    J = robot.jacobian(panda, q)
    Jp = jax.jacfwd(lambda x: robot.tool_pose(panda, x)[:3, 3])(q)
    np.testing.assert_allclose(J[:3], Jp, atol=1e-5)


def test_vmap_over_10000_configurations(panda):
    qs = jnp.asarray(random_q(panda, 10_000, 1), jnp.float32)
    f = jax.jit(jax.vmap(lambda q: (robot.tool_pose(panda, q), robot.jacobian(panda, q),
                                    robot.sphere_positions(panda, q))))
    T, J, X = jax.block_until_ready(f(qs))
    assert T.shape == (10_000, 4, 4) and J.shape == (10_000, 6, 7)
    assert X.shape == (10_000, panda.sphere_radius.shape[0], 3)
    assert np.isfinite(np.asarray(X)).all()


def test_limits_come_from_urdf_and_franka(panda):
    np.testing.assert_allclose(panda.q_min, [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
    np.testing.assert_allclose(panda.qd_max, [2.175] * 4 + [2.61] * 3)
    np.testing.assert_allclose(panda.qdd_max, [15, 7.5, 10, 12.5, 15, 20, 20])
    assert panda.qddd_max.shape == (7,) and panda.tau_max.shape == (7,)


def test_spheres_cover_collision_meshes(panda):
    S = panda.sphere_radius.shape[0]
    assert 50 <= S <= 60, S
    centres, radii, links = map(np.asarray, (panda.sphere_center, panda.sphere_radius, panda.sphere_link))
    for li, name in enumerate(robot.ARM_LINKS[:-1]):
        # the whole surface, faces included (3 mm samples, finer than the fit's), not only the vertices
        v = np.concatenate([robot.mesh_vertices(name), robot.mesh_surface_points(name, 0.003)])
        m = links == li
        d = np.linalg.norm(v[:, None] - centres[m][None], axis=-1) - radii[m][None]
        assert d.min(1).max() < 0.003, (name, d.min(1).max())


def test_self_collision_pairs_respect_srdf(panda):
    links = np.asarray(panda.sphere_link)
    names = list(robot.ARM_LINKS[:-1]) + [robot.TOOL_LINK]
    disabled = robot.parse_srdf_disabled(robot.description_dir() / "srdf" / "panda.srdf")
    pairs = np.asarray(panda.self_pairs)
    assert len(pairs) > 100
    for i, j in pairs:
        a, b = names[links[i]], names[links[j]]
        assert a != b and frozenset((a, b)) not in disabled
    # link0-link5 is not disabled: some of its sphere pairs must be checked
    assert any({names[links[i]], names[links[j]]} == {"panda_link0", "panda_link5"} for i, j in pairs)


def test_home_is_collision_free_and_folded_is_not(panda):
    assert float(robot.self_collision_distance(panda, jnp.asarray(robot.Q_HOME))) > 0.0
    # elbow folded fully with the wrist turned into the base: the tool reaches link0/link1
    q = jnp.asarray([0.0, 1.7, 0.0, -3.0, 0.0, 3.7, 0.0])
    assert float(robot.self_collision_distance(panda, q)) < 0.0
