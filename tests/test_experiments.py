"""Sweep configs, the results store (resume) and the report tables, against hand-computed values."""

import json
import math

import pytest

from dbpf_jax.experiments import builtin_configs, load_config, parse_config
from dbpf_jax.results import ResultStore, mcnemar_p, paired, paired_markdown, summarize, table_markdown


def test_builtin_configs_are_the_papers_grids():
    t1, t2, t3 = (load_config(n) for n in ("table1", "table2", "table3"))
    assert len(t1.cells) == 1 and len(t1.methods) == 5 and t1.trials == 100
    assert t1.cells[0].bin_size == (0.41, 0.30, 0.15) and t1.cells[0].objects == 11 and t1.cells[0].speed == 0.08
    assert len(t2.cells) == 9 and {c.objects for c in t2.cells} == {1, 5, 11}
    assert len(t3.cells) == 24  # 2 arrangements x (3 constant speeds + varying) x 3 bins
    assert sum(c.motion == "varying" and c.speed == (0.06, 0.10) for c in t3.cells) == 6
    assert set(builtin_configs()) >= {"table1", "table2", "table3"}


@pytest.mark.parametrize("data, field", [
    ({"scenario": {"bin": "huge"}}, "scenario.bin"),
    ({"scenario": {"bin": [0.3, 0.2]}}, "scenario.bin"),
    ({"scenario": {"objects": 0}}, "scenario.objects"),
    ({"scenario": {"arrangement": "messy"}}, "scenario.arrangement"),
    ({"scenario": {"motion": "teleport"}}, "scenario.motion"),
    ({"scenario": {"motion": "varying", "speed": 0.06}}, "scenario.speed"),
    ({"scenario": {"speed": -1.0}}, "scenario.speed"),
    ({"scenario": {"colour": "red"}}, "scenario.colour"),
    ({"method": {"name": "magic"}}, "method.name"),
    ({"run": {"trials": 0}}, "run.trials"),
    ({"run": {"seed": -3}}, "run.seed"),
])
def test_bad_values_name_the_field(data, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        parse_config(data)


def test_lists_make_a_product_and_seeds_pair_methods():
    cfg = parse_config({"scenario": {"bin": ["small", [0.5, 0.4, 0.2]], "objects": [1, 5], "speed": [0.06, 0.1]},
                        "method": {"name": ["dbpf", "dbpf-no-vm"]}, "run": {"trials": 3, "seed": 9}})
    assert len(cfg.cells) == 8 and cfg.n_trials == 48
    c = cfg.cells[0]
    assert cfg.trial_seed(c, "dbpf", 1) == cfg.trial_seed(c, "dbpf-no-vm", 1)
    assert cfg.trial_seed(c, "dbpf", 1) != cfg.trial_seed(c, "dbpf", 2)


def _row(cell, method, trial, success, tt, collision):
    c = json.loads(cell.key)
    return dict(sweep="t", cell=cell.key, method=method, trial=trial, seed=trial, bin=str(c["bin"]),
                objects=c["objects"], arrangement=c["arrangement"], motion=c["motion"], speed=json.dumps(c["speed"]),
                success=int(success), total_time=tt, collision=int(collision), failure="" if success else "timeout",
                picked_object=0, unstable=0, backend="cpu", device="cpu")


def test_store_resumes_without_duplicates(tmp_path):
    cfg = parse_config({"run": {"trials": 4}})
    cell = cfg.cells[0]
    db = tmp_path / "r.sqlite"
    with ResultStore(db) as s:
        s.add([_row(cell, "dbpf", 0, True, 5.0, False), _row(cell, "dbpf", 1, False, None, True)])
    with ResultStore(db) as s:  # a second process after an interruption
        assert s.done("t") == {(cell.key, "dbpf", 0), (cell.key, "dbpf", 1)}
        s.add([_row(cell, "dbpf", 1, True, 1.0, False), _row(cell, "dbpf", 2, True, 7.0, False)])
        rows = s.rows("t")
    assert len(rows) == 3
    assert rows[1]["success"] == 0  # the first write of trial 1 is kept


def test_summary_and_table_match_hand_computation():
    cell = parse_config({}).cells[0]
    rows = [_row(cell, "dbpf", 0, True, 4.0, False), _row(cell, "dbpf", 1, True, 6.0, False),
            _row(cell, "dbpf", 2, False, None, True), _row(cell, "dbpf", 3, False, None, False)]
    s = summarize(rows)
    assert s["sr"] == 50.0 and s["cr"] == 25.0 and s["tt_mean"] == 5.0 and math.isclose(s["tt_std"], 1.0)
    md = table_markdown(rows, "Table I")
    assert "| Ours-Full | 50% | 5.0 ± 1.0 | 25% | 4 |" in md


def test_table3_layout_for_one_bin_of_its_grid():
    """A Table III sweep with one bin done so far keeps Table III's rows (arrangement x speed), hand-counted."""
    cfg = load_config("table3")
    small = [c for c in cfg.cells if c.bin == "small"]
    assert len(small) == 8
    rows = [_row(c, "dbpf", t, t < i + 1, 5.0, False) for i, c in enumerate(small) for t in range(4)]
    md = table_markdown(rows, "table3")
    assert "| Arrangement | Speed | small SR | small TT (s) | small CR |" in md
    neat = [c for c in small if c.arrangement == "neat"]
    for i, c in enumerate(small):
        spn = "Varying" if c.motion == "varying" else {0.06: "Slow", 0.08: "Middle", 0.1: "Fast"}[c.speed]
        sr = f"{100 * min(i + 1, 4) / 4:.0f}%"
        assert f"| {c.arrangement.capitalize()} | {spn} | {sr} | 5.0 ± 0.0 | 0% |" in md
    assert len(neat) == 4 and md.count("| Neat |") == 4 and md.count("| Cluttered |") == 4


def test_paired_comparison_counts_by_trial_and_refuses_other_seeds():
    """Two runs of one sweep compared trial by trial: hand-counted discordant pairs, the exact McNemar p (closed
    form: 2 * sum_{i<=2} C(7, i) / 2^7), trials of one run only left out, other seeds refused."""
    cfg = load_config("table3")
    a, b = cfg.cells[0], cfg.cells[1]
    before = [_row(a, "dbpf", t, t < 6, 5.0, t == 0) for t in range(8)] + [_row(b, "dbpf", 0, True, 5.0, False)]
    after = [_row(a, "dbpf", t, 1 <= t < 2 or t >= 6, 5.0, False) for t in range(9)]  # trial 8: after only
    rows = paired(before, after)
    assert [r["cell"] for r in rows] == [a.key, "all"]
    r = rows[0]
    assert (r["n"], r["sr_before"], r["sr_after"], r["only_before"], r["only_after"]) == (8, 6, 3, 5, 2)
    assert (r["cr_before"], r["cr_after"]) == (1, 0)
    assert math.isclose(r["mcnemar_p"], 2 * (1 + 7 + 21) / 2 ** 7)
    # independent draws at 6/8 and 3/8: 8 (6/8 * 5/8 + 3/8 * 2/8) = 4.5 discordant pairs expected
    assert math.isclose(r["discordant_indep"], 4.5) and math.isclose(rows[1]["discordant_indep"], 4.5)
    assert mcnemar_p(0, 0) == 1.0 and mcnemar_p(9, 0) == 2 / 2 ** 9 and mcnemar_p(3, 3) == 1.0
    md = paired_markdown(before, after)
    assert "| **all** | 8 | 6 | 3 | 5 | 2 | 0.45 | 7 (4.5) | 1 | 0 |" in md
    other = [dict(x, seed=x["seed"] + 1) for x in after]
    with pytest.raises(ValueError, match="seed"):
        paired(before, other)


def test_paired_independence_expectation_is_summed_over_cells_not_pooled():
    """Over all cells the expected discordance is the per-cell sum: cell a (8 pairs at 6/8 and 3/8) 4.5, plus
    cell b (1 pair, picked before only) 1; pooling the rates (7/9, 3/9) would give 48/9."""
    cfg = load_config("table3")
    a, b = cfg.cells[0], cfg.cells[1]
    before = [_row(a, "dbpf", t, t < 6, 5.0, False) for t in range(8)] + [_row(b, "dbpf", 0, True, 5.0, False)]
    after = [_row(a, "dbpf", t, 1 <= t < 2 or t >= 6, 5.0, False) for t in range(8)] + [
        _row(b, "dbpf", 0, False, 5.0, False)]
    rows = {r["cell"]: r for r in paired(before, after)}
    assert math.isclose(rows[b.key]["discordant_indep"], 1.0)
    assert math.isclose(rows["all"]["discordant_indep"], 5.5)


def test_store_adds_the_task_columns_to_an_older_database(tmp_path):
    """A database written before the task counters existed gains them (NULL for its rows) and takes new rows;
    the report's task table counts by hand."""
    import sqlite3

    from dbpf_jax.results import FIELDS, SCHEMA, task_markdown

    db = tmp_path / "old.sqlite"
    old_schema = "\n".join(ln for ln in SCHEMA.splitlines()
                           if not ln.strip().startswith(("n_track", "n_surpass", "n_retry", "min_env_dist")))
    con = sqlite3.connect(db)
    con.executescript(old_schema)
    cell = parse_config({}).cells[0]
    old_fields = [f for f in FIELDS if f not in ("n_track", "n_surpass", "n_retry", "min_env_dist")]
    r0 = {**_row(cell, "dbpf", 0, True, 4.0, False), "finished_at": 0.0}
    con.execute(f"INSERT INTO trials ({', '.join(old_fields)}) VALUES ({', '.join('?' * len(old_fields))})",
                [r0[f] for f in old_fields])
    con.commit()
    con.close()
    with ResultStore(db) as s:  # reading an older database reads it as it is, and leaves it so
        assert s.rows("t")[0]["n_surpass"] is None and s.rows("t")[0]["success"] == 1
    assert "n_surpass" not in {r[1] for r in sqlite3.connect(db).execute("PRAGMA table_info(trials)")}
    with ResultStore(db) as s:
        s.add([{**_row(cell, "dbpf", t, t == 1, 4.0, False), "n_track": 3 + t, "n_surpass": 2 * t, "n_retry": t,
                "min_env_dist": 0.01 * t} for t in (1, 2, 3)])
        rows = s.rows("t")
    assert [r["n_surpass"] for r in rows] == [None, 2, 4, 6]
    md = task_markdown(rows)  # picked: trial 1; failed: trials 2 and 3
    assert "| Ours-Full | 3 | 4.0 / 5.5 | 2.0 / 5.0 | 1.0 / 2.5 | 20 |" in md
    assert task_markdown(rows[:1]) == ""


def test_cli_runs_as_a_module():
    """`python -m dbpf_jax.cli` (the GPU script's entry point) runs the CLI: a bad config is reported, exit 2."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "dbpf_jax.cli", "sweep", "no_such_config", "--db", "x.sqlite"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 2
    assert "dbpf sweep: error: config 'no_such_config' not found" in out.stderr
    assert "Traceback" not in out.stderr


def test_cochran_q_against_closed_forms():
    """Two runs: Q is McNemar's uncorrected chi-square (b - c)^2 / (b + c), p = erfc(sqrt(Q / 2)) (1 degree of
    freedom). Three runs of hand-made outcomes: Q by the other textbook form, k (k - 1) sum_j (C_j - mean C)^2 /
    sum_i R_i (k - R_i), and p = exp(-Q / 2) (2 degrees of freedom). Runs that agree on every trial: (0, 1)."""
    import numpy as np

    from dbpf_jax.results import cochran_q

    b, c = 9, 3  # picked only in run 1, only in run 2; plus 20 picked by both, 4 by neither
    x2 = np.array([[1, 0]] * b + [[0, 1]] * c + [[1, 1]] * 20 + [[0, 0]] * 4)
    q, p = cochran_q(x2)
    assert math.isclose(q, (b - c) ** 2 / (b + c)) and math.isclose(p, math.erfc(math.sqrt(q / 2)))
    x3 = np.array([[1, 1, 0], [1, 0, 0], [1, 1, 1], [0, 0, 0], [1, 0, 1], [1, 1, 0], [1, 0, 0], [0, 1, 0]])
    k, cj, ri = 3, x3.sum(0), x3.sum(1)  # C = (6, 4, 2), sum R (k - R) = 12
    q_ref = k * (k - 1) * float(((cj - cj.mean()) ** 2).sum()) / float((ri * (k - ri)).sum())
    q, p = cochran_q(x3)
    assert math.isclose(q, q_ref) and math.isclose(q, 48 / 12) and math.isclose(p, math.exp(-q / 2))
    assert cochran_q(np.ones((5, 4))) == (0.0, 1.0)
    with pytest.raises(ValueError, match="x: .*at least 2 runs"):
        cochran_q(np.ones((5, 1)))


def test_repeats_of_a_sweep_count_by_trial_and_the_cli_tables_them(tmp_path, capsys):
    """Three runs of one sweep: each cell's successes a run, Cochran's Q per cell and over all, the trials by how
    many runs picked them; a trial missing from one run is left out; other seeds are refused. `dbpf compare` with
    three databases prints the repeats table, with two the paired one."""
    from dbpf_jax.cli import main as dbpf
    from dbpf_jax.results import cochran_q, repeats

    cfg = load_config("table3")
    a, b = cfg.cells[0], cfg.cells[1]
    pick = {0: [1, 1, 0, 1], 1: [1, 0, 0, 1], 2: [1, 1, 1, 0]}  # run -> cell a's trials 0..3 picked
    runs = [[_row(a, "dbpf", t, pick[j][t], 5.0, False) for t in range(4)] + [_row(b, "dbpf", 0, j != 1, 5.0, False)]
            for j in range(3)]
    runs[2].append(_row(b, "dbpf", 1, True, 5.0, False))  # in run 3 only: left out
    rows = {r["cell"]: r for r in repeats(runs)}
    assert rows[a.key]["n"] == 4 and rows[a.key]["picked"] == [3, 2, 3] and rows[a.key]["by_picked"] == [0, 1, 2, 1]
    assert rows[b.key]["picked"] == [1, 0, 1] and rows["all"]["n"] == 5 and rows["all"]["picked"] == [4, 2, 4]
    import numpy as np

    x_all = np.array([[pick[j][t] for j in range(3)] for t in range(4)] + [[1, 0, 1]])
    assert (rows["all"]["q"], rows["all"]["p"]) == pytest.approx(cochran_q(x_all))
    with pytest.raises(ValueError, match="seeds"):
        repeats([runs[0], runs[1], [dict(r, seed=r["seed"] + 1) for r in runs[2]]])
    with pytest.raises(ValueError, match="runs: at least 2"):
        repeats(runs[:1])
    paths = []
    for j, rs in enumerate(runs):
        paths.append(str(tmp_path / f"run{j}.sqlite"))
        with ResultStore(paths[-1]) as s:
            s.add(rs)
    assert dbpf(["compare", *paths]) == 0
    out = capsys.readouterr().out
    assert "| picked, run0 | picked, run1 | picked, run2 | Cochran's Q | p |" in out
    assert f"| **all** | 5 | 4 | 2 | 4 | {rows['all']['q']:.2f} | {rows['all']['p']:.2g} |" in out
    assert "0 in 0, 1 in 1, 3 in 2, 1 in 3" in out
    assert dbpf(["compare", *paths[:2]]) == 0 and "McNemar p" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:  # bad input: one line naming the argument, exit 2
        dbpf(["compare", *paths[:2], str(tmp_path / "none.sqlite")])
    assert e.value.code == 2 and "dbpf compare: error: more[0]: no such file" in capsys.readouterr().err
