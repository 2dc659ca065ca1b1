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
