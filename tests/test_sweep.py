"""The sweep driver resumes an interrupted sweep without redoing or losing trials."""

import pytest

from dbpf_jax.experiments import parse_config
from dbpf_jax.results import ResultStore, code_version, source_digest
from dbpf_jax.sweep import TrialResult, run_sweep


class Recorder:
    def __init__(self, fail_after=None):
        self.calls = []
        self.fail_after = fail_after

    def __call__(self, cells, methods, seeds):
        if self.fail_after is not None and len(self.calls) >= self.fail_after:
            raise KeyboardInterrupt
        assert len({c.key for c in cells}) == 1 and len(set(methods)) == 1  # default group: one cell and method
        self.calls.append((cells[0].key, methods[0], tuple(seeds)))
        return [TrialResult(success=s % 2 == 0, total_time=float(s % 7), collision=False, failure="",
                            picked_object=0) for s in seeds]


def test_interrupted_sweep_resumes(tmp_path):
    cfg = parse_config({"scenario": {"objects": [1, 5]}, "method": {"name": ["dbpf", "dbpf-no-rs"]},
                        "run": {"trials": 5}})
    db = str(tmp_path / "r.sqlite")
    first = Recorder(fail_after=3)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(cfg, db, first, batch=2, backend="test", device="cpu", progress=False)
    with ResultStore(db) as s:
        assert len(s.rows(cfg.name)) == 5  # batches of 2, 2 and 1 (one cell and method) landed before it
    second = Recorder()
    out = run_sweep(cfg, db, second, batch=2, backend="test", device="cpu", progress=False)
    assert out["ran"] == 20 - 5 and out["skipped"] == 5
    with ResultStore(db) as s:
        rows = s.rows(cfg.name)
    assert len(rows) == 20 and len({(r["cell"], r["method"], r["trial"]) for r in rows}) == 20
    seen = {x for c in first.calls + second.calls for x in [(c[0], c[1], s) for s in c[2]]}
    assert len(seen) == 20  # no trial ran twice
    # paired seeds: both methods see the same seeds for the same cell and trial
    by = {(r["cell"], r["trial"], r["method"]): r["seed"] for r in rows}
    assert all(by[(c, t, "dbpf")] == by[(c, t, "dbpf-no-rs")] for c, t, m in by)


def test_max_trials_runs_a_prefix_and_the_rest_follows(tmp_path):
    cfg = parse_config({"scenario": {"objects": [1, 5]}, "method": {"name": ["dbpf"]}, "run": {"trials": 4}})
    db = str(tmp_path / "r.sqlite")
    first = Recorder()
    assert run_sweep(cfg, db, first, batch=4, backend="test", device="cpu", progress=False, max_trials=4)["ran"] == 4
    assert len(first.calls) == 1  # one whole batch, the first cell's
    grouped = Recorder()
    grouped.controller_group = 2  # how the runner runs its controller: in the run's note, beside the batch
    grouped.arrangements_apart = True  # and how it batched the cells (make_batch_runner's share_arrangements)
    grouped.deterministic = "run_to_run"  # and sim.make_deterministic's mode (dbpf sweep --deterministic)
    out = run_sweep(cfg, db, grouped, batch=4, backend="test", device="cpu", progress=False)
    assert (out["ran"], out["skipped"]) == (4, 4)
    with ResultStore(db) as s:
        notes = [r["note"] for r in s.runs()]
    assert "controller_group" not in notes[0] and notes[1].endswith(
        ", controller_group 2, arrangements apart, deterministic run_to_run")


