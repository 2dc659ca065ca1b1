"""End to end on the CPU: `dbpf sweep` of a tiny config with the full DBPF controller really picks."""

import dataclasses
import sqlite3
import types

import jax
import numpy as np

from dbpf_jax import loop
from dbpf_jax.cli import main as dbpf
from dbpf_jax.experiments import Cell


def test_tiny_sweep_really_picks(tmp_path):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text('[scenario]\nbin = "middle"\nobjects = 1\narrangement = "neat"\nmotion = "constant"\n'
                   'speed = 0.06\n[method]\nname = "dbpf"\n[run]\ntrials = 2\nseed = 0\n')
    db = tmp_path / "r.sqlite"
    assert dbpf(["sweep", str(cfg), "--db", str(db), "--backend", "cpu", "--quality", "fast", "--no-progress"]) == 0
    rows = sqlite3.connect(db).execute("SELECT success, total_time, collision, failure FROM trials").fetchall()
    assert len(rows) == 2
    # the task model's counters: a pick needs a Track decision first; at most one decision a depth frame (10 Hz
    # over the 20 s episode); the latched collision flag agrees with the smallest distance seen
    task_rows = sqlite3.connect(db).execute(
        "SELECT success, n_track, n_surpass, n_retry, min_env_dist, collision FROM trials").fetchall()
    from dbpf_jax.sim import EnvConfig

    for success, n_track, n_surpass, n_retry, d_min, collision in task_rows:
        assert min(n_track, n_surpass, n_retry) >= 0 and n_track + n_surpass <= 201, task_rows
        assert n_track >= 1 if success else True, task_rows
        assert bool(collision) == (d_min < -EnvConfig().collision_tol), task_rows
    assert sum(r[0] for r in rows) >= 1, rows  # at least one object lifted clear of the rim and held
    assert all(r[2] == 0 for r in rows), rows  # and no collision with bin, conveyor or table
    for success, tt, _, failure in rows:
        assert (tt is not None and 0 < tt < 20) if success else failure
    # a second run resumes: nothing left to do
    assert dbpf(["sweep", str(cfg), "--db", str(db), "--backend", "cpu", "--quality", "fast", "--no-progress"]) == 0
    assert sqlite3.connect(db).execute("SELECT COUNT(*) FROM trials").fetchone()[0] == 2


def test_an_episode_done_stays_as_it_ended_whatever_its_batch_mates_do():
    """Two episodes in one C MuJoCo batch, the controller one episode a group: once the first is done (its pick
    held), it is no longer stepped, sensed or controlled while the other runs on -- its physics and metrics stay
    as they were at its done tick (bit for bit) and its controller group is skipped (its command comes back
    zero). Its TrialResult (TT, collision, min_env_dist, the task counters) is the same, bit for bit, beside a
    batch mate that ends 29 ticks later: the record ends at its own done tick."""
    import dataclasses

    import numpy as np

    from dbpf_jax import loop
    from dbpf_jax.experiments import Cell

    cfg = dataclasses.replace(loop.LoopConfig.quality("fast"), controller_group=1, max_time=12.0)
    ep = loop.Episodes(Cell(bin="middle", objects=1, arrangement="neat", motion="constant", speed=0.1), "cpu", cfg)

    def run(seeds):
        ticks = []

        def on_tick(k, state, cmd, depth):
            m = state.tick.metrics
            ticks.append(dict(qpos=np.stack([d.qpos.copy() for d in state.datas]), cmd_q=np.asarray(cmd.q).copy(),
                              done=np.asarray(m.success) | np.asarray(m.unstable),
                              metrics=[np.asarray(x).copy() for x in (m.success, m.t_lift, m.collision,
                                                                      m.min_env_dist)]))

        res, _ = loop.run_cpu(ep, "dbpf", seeds, on_tick=on_tick)
        return res, ticks, [next((k for k, t in enumerate(ticks) if t["done"][i]), None) for i in range(2)]

    res, ticks, done_at = run([5, 3])  # done at ticks 337 and 347 on this CPU
    assert all(r.success for r in res) and done_at[0] < done_at[1], (res, done_at)
    ka = done_at[0]
    for t in ticks[ka + 1:]:
        assert np.array_equal(t["qpos"][0], ticks[ka]["qpos"][0])
        assert all(np.array_equal(x[0], y[0]) for x, y in zip(t["metrics"], ticks[ka]["metrics"]))
        assert np.all(t["cmd_q"][0] == 0.0)  # its group was skipped
    assert not np.array_equal(ticks[-1]["qpos"][1], ticks[ka]["qpos"][1])  # the other ran on
    res2, _, done2 = run([5, 4])  # the other done at 376: the batch runs 29 ticks longer
    assert done2[0] == ka and done2[1] > done_at[1], (done2, done_at)
    assert res2[0] == res[0], (res2[0], res[0])


