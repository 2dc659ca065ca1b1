"""The baselines of Table II (SPA, PBVS, LSPPA) on the CPU: each picks from a static bin in the closed loop with
commands inside the Franka limits; SPA's RRT-Connect plans are collision-free against the static scene as C MuJoCo
sees it (its own capsules, mj_geomDistance), and the planners' sphere-model checker agrees with MuJoCo."""

import dataclasses

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from dbpf_jax import collision, loop, robot, scene
from dbpf_jax.baselines import BaselineConfig, make_planner, planning
from dbpf_jax.experiments import Cell
from dbpf_jax.tam import TamConfig, solve_ik


@pytest.fixture(scope="module")
def episodes():
    cfg = dataclasses.replace(loop.LoopConfig.quality("fast"), max_time=8.0)
    return loop.Episodes(Cell(bin="middle", objects=1, arrangement="neat", motion="static", speed=0.0), "cpu", cfg)


@pytest.fixture(scope="module")
def mj_static(episodes):
    """min over (robot capsule, static box) pairs of mj_geomDistance at arm joints q (7,): C MuJoCo's verdict."""
    m = episodes.sc.model
    d = mujoco.MjData(m)
    ids = episodes.sc.ids
    static = [m.geom(n).id for n in scene.STATIC_BOXES]
    rob = [int(g) for g in ids["robot_geoms"]]

    def dist(q) -> float:
        d.qpos[ids["arm_qpos"]] = q
        mujoco.mj_forward(m, d)
        return min(mujoco.mj_geomDistance(m, d, a, b, 0.5, None) for a in rob for b in static)

    return dist


@pytest.mark.parametrize("method", ["spa", "pbvs", "lsppa"])
def test_baseline_picks_from_static_bin(episodes, method):
    panda = episodes.panda
    cmds = []
    res, _ = loop.run_cpu(episodes, method, [0],
                          on_tick=lambda k, s, c, d: cmds.append((np.asarray(c.q[0]), np.asarray(c.qd[0]))))
    assert res[0].success and not res[0].collision, res
    assert 0 < res[0].total_time < 8.0
    q = np.array([c[0] for c in cmds])
    qd = np.array([c[1] for c in cmds])
    tol = 1e-4
    assert np.all(q >= np.asarray(panda.q_min) - tol) and np.all(q <= np.asarray(panda.q_max) + tol)
    assert np.all(np.abs(qd) <= np.asarray(panda.qd_max) + tol)
    acc = np.abs(np.diff(qd, axis=0)) / episodes.dt
    assert np.all(acc <= np.asarray(panda.qdd_max) * (1 + 1e-3) + tol), acc.max(0)


def _static(ep):
    i = ep.info
    return collision.make_cuboids(i["static_centres"], i["static_half"], i["static_rot"])


def _down_pose(p):
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # tool z pointing down
    T[:3, 3] = p
    return jnp.asarray(T, jnp.float32)


def test_spa_plans_are_collision_free_in_mujoco(episodes, mj_static):
    panda = episodes.panda
    planner = make_planner("spa", BaselineConfig(), panda, _static(episodes), episodes.dt)
    home = np.asarray(robot.Q_HOME, float)
    goals = []
    for p in [(-0.25, -0.5, 0.2), (0.0, -0.45, 0.12), (0.25, -0.6, 0.2)]:  # pre-grasp poses over the picking region
        q, ok, _, _ = solve_ik(panda, _down_pose(p), TamConfig(free_yaw=False))
        assert bool(ok)
        goals.append((home, np.asarray(q, float)))
    rng = np.random.default_rng(3)  # and between random valid configurations
    Q = np.clip(home + rng.uniform(-1, 1, (64, 7)) * 0.7 * (planner.checker.q_hi - planner.checker.q_lo) / 2,
                planner.checker.q_lo, planner.checker.q_hi)
    Q = Q[planner.checker.valid(Q)]
    goals += [(Q[0], Q[1]), (Q[2], Q[3])]
    for q0, q1 in goals:
        ok, q, qd, n, _, _ = planner.plan_one(q0, np.zeros(7), np.zeros(7), q1, None)
        assert ok and n > 1
        q, qd = q[:n].astype(float), qd[:n].astype(float)
        np.testing.assert_allclose(q[-1], q1, atol=1e-4)
        assert np.all(np.abs(qd) <= planner.v_max + 1e-4)
        assert np.all(np.abs(np.diff(qd, axis=0)) / episodes.dt <= planner.a_max * 1.01 + 1e-3)
        path = np.concatenate([q0[None], q])
        dense = np.concatenate([a + np.linspace(0, 1, 4, endpoint=False)[:, None] * (b - a)
                                for a, b in zip(path[:-1], path[1:])] + [path[-1:]])
        d = np.array([mj_static(x) for x in dense])
        assert d.min() > 0.0, (d.min(), q0, q1)


def test_checker_is_conservative_against_mujoco(episodes, mj_static):
    """Every configuration C MuJoCo finds touching the table, conveyor or pedestal, the planners' checker rejects."""
    ch = planning.StaticChecker(episodes.panda, _static(episodes))
    rng = np.random.default_rng(0)
    Q = rng.uniform(ch.q_lo, ch.q_hi, (300, 7))
    d_mj = np.array([mj_static(q) for q in Q])
    d_static, _ = ch.distances(Q)
    hit = d_mj < 0
    assert hit.sum() > 10  # the sample does reach the static scene
    assert not np.any(hit & (d_static > ch.margin)), Q[hit & (d_static > ch.margin)]


def test_table2_has_every_row():
    """Table II's built-in config runs the three baselines and DBPF; the report prints a row for each."""
    from dbpf_jax.experiments import load_config
    from dbpf_jax.results import table_markdown

    cfg = load_config("table2")
    assert cfg.methods == ("spa", "pbvs", "lsppa", "dbpf") and len(cfg.cells) == 9
    rows = [dict(cell=c.key, method=m, trial=0, objects=c.objects, motion=c.motion, bin=c.bin,
                 success=int(m == "dbpf"), total_time=5.0 if m == "dbpf" else None, collision=int(m == "spa"))
            for c in cfg.cells for m in cfg.methods]
    md = table_markdown(rows)
    for scene_name in ("Dynamic-to-static", "Fully dynamic", "Disturbed static"):
        for label in ("SPA", "PBVS", "LSPPA", "Ours-Full"):
            assert f"| {scene_name} | {label} |" in md
    assert "| Fully dynamic | SPA | 0% | - | 100% |" in md
