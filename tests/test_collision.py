"""Analytic SDFs against closed-form points and finite differences; self-collision against C MuJoCo."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from dbpf_jax import bins, collision, costs, robot


def rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def test_box_sdf_closed_form_points():
    R = rot([0.3, -0.5, 1.0], 0.7)
    c, h = np.array([0.2, -0.1, 0.4]), np.array([0.3, 0.2, 0.1])
    boxes = collision.make_cuboids(c[None], h[None], R[None])
    local = np.array([
        [0.0, 0.0, 0.0],  # centre: -min half = -0.1
        [0.25, 0.0, 0.0],  # inside, 0.05 from the +x face ... but 0.1 from z faces -> -0.05
        [0.0, 0.0, 0.06],  # inside near +z face: -0.04
        [0.5, 0.0, 0.0],  # outside a face: 0.2
        [0.4, 0.3, 0.0],  # outside an edge: sqrt(0.1^2 + 0.1^2)
        [0.4, -0.3, -0.2],  # outside a corner: sqrt(0.1^2 + 0.1^2 + 0.1^2)
        [0.3, 0.2, 0.1],  # on the corner: 0
    ])
    expected = np.array([-0.1, -0.05, -0.04, 0.2, np.sqrt(0.02), np.sqrt(0.03), 0.0])
    world = local @ R.T + c
    got = np.asarray(collision.scene_sdf(boxes, jnp.asarray(world, jnp.float32)))
    np.testing.assert_allclose(got, expected, atol=2e-6)
    got_xyz = np.asarray(collision.scene_sdf_xyz(boxes, *jnp.asarray(world.T, jnp.float32)))
    np.testing.assert_allclose(got_xyz, expected, atol=2e-6)
    # spheres: closed form
    np.testing.assert_allclose(collision.sphere_sdf(jnp.zeros(3), 0.5, jnp.array([[0.0, 0.0, 2.0], [0.1, 0, 0]])),
                               [1.5, -0.4], atol=1e-6)


def test_bin_sdf_at_pose_matches_moved_cuboids():
    local = collision.bin_local("middle")
    pose = np.array([0.55, -0.2, 0.6])
    T = np.asarray(collision.planar_pose_matrix(jnp.asarray(pose, jnp.float32), 0.3))
    world = collision.make_cuboids(np.asarray(local.centre) @ T[:3, :3].T + T[:3, 3], np.asarray(local.half),
                                   np.broadcast_to(T[:3, :3], (5, 3, 3)))
    rng = np.random.default_rng(0)
    x = rng.uniform([0.2, -0.5, 0.2], [0.9, 0.1, 0.6], (200, 3)).astype(np.float32)
    r = np.zeros(200, np.float32)
    ref = np.asarray(collision.sphere_distances(world, jnp.asarray(x), r))
    got = np.asarray(collision.bin_distances(local, jnp.asarray(pose, jnp.float32), 0.3, jnp.asarray(x), r))
    got_xyz = np.asarray(collision.bin_sdf_xyz(local, jnp.asarray(pose, jnp.float32), 0.3, *jnp.asarray(x.T)))
    np.testing.assert_allclose(got, ref, atol=1e-5)
    np.testing.assert_allclose(got_xyz, ref, atol=1e-5)
    assert (ref < 0).any() and (ref > 0).any()


def test_known_rotations_skip_zero_terms_with_the_same_floats():
    """scene_sdf_xyz with the boxes' rotations known while tracing (constants) leaves out R's zero entries: the
    same floats as the full formula R^T (p - c) on the same constants, as with R traced (the general path) where R
    has zeros, close to a float64 NumPy reference, and 9 fewer multiplies an axis-aligned box."""
    R90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # a signed permutation
    Rs = np.stack([np.eye(3), R90, rot([0.3, -0.5, 1.0], 0.7)])
    c = np.array([[0.2, -0.1, 0.4], [0.0, 0.3, 0.1], [-0.2, 0.0, 0.3]])
    h = np.array([[0.3, 0.2, 0.1], [0.05, 0.2, 0.15], [0.1, 0.1, 0.2]])
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.6, 0.8, (3, 2000)).astype(np.float32)
    for k in range(3):
        boxes = collision.make_cuboids(c[k:k + 1], h[k:k + 1], Rs[k:k + 1])
        known = np.asarray(jax.jit(lambda x, y, z: collision.scene_sdf_xyz(boxes, x, y, z))(*pts))

        def full(x, y, z, R=boxes.R[0], c=boxes.centre[0], h=boxes.half[0]):  # every term, R a constant
            dx, dy, dz = x - c[0], y - c[1], z - c[2]
            q = [jnp.abs(R[0, i] * dx + R[1, i] * dy + R[2, i] * dz) - h[i] for i in range(3)]
            o = [jnp.maximum(v, 0.0) for v in q]
            return jnp.sqrt(o[0] * o[0] + o[1] * o[1] + o[2] * o[2]) + jnp.minimum(
                jnp.maximum(jnp.maximum(q[0], q[1]), q[2]), 0.0)

        np.testing.assert_array_equal(known, np.asarray(jax.jit(full)(*pts)))
        if k < 2:  # R traced: a general rotation differs in the last bit from its constants (as before the skip)
            np.testing.assert_array_equal(known, np.asarray(jax.jit(collision.scene_sdf_xyz)(boxes, *pts)))
        q = np.abs((pts.T.astype(np.float64) - c[k]) @ Rs[k]) - h[k]  # R^T (p - c), row-wise
        ref = np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(1), 0.0)
        np.testing.assert_allclose(known, ref, atol=2e-6)
    eye = collision.make_cuboids(c[:2], h[:2])
    spec = jax.ShapeDtypeStruct((8,), jnp.float32)

    def n_mul(f, *args):
        return jax.jit(f).lower(*args).as_text().count("stablehlo.multiply")

    assert n_mul(lambda x, y, z: collision.scene_sdf_xyz(eye, x, y, z), spec, spec, spec) == \
        n_mul(collision.scene_sdf_xyz, eye, spec, spec, spec) - 9 * 2


def test_sdf_gradient_matches_finite_differences():
    R = rot([1.0, 2.0, 0.5], -0.4)
    boxes = collision.make_cuboids([[0.1, 0.0, 0.2], [0.5, 0.3, 0.0]], [[0.2, 0.1, 0.15], [0.05, 0.3, 0.1]],
                                   np.stack([R, np.eye(3)]))
    f = lambda p: collision.scene_sdf(boxes, p)  # noqa: E731
    g = jax.jit(jax.grad(f))
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.4, 0.8, (60, 3))
    h = 1e-4
    fj = jax.jit(f)
    f64 = lambda p: np.asarray(fj(jnp.asarray(p, jnp.float32)), np.float64)  # noqa: E731
    for p in pts:
        fd = np.array([(f64(p + h * e) - f64(p - h * e)) / (2 * h) for e in np.eye(3)])
        an = np.asarray(g(jnp.asarray(p, jnp.float32)))
        assert np.all(np.isfinite(an))
        np.testing.assert_allclose(an, fd, atol=2e-2)
        assert abs(np.linalg.norm(an) - 1.0) < 1e-3  # an SDF has a unit gradient almost everywhere
    # the gradient at the box centre (all q < 0, no outside part) stays finite
    assert np.all(np.isfinite(np.asarray(g(jnp.array([0.1, 0.0, 0.2])))))


def test_coordinate_array_kinematics_match_robot(panda):
    rng = np.random.default_rng(2)
    q = rng.uniform(np.asarray(panda.q_min), np.asarray(panda.q_max), (20, 7)).astype(np.float32)
    qd = rng.normal(size=(20, 7)).astype(np.float32)
    arm = jax.jit(lambda a, b: costs.arm_state(panda, a, b))(jnp.asarray(q.T), jnp.asarray(qd.T))
    ref = jax.jit(jax.vmap(lambda a: (robot.tool_pose(panda, a), robot.jacobian(panda, a),
                                      robot.sphere_positions(panda, a), robot.self_collision_distance(panda, a))))
    T, J, X, d_pairs = (np.asarray(v) for v in ref(jnp.asarray(q)))
    np.testing.assert_allclose(np.moveaxis(np.asarray(arm.p_tool), -1, 0), T[:, :3, 3], atol=2e-6)
    np.testing.assert_allclose(np.moveaxis(np.asarray(arm.R_tool), -1, 0), T[:, :3, :3], atol=2e-6)
    np.testing.assert_allclose(np.asarray(arm.v_tool).T, np.einsum("kij,kj->ki", J[:, :3], qd), atol=1e-5)
    np.testing.assert_allclose(np.moveaxis(np.asarray(arm.spheres), -1, 0), np.swapaxes(X, 1, 2), atol=2e-6)
    d_blocks = np.asarray(jax.jit(lambda s: collision.self_distance_xyz(panda, *s))(arm.spheres))
    np.testing.assert_allclose(d_blocks, d_pairs, atol=2e-6)



def test_each_platforms_form_gives_the_same_floats(panda):
    """The GPU's forms against the CPU's, on random joint states (exact zero angles among them) whose self distances
    span 1 cm and more: the chained self distance bit for bit the rows', the unrolled joint chain within 3e-7 of the
    scan's frames (the CPU's forms, which arm_state runs here, match robot.py in
    test_coordinate_array_kinematics_match_robot)."""
    rng = np.random.default_rng(12)
    q = rng.uniform(np.asarray(panda.q_min), np.asarray(panda.q_max), size=(200, 7)).T.astype(np.float32)
    q[:, :3] = 0.0
    R0 = jnp.broadcast_to(jnp.eye(3)[:, :, None], (3, 3, 200))
    p0 = jnp.zeros((3, 200))
    scan = jax.jit(lambda q: costs.link_frames_scan(panda, q, R0, p0))(q)
    unrolled = jax.jit(lambda q: costs.link_frames_unrolled(panda, q, R0, p0))(q)
    for a, b in zip(jax.tree_util.tree_leaves(unrolled), jax.tree_util.tree_leaves(scan)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=3e-7)
    spheres = jax.jit(lambda q: costs.arm_state(panda, q, jnp.zeros_like(q)).spheres)(q)  # (3, S, 200)
    chain = np.asarray(jax.jit(lambda s: collision.self_distance_chain(panda, *s))(spheres))
    rows = np.asarray(jax.jit(lambda s: collision.self_distance_rows(panda, *s))(spheres))
    np.testing.assert_array_equal(chain, rows)
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda s: collision.self_distance_xyz(panda, *s))(spheres)), rows)
    assert np.ptp(chain) > 0.01


def test_a_gpu_lowers_the_chains_and_the_cpu_the_rows_and_scan(panda):
    """lax.platform_dependent hands XLA one form: lowered for CUDA (no GPU needed to lower), link_frames is the
    unrolled chain (its optimization barrier, no while loop) and the self distance has no reduction; for the CPU,
    the scan's while loop and the rows' reductions."""
    q = jnp.zeros((7, 4))
    R0, p0 = jnp.broadcast_to(jnp.eye(3)[:, :, None], (3, 3, 4)), jnp.zeros((3, 4))
    s = jnp.zeros((3, len(np.asarray(panda.sphere_radius)), 4))

    def text(f, *args, platform):
        return jax.jit(f).trace(*args).lower(lowering_platforms=(platform,)).as_text()

    fk = lambda q: costs.link_frames(panda, q, R0, p0)  # noqa: E731
    sd = lambda s: collision.self_distance_xyz(panda, *s)  # noqa: E731
    gpu_fk, cpu_fk = text(fk, q, platform="cuda"), text(fk, q, platform="cpu")
    assert "optimization_barrier" in gpu_fk and "stablehlo.while" not in gpu_fk
    assert "stablehlo.while" in cpu_fk and "optimization_barrier" not in cpu_fk
    assert "stablehlo.reduce" not in text(sd, s, platform="cuda")
    assert "stablehlo.reduce" in text(sd, s, platform="cpu")


def test_link_frames_of_a_traced_model_match_the_folded_chain(panda):
    """costs.link_frames_unrolled folds the model's known joint transforms and axes while tracing; with them traced
    (jit arguments) every term multiplies: the same frames to rounding. The folded chain matches the scan in
    test_each_platforms_form_gives_the_same_floats; here also R^T R = I in float64 and the last frame is Rs[6]."""
    rng = np.random.default_rng(12)
    q = rng.uniform(np.asarray(panda.q_min), np.asarray(panda.q_max), size=(200, 7)).T.astype(np.float32)
    q[:, :3] = 0.0  # exact zeros of the joint angles too
    R0 = jnp.broadcast_to(jnp.asarray(panda.T_world_base[:3, :3], jnp.float32)[:, :, None], (3, 3, 200))
    p0 = jnp.broadcast_to(jnp.asarray(panda.T_world_base[:3, 3], jnp.float32)[:, None], (3, 200))
    known = jax.jit(lambda q: costs.link_frames_unrolled(panda, q, R0, p0))(q)
    traced = jax.jit(lambda T, u, q: costs.link_frames_unrolled(panda.replace(T_parent_joint=T, axis=u), q, R0,
                                                                p0))(panda.T_parent_joint, panda.axis, q)
    for a, b in zip(jax.tree_util.tree_leaves(traced), jax.tree_util.tree_leaves(known)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-6)
    (R7, _), (Rs, _) = known
    np.testing.assert_array_equal(np.asarray(Rs[6]), np.asarray(R7))
    RtR = np.einsum("jban,jbcn->jacn", np.asarray(Rs, np.float64), np.asarray(Rs, np.float64))
    np.testing.assert_allclose(RtR, np.broadcast_to(np.eye(3)[None, :, :, None], RtR.shape), atol=2e-6)


def test_joint_axes_are_the_frames_columns(panda):
    """costs.joint_axes against the product it replaced: the Panda's axes (all z, known while tracing) give the
    frames' third columns bit for bit, with no arithmetic; general and traced axes match float64 NumPy."""
    rng = np.random.default_rng(6)
    R = np.stack([np.stack([rot(rng.normal(size=3), rng.uniform(-3, 3)) for _ in range(50)], -1)
                  for _ in range(7)]).astype(np.float32)  # (7, 3, 3, 50)
    axis = np.asarray(panda.axis, np.float32)
    assert np.all(axis == [0.0, 0.0, 1.0])
    got = np.asarray(jax.jit(lambda R: costs.joint_axes(R, jnp.asarray(axis)))(R))
    np.testing.assert_array_equal(got, R[:, :, 2])
    np.testing.assert_array_equal(got, np.asarray(jax.jit(lambda R: jnp.einsum("jabn,jb->jan", R, axis))(R)))
    u = rng.normal(size=(7, 3)).astype(np.float32)
    u[2, 0] = 0.0  # a zero in a column that others fill
    ref = np.einsum("jabn,jb->jan", R.astype(np.float64), u.astype(np.float64))
    np.testing.assert_allclose(np.asarray(jax.jit(lambda R: costs.joint_axes(R, jnp.asarray(u)))(R)), ref,
                               atol=1e-6)
    np.testing.assert_allclose(np.asarray(jax.jit(costs.joint_axes)(R, u)), ref, atol=1e-6)
    with pytest.raises(ValueError, match="u: allowed"):
        costs.joint_axes(jnp.asarray(R), jnp.zeros((7, 3)))