def test_sweep_cli_names_a_bad_filter():
    from dbpf_jax.cli import main as dbpf

    with pytest.raises(SystemExit, match=r"--objects: allowed a comma-separated subset of \[1, 5, 11\]"):
        dbpf(["sweep", "table2", "--db", "unused.sqlite", "--objects", "7"])
    with pytest.raises(SystemExit, match=r"--bins: allowed a comma-separated subset of \['large', 'middle', 'small'\]"):
        dbpf(["sweep", "table3", "--db", "unused.sqlite", "--bins", "huge"])
    with pytest.raises(SystemExit, match=r"--arrangements: allowed a comma-separated subset of \['cluttered', 'n"):
        dbpf(["sweep", "table3", "--db", "unused.sqlite", "--arrangements", "tidy"])
    with pytest.raises(SystemExit, match="--max-trials"):
        dbpf(["sweep", "table2", "--db", "unused.sqlite", "--max-trials", "0"])
    with pytest.raises(SystemExit, match="--shard: allowed I/N"):
        dbpf(["sweep", "table2", "--db", "unused.sqlite", "--shard", "2/2"])
    with pytest.raises(SystemExit, match="--controller-group: allowed an integer >= 1; got 0"):
        dbpf(["sweep", "table2", "--db", "unused.sqlite", "--controller-group", "0"])


def test_bins_and_objects_filters_keep_only_those_cells():
    from dbpf_jax.commands.sweep import _only
    from dbpf_jax.experiments import builtin_configs, load_config

    t3 = load_config(builtin_configs()["table3"])
    large = _only(t3, "bin", "large", str, flag="--bins")
    assert len(large.cells) == 8 and {c.bin for c in large.cells} == {"large"}
    assert [c for c in t3.cells if c.bin == "large"] == list(large.cells)  # same cells, same order (same seeds)
    neat_small = _only(_only(t3, "bin", "small", str), "arrangement", "neat", str)
    assert [c for c in t3.cells if (c.bin, c.arrangement) == ("small", "neat")] == list(neat_small.cells)
    assert len(neat_small.cells) == 4
    t2 = load_config(builtin_configs()["table2"])
    assert {c.objects for c in _only(t2, "objects", "1,11", int).cells} == {1, 11}


def test_shards_split_the_grid_without_overlap(tmp_path):
    cfg = parse_config({"scenario": {"objects": [1, 5, 11]}, "method": {"name": ["dbpf", "dbpf-no-rs"]},
                        "run": {"trials": 3}})
    db = str(tmp_path / "r.sqlite")
    import threading

    recs = [Recorder() for _ in range(3)]
    workers = [threading.Thread(target=run_sweep, args=(cfg, db, rec, 8, "test", "cpu"),
                                kwargs=dict(progress=False, shard=(i, 3))) for i, rec in enumerate(recs)]
    for w in workers:  # at the same time, on one database
        w.start()
    for w in workers:
        w.join()
    groups = [{(c[0], c[1]) for c in rec.calls} for rec in recs]
    assert [len(g) for g in groups] == [2, 2, 2] and len(set().union(*groups)) == 6  # 6 (cell, method) groups
    with ResultStore(db) as s:
        assert len(s.rows(cfg.name)) == 18
    with pytest.raises(ValueError, match="shard"):
        run_sweep(cfg, db, Recorder(), batch=8, backend="test", device="cpu", progress=False, shard=(3, 3))


class WithSettings(Recorder):
    def __init__(self, settings):
        super().__init__()
        self.settings = settings


def test_a_resumed_sweep_with_other_settings_is_refused(tmp_path):
    """The runner's settings go into the run's row; a run that would add trials of other settings to the same sweep
    is refused with the differing fields named, unless allowed; the same settings resume as before."""
    cfg = parse_config({"scenario": {"objects": [1]}, "method": {"name": ["dbpf"]}, "run": {"trials": 4}})
    db = str(tmp_path / "r.sqlite")
    a = {"agent": {"task": {"shift_needs_loss": True, "m_min": 0.3}}, "n_layouts": 8}
    b = {"agent": {"task": {"shift_needs_loss": False, "m_min": 0.3}}, "n_layouts": 8}
    run_sweep(cfg, db, WithSettings(a), batch=2, backend="test", device="cpu", progress=False, max_trials=2)
    with ResultStore(db) as s:
        assert s.last_settings(cfg.name) == a
    changed = r"\(agent\.task\.shift_needs_loss: True -> False\); allowed: the same settings"
    with pytest.raises(ValueError, match=changed):
        run_sweep(cfg, db, WithSettings(b), batch=2, backend="test", device="cpu", progress=False)
    with ResultStore(db) as s:
        assert len(s.rows(cfg.name)) == 2  # nothing was added
    assert run_sweep(cfg, db, WithSettings(a), batch=2, backend="test", device="cpu", progress=False,
                     max_trials=1)["ran"] == 1
    out = run_sweep(cfg, db, WithSettings(b), batch=2, backend="test", device="cpu", progress=False,
                    allow_changed_settings=True)
    assert out["ran"] == 1
    with ResultStore(db) as s:
        assert s.last_settings(cfg.name) == b  # the mixed run records its own settings
        assert s.last_settings("another sweep") is None


