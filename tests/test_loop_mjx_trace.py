"""The MJX closed-loop program traces and shards on the CPU without compiling (compiling it takes ~11 min here).

In a child process with two host devices: the chunk program of a batch that mixes DBPF variants, motion
profiles and arrangements of one model (per-episode arguments) keeps the state's shapes, and lowering it over a two-device mesh splits every
per-episode input along the episode axis. The controller runs in groups of two (LoopConfig.controller_group, as the
GPU sweeps run it); what the groups compute is tests/test_sweep_batching.py's (grouped_vmap against vmap).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

_CHILD = r"""
import json, sys
import jax, jax.numpy as jnp, numpy as np
sys.path.insert(0, {root!r})
import dataclasses
from dbpf_jax import loop, loop_mjx
from dbpf_jax.experiments import Cell

cell = Cell("middle", 1, "cluttered", "constant", 0.08)
cells = [cell, Cell("middle", 1, "cluttered", "disturbed", 0.08),
         Cell("middle", 1, "neat", "varying", (0.06, 0.1))]  # the other arrangement: the same model and program
methods = ["dbpf", "dbpf-no-rs", "dbpf-no-vm"]
# the controller two episodes at a time (LoopConfig.controller_group, as the GPU sweeps run it; None runs the same
# program with one group)
lc = dataclasses.replace(loop.LoopConfig.quality("fast"), max_time=0.2, chunk_ticks=2, controller_group=2)
ep = loop.Episodes(cell, "mjx", lc)
keys, sharding, B_pad = loop_mjx._keys_and_sharding([0, 1, 2], None)
init, chunk = loop_mjx._fns(ep, False)
abl, dyn = loop_mjx.episode_args(ep, methods, cells, B_pad)
layouts = loop_mjx.episode_layouts(ep, cells, B_pad)
neat = loop.Episodes(cells[2], "mjx", lc).env.params.layouts
layouts_ok = (np.array_equal(layouts[0], ep.env.params.layouts) and np.array_equal(layouts[2], neat)
              and np.array_equal(layouts[3], neat) and not np.array_equal(neat, ep.env.params.layouts))
state = jax.eval_shape(init, keys, dyn, layouts)
scalar = jax.ShapeDtypeStruct((), jnp.int32)
sh = lambda t: jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), t)
same_as_state = lambda out: jax.tree_util.tree_all(jax.tree_util.tree_map(
    lambda a, b: a.shape == b.shape and a.dtype == b.dtype, out, state))
lowered = chunk.lower((scalar, scalar, sh(state)), sh(abl), sh(dyn))  # one trace: its out_info, its text
same = same_as_state(lowered.out_info[0][2])
text = lowered.as_text()
print(json.dumps(dict(B_pad=B_pad, n_dev=len(jax.devices()), same=bool(same), layouts_ok=bool(layouts_ok),
                      split=text.count('sdy.sharding<@mesh, [{{"ep"}}') + text.count("devices=[2"),
                      motion=np.asarray(dyn[0]).tolist(), vm=np.asarray(abl.vm).tolist(),
                      rs=np.asarray(abl.rs).tolist(), speed=np.asarray(dyn[1]).tolist(),
                      n_args=len(jax.tree_util.tree_leaves((state, abl, dyn))))))
"""


def test_chunk_traces_with_per_episode_arguments_and_shards_over_two_devices(tmp_path):
    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, "-c", _CHILD.format(root=root)], capture_output=True, text=True, env=env,
                       timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert r["n_dev"] == 2 and r["B_pad"] == 4  # three episodes padded to a multiple of two devices
    assert r["same"]  # the chunk keeps the state's shapes and dtypes
    assert r["layouts_ok"]  # each episode starts from its own arrangement's layouts (the neat one's are not ep's)
    from dbpf_jax import sim

    assert r["motion"] == [sim.MOTION_CODE[m] for m in ("constant", "disturbed", "varying", "varying")]
    assert r["vm"] == [1.0, 1.0, 0.0, 0.0] and r["rs"] == [1.0, 0.0, 1.0, 1.0]
    assert abs(r["speed"][2][0] - 0.06) < 1e-6 and abs(r["speed"][2][1] - 0.10) < 1e-6
    assert r["split"] >= r["n_args"]  # every per-episode input is split over the two devices along "ep"