def test_sphere_centres_keep_the_per_link_floats(panda):
    """costs.sphere_centres (one formula, each sphere's link frame gathered) against the form it replaced: the
    spheres grouped by link, each group's centres from its frame, the groups joined; the same floats, bit for bit,
    and the float64 NumPy product within float32 rounding."""
    rng = np.random.default_rng(5)
    link, C = np.asarray(panda.sphere_link), np.asarray(panda.sphere_center, np.float32)
    assert np.all(np.diff(link) >= 0) and len(np.unique(link)) == 9
    n = 200
    R_all = np.stack([np.stack([rot(rng.normal(size=3), rng.uniform(-3, 3)) for _ in range(n)], -1)
                      for _ in range(9)]).astype(np.float32)  # (9, 3, 3, n)
    p_all = rng.uniform(-1, 1, (9, 3, n)).astype(np.float32)

    def per_link(R_all, p_all):
        groups = []
        for l in np.unique(link):
            m = C[link == l]
            groups.append(jnp.stack([sum(R_all[l, a, k][None] * m[:, k, None] for k in range(3)) + p_all[l, a][None]
                                     for a in range(3)]))
        return jnp.concatenate(groups, axis=1)

    got = np.asarray(jax.jit(lambda R, p: costs.sphere_centres(link, jnp.asarray(C), R, p))(R_all, p_all))
    ref = np.asarray(jax.jit(per_link)(R_all, p_all))
    assert got.shape == (3, len(link), n)
    np.testing.assert_array_equal(got, ref)
    f64 = np.einsum("sabn,sb->asn", R_all[link].astype(np.float64), C.astype(np.float64)) + np.moveaxis(
        p_all[link], 0, 1)
    np.testing.assert_allclose(got, f64, atol=1e-6)


