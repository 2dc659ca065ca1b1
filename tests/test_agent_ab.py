"""benchmarks/agent_ab.py --merge: variants run in separate processes joined into one paired A/B file."""
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import agent_ab  # noqa: E402

HEAD = dict(config="table1", cell="middle/11obj/cluttered/constant@0.08", method="dbpf", trials=6, first=0,
            backend="mjx-warp", device="NVIDIA H200")


def _write(path, variants):
    path.write_text(json.dumps(HEAD | dict(variants=[dict(variant=n, outcomes=o) for n, o in variants])))
    return str(path)


def test_merge_recomputes_pairs_against_first_file(tmp_path):
    a = _write(tmp_path / "a.json", [("base", [True, True, False, True, False, True])])
    b = _write(tmp_path / "b.json", [("x=1", [True, False, True, False, False, True]),
                                     ("y=2", [False, False, False, False, False, False])])
    out = json.loads(agent_ab.merge([a, b], str(tmp_path / "m.json")).read_text())
    assert [v["variant"] for v in out["variants"]] == ["base", "x=1", "y=2"]
    assert "vs_first" not in out["variants"][0]
    # hand count against base: x=1 loses trials 1 and 3, gains trial 2; y=2 loses all 4 of base's picks
    assert out["variants"][1]["vs_first"] == dict(first_only=2, this_only=1, mcnemar_p=1.0)
    assert out["variants"][2]["vs_first"]["first_only"] == 4 and out["variants"][2]["vs_first"]["this_only"] == 0
    assert out["variants"][2]["vs_first"]["mcnemar_p"] == pytest.approx(2 * 0.5**4)  # exact two-sided binomial
    assert out["merged_from"] == [a, b] and out["trials"] == 6


def test_merge_refuses_runs_of_another_cell(tmp_path):
    a = _write(tmp_path / "a.json", [("base", [True] * 6)])
    other = json.loads(Path(a).read_text()) | dict(cell="small/5obj/neat/constant@0.06", first=3)
    (tmp_path / "b.json").write_text(json.dumps(other))
    with pytest.raises(SystemExit, match="cell, first"):
        agent_ab.merge([a, str(tmp_path / "b.json")], str(tmp_path / "m.json"))


def _db_of(path, cfg, cell, outcomes, seed_shift=0):
    """A sweep database holding trials 0.. of `cell` (method dbpf) with these outcomes."""
    from dbpf_jax.results import ResultStore

    rows = [dict(sweep=cfg.name, cell=cell.key, method="dbpf", trial=t,
                 seed=cfg.trial_seed(cell, "dbpf", t) + seed_shift,
                 bin=cell.bin, objects=cell.objects, arrangement=cell.arrangement, motion=cell.motion,
                 speed=json.dumps(cell.speed), success=int(ok), total_time=5.0 if ok else None, collision=0,
                 failure="" if ok else "no_contact", picked_object=0 if ok else None, unstable=0,
                 backend="mjx-warp", device="gpu:NVIDIA H200") for t, ok in enumerate(outcomes)]
    with ResultStore(path) as s:
        s.add(rows)
    return str(path)


def test_against_pairs_a_file_with_the_same_trials_of_a_sweep_database(tmp_path):
    cfg, cell = agent_ab._track.sweep_cell("table1", 0)
    head = HEAD | dict(cell=cell.label())
    (tmp_path / "a.json").write_text(json.dumps(head | dict(variants=[
        dict(variant="base", outcomes=[True, True, True, True, False, True])])))
    db = _db_of(tmp_path / "old.sqlite", cfg, cell, [False, True, False, False, False, True, True, True])
    out = json.loads(agent_ab.merge([str(tmp_path / "a.json")], str(tmp_path / "m.json"), db).read_text())
    # hand count, trials 0-5 only: the file gains trials 0, 2, 3 and loses none
    assert out["variants"][0]["vs_db"] == dict(first_only=0, this_only=3, mcnemar_p=pytest.approx(2 * 0.5**3))
    assert out["against"]["outcomes"] == [False, True, False, False, False, True]
    assert out["against"]["device"] == ["gpu:NVIDIA H200"]


