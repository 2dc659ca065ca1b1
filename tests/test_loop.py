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
    assert sum(r[0] for r in rows) >= 1, rows  # at least one object lifted clear of the rim and held
    assert all(r[2] == 0 for r in rows), rows  # and no collision with bin, conveyor or table
    for success, tt, _, failure in rows:
        assert (tt is not None and 0 < tt < 20) if success else failure
    # a second run resumes: nothing left to do
    assert dbpf(["sweep", str(cfg), "--db", str(db), "--backend", "cpu", "--quality", "fast", "--no-progress"]) == 0
    assert sqlite3.connect(db).execute("SELECT COUNT(*) FROM trials").fetchone()[0] == 2