def test_a_field_added_at_its_neutral_value_resumes_a_sweep_recorded_without_it(tmp_path):
    """Settings recorded before a field existed read it at the runner's `settings_absent` value: the same program
    resumes without --allow-changed-settings, another value of the new field is refused by name. The committed
    Table III database of 2026-12-20 (recorded before env_weight and env_brake) against today's full-quality
    runner: no difference."""
    import dataclasses
    import pathlib
    import shutil

    from dbpf_jax.agent import ADDED_NEUTRAL, DBPFConfig
    from dbpf_jax.experiments import builtin_configs, load_config
    from dbpf_jax.loop import make_batch_runner
    from dbpf_jax.results import settings_diff

    cfg = parse_config({"scenario": {"objects": [1]}, "method": {"name": ["dbpf"]}, "run": {"trials": 3}})
    db = str(tmp_path / "r.sqlite")
    old = {"agent": {"eps_env": 0.02}, "n_layouts": 8}
    run_sweep(cfg, db, WithSettings(old), batch=1, backend="test", device="cpu", progress=False, max_trials=1)
    neutral, braked = ({"agent": {"eps_env": 0.02, "env_brake": v}, "n_layouts": 8} for v in (None, 0.1))
    with pytest.raises(ValueError, match=r"agent\.env_brake: '\(absent\)' -> 0\.1"):
        run_sweep(cfg, db, WithSettings(braked), batch=1, backend="test", device="cpu", progress=False)
    runner = WithSettings(neutral)
    with pytest.raises(ValueError, match=r"agent\.env_brake: '\(absent\)' -> None"):
        run_sweep(cfg, db, runner, batch=1, backend="test", device="cpu", progress=False)  # no settings_absent
    runner.settings_absent = {"agent.env_brake": None}
    assert run_sweep(cfg, db, runner, batch=1, backend="test", device="cpu", progress=False, max_trials=1)["ran"] == 1
    braked_runner = WithSettings(braked)
    braked_runner.settings_absent = runner.settings_absent
    with pytest.raises(ValueError, match=r"agent\.env_brake: None -> 0\.1"):  # the last run recorded None
        run_sweep(cfg, db, braked_runner, batch=1, backend="test", device="cpu", progress=False)
    assert settings_diff({"a": 1}, {"a": 1, "b": 2}, absent_as={"b": 2}) == []
    assert settings_diff({"a": 1, "b": 3}, {"a": 1}, absent_as={"b": 2}) == ["b: 3 -> 2"]

    committed = pathlib.Path(__file__).parents[1] / "benchmarks/results/gpu/table3_v3_warp_h200_h100.sqlite"
    shutil.copy(committed, tmp_path / "t3.sqlite")  # read a copy: the committed file stays as it is
    with ResultStore(tmp_path / "t3.sqlite") as s:
        recorded = s.last_settings("table3")
    assert "env_brake" not in recorded["agent"] and "env_weight" not in recorded["agent"]
    now = make_batch_runner(load_config(builtin_configs()["table3"]), backend="cpu", quality="full",
                            mjx_impl="warp")[0]
    assert settings_diff(recorded, now.settings) == ["agent.env_brake: '(absent)' -> None",
                                                     "agent.env_weight: '(absent)' -> 5000.0"]
    assert settings_diff(recorded, now.settings, absent_as=now.settings_absent) == []
    assert set(ADDED_NEUTRAL) <= {f.name for f in dataclasses.fields(DBPFConfig)}  # no stale or misspelt name


