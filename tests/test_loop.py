"""End to end on the CPU: `dbpf sweep` of a tiny config with the full DBPF controller really picks."""

import sqlite3

from dbpf_jax.cli import main as dbpf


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