def _sphere_mjcf(panda) -> str:
    """The Panda chain from the model's joint origins, with one sphere geom per collision sphere."""
    def pose_attr(T):
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.asarray(T[:3, :3], np.float64).ravel())
        return 'pos="{:.9g} {:.9g} {:.9g}" quat="{:.9g} {:.9g} {:.9g} {:.9g}"'.format(*T[:3, 3], *quat)

    Tp, axis = np.asarray(panda.T_parent_joint, np.float64), np.asarray(panda.axis)
    link, centre = np.asarray(panda.sphere_link), np.asarray(panda.sphere_center)
    radius = np.asarray(panda.sphere_radius)

    def geoms(l):
        return "".join(f'<geom name="s{s}" type="sphere" size="{radius[s]:.9g}" pos="{centre[s, 0]:.9g} '
                       f'{centre[s, 1]:.9g} {centre[s, 2]:.9g}" contype="0" conaffinity="0"/>'
                       for s in np.nonzero(link == l)[0])

    body = f'<body name="link8" {pose_attr(Tp[7])}>{geoms(8)}</body>'
    for i in range(6, -1, -1):
        body = (f'<body name="link{i + 1}" {pose_attr(Tp[i])}><joint name="j{i + 1}" type="hinge" '
                f'axis="{axis[i, 0]} {axis[i, 1]} {axis[i, 2]}"/>{geoms(i + 1)}{body}</body>')
    return (f'<mujoco><compiler angle="radian"/><worldbody><body name="link0" '
            f'{pose_attr(np.asarray(panda.T_world_base))}>{geoms(0)}{body}</body></worldbody></mujoco>')


