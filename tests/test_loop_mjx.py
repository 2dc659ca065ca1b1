"""The MJX closed loop (loop_mjx.run_mjx): well-formed results, sharding invariance, parity with run_cpu.

One object, the "fast" controller, a fraction of a second of episode time: MJX on a CPU is slow.
"""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dbpf_jax import loop, task
from dbpf_jax.experiments import Cell

# MJX on a 2-core CPU compiles the closed loop in ~11 min and runs ~60 s a tick: far over the suite's budget.
# Run with DBPF_SLOW_TESTS=1 (or on a GPU machine).
pytestmark = pytest.mark.skipif(os.environ.get("DBPF_SLOW_TESTS") != "1",
                                reason="MJX closed loop on a CPU: ~30 min; set DBPF_SLOW_TESTS=1")
from dbpf_jax.sweep import TrialResult

CELL = Cell("middle", 1, "cluttered", "constant", 0.08)
SEEDS = [0, 1, 2]  # odd: two devices need one padding episode
MAX_TIME = 0.2  # s: 10 control ticks, 2 depth frames, 6 marker frames
CHUNK = 4  # ticks per jitted call: the host loop runs 3 calls, the last one partly masked


def _config() -> loop.LoopConfig:
    return dataclasses.replace(loop.LoopConfig.quality("fast"), max_time=MAX_TIME, chunk_ticks=CHUNK)


def _summary(results, trace) -> dict:
    return dict(results=[dataclasses.asdict(r) for r in results], t=[t["t"] for t in trace],
                **{k: [np.asarray(t[k]).tolist() for t in trace] for k in ("mode", "q", "q_cmd", "T_target")})


# One child process with two host devices runs the episodes unsharded (one device) and sharded (two devices).
_CHILD = """
import json, os, sys
import jax
sys.path.insert(0, {root!r})
from dbpf_jax.paths import enable_compilation_cache
enable_compilation_cache(0.5)
from tests.test_loop_mjx import CELL, SEEDS, _config, _summary
from dbpf_jax import loop
from dbpf_jax.loop_mjx import run_mjx
assert len(jax.devices()) == 2, jax.devices()
ep = loop.Episodes(CELL, "mjx", _config())
out = dict(one=_summary(*run_mjx(ep, "dbpf", SEEDS, record=True, devices=jax.devices()[:1])),
           two=_summary(*run_mjx(ep, "dbpf", SEEDS, record=True)))
try:
    run_mjx(ep, "dbpf-no-such", SEEDS)
except ValueError as e:
    out["bad_method"] = str(e)
print("RESULT" + json.dumps(out))
"""
XLA_TWO_DEVICES = "--xla_force_host_platform_device_count=2"


@pytest.fixture(scope="module")
def mjx_runs() -> dict:
    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=XLA_TWO_DEVICES)
    out = subprocess.run([sys.executable, "-c", _CHILD.format(root=root)], env=env, capture_output=True, text=True,
                         timeout=3600, cwd=root)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT")]
    assert out.returncode == 0 and lines, out.stderr[-3000:]
    return json.loads(lines[-1][len("RESULT"):])


def test_run_mjx_well_formed(mjx_runs):
    run = mjx_runs["one"]
    n_ticks = int(round(MAX_TIME / loop.LoopConfig().agent.controller.dt_ctrl))
    assert n_ticks == 10
    results = [TrialResult(**r) for r in run["results"]]
    assert len(results) == len(SEEDS)
    # nothing finishes in 0.2 s: every tick ran, and the failure names the stage reached
    assert run["t"] == pytest.approx([k * 0.02 for k in range(n_ticks)])
    for r in results:
        assert not r.success and r.total_time is None and not r.unstable and not r.collision
        assert r.failure in ("bin_never_arrived", "no_suction_pose", "never_reached_target")
    mode, q, q_cmd, T = (np.asarray(run[k]) for k in ("mode", "q", "q_cmd", "T_target"))
    assert mode.shape == (n_ticks, len(SEEDS)) and q_cmd.shape == (n_ticks, len(SEEDS), 7)
    assert T.shape == (n_ticks, len(SEEDS), 4, 4)
    assert np.all(np.isfinite(q_cmd)) and np.all(np.isfinite(q)) and np.all(np.isfinite(T))
    assert np.all((mode >= task.Mode.WAIT) & (mode <= task.Mode.DONE))
    # the servos track the commands: the measured joints stay near the command
    assert np.max(np.abs(q[-1] - q_cmd[-1])) < 0.05
    assert "method" in mjx_runs["bad_method"]


def test_sharded_over_two_host_devices_matches_one_device(mjx_runs):
    one, two = mjx_runs["one"], mjx_runs["two"]
    assert two["results"] == one["results"]
    assert two["mode"] == one["mode"]
    np.testing.assert_allclose(two["q"], one["q"], atol=1e-5)
    np.testing.assert_allclose(two["q_cmd"], one["q_cmd"], atol=1e-5)


def test_mjx_and_cpu_back_ends_agree_on_first_ticks(mjx_runs):
    one = mjx_runs["one"]
    ep_cpu = loop.Episodes(CELL, "cpu", _config())
    _, trace_cpu = loop.run_cpu(ep_cpu, "dbpf", SEEDS[:1], record=True)
    assert len(trace_cpu) == len(one["mode"])
    assert [m[0] for m in one["mode"]] == [int(t["mode"][0]) for t in trace_cpu]
    q_mjx = np.asarray(one["q"])[:, 0]  # (T, 7) episode of seed 0
    q_cpu = np.stack([t["q"][0] for t in trace_cpu])
    np.testing.assert_allclose(q_mjx, q_cpu, atol=2e-3)