def test_a_database_from_before_the_settings_and_code_columns_resumes_and_gains_them(tmp_path):
    import sqlite3

    from dbpf_jax.results import SCHEMA

    cfg = parse_config({"scenario": {"objects": [1]}, "method": {"name": ["dbpf"]}, "run": {"trials": 3}})
    db = tmp_path / "old.sqlite"
    con = sqlite3.connect(db)
    con.executescript(SCHEMA.replace("    note TEXT,\n    settings TEXT,\n    code TEXT\n", "    note TEXT\n"))
    con.execute("INSERT INTO runs VALUES ('x', 0, 1, 1, 1, 'test', 'cpu', 1, 0, '')")
    con.commit()
    con.close()
    assert not {"settings", "code"} & {r[1] for r in sqlite3.connect(db).execute("PRAGMA table_info(runs)")}
    with ResultStore(db) as s:
        assert s.last_settings(cfg.name) is None
    assert run_sweep(cfg, str(db), WithSettings({"k": 1}), batch=3, backend="test", device="cpu",
                     progress=False)["ran"] == 3
    with ResultStore(db) as s:
        assert s.last_settings(cfg.name) == {"k": 1} and len(s.runs()) == 2
        old, new = s.runs()
        assert old["code"] is None and new["code"] == code_version()


def test_the_batch_runner_carries_its_settings():
    """make_batch_runner's settings are the loop config's, JSON round-tripped, without the MJX implementation (the
    trials' back end column records it) and the controller group: so a changed default of the task model shows up
    by name, and a database resumes under another group or batch."""
    import dataclasses

    from dbpf_jax.experiments import builtin_configs, load_config
    from dbpf_jax.loop import LoopConfig, make_batch_runner
    from dbpf_jax.results import settings_diff

    cfg = load_config(builtin_configs()["table1"])
    run = make_batch_runner(cfg, backend="cpu", quality="fast", mjx_impl="warp", controller_group=64)[0]
    assert "mjx_impl" not in run.settings and "controller_group" not in run.settings  # how, not what, is run
    assert run.settings == make_batch_runner(cfg, backend="cpu", quality="fast")[0].settings
    assert run.settings["agent"]["task"]["shift_needs_loss"] == LoopConfig.quality("fast").agent.task.shift_needs_loss
    assert run.settings["n_layouts"] == 2
    full = make_batch_runner(cfg, backend="cpu", quality="full")[0].settings
    assert "n_layouts: 8 -> 2" in settings_diff(full, run.settings)
    assert settings_diff(full, full) == []
    other = dataclasses.replace(LoopConfig(), n_layouts=3)
    assert settings_diff(full, {**full, "n_layouts": other.n_layouts}) == ["n_layouts: 8 -> 3"]


def test_sweep_cli_refuses_other_settings_before_running_a_trial(tmp_path):
    from dbpf_jax.cli import main as dbpf

    db = str(tmp_path / "r.sqlite")
    with ResultStore(db) as s:
        s.log_run("table1", 0.0, 1, "cpu", "cpu", 1, None, settings={"n_layouts": 99})
    with pytest.raises(SystemExit, match=r"settings: .*n_layouts: 99 -> 2.*--allow-changed-settings"):
        dbpf(["sweep", "table1", "--db", db, "--backend", "cpu", "--quality", "fast", "--trials", "1",
              "--no-progress"])
    with ResultStore(db) as s:
        assert s.rows("table1") == [] and len(s.runs()) == 1  # refused before any trial ran or was logged