def test_self_collision_matches_mujoco(panda):
    m = mujoco.MjModel.from_xml_string(_sphere_mjcf(panda))
    d = mujoco.MjData(m)
    pairs = np.asarray(panda.self_pairs)
    # folded home pose, random poses, and poses folded onto themselves (elbow and wrist closed)
    qs = [np.array(robot.Q_HOME)]
    rng = np.random.default_rng(3)
    qs += list(rng.uniform(np.asarray(panda.q_min), np.asarray(panda.q_max), (6, 7)))
    qs += [np.array([0.0, 1.0, 0.0, -3.0, 0.0, 3.7, 0.0]), np.array([0.0, -1.7, 0.0, -3.0, 0.0, 0.0, 0.0])]
    signs = []
    for q in qs:
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        fromto = np.zeros(6)
        ref = min(mujoco.mj_geomDistance(m, d, int(i), int(j), 1.0, fromto) for i, j in pairs)
        ours = float(collision.self_distance(panda, robot.sphere_positions(panda, jnp.asarray(q, jnp.float32))))
        assert abs(ours - ref) < 1e-5, (q, ours, ref)
        signs.append(ref < 0)
    assert any(signs) and not all(signs)  # configurations in and out of collision


def test_cost_terms_closed_form(panda):
    from dbpf_jax import poses

    rng = np.random.default_rng(5)
    Ra = np.stack([rot(rng.normal(size=3), rng.uniform(0, 3)) for _ in range(8)])
    Rb = rot([0.2, 1.0, -0.3], 1.1)
    pa, pb = rng.normal(size=(8, 3)), rng.normal(size=3)
    Ta = np.tile(np.eye(4), (8, 1, 1))
    Ta[:, :3, :3], Ta[:, :3, 3] = Ra, pa
    Tb = np.eye(4)
    Tb[:3, :3], Tb[:3, 3] = Rb, pb
    ref = np.asarray(poses.pose_distance(jnp.asarray(Ta, jnp.float32), jnp.asarray(Tb, jnp.float32), 15.0, 100.0))
    got = np.asarray(costs.pose_cost(jnp.asarray(np.moveaxis(Ra, 0, -1), jnp.float32),
                                     jnp.asarray(pa.T, jnp.float32), jnp.asarray(Rb, jnp.float32),
                                     jnp.asarray(pb[:, None], jnp.float32), 15.0, 100.0))
    np.testing.assert_allclose(got, ref, rtol=1e-4)  # Eq. 8
    # the lateral term: the error across the target's z axis, by NumPy's projection onto the target's x-y plane
    lat = np.asarray(costs.pose_cost(jnp.asarray(np.moveaxis(Ra, 0, -1), jnp.float32),
                                     jnp.asarray(pa.T, jnp.float32), jnp.asarray(Rb, jnp.float32),
                                     jnp.asarray(pb[:, None], jnp.float32), 15.0, 100.0, 40.0))
    across = np.linalg.norm(((pa - pb) @ Rb)[:, :2], axis=1)  # R_b^T (d_a - d_b), its x and y
    np.testing.assert_allclose(lat - got, 40.0 * across, rtol=1e-4, atol=1e-4)
    # Eq. 10-11: v_ref = v_bin + alpha_v N_z, L1 norm
    v_ref = np.asarray(costs.reference_velocity(jnp.array([0.1, 0, 0]), jnp.asarray(Tb, jnp.float32), 0.05))
    np.testing.assert_allclose(v_ref, [0.1, 0, 0] + 0.05 * Rb[:, 2], atol=1e-6)
    np.testing.assert_allclose(costs.velocity_cost(jnp.array([[0.2], [0.0], [-0.1]]), jnp.zeros(3), 5.0), [1.5],
                               rtol=1e-6)
    # Eq. 5: hinge outside the box shrunk by 5 % of the half range: [-0.95, 0.95] for [-1, 1]
    x = jnp.array([[0.9, 1.0, -1.2]])
    np.testing.assert_allclose(costs.bound_cost(x, -jnp.ones(1), jnp.ones(1), 1000.0), [0.0, 50.0, 250.0], rtol=1e-4)
    # Eq. 14-15 hinges
    np.testing.assert_allclose(costs.env_collision_cost(jnp.array([[0.1], [0.02]]), jnp.array([[-0.01], [0.5]]),
                                                        1.0, 2.0, 0.05, 10.0), [10 * (0.03 + 2 * 0.06)], rtol=1e-5)
    np.testing.assert_allclose(costs.self_collision_cost(jnp.array([0.0, 0.02]), 0.01, 100.0), [1.0, 0.0], atol=1e-6)


