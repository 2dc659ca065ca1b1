"""benchmarks/_trace.py: a jax.profiler trace read back per XLA op, against hand-computed intervals and a program
whose cost is known (one large matmul beside elementwise work)."""
import inspect
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import _trace  # noqa: E402


def _ev(tid, ts, dur, op=None):
    return dict(pid=1, tid=tid, ts=ts, dur=dur, args=dict(hlo_op=op, hlo_module="m") if op else {})


def test_union_and_self_times_by_hand():
    # thread 1: A [0, 10) holds B [2, 5) and C [6, 9); thread 2: D [8, 12) overlaps A and C
    evs = [_ev(1, 0, 10, "A"), _ev(1, 2, 3, "B"), _ev(1, 6, 3, "C"), _ev(2, 8, 4, "D")]
    assert _trace._union_us([(e["ts"], e["ts"] + e["dur"]) for e in evs]) == 12.0
    assert _trace._self_times(evs) == {0: 4.0, 1: 3.0, 2: 3.0, 3: 4.0}
    s = _trace.summarise(evs + [_ev(1, 20, 5)], "m", {}, calls=2, wall_ms=0.01)  # the op-less event is left out
    assert s["attributed"] and s["ops"] == 2.0 and s["distinct_ops"] == 4
    assert s["busy_ms"] == pytest.approx(12e-3 / 2)
    assert [r["op"] for r in s["top"]][:2] in (["A", "D"], ["D", "A"]) and s["top"][0]["ms"] == pytest.approx(2e-3)


def test_overlapping_kernels_are_not_nested():
    # one stream: K1 [0, 10) and K2 [9, 19) overlap by the tracer's 1 us, K3 [19, 22) follows; a while op W [30, 50)
    # holds L1 [31, 40) and L2 [39, 48), which overlap each other; self times never below zero, and they sum to the
    # busy time but for K1 and K2's overlap (inside W the overlap of L1 and L2 comes off W)
    evs = [_ev(1, 0, 10, "K1"), _ev(1, 9, 10, "K2"), _ev(1, 19, 3, "K3"),
           _ev(1, 30, 20, "W"), _ev(1, 31, 9, "L1"), _ev(1, 39, 9, "L2")]
    assert _trace._self_times(evs) == {0: 10.0, 1: 10.0, 2: 3.0, 3: 2.0, 4: 9.0, 5: 9.0}
    s = _trace.summarise(evs, "m", {}, calls=1, wall_ms=0.05)
    assert min(r["ms"] for r in s["top"]) > 0
    assert sum(r["ms"] for r in s["by_source"]) == pytest.approx(s["busy_ms"] + 1e-3)


def test_no_op_events_is_not_attributed():
    s = _trace.summarise([_ev(1, 0, 5)], "m", {}, calls=1, wall_ms=1.0)
    assert s == dict(attributed=False, calls=1, wall_ms=1.0, ops=0)


def test_hlo_sources_needs_a_module():
    with pytest.raises(ValueError, match="hlo_text"):
        _trace.hlo_sources("not hlo")


def _program(x, y):
    a = x @ y  # MATMUL: ~0.9 GFLOP, the program's cost
    b = jnp.sin(x[:64, :64])
    return a, jax.lax.fori_loop(0, 3, lambda i, c: c + jnp.tanh(c), b)  # a alone: no op fuses into the matmul


def test_op_profile_finds_the_matmul_on_this_file():
    line = next(i for i, s in enumerate(inspect.getsource(_program).splitlines()) if "MATMUL" in s)
    matmul_line = _program.__code__.co_firstlineno + line
    x = jnp.ones((768, 768), jnp.float32)
    y = jnp.full((768, 768), 0.5, jnp.float32)
    r = _trace.op_profile(jax.jit(_program), x, y, reps=3)
    assert r["attributed"] and r["calls"] == 3 and r["ops"] >= 3
    top = r["top"][0]
    assert "dot_general" in top["op_name"] and top["source"] == f"test_trace.py:{matmul_line}"
    assert top["share"] > 0.5  # the matmul outweighs the 64 x 64 elementwise work
    body = [t for t in r["top"] if "while/body" in t["op_name"]]
    assert body and all(t["per_call"] == 3.0 for t in body)  # the loop body's ops: three a call
    assert 0.0 < r["busy_ms"] and 0.0 < r["busy_share"] <= 1.05  # the ops fit in the calls' wall time
    assert r["by_source"][0]["file"] == "test_trace.py"


def test_unattributed_device_kernels_are_summarised_by_name():
    # kernels in a CUDA graph: no hlo_op, on a device process; a host event beside them is left out
    evs = [dict(_ev(1, 0, 4), name="k1", process="/device:GPU:0"), dict(_ev(1, 5, 2), name="k2", process="/device:GPU:0"),
           dict(_ev(9, 0, 50), name="host", process="/host:CPU")]
    s = _trace.summarise(evs, "m", {}, calls=1, wall_ms=0.01)
    assert not s["attributed"] and s["ops"] == 2.0 and s["busy_ms"] == pytest.approx(6e-3)
    assert [r["op"] for r in s["top"]] == ["k1", "k2"]