def test_log_to_stderr_prints_each_line_once(capsys):
    """loop.log_to_stderr: dbpf_jax's INFO lines reach stderr once, however often it is called (a sweep and a
    benchmark in one process both call it)."""
    import logging

    from dbpf_jax import loop

    root = logging.getLogger("dbpf_jax")
    before = list(root.handlers), root.level, root.propagate
    try:  # a handler an earlier test's sweep installed writes to that test's stderr: start without it
        root.handlers[:] = [h for h in root.handlers if not getattr(h, "_dbpf_stderr", False)]
        loop.log_to_stderr()
        loop.log_to_stderr()
        logging.getLogger("dbpf_jax.loop_mjx").info("chunk program compiled in %.1f s", 1.5)
        err = capsys.readouterr().err
    finally:
        root.handlers[:] = before[0]
        root.setLevel(before[1])
        root.propagate = before[2]
    assert err.count("dbpf_jax.loop_mjx: chunk program compiled in 1.5 s") == 1


def test_episode_keys_are_prngkeys_of_the_seeds():
    """loop.episode_keys makes all keys in one call; each is jax.random.PRNGKey of its seed, inside the sweep's
    seed range [0, 2^31) and outside it (negative and wider seeds go one PRNGKey call each)."""
    for seeds in ([0, 1, 7, 2**31 - 1, 123456789], [5, -3, 2**31 + 5]):
        ref = np.stack([np.asarray(jax.random.PRNGKey(s)) for s in seeds])
        got = loop.episode_keys(seeds)
        assert got.dtype == ref.dtype and np.array_equal(np.asarray(got), ref)


def test_episode_args_gathered_as_built_one_by_one():
    """loop_mjx.episode_args builds each distinct method and motion once and gathers them; the rows equal
    task.Ablation.for_method and loop.motion_arrays of each episode, stacked, in order, padded with the last."""
    from dbpf_jax import loop_mjx, task

    cells = [Cell("middle", 1, "cluttered", m, s) for m, s in
             [("constant", 0.08), ("varying", (0.05, 0.15)), ("constant", 0.08), ("static", 0.0)]]
    methods = ["dbpf", "dbpf-no-vm", "dbpf-no-tam", "dbpf"]
    ep = types.SimpleNamespace(cell=cells[0])
    abl, (motion, speed) = loop_mjx.episode_args(ep, methods, cells, 6)
    pad = lambda xs: xs + [xs[-1]] * 2  # noqa: E731
    for f in dataclasses.fields(task.Ablation):
        ref = np.stack([np.asarray(getattr(task.Ablation.for_method(m), f.name)) for m in pad(methods)])
        assert np.array_equal(np.asarray(getattr(abl, f.name)), ref), f.name
    ref = [loop.motion_arrays(c) for c in pad(cells)]
    assert np.array_equal(np.asarray(motion), np.stack([np.asarray(r[0]) for r in ref]))
    assert np.array_equal(np.asarray(speed), np.stack([np.asarray(r[1]) for r in ref]))