def test_braking_threshold_closed_form(panda):
    """Sphere 0 closes on the wall at 0.25 m/s, sphere 1 moves away, sphere 2 closes then recedes: the bin's
    threshold is eps + brake * max(0, -dd/dt) per step, the first step taking the first difference's."""
    t = jnp.asarray(np.cumsum(np.r_[np.full(3, 0.02), 0.05, 0.1]), jnp.float32)  # (H,) state times, uneven steps
    tn = np.asarray(t)
    d = np.stack([0.10 - 0.25 * tn, 0.05 + 0.1 * tn,
                  0.08 - 0.3 * np.minimum(tn, 0.06) + 0.3 * np.maximum(tn - 0.06, 0)])
    got = np.asarray(costs.braking_threshold(jnp.asarray(d[:, :, None], jnp.float32), t, 0.02, 0.1))[:, :, 0]
    np.testing.assert_allclose(got[0], 0.02 + 0.1 * 0.25, atol=1e-5)
    np.testing.assert_allclose(got[1], 0.02, atol=1e-6)
    np.testing.assert_allclose(got[2], [0.05, 0.05, 0.05, 0.02, 0.02], atol=1e-5)
    # in Eq. 14's hinge: sphere 0 at 30 mm pays for 15 mm of margin with the brake, none without it
    cost = costs.env_collision_cost(jnp.full((1, 1), 1.0), jnp.full((1, 1), 0.03), 1.0, 1.0, 0.02, 100.0,
                                    jnp.full((1, 1), 0.045))
    np.testing.assert_allclose(cost, [100.0 * 0.015], rtol=1e-5)
    np.testing.assert_allclose(costs.env_collision_cost(jnp.full((1, 1), 1.0), jnp.full((1, 1), 0.03), 1.0, 1.0,
                                                        0.02, 100.0), [0.0], atol=1e-7)


