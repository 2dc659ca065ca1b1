"""The pose selection metric M (Eq. 4): weights, reachability, consistency, masking, jit/vmap."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dbpf_jax import tam, tamn
from dbpf_jax.poses import Candidates, pose_distance, suction_pose
from dbpf_jax.select import SelectConfig, lookup, select_pose

UP = np.array([0.0, 0.0, 1.0])


def T_tool(p, z=(0.0, 0.0, -1.0)):
    return suction_pose(jnp.asarray(p, jnp.float32), -jnp.asarray(z, jnp.float32))


def cands(pos, score, valid=None, normal=None):
    pos = jnp.asarray(pos, jnp.float32)
    n = pos.shape[0]
    normal = jnp.tile(jnp.asarray(UP, jnp.float32), (n, 1)) if normal is None else jnp.asarray(normal, jnp.float32)
    valid = jnp.ones(n, bool) if valid is None else jnp.asarray(valid)
    return Candidates(position=pos, normal=normal, score=jnp.asarray(score, jnp.float32), valid=valid)


def const_scorer(T):  # every pose reachable, the same score in every direction
    return jnp.full(T.shape[:-2] + (128,), 0.5)


@functools.lru_cache(maxsize=None)
def jitted(scorer):  # one compiled program per scorer: weights are arguments
    return jax.jit(lambda prm, c, T_t, T_p, h, v, a: select_pose(prm, scorer, c, T_t, T_p, h, v, a))


def call(cfg, scorer, c, T_t, T_prev=None, has_prev=False, v_bin=(0.08, 0.0, 0.0), alpha_v=0.05):
    T_prev = jnp.eye(4) if T_prev is None else T_prev
    f = jitted(scorer)
    return f(cfg.params(), c, T_t, T_prev, jnp.asarray(has_prev), jnp.asarray(v_bin, jnp.float32),
             jnp.asarray(alpha_v, jnp.float32))


ONLY_U = SelectConfig(w_access=0.0, w_tam=0.0, w_consistency=0.0, w_height=0.0, w_suction=1.0)


def test_only_suction_weight_picks_the_best_scored_valid_candidate():
    rng = np.random.default_rng(0)
    pos = np.c_[rng.uniform(0.4, 0.6, 16), rng.uniform(-0.2, 0.2, 16), rng.uniform(0.05, 0.15, 16)]
    U = rng.uniform(0, 1, 16)
    valid = np.ones(16, bool)
    valid[np.argmax(U)] = False  # the best one is padding: it must not win
    sel = call(ONLY_U, const_scorer, cands(pos, U, valid), T_tool((0.45, 0.0, 0.4)))
    assert bool(sel.found) and int(sel.index) == int(np.argmax(np.where(valid, U, -1)))
    np.testing.assert_allclose(sel.T_opt[:3, 3], pos[int(sel.index)], atol=1e-6)
    np.testing.assert_allclose(sel.M[valid], U[valid], atol=1e-6)


@pytest.fixture(scope="module")
def scorers(panda):
    return {"tamn": tamn.make_tamn_scorer(tamn.load_tamn()), "exact": tam.make_exact_scorer(panda)}


@pytest.mark.parametrize("which", ["tamn", "exact"])
def test_unreachable_candidate_never_wins(scorers, which):
    scorer = scorers[which]
    # candidate 0 is far out of reach but best on every other term (suction score, height, consistency)
    pos = np.array([[1.5, 0.0, 0.4], [0.5, 0.1, 0.1], [0.55, -0.1, 0.12]])
    U = np.array([1.0, 0.3, 0.2])
    T_prev = T_tool(pos[0])
    for cfg in (SelectConfig(), dataclasses.replace(SelectConfig(), w_access=0.0, w_tam=0.0)):
        sel = call(cfg, scorer, cands(pos, U), T_tool((0.45, 0.0, 0.4)), T_prev, True)
        assert bool(sel.found) and int(sel.index) != 0
        assert not bool(sel.usable[0]) and float(sel.T_goal[0]) == pytest.approx(-1.0)
    # the gate is an array too: switched off (the no-TAM ablation) the unreachable one wins on U alone
    sel = call(dataclasses.replace(ONLY_U, gate_unreachable=False), scorer, cands(pos, U), T_tool((0.45, 0, 0.4)))
    assert int(sel.index) == 0


def test_consistency_breaks_a_tie_toward_the_previous_target():
    pos = np.array([[0.5, -0.1, 0.1], [0.5, 0.1, 0.1]])  # symmetric about p_t: every other term ties
    c = cands(pos, [0.7, 0.7])
    T_t = T_tool((0.5, 0.0, 0.4))
    for k in (0, 1):
        sel = call(SelectConfig(), const_scorer, c, T_t, T_tool(pos[k] + [0.0, 0.0, 0.01]), True)
        assert int(sel.index) == k
        pd = float(pose_distance(sel.T_opt, T_tool(pos[k] + [0.0, 0.0, 0.01])))
        # the consistency term is w3 / max(pd, pd_floor), computed here independently
        other = 1 - k
        pd_o = float(pose_distance(T_tool(pos[other]), T_tool(pos[k] + [0.0, 0.0, 0.01])))
        w3 = SelectConfig().w_consistency
        np.testing.assert_allclose(float(sel.M[k] - sel.M[other]), w3 / max(pd, 0.02) - w3 / pd_o, rtol=1e-4)


def test_suction_gate_drops_a_held_target_that_cannot_seal():
    """The agent's consistency weight (0.15 / pd_floor = 7.5) holds the previous target even with U = 0 against a
    sealable one (U = 0.9); SelectConfig.u_min excludes it, and with every candidate below it nothing is found."""
    pos = np.array([[0.5, -0.1, 0.1], [0.5, 0.1, 0.1]])
    T_t, T_prev = T_tool((0.5, 0.0, 0.4)), T_tool(pos[0])
    held = SelectConfig(w_consistency=0.15)
    assert int(call(held, const_scorer, cands(pos, [0.0, 0.9]), T_t, T_prev, True).index) == 0
    gated = dataclasses.replace(held, u_min=0.1)
    sel = call(gated, const_scorer, cands(pos, [0.0, 0.9]), T_t, T_prev, True)
    assert int(sel.index) == 1 and not bool(sel.usable[0]) and bool(sel.found)
    sel = call(gated, const_scorer, cands(pos, [0.05, 0.09]), T_t, T_prev, True)
    assert not bool(sel.found)
    with pytest.raises(ValueError, match="u_min"):
        SelectConfig(u_min=1.5)


def test_terms_against_numpy():
    """T_access and T_goal come from the scorer's rows in the Eq. 4 / Eq. 10 directions; Z is normalised by the
    mean height of the valid candidates."""
    dirs = np.asarray(tam.directions(), np.float64)
    a = np.array([0.3, -0.5, 0.8])

    def lin_scorer(T):  # score of direction k depends on the pose's x position and on n_k
        return 0.5 + 0.1 * T[..., 0, 3][..., None] * jnp.asarray(dirs @ a, jnp.float32)

    pos = np.array([[0.5, -0.1, 0.1], [0.6, 0.2, 0.2], [0.4, 0.0, 0.3]])
    normal = np.array([[0.0, 0.0, 1.0], [0.3, 0.0, 0.95], [0.0, -0.2, 0.98]])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    valid = np.array([True, True, False])
    cfg = SelectConfig(w_access=0.3, w_tam=0.7, w_consistency=0.0, w_height=0.2, w_suction=0.5)
    p_t = np.array([0.45, 0.0, 0.45])
    v_bin, alpha_v = np.array([0.08, 0.02, 0.0]), 0.05
    sel = call(cfg, lin_scorer, cands(pos, [0.2, 0.9, 1.0], valid, normal), T_tool(p_t), v_bin=v_bin, alpha_v=alpha_v)

    def interp(x, n):
        n = n / np.linalg.norm(n)
        w = np.exp(cfg.kappa * dirs @ n)
        w /= w.sum()
        return w @ (0.5 + 0.1 * x * dirs @ a)

    for i in range(2):
        t_acc = interp(p_t[0], pos[i] - p_t)
        t_goal = interp(pos[i, 0], v_bin + alpha_v * -normal[i])  # N_z(s) = -normal
        h = pos[i, 2] / pos[valid, 2].mean()
        expect = 0.3 * t_acc + 0.7 * t_goal + 0.2 * h + 0.5 * [0.2, 0.9][i]
        np.testing.assert_allclose(float(sel.T_access[i]), t_acc, rtol=1e-4)
        np.testing.assert_allclose(float(sel.T_goal[i]), t_goal, rtol=1e-4)
        np.testing.assert_allclose(float(sel.M[i]), expect, rtol=1e-4)
        np.testing.assert_allclose(float(sel.M_tam[i]), 0.3 * t_acc + 0.7 * t_goal, rtol=1e-4)
    assert not bool(sel.usable[2]) and int(sel.index) in (0, 1)
    np.testing.assert_allclose(float(sel.M_tam_opt), float(sel.M_tam[int(sel.index)]))


def test_lookup_recovers_grid_directions():
    dirs = tam.directions()
    scores = jnp.arange(128, dtype=jnp.float32)
    np.testing.assert_allclose(lookup(scores, dirs[jnp.array([3, 77])], jnp.asarray(2000.0)), [3.0, 77.0], atol=1e-3)


def test_all_invalid_and_nan_candidates_are_handled():
    pos = np.array([[0.5, 0.0, 0.1], [np.nan, 0.0, 0.1]])
    T_t = T_tool((0.45, 0.0, 0.4))
    sel = call(SelectConfig(), const_scorer, cands(pos, [0.9, 1.0], [False, True]), T_t)
    assert not bool(sel.found)
    for leaf in jax.tree.leaves(sel):
        assert np.isfinite(np.asarray(leaf, np.float64)).all()
    np.testing.assert_allclose(sel.T_opt, T_t)
    sel = call(SelectConfig(), const_scorer, cands(pos, [0.9, 1.0], [True, True]), T_t)
    assert bool(sel.found) and int(sel.index) == 0  # the NaN row is masked, the finite one wins


def test_vmap_over_episodes_and_weights_do_not_recompile():
    E, N = 4, 8
    rng = np.random.default_rng(3)
    pos = np.stack([rng.uniform(0.4, 0.6, (E, N)), rng.uniform(-0.2, 0.2, (E, N)), rng.uniform(0.05, 0.2, (E, N))], -1)
    U = rng.uniform(0, 1, (E, N))
    c = jax.vmap(lambda p, u: cands(p, u))(jnp.asarray(pos), jnp.asarray(U))
    T_t = jnp.tile(T_tool((0.45, 0.0, 0.4))[None], (E, 1, 1))
    f = jax.jit(jax.vmap(lambda prm, c, T: select_pose(prm, const_scorer, c, T, jnp.eye(4), False,
                                                        jnp.zeros(3), 0.05), in_axes=(None, 0, 0)))
    idx_u = f(ONLY_U.params(), c, T_t).index
    np.testing.assert_array_equal(idx_u, U.argmax(1))
    only_z = SelectConfig(w_access=0.0, w_tam=0.0, w_consistency=0.0, w_height=1.0, w_suction=0.0)
    np.testing.assert_array_equal(f(only_z.params(), c, T_t).index, pos[..., 2].argmax(1))
    f(SelectConfig().params(), c, T_t)
    assert f._cache_size() == 1


def test_wrong_shapes_are_reported_by_field_name():
    c = cands(np.zeros((3, 3)), np.zeros(3))
    with pytest.raises(ValueError, match="cands.score"):
        select_pose(SelectConfig().params(), const_scorer, c.replace(score=jnp.zeros(4)), jnp.eye(4), jnp.eye(4),
                    False, jnp.zeros(3), 0.05)
    with pytest.raises(ValueError, match="v_bin"):
        select_pose(SelectConfig().params(), const_scorer, c, jnp.eye(4), jnp.eye(4), False, jnp.zeros(2), 0.05)


def test_yaw_options_turn_a_candidate_the_wrist_test_refuses_and_leave_accepted_ones_as_they_are():
    # The wrist test accepts a pose only when its tool x axis points along world -y (closed form: the candidate
    # below a tool whose x is world +x needs the +90 deg turn about its approach axis, which points down).
    def pose_ok(S):
        return S[:, 1, 0] < -0.99

    pos = np.array([[0.5, 0.0, 0.1], [0.5, 0.1, 0.1]])
    c = cands(pos, [0.9, 0.5])
    T_t = T_tool((0.45, 0.0, 0.4))  # x axis world +x, approach axis -z
    run = lambda y, ok: select_pose(ONLY_U.params(), const_scorer, c, T_t, jnp.eye(4), False,  # noqa: E731
                                    jnp.zeros(3), 0.05, pose_ok=ok, yaw_options=y)
    assert not bool(run(1, pose_ok).found)  # no turn: both refused
    sel = run(4, pose_ok)
    assert bool(sel.found) and int(sel.index) == 0 and bool(sel.usable.all())
    R = np.asarray(sel.T_opt[:3, :3])
    # a turn of theta about the tool z (world -z) maps x = +x to (cos theta, -sin theta, 0): -y is theta = +90 deg
    np.testing.assert_allclose(R[:, 0], [0.0, -1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(R[:, 2], [0.0, 0.0, -1.0], atol=1e-6)  # the approach axis is kept
    np.testing.assert_allclose(sel.T_opt[:3, 3], pos[0], atol=1e-6)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-6)
    # every turn but 0 accepted: the smallest, +90 deg, is taken
    sel = run(4, lambda S: S[:, 0, 0] < 0.5)
    np.testing.assert_allclose(sel.T_opt[:3, 0], [0.0, -1.0, 0.0], atol=1e-6)
    # with every turn accepted, turn 0 is taken: the same pose as without the search
    everyone = lambda S: jnp.ones(S.shape[0], bool)  # noqa: E731
    np.testing.assert_array_equal(run(4, everyone).T_opt, run(1, everyone).T_opt)
    # no turn accepted: invalid, as without the search
    assert not bool(run(4, lambda S: jnp.zeros(S.shape[0], bool)).found)


def test_yaw_turn_angles_are_ordered_by_the_turn_they_ask():
    from dbpf_jax.select import yaw_turn_angles

    np.testing.assert_allclose(np.degrees(yaw_turn_angles(4)), [0.0, 90.0, -90.0, 180.0], atol=1e-9)
    np.testing.assert_allclose(np.degrees(yaw_turn_angles(1)), [0.0])
    with pytest.raises(ValueError, match="yaw_options"):
        yaw_turn_angles(0)