def test_against_refuses_missing_trials_and_other_seeds(tmp_path):
    cfg, cell = agent_ab._track.sweep_cell("table1", 0)
    short = _db_of(tmp_path / "short.sqlite", cfg, cell, [True] * 4)
    with pytest.raises(SystemExit, match=r"--against: .* lacks trials \[4, 5\]"):
        agent_ab.db_outcomes(short, cfg, cell, "dbpf", 0, 6)
    other = _db_of(tmp_path / "other.sqlite", cfg, cell, [True] * 6, seed_shift=1)
    with pytest.raises(SystemExit, match="other seeds"):
        agent_ab.db_outcomes(other, cfg, cell, "dbpf", 0, 6)
    with pytest.raises(SystemExit, match="allowed an existing"):
        agent_ab.db_outcomes(str(tmp_path / "none.sqlite"), cfg, cell, "dbpf", 0, 6)


def test_pool_pairs_trials_across_files_and_counts_by_hand(tmp_path):
    """Two cells pooled (the second with its variants 0 and 2): picks, discordant pairs, the total times of the
    trials both picked, and the sign test, each against a hand count."""
    def write(name, variants, touched=None):
        vs = [dict(variant=n, outcomes=[t is not None for t in tt], total_times=tt) for n, tt in variants]
        for v, hit in zip(vs, touched or []):
            v["collided"] = hit
        (tmp_path / name).write_text(json.dumps(HEAD | dict(variants=vs)))
        return str(tmp_path / name)

    a = write("a.json", [("old", [5.0, 6.0, None, 4.0]), ("new", [4.0, 5.0, 3.0, None])],
              touched=[[True, True, False, True], [False, True, True, False]])
    b = write("b.json", [("old", [7.0, None, 5.0]), ("other", [1.0, 1.0, 1.0]), ("new", [6.0, 2.0, 5.0])])
    res = agent_ab.pool([a, b + ":0:2"])
    c0, c1, tot = res["cells"][0], res["cells"][1], res["pooled"]
    assert (c0["ref_picked"], c0["new_picked"], c0["first_only"], c0["this_only"]) == (3, 3, 1, 1)
    assert c0["both_picked"] == 2 and c0["tt_ref"] == pytest.approx(5.5) and c0["tt_new"] == pytest.approx(4.5)
    assert (c1["ref"], c1["new"], c1["both_picked"], c1["sooner"], c1["later"]) == ("old", "new", 2, 1, 0)
    # pooled: 7 trials; old picked 5, new 6; old only trial a3, new only a2 and b1; both picked a0, a1, b0, b2
    assert (tot["trials"], tot["ref_picked"], tot["new_picked"], tot["first_only"], tot["this_only"]) == (7, 5, 6, 1, 2)
    assert tot["both_picked"] == 4 and (tot["sooner"], tot["later"]) == (3, 0)  # b2 is a tie
    assert tot["tt_ref"] == pytest.approx((5 + 6 + 7 + 5) / 4) and tot["tt_new"] == pytest.approx((4 + 5 + 6 + 5) / 4)
    assert tot["sign_p"] == pytest.approx(2 * 0.5**3)
    # touches: only a.json records them; old touched a0, a1, a3, new a1, a2: old only a0, a3, new only a2
    assert (c0["touch_trials"], c0["ref_touched"], c0["new_touched"]) == (4, 3, 2) and "touch_trials" not in c1
    assert (tot["touch_trials"], tot["touch_ref_only"], tot["touch_new_only"]) == (4, 2, 1)
    assert tot["touch_p"] == pytest.approx(1.0)  # exact two-sided McNemar of 2 against 1
    md = agent_ab._pool_markdown(res)
    assert "**pooled**" in md and "| 3 -> 2 (2 / 1), 1 |" in md and md.splitlines()[3].endswith("| - |")
    with pytest.raises(SystemExit, match="variant indices"):
        agent_ab.pool([b + ":0"])
    with pytest.raises(SystemExit, match="named twice"):
        agent_ab.pool([a, b, a + ":0:1"])