def test_grasp_clearance_matches_the_arms_wrist_spheres(panda):
    """The wrist spheres placed from the tool pose alone are the arm's own (FK) spheres, and their bin
    distances, shifted along the approach axis, are the brute-force NumPy minimum."""
    rng = np.random.default_rng(5)
    q = rng.uniform(np.asarray(panda.q_min), np.asarray(panda.q_max), (12, 7)).astype(np.float32)
    T = np.asarray(jax.vmap(lambda a: robot.tool_pose(panda, a))(jnp.asarray(q)))
    X = np.asarray(jax.vmap(lambda a: robot.sphere_positions(panda, a))(jnp.asarray(q)))  # (N, S, 3)
    link, rad = np.asarray(panda.sphere_link), np.asarray(panda.sphere_radius)
    wrist = link >= 7
    local = collision.bin_local((0.41, 0.30, 0.15))
    pose, z0 = jnp.array([0.45, 0.05, 0.3]), 0.2
    offsets = np.array([0.015, 0.0, -0.05, -0.1], np.float32)
    spheres = collision.wrist_spheres(panda)
    got = np.asarray(jax.jit(lambda T_, o_: collision.grasp_clearance(spheres, local, pose, z0, T_, o_))(
        jnp.asarray(T), jnp.asarray(offsets)))
    # reference: the FK spheres moved along the tool z axis, the bin's five boxes by NumPy in the bin frame
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    boxes_c, boxes_h = bins.bin_cuboids((0.41, 0.30, 0.15))
    ref = []
    for n in range(len(q)):
        d_min = np.inf
        for o in offsets:
            p = X[n, wrist] + o * T[n, :3, 2]
            pb = (p - np.array([0.45, 0.05, z0])) @ R
            for bc, bh in zip(np.asarray(boxes_c), np.asarray(boxes_h)):
                e = np.abs(pb - bc) - bh
                sdf = np.linalg.norm(np.maximum(e, 0), axis=-1) + np.minimum(e.max(-1), 0)
                d_min = min(d_min, np.min(sdf - rad[wrist]))
        ref.append(d_min)
    np.testing.assert_allclose(got, ref, atol=2e-5)
