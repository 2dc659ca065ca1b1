"""The MJX closed-loop program traces and shards on the CPU without compiling (compiling it takes ~11 min here).

In a child process with two host devices: the chunk program of a batch that mixes DBPF variants, motion
profiles and arrangements of one model (per-episode arguments; each episode its arrangement's layouts, and the
same program text whichever arrangement's Episodes runs it, two processes at once) keeps the state's shapes, and
lowering it over a two-device mesh splits every per-episode input along the episode axis. The controller runs in groups of two (LoopConfig.controller_group, as the
GPU sweeps run it); what the groups compute is tests/test_sweep_batching.py's (grouped_vmap against vmap).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

_CHILD = r"""
import hashlib, json, sys
import jax, jax.numpy as jnp, numpy as np
sys.path.insert(0, {root!r})
import dataclasses
from dbpf_jax import loop, loop_mjx
from dbpf_jax.experiments import Cell

cells = [Cell("middle", 1, "cluttered", "constant", 0.08), Cell("middle", 1, "cluttered", "disturbed", 0.08),
         Cell("middle", 1, "neat", "varying", (0.06, 0.1))]  # two arrangements: the same model and program
cell = Cell("middle", 1, sys.argv[1], "constant", 0.08)  # the Episodes the batch runs on: either arrangement
methods = ["dbpf", "dbpf-no-rs", "dbpf-no-vm"]
# the controller two episodes at a time (LoopConfig.controller_group, as the GPU sweeps run it; None runs the same
# program with one group)
lc = dataclasses.replace(loop.LoopConfig.quality("fast"), max_time=0.2, chunk_ticks=2, controller_group=2)
ep = loop.Episodes(cell, "mjx", lc)
keys, sharding, B_pad = loop_mjx._keys_and_sharding([0, 1, 2], None)
init, chunk = loop_mjx._fns(ep, False)
abl, dyn = loop_mjx.episode_args(ep, methods, cells, B_pad)
layouts = loop_mjx.episode_layouts(ep, cells, B_pad)
own = {{a: np.asarray(loop._scene(loop.scenario_of(Cell("middle", 1, a, "constant", 0.08), lc.n_layouts)).layouts,
                    np.float32) for a in ("cluttered", "neat")}}
layouts_ok = (all(np.array_equal(np.asarray(layouts[i]), own[c.arrangement]) for i, c in enumerate(cells + cells[-1:]))
              and not np.array_equal(own["neat"], own["cluttered"]))
state = jax.eval_shape(init, keys, dyn, layouts)
scalar = jax.ShapeDtypeStruct((), jnp.int32)
sh = lambda t: jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), t)
same_as_state = lambda out: jax.tree_util.tree_all(jax.tree_util.tree_map(
    lambda a, b: a.shape == b.shape and a.dtype == b.dtype, out, state))
lowered = chunk.lower((scalar, scalar, sh(state)), sh(abl), sh(dyn))  # one trace: its out_info, its text
same = same_as_state(lowered.out_info[0][2])
text = lowered.as_text()
print(json.dumps(dict(B_pad=B_pad, n_dev=len(jax.devices()), same=bool(same), layouts_ok=bool(layouts_ok),
                      sha=hashlib.sha256(text.encode()).hexdigest(),
                      split=text.count('sdy.sharding<@mesh, [{{"ep"}}') + text.count("devices=[2"),
                      motion=np.asarray(dyn[0]).tolist(), vm=np.asarray(abl.vm).tolist(),
                      rs=np.asarray(abl.rs).tolist(), speed=np.asarray(dyn[1]).tolist(),
                      n_args=len(jax.tree_util.tree_leaves((state, abl, dyn))))))
"""


def test_chunk_traces_with_per_episode_arguments_and_shards_over_two_devices(tmp_path):
    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    procs = [subprocess.Popen([sys.executable, "-c", _CHILD.format(root=root), a], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env) for a in ("cluttered", "neat")]
    rs = []
    for p in procs:
        out, err = p.communicate(timeout=900)
        assert p.returncode == 0, err[-3000:]
        rs.append(json.loads(out.strip().splitlines()[-1]))
    # the batch on either arrangement's Episodes: a fresh process lowers the same program text (the chunk never
    # reads the layouts; in one process a second lowering differs in private function names and Warp's call ids)
    assert rs[0]["sha"] == rs[1]["sha"]
    r = rs[0]
    assert r["n_dev"] == 2 and r["B_pad"] == 4  # three episodes padded to a multiple of two devices
    assert r["same"]  # the chunk keeps the state's shapes and dtypes
    assert r["layouts_ok"] and rs[1]["layouts_ok"]  # each episode gets its own arrangement's layouts
    from dbpf_jax import sim

    assert r["motion"] == [sim.MOTION_CODE[m] for m in ("constant", "disturbed", "varying", "varying")]
    assert r["vm"] == [1.0, 1.0, 0.0, 0.0] and r["rs"] == [1.0, 0.0, 1.0, 1.0]
    assert abs(r["speed"][2][0] - 0.06) < 1e-6 and abs(r["speed"][2][1] - 0.10) < 1e-6
    assert r["split"] >= r["n_args"]  # every per-episode input is split over the two devices along "ep"
