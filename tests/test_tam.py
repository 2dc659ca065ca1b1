"""Exact TAM (Eq. 1-3) against Pinocchio and NumPy, the shipped TAMN against exact TAM, and the training job."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pinocchio as pin
import pytest

from dbpf_jax import robot, tam, tamn


def pin_fk(pin_model, q):
    model, data, tool = pin_model
    pin.forwardKinematics(model, data, np.asarray(q, np.float64))
    pin.updateFramePlacements(model, data)
    return data.oMf[tool].homogeneous


def reachable_targets(panda, n, seed):
    """Tool poses known to be reachable: FK of configurations scattered around Q_HOME."""
    rng = np.random.default_rng(seed)
    q = np.asarray(robot.Q_HOME) + rng.uniform(-0.6, 0.6, size=(n, 7))
    q = np.clip(q, np.asarray(panda.q_min) + 0.05, np.asarray(panda.q_max) - 0.05)
    return jax.vmap(lambda x: robot.tool_pose(panda, x))(jnp.asarray(q, jnp.float32))


def test_directions_are_unit_and_spread():
    d = np.asarray(tam.directions(), np.float64)
    assert d.shape == (128, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    assert np.linalg.norm(d.mean(0)) < 0.02
    cos = d @ d.T - 2 * np.eye(128)
    nn = np.arccos(np.clip(cos.max(1), -1, 1))  # angle to the nearest neighbour
    assert nn.min() / nn.max() > 0.6, (nn.min(), nn.max())
    # equal-area: every octant holds 16 +- 3 directions
    octant = (d[:, 0] > 0) * 4 + (d[:, 1] > 0) * 2 + (d[:, 2] > 0)
    assert np.all(np.abs(np.bincount(octant, minlength=8) - 16) <= 3)


@pytest.mark.parametrize("free_yaw", [False, True])
def test_ik_reproduces_reachable_poses(panda, pin_model, free_yaw):
    cfg = tam.TamConfig(free_yaw=free_yaw)
    T_target = reachable_targets(panda, 32, seed=1)
    q, ok, _, _ = jax.jit(jax.vmap(lambda T: tam.solve_ik(panda, T, cfg)))(T_target)
    q, ok = np.asarray(q), np.asarray(ok)
    assert ok.mean() >= 0.95, ok.mean()
    lo, hi = np.asarray(panda.q_min), np.asarray(panda.q_max)
    for qi, Ti in zip(q[ok], np.asarray(T_target, np.float64)[ok]):
        assert np.all(qi >= lo - 1e-6) and np.all(qi <= hi + 1e-6)
        T = pin_fk(pin_model, qi)
        assert np.linalg.norm(T[:3, 3] - Ti[:3, 3]) < 1e-3
        if free_yaw:
            ang = np.arccos(np.clip(T[:3, 2] @ Ti[:3, 2], -1, 1))
        else:
            ang = np.linalg.norm(pin.log3(Ti[:3, :3].T @ T[:3, :3]))
        assert ang < 0.01


def test_condition_and_quality_index_match_pinocchio_and_numpy(panda, pin_model):
    model, data, tool = pin_model
    rng = np.random.default_rng(2)
    qs = rng.uniform(np.asarray(panda.q_min), np.asarray(panda.q_max), size=(50, 7))
    n = tam.directions()
    C, I = jax.jit(jax.vmap(lambda q: (tam.inverse_condition(robot.jacobian(panda, q)),
                                       tam.quality_index(robot.jacobian(panda, q), n))))(jnp.asarray(qs, jnp.float32))
    for q, c, i in zip(qs, np.asarray(C), np.asarray(I)):
        J = pin.computeFrameJacobian(model, data, q, tool, pin.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(c, 1.0 / np.linalg.cond(J), rtol=1e-3)
        np.testing.assert_allclose(i, np.linalg.norm(np.asarray(n, np.float64) @ J[:3], axis=1), rtol=1e-4, atol=1e-6)


@pytest.fixture(scope="module")
def exact_batch(panda):
    """Exact TAM of one batch (one compilation): 3 unreachable poses, 4 reachable poses and the same 4 turned
    90 deg about their approach axis, 256 held-out workspace poses."""
    down = jnp.eye(4).at[:3, :3].set(jnp.diag(jnp.array([1.0, -1.0, -1.0])))
    far = jnp.tile(down, (3, 1, 1)).at[:, :3, 3].set(jnp.array([[1.4, 0.0, 0.3], [0.0, -1.3, 0.5], [0.9, 0.9, 0.2]]))
    T = reachable_targets(panda, 4, seed=3)
    Rz = jnp.eye(4).at[:2, :2].set(jnp.array([[0.0, -1.0], [1.0, 0.0]]))
    held_out = tamn.sample_poses(jax.random.PRNGKey(20_261_213), 256)  # not a training key
    cell = tamn.sample_poses(jax.random.PRNGKey(20_261_213), 256, tamn.CELL_WORKSPACE)
    poses = jnp.concatenate([far, T, T @ Rz, held_out, cell])
    scores, ok = jax.jit(jax.vmap(lambda x: tam.tam_scores(panda, x)))(poses)
    return {"far": (scores[:3], ok[:3]), "yaw": (scores[3:11], ok[3:11]), "held_out": (held_out, scores[11:267]),
            "cell": (cell, scores[267:], ok[267:])}


def test_ik_reports_unreachable_poses(exact_batch):
    scores, ok = exact_batch["far"]
    assert not np.asarray(ok).any()
    np.testing.assert_array_equal(np.asarray(scores), -1.0)


def test_tam_ignores_rotation_about_the_approach_axis(exact_batch):
    s, ok = exact_batch["yaw"]
    assert np.asarray(ok).all()
    s = np.asarray(s)
    np.testing.assert_allclose(s[:4], s[4:], atol=2e-3)
    assert s.min() >= 0 and s.max() <= 1


def test_shipped_tamn_matches_exact_tam_on_held_out_poses(exact_batch):
    model = tamn.load_tamn()
    T, exact = exact_batch["held_out"]
    scorer = jax.jit(tamn.make_tamn_scorer(model))
    mse = float(jnp.mean((scorer(T) - exact) ** 2))
    assert mse < 0.004, mse
    # outside its workspace the network declares poses unreachable
    np.testing.assert_array_equal(np.asarray(scorer(T.at[:, 0, 3].add(2.0))), -1.0)


def _tamn_numpy(model, T_world_base, T_world_tool):
    """The network as trained, in float64 NumPy: base transform, encode, Dense + tanh-GELU layers, clip, mask."""
    T = np.linalg.inv(T_world_base) @ np.asarray(T_world_tool, np.float64)
    ws = model.workspace
    lo, hi = np.array([ws.x[0], ws.y[0], ws.z[0]]), np.array([ws.x[1], ws.y[1], ws.z[1]])
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    p, z = T[:, :3, 3], T[:, :3, 2]
    w = p - tamn.FLANGE_BACK * z
    r = np.linalg.norm(w - np.array(tamn.SHOULDER), axis=1, keepdims=True)
    x = np.concatenate([(p - mid) / half, z, (w - mid) / half, (r - 0.7) / 0.3], axis=1)
    for i in range(model.depth + 1):
        layer = {k: np.asarray(v, np.float64) for k, v in model.params[f"Dense_{i}"].items()}
        x = x @ layer["kernel"] + layer["bias"]
        if i < model.depth:
            x = 0.5 * x * (1 + np.tanh(np.sqrt(2 / np.pi) * (x + 0.044715 * x**3)))
    ok = np.all((p >= lo - 1e-3) & (p <= hi + 1e-3), axis=1) & (-T[:, 2, 2] >= np.cos(np.radians(ws.max_tilt_deg)) - 1e-3)
    return np.where(ok[:, None], np.clip(x, -1, 1), -1.0), ok


@pytest.mark.parametrize("name", ["tamn", "tamn_cell"])
def test_tamn_scorer_forms_match_the_network_in_numpy(name):
    """The folded scorer (base transform and encoding inside the first layer) and the plain one both compute the
    trained network: against float64 NumPy, on poses in a rotated, shifted base's world frame, a quarter of them
    moved out of the box or tilted past the cone."""
    model = tamn.load_tamn(name=name)
    c, s_ = np.cos(0.7), np.sin(0.7)
    T_wb = np.array([[c, -s_, 0, 0.2], [s_, c, 0, -0.1], [0, 0, 1, 0.05], [0, 0, 0, 1]])
    T = np.asarray(tamn.sample_poses(jax.random.PRNGKey(7), 512, model.workspace), np.float64)
    T[::8, 1, 3] += 0.5  # out of the box
    tilt = np.array([[1, 0, 0], [0, np.cos(1.2), -np.sin(1.2)], [0, np.sin(1.2), np.cos(1.2)]])
    T[4::8, :3, :3] = tilt @ T[4::8, :3, :3]  # most of these past 60 deg
    T_world = T_wb @ T
    want, ok = _tamn_numpy(model, T_wb, T_world)
    assert 0.1 < 1 - ok.mean() < 0.3 and (want[ok] > -1).any()
    for fold in (True, False):
        got = np.asarray(jax.jit(tamn.make_tamn_scorer(model, jnp.asarray(T_wb, jnp.float32), fold))(
            jnp.asarray(T_world, jnp.float32)))
        np.testing.assert_array_equal(got[~ok], -1.0)
        np.testing.assert_allclose(got, want, atol=2e-4, err_msg=f"fold_input={fold}")


def test_shipped_cell_tamn_decides_reachability(exact_batch):
    """The CPU-sized network for the simulated cell (30,000 poses; MSE above the paper's goal, see
    train/README.md) must at least tell reachable from unreachable poses, which is what selection gates on."""
    T, exact, ok = exact_batch["cell"]
    pred = np.asarray(jax.jit(tamn.make_tamn_scorer(tamn.load_tamn(name="tamn_cell")))(T))
    assert np.mean((pred.mean(1) > -0.5) == np.asarray(ok)) > 0.95
    assert float(np.mean((pred - np.asarray(exact)) ** 2)) < 0.1 * float(np.var(np.asarray(exact)))


def test_train_tamn_small_runs_and_resumes(tmp_path):
    import flax.serialization

    from dbpf_jax import cli
    from dbpf_jax.commands.train_tamn import presets

    out = tmp_path / "run"
    assert cli.main(["train-tamn", "--small", "--quiet", "--out", str(out), "--export", str(tmp_path / "w")]) == 0
    summary = json.loads((out / "fit" / "summary.json").read_text())
    assert summary["epochs"] == 20 and np.isfinite(summary["val_mse"])
    assert (out / "fit" / "loss.png").stat().st_size > 1000
    full = flax.serialization.msgpack_restore((out / "fit" / "checkpoint.msgpack").read_bytes())
    assert full["train"][-1] < 0.5 * full["train"][0]  # training lowers the loss
    model = tamn.load_tamn(tmp_path / "w")  # the exported weights load and score poses
    assert tamn.make_tamn_scorer(model)(jnp.eye(4)[None].at[:, :3, 3].set(0.5)).shape == (1, 128)

    # data: a lost chunk is redone, identically, and nothing else
    data_cfg, train_cfg = presets(True)
    c1 = dict(np.load(out / "data" / "chunk_00001.npz"))
    (out / "data" / "chunk_00001.npz").unlink()
    assert tamn.generate_dataset(robot.load_panda(), data_cfg, out / "data", progress=False)["chunks_written"] == 1
    c1b = np.load(out / "data" / "chunk_00001.npz")
    np.testing.assert_array_equal(c1b["pose"], c1["pose"])
    np.testing.assert_array_equal(c1b["scores"], c1["scores"])

    # training: a run cut after 7 epochs resumes from its checkpoint and ends where the uncut run ended
    tamn.train(train_cfg, out / "data", tmp_path / "cut", progress=False, stop_after=7)
    cut = flax.serialization.msgpack_restore((tmp_path / "cut" / "checkpoint.msgpack").read_bytes())
    assert int(cut["epoch"]) == 7
    tamn.train(train_cfg, out / "data", tmp_path / "cut", progress=False)
    cut = flax.serialization.msgpack_restore((tmp_path / "cut" / "checkpoint.msgpack").read_bytes())
    assert int(cut["epoch"]) == 20
    for a, b in zip(jax.tree.leaves(cut["params"]), jax.tree.leaves(full["params"])):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