KILLED_RUN = """
import sys, time
from dbpf_jax.experiments import parse_config
from dbpf_jax.sweep import TrialResult, run_sweep

class Runner:
    settings = {"agent": {"task": {"shift_needs_loss": True}}}
    calls = 0

    def __call__(self, cells, methods, seeds):
        Runner.calls += 1
        if Runner.calls == 2:
            print("second batch", flush=True)
            time.sleep(600)  # killed here, after the first batch was stored
        return [TrialResult(success=True, total_time=1.0, collision=False, failure="", picked_object=0)
                for _ in seeds]

cfg = parse_config({"scenario": {"objects": [1]}, "method": {"name": ["dbpf"]}, "run": {"trials": 4}})
run_sweep(cfg, sys.argv[1], Runner(), batch=2, backend="test", device="cpu", progress=False)
"""


def test_a_run_killed_mid_sweep_keeps_its_settings_and_count(tmp_path):
    """SIGKILL after the first batch (as a TERM to a background sweep or a device call's time limit): the run's row
    was written before its first trial and counted its stored batch, so the next run with other settings is still
    refused, and the report shows the run as stopped."""
    import subprocess
    import sys

    db = tmp_path / "k.sqlite"
    proc = subprocess.Popen([sys.executable, "-c", KILLED_RUN, str(db)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "second batch"
    finally:
        proc.kill()
        proc.wait()
    with ResultStore(db) as s:
        assert len(s.rows("sweep")) == 2
        (run,) = s.runs()
        assert run["trials_run"] == 2 and run["finished_at"] is None and run["wall_s"] >= 0
        assert s.last_settings("sweep") == {"agent": {"task": {"shift_needs_loss": True}}}
    from dbpf_jax.cli import main as dbpf

    dbpf(["report", str(db), "--out", str(tmp_path / "k.md")])
    report = (tmp_path / "k.md").read_text()
    assert "Run of sweep: 2 trials in 0 s on cpu (test, batch 2), stopped before its end" in report
    assert f"stored batch); code: {code_version()}\n" in report
    cfg = parse_config({"scenario": {"objects": [1]}, "method": {"name": ["dbpf"]}, "run": {"trials": 4}})
    other = WithSettings({"agent": {"task": {"shift_needs_loss": False}}})
    with pytest.raises(ValueError, match=r"shift_needs_loss: True -> False"):
        run_sweep(cfg, str(db), other, batch=2, backend="test", device="cpu", progress=False)
    out = run_sweep(cfg, str(db), WithSettings({"agent": {"task": {"shift_needs_loss": True}}}), batch=2,
                    backend="test", device="cpu", progress=False)
    assert out == {**out, "ran": 2, "skipped": 2}
    with ResultStore(db) as s:
        runs = s.runs()
        assert [r["trials_run"] for r in runs] == [2, 2] and runs[1]["finished_at"] is not None


def test_source_digest_is_the_files_paths_and_bytes(tmp_path):
    """The digest of dbpf_jax/ and scenes/ against hashlib over the same files by hand; it ignores __pycache__ and
    changes with one byte of one file."""
    import hashlib

    (tmp_path / "dbpf_jax" / "__pycache__").mkdir(parents=True)
    (tmp_path / "scenes").mkdir()
    (tmp_path / "dbpf_jax" / "a.py").write_bytes(b"x = 1\n")
    (tmp_path / "scenes" / "b.json").write_bytes(b"{}")
    (tmp_path / "dbpf_jax" / "__pycache__" / "a.cpython-311.pyc").write_bytes(b"junk")
    (tmp_path / "tests").mkdir()
    (tmp_path / "tests" / "t.py").write_bytes(b"not code a trial runs")
    h = hashlib.sha256()
    for rel, data in ((b"dbpf_jax/a.py", b"x = 1\n"), (b"scenes/b.json", b"{}")):
        h.update(len(rel).to_bytes(4, "little") + rel + len(data).to_bytes(8, "little") + data)
    assert source_digest(tmp_path) == h.hexdigest()[:12]
    (tmp_path / "dbpf_jax" / "a.py").write_bytes(b"x = 2\n")
    assert source_digest(tmp_path) != h.hexdigest()[:12]


def test_code_version_names_the_commit_and_a_dirty_tree(tmp_path, monkeypatch):
    import subprocess

    (tmp_path / "dbpf_jax").mkdir()
    (tmp_path / "scenes").mkdir()
    (tmp_path / "dbpf_jax" / "a.py").write_text("x = 1\n")
    monkeypatch.delenv("DBPF_CODE_VERSION", raising=False)
    assert code_version(tmp_path) == f"src {source_digest(tmp_path)}"  # no git checkout: the digest alone
    git = ["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run(git + ["init", "-q"], check=True)
    subprocess.run(git + ["add", "."], check=True)
    subprocess.run(git + ["commit", "-qm", "c"], check=True)
    head = subprocess.run(git + ["rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    (tmp_path / "README").write_text("not code")
    assert code_version(tmp_path) == f"src {source_digest(tmp_path)}, git {head}"
    (tmp_path / "dbpf_jax" / "a.py").write_text("x = 2\n")
    monkeypatch.setenv("DBPF_CODE_VERSION", "abc1234")
    assert code_version(tmp_path) == f"src {source_digest(tmp_path)}, git {head}+dirty, given abc1234"


def test_deterministic_note_names_what_the_mode_changed_on_each_backend():
    """The run note says "no graph capture" only where MJX Warp ran; elsewhere only XLA's flag was set; the record
    bound appears where given; no mode, no note."""
    from dbpf_jax.commands.sweep import deterministic_note

    assert deterministic_note(None, 0, "mjx-warp") is None
    assert deterministic_note("run_to_run", 0, "mjx-warp") == "run_to_run (no graph capture)"
    assert deterministic_note("gpu_to_gpu", 256, "mjx-warp") == "gpu_to_gpu (max records 256, no graph capture)"
    for backend in ("mjx", "cpu"):
        assert deterministic_note("run_to_run", 0, backend) == "run_to_run (no Warp physics: XLA's flag only)"


def test_sweep_cli_deterministic_mode_reaches_the_run_note(tmp_path):
    """`dbpf sweep --deterministic` sets sim.make_deterministic's mode before JAX starts (else it would raise) and
    the run's note records it, with --deterministic-max-records's bound (refused without the mode); a shard with no
    scene group runs no trial. In a child process: the mode is
    process-wide."""
    pytest.importorskip("warp", reason="warp-lang is not installed (pip install -e '.[test]' installs it)")
    import os
    import subprocess
    import sys

    db = tmp_path / "d.sqlite"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-m", "dbpf_jax.cli", "sweep", "table3", "--db", str(db), "--backend", "mjx",
                          "--mjx-impl", "warp", "--deterministic", "--shard", "7/8", "--no-progress"],
                         capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    with ResultStore(str(db)) as s:
        assert [r["note"].split(", ", 1)[1] for r in s.runs()] == ["deterministic run_to_run (no graph capture)"]
        assert s.rows() == []
    bad = subprocess.run([sys.executable, "-m", "dbpf_jax.cli", "sweep", "table3", "--db", str(db), "--deterministic",
                          "always"], capture_output=True, text=True, timeout=300, env=env)
    assert bad.returncode == 2 and "--deterministic: invalid choice: 'always'" in bad.stderr
    db2 = tmp_path / "e.sqlite"  # a record bound reaches Warp's modules' options and the note
    out = subprocess.run([sys.executable, "-m", "dbpf_jax.cli", "sweep", "table3", "--db", str(db2), "--backend",
                          "mjx", "--mjx-impl", "warp", "--deterministic", "--deterministic-max-records", "8", "--shard",
                          "7/8", "--no-progress"], capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    with ResultStore(str(db2)) as s:
        assert [r["note"].split(", ", 1)[1] for r in s.runs()] == ["deterministic run_to_run (max records 8, no graph capture)"]
    lone = subprocess.run([sys.executable, "-m", "dbpf_jax.cli", "sweep", "table3", "--db", str(db2),
                           "--deterministic-max-records", "8"], capture_output=True, text=True, timeout=300, env=env)
    assert lone.returncode != 0 and "--deterministic-max-records: allowed an integer >= 0, and only with " \
        "--deterministic; got 8" in lone.stderr
