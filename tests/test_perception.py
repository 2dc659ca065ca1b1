"""Suction candidates: SuctionNet seal and wrench scores against NumPy, and on ray-cast depth of known shapes."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from dbpf_jax import bins, perception, sensors
from dbpf_jax.perception import PerceptionConfig, SuctionConfig

# ----------------------------------------------------------------------------------------- NumPy oracle


def np_seal(p, mask, r=0.01, nb=72, tol=1e-3, hcol=0.005, gain=1e5):
    """The FACTS.md seal score, written plainly with loops."""
    p = p[mask]
    rho = np.hypot(p[:, 0], p[:, 1])
    if np.any((rho < r) & (p[:, 2] > hcol)):
        return 0.0
    zmax = [None] * nb
    for q, rh in zip(p, rho):
        if abs(rh - r) < tol:
            k = min(int((np.arctan2(q[1], q[0]) % (2 * np.pi)) // (2 * np.pi / nb)), nb - 1)
            zmax[k] = q[2] if zmax[k] is None else max(zmax[k], q[2])
    if any(z is None for z in zmax):
        return 0.0
    verts = [(r * np.cos((k + 0.5) * 2 * np.pi / nb), r * np.sin((k + 0.5) * 2 * np.pi / nb), zmax[k])
             for k in range(nb)]
    ideal = 2 * r * np.sin(np.pi / nb)
    deform = min(ideal / np.linalg.norm(np.subtract(verts[(k + 1) % nb], verts[k])) for k in range(nb))
    z = np.array(zmax)
    return float(np.exp(-gain * np.mean((z - z.mean()) ** 2)) * deform)


def np_wrench(d_world, R, r=0.01, k=15.6):
    d = R.T @ d_world
    g = R.T @ np.array([0, 0, -9.81])
    tau = np.cross(d, g)
    return 1 - min(1.0, np.hypot(tau[0], tau[1]) / (k * r * np.pi * np.sqrt(2)))


def _random_cloud(rng, kind):
    """Points around a cup ring: a noisy or tilted patch, sometimes with a gap or a bump inside the cup."""
    t = rng.uniform(0, 2 * np.pi, 3000)
    rho = np.concatenate([rng.uniform(0.0092, 0.0108, 2400), rng.uniform(0, 0.02, 600)])
    x, y = rho * np.cos(t), rho * np.sin(t)
    slope = rng.normal(0, 0.05, 2)
    z = x * slope[0] + y * slope[1] + rng.normal(0, [2e-4, 1e-3, 3e-3][kind % 3], 3000)
    p = np.stack([x, y, z], 1)
    mask = rng.random(3000) > 0.1
    if kind == 3:  # an angular gap
        mask &= ~((t > 1.0) & (t < 1.2))
    if kind == 4:  # something sticking up inside the cup
        p[2500] = [0.002, 0.001, 0.01]
        mask[2500] = True
    return p.astype(np.float32), mask


def test_seal_score_matches_numpy_on_random_clouds():
    rng = np.random.default_rng(0)
    f = jax.jit(perception.seal_score)
    vals = []
    for i in range(10):
        p, mask = _random_cloud(rng, i)
        got, want = float(f(jnp.asarray(p), jnp.asarray(mask))), np_seal(p.astype(np.float64), mask)
        vals.append(want)
        assert abs(got - want) < 1e-4 + 1e-3 * want, (i, got, want)
    assert max(vals) > 0.5 and min(vals) == 0.0  # the cases cover good seals and failures


def test_wrench_score_matches_numpy():
    rng = np.random.default_rng(1)
    for _ in range(20):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        R = np.asarray(perception.tangent_frame(jnp.asarray(n)))
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-5)
        np.testing.assert_allclose(R[:, 2], n, atol=1e-6)
        d = rng.normal(0, 0.05, 3)
        got = float(perception.wrench_score(jnp.asarray(d, jnp.float32), jnp.asarray(R, jnp.float32)))
        assert abs(got - np_wrench(d, R)) < 1e-5


# ----------------------------------------------------------------------------------------- ray-cast scenes

INTR = perception.d435_depth(128, 75)
SIZE = "middle"


def _bin_xml(extra):
    c, h = bins.bin_cuboids(SIZE)
    walls = "".join(f'<geom type="box" pos="{" ".join(map(str, c[k]))}" size="{" ".join(map(str, h[k]))}" '
                    f'material="m"/>' for k in range(5))
    return (f'<mujoco><asset><material name="m"/></asset><worldbody><geom type="plane" pos="0 0 -0.01" '
            f'size="2 2 0.1" material="m"/><body name="bin">{walls}</body>{extra}</worldbody></mujoco>')


# a 10 x 8 x 6 cm box (top face at z = 0.07) and a sphere of radius 8 mm, below the cup radius
OBJECTS = ('<geom name="box" type="box" pos="-0.05 0.02 0.04" size="0.05 0.04 0.03" material="m"/>'
           '<geom name="ball" type="sphere" pos="0.12 -0.06 0.018" size="0.008" material="m"/>')


def _T_cam(pos=(0.0, 0.0, 0.45)):
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = pos
    return T


@pytest.fixture(scope="module")
def frame():
    m = mujoco.MjModel.from_xml_string(_bin_xml(OBJECTS))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    T = _T_cam()
    depth = sensors.depth_image_mujoco(m, d, T, INTR)
    # oracle for the crop: which pixels see an object (geom ids from C MuJoCo's ray casting)
    rays = sensors.pixel_rays(INTR).reshape(-1, 3)
    dirs = (rays / np.linalg.norm(rays, axis=1, keepdims=True)) @ T[:3, :3].T
    gid = np.zeros(len(dirs), np.int32)
    dist = np.zeros(len(dirs))
    mujoco.mj_multiRay(m, d, T[:3, 3], dirs.reshape(-1), None, 1, -1, gid, dist, None, len(dirs), 10.0)
    obj = np.isin(gid, [m.geom("box").id, m.geom("ball").id])
    return depth, T, obj


_score_jit = jax.jit(perception.score_candidates, static_argnums=(1, 6))


def _score_at(depth, T, pts, normal=(0, 0, 1.0), centroid=None, cfg=perception.PerceptionConfig()):
    pts = jnp.asarray(pts, jnp.float32)
    n = jnp.tile(jnp.asarray(normal, jnp.float32), (len(pts), 1))
    cent = pts if centroid is None else jnp.tile(jnp.asarray(centroid, jnp.float32), (len(pts), 1))
    seal, wrench = _score_jit(jnp.asarray(depth), INTR, jnp.asarray(T, jnp.float32), pts, n, cent, cfg)
    return np.asarray(seal), np.asarray(wrench)


def test_seal_on_flat_face_edge_and_small_sphere(frame):
    depth, T, _ = frame
    seal, _ = _score_at(depth, T, [[-0.05, 0.02, 0.07],  # centre of the box top
                                   [-0.003, 0.02, 0.07],  # 3 mm from the top's +x edge
                                   [0.12, -0.06, 0.026]])  # top of the 8 mm sphere
    assert seal[0] > 0.95, seal
    assert seal[1] < 0.05 and seal[2] < 0.05, seal
    noisy = sensors.add_depth_noise(jnp.asarray(depth), jax.random.key(0), INTR, sensors.DepthNoise(p_missing=0.0))
    seal_n, _ = _score_at(np.asarray(noisy), T, [[-0.05, 0.02, 0.07]])
    assert seal_n[0] > 0.6, seal_n  # D435 noise at 0.38 m (0.4 mm) costs a little fit


def _look_at(target, pos):
    """T_world_camera (optical frame: z forward) at pos looking at target, x horizontal."""
    T = np.eye(4)
    T[:3, 3] = pos
    z = np.asarray(target, float) - T[:3, 3]
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    return T


def test_seal_on_a_sphere_seen_obliquely_matches_the_closed_form():
    """On a sphere, the cup's ring about any radial normal lies at one height: the exact seal score is 1.

    Seen obliquely, a camera ray through a tangent-plane ring point meets the sphere at another radius, outside the
    1 mm ring band; scored there (one read along the camera ray) the ring's bins empty and the seal is 0.
    """
    R0 = 0.04
    m = mujoco.MjModel.from_xml_string(_bin_xml(f'<geom type="sphere" pos="0 0 {R0}" size="{R0}" material="m"/>'))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    offs = jnp.asarray(perception.seal_offsets(perception.PerceptionConfig()), jnp.float32)
    for cam_x, polar_deg in ((0.0, 30.0), (0.25, 0.0)):  # overhead camera, tilted normal; oblique camera, top
        T = _look_at([0.0, 0.0, R0], [cam_x, 0.0, 0.40])
        depth = sensors.depth_image_mujoco(m, d, T, INTR)
        a = np.deg2rad(polar_deg)
        n = np.array([np.sin(a), 0.0, np.cos(a)])
        p = np.array([0.0, 0.0, R0]) + R0 * n
        seal, _ = _score_at(depth, T, [p], normal=n)
        assert seal[0] > 0.95, (cam_x, polar_deg, seal)
        R = perception.tangent_frame(jnp.asarray(n, jnp.float32))
        pj = jnp.asarray(p, jnp.float32)
        q, ok = perception.sample_surface(jnp.asarray(depth), INTR, jnp.asarray(T, jnp.float32), pj + offs @ R[:, :2].T)
        assert float(perception.seal_score((q - pj) @ R, ok)) < 0.05  # the camera-ray read misses this seal


def test_seal_at_a_box_edge_seen_obliquely():
    """Box top (x in [-0.1, 0], z = 0.07) seen from the +x side, whose side face the camera sees.

    Closed form: the 10 mm cup ring at 8 mm from the edge overhangs it by 2 mm (7 cm drop: no seal); at 12 mm it
    lies on the face (seal 1). The side face seen past the edge must not pass for surface under the rim.
    """
    m = mujoco.MjModel.from_xml_string(_bin_xml(OBJECTS))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    for cam_x in (0.15, 0.3):
        T = _look_at([0.0, 0.02, 0.07], [cam_x, 0.02, 0.40])
        depth = sensors.depth_image_mujoco(m, d, T, INTR)
        for reads in (2, 3):  # with 2 reads and no convergence test the 8 mm point scored 0.59
            seal, _ = _score_at(depth, T, [[-0.008, 0.02, 0.07], [-0.012, 0.02, 0.07], [-0.05, 0.02, 0.07]],
                                cfg=perception.PerceptionConfig(surface_reads=reads))
            assert seal[0] < 0.05 and seal[1] > 0.8 and seal[2] > 0.95, (cam_x, reads, seal)


def test_wrench_falls_off_away_from_the_centroid(frame):
    depth, T, _ = frame
    offs = np.array([0.0, 0.01, 0.02, 0.03])
    pts = np.stack([-0.05 + offs, np.full(4, 0.02), np.full(4, 0.07)], 1)
    _, wrench = _score_at(depth, T, pts, centroid=(-0.05, 0.02, 0.07))
    np.testing.assert_allclose(wrench, 1 - 9.81 * offs / (15.6 * 0.01 * np.pi * np.sqrt(2)), atol=1e-5)
    assert np.all(np.diff(wrench) < 0)


def test_perceive_crops_to_the_bin_and_scores_the_box_top(frame):
    depth, T, obj = frame
    lo, hi = perception.bin_box(SIZE)
    T_bin = jnp.eye(4)
    f = jax.jit(lambda dep, key: perception.perceive(dep, jnp.asarray(T, jnp.float32), T_bin, lo, hi, key, INTR))
    out = f(jnp.asarray(depth), jax.random.key(0))
    # crop = exactly the pixels that see an object, minus the sphere's lowest 6 mm (floor margin)
    assert int(out.n_points) <= int(obj.sum()) and int(out.n_points) >= int(obj.sum()) - 12
    assert not np.any(np.asarray(out.valid) & ~obj)
    c = out.candidates
    v = np.asarray(c.valid)
    pos, sc, nrm = np.asarray(c.position)[v], np.asarray(c.score)[v], np.asarray(c.normal)[v]
    assert 3 <= v.sum() <= 64 and np.all(np.diff(sc) <= 1e-7)  # sorted, best first
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(len(pos))
    assert d.min() >= 0.02  # suction NMS
    assert np.all(nrm @ np.array([0, 0, 1.0]) > 0.9) or np.all(np.sum(nrm * (T[:3, 3] - pos), 1) > 0)
    best = pos[0]
    assert abs(best[2] - 0.07) < 2e-3 and sc[0] > 0.5  # the box's top face wins
    assert np.all(sc <= 1.0) and np.all(sc >= 0.0)


def test_bad_data_is_masked_and_counted(frame):
    depth, T, _ = frame
    lo, hi = perception.bin_box(SIZE)
    T_bin = jnp.eye(4)
    f = jax.jit(jax.vmap(lambda dep, key: perception.perceive(dep, jnp.asarray(T, jnp.float32), T_bin, lo, hi,
                                                              key, INTR)))
    bad = np.array(depth)
    bad[10:20, 30:40] = np.nan
    batch = jnp.stack([jnp.asarray(bad), jnp.zeros_like(jnp.asarray(depth))])
    out = f(batch, jax.random.split(jax.random.key(1), 2))
    assert list(np.asarray(out.n_bad_pixels)) == [100, 0]
    assert int(out.n_points[1]) == 0 and not bool(jnp.any(out.candidates.valid[1]))
    assert bool(jnp.all(jnp.isfinite(out.candidates.score))) and bool(jnp.any(out.candidates.valid[0]))
    # the bin estimate shifted by 30 cm: the crop follows the estimate, not the truth
    T_far = jnp.eye(4).at[0, 3].set(0.3)
    g = jax.jit(jax.vmap(lambda Tb: perception.crop_to_bin(*perception.back_project(jnp.asarray(depth), INTR,
                                                                                   jnp.asarray(T, jnp.float32)),
                                                           Tb, lo, hi)))
    crops = np.asarray(g(jnp.stack([T_bin, T_far])))
    pts = np.asarray(perception.back_project(jnp.asarray(depth), INTR, jnp.asarray(T, jnp.float32))[0])
    on_wall = np.abs(pts[:, 0] - 0.2) < 0.006  # the true +x wall, inside the shifted estimate's interior
    assert not np.any(crops[0] & on_wall) and np.sum(crops[1] & on_wall) > 20


def test_intrinsics_scale_keeps_the_d435_field_of_view():
    for w, h in ((848, 480), (128, 75), (64, 48)):
        k = perception.d435_depth(w, h)
        assert abs(2 * np.degrees(np.arctan(w / 2 / k.fx)) - 87.0) < 1e-6
        assert abs(2 * np.degrees(np.arctan(h / 2 / k.fy)) - 58.0) < 1e-6
    with pytest.raises(ValueError, match="cup_radius"):
        SuctionConfig(cup_radius=1.0)
    with pytest.raises(ValueError, match="n_candidates"):
        PerceptionConfig(n_candidates=0)


def test_pca_normals_match_eigh_and_a_tilted_plane():
    rng = np.random.default_rng(2)
    P = rng.normal(size=(500, 12, 3)) * [0.01, 0.007, 0.0004]
    R = np.linalg.qr(rng.normal(size=(500, 3, 3)))[0]
    C = np.einsum("nki,nkj->nij", P @ R.transpose(0, 2, 1), P @ R.transpose(0, 2, 1)) / 12
    v = np.asarray(perception.smallest_eigenvector(jnp.asarray(C, jnp.float32)))
    assert np.abs(np.sum(v * np.linalg.eigh(C)[1][:, :, 0], 1)).min() > 0.9999
    # a plane z = 0.2 x + 0.1 y seen from above: every interior pixel gets its normal, facing the camera
    intr = INTR
    T = _T_cam((0.0, 0.0, 0.5))
    rays = perception.pixel_rays(intr) @ T[:3, :3].T  # world directions with unit depth (world z = -1)
    n_true = np.array([-0.2, -0.1, 1.0]) / np.linalg.norm([-0.2, -0.1, 1.0])
    o = T[:3, 3]
    tt = -(o @ n_true) / (rays @ n_true)  # ray parameter to the plane n.x = 0
    p = o + tt[..., None] * rays
    normals, ok = perception.estimate_normals(jnp.asarray(p, jnp.float32), jnp.ones(p.shape[:2], bool),
                                              jnp.asarray(o, jnp.float32))
    assert bool(ok[1:-1, 1:-1].all())
    assert np.abs(np.asarray(normals)[1:-1, 1:-1] @ n_true - 1).max() < 1e-4


def test_approach_corridor_against_the_bin_walls():
    """Closed-form cases of the corridor test in a 0.41 x 0.30 x 0.15 bin placed at (0.2, -0.5), yawed 90 deg."""
    lo, hi = perception.bin_box("middle")
    T = perception.planar_pose_matrix(jnp.asarray(0.2), jnp.asarray(-0.5), jnp.asarray(0.05), jnp.asarray(np.pi / 2))
    up = jnp.array([0.0, 0.0, 1.0])
    t45 = jnp.array([0.0, -0.7071, 0.7071])  # tilted toward the bin's -x wall (world -y after the yaw)

    def world(p_bin):
        return (T @ jnp.append(jnp.asarray(p_bin, jnp.float32), 1.0))[:3]

    cases = [  # (bin-frame point, world normal, expected)
        ([0.0, 0.0, 0.03], up, True),  # centre, straight up
        ([float(hi[0]) - 0.02, 0.0, 0.03], up, False),  # 2 cm from the +x wall, below the rim
        ([float(hi[0]) - 0.05, 0.0, 0.03], up, True),  # 5 cm from it: the 3.5 cm corridor fits
        ([float(lo[0]) + 0.06, 0.0, 0.03], t45, False),  # leaning into the -x wall: the corridor meets it
        ([float(lo[0]) + 0.06, 0.0, float(hi[2]) + 0.01], t45, True),  # above the rim
    ]
    pos = jnp.stack([world(p) for p, _, _ in cases])
    nrm = jnp.stack([n for _, n, _ in cases])
    got = perception.approach_clear(pos, nrm, T, lo, hi, 0.15, 0.035)
    assert [bool(g) for g in got] == [c[2] for c in cases]


def test_focus_draws_candidates_near_the_tracked_target(frame):
    """n_focus of the N draws come from points within focus_radius of the focus; without one, plain draws."""
    depth, T, obj = frame
    lo, hi = perception.bin_box(SIZE)
    cfg = perception.PerceptionConfig(n_candidates=12, n_focus=6, focus_radius=0.015)
    focus = np.array([-0.05, 0.02, 0.07])  # the box top's centre
    f = jax.jit(lambda key, has: perception.perceive(jnp.asarray(depth), jnp.asarray(T, jnp.float32), jnp.eye(4),
                                                     lo, hi, key, INTR, cfg, focus=jnp.asarray(focus),
                                                     has_focus=has))
    pts, ok = perception.back_project(jnp.asarray(depth), INTR, jnp.asarray(T, jnp.float32))
    share = np.mean(np.linalg.norm(np.asarray(pts)[np.asarray(ok)] - focus, axis=1) < 0.015)
    near_on, near_off = [], []
    for i in range(8):
        for has, acc in ((True, near_on), (False, near_off)):
            c = f(jax.random.key(i), jnp.asarray(has)).candidates
            acc.append(np.sum(np.linalg.norm(np.asarray(c.position) - focus, axis=1) < 0.015))
    assert share < 0.2, share  # the focus region is a small part of the cloud
    assert min(near_on) >= 6, near_on  # every focus draw lands near the target (NumPy distance)
    assert np.mean(near_off) < 12 * share + 2, (near_off, share)  # without a focus: uniform over the cloud
    with pytest.raises(ValueError, match="n_focus"):
        perception.PerceptionConfig(n_candidates=8, n_focus=8)
