"""What bounds the DBPF controller step: XLA's cost analysis (flops, bytes accessed) of the compiled, vmapped step.

Compiles `jax.jit(jax.vmap(step))` of the full-preset controller (Kalman, perception + TAMN selection, task model,
one MPPI iteration at K = 500, H = 30; both branches of the depth-frame `lax.cond` are in the program) for a batch
of episodes on abstract inputs, without running it, and reports the compiled program's flops and bytes accessed
per episode with their arithmetic intensity. The figures are those of the backend that compiles (this CPU's XLA
fusion; a GPU's fusion moves fewer bytes), so they bound the intensity rather than measure a GPU's traffic.
`temp_mb` is XLA's scratch memory for the whole batch's step (its buffer assignment, inputs and outputs apart).
`--group G` compiles the step as the MJX loop runs it under `LoopConfig.controller_group = G` (G episodes at a
time in a scan); XLA's cost analysis then counts the scan's body once, so its flops and bytes are of one group.

    python benchmarks/controller_cost.py --batch 8 --out benchmarks/results/cpu
    python benchmarks/controller_cost.py --batch 500 --out DIR --hlo    # and the compiled program as text
    python benchmarks/controller_cost.py --batch 500 --out DIR --time 20    # and the step's run time
    python benchmarks/controller_cost.py --batch 500 --out DIR --time 20 --variant NAME    # a candidate form
    python benchmarks/controller_cost.py --batch 500 --out DIR --time 20 --group 100    # 100 episodes at a time

`--hlo` also writes the compiled module's text (controller_step_hlo.txt.gz: every fusion with its operands'
shapes, layouts and source lines), to read which producers XLA fused into a costly kernel. `--time REPS` runs the
compiled step (no depth frame) REPS times on one concrete batch, every episode at its start (the arm at
robot.Q_HOME, the marker seen, t = 3 s), blocked on the outputs: the median and best wall time, and the commands'
joint targets, modes, d_dynamic and cost terms in controller_step_out.npz, to check that a changed program still
computes the same commands. `--variant` compiles one of _variants.VARIANTS in place of the committed form (the
same floats in another program; `--compare DIR` then checks its commands bit for bit against another run's).
"""
import argparse
import gzip
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import numpy as np  # noqa: E402

import _variants  # noqa: E402
from _timing import timed  # noqa: E402
from dbpf_jax import agent, loop, robot  # noqa: E402
from dbpf_jax.experiments import Cell  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=8, help="episodes in the vmapped step (the costs are per episode)")
    ap.add_argument("--out", type=Path, required=True, help="folder for controller_cost.json")
    ap.add_argument("--hlo", action="store_true", help="also write the compiled module as controller_step_hlo.txt.gz")
    ap.add_argument("--time", type=int, default=0, metavar="REPS",
                    help="also run the compiled step REPS times on concrete inputs (median and best wall time)")
    ap.add_argument("--variant", default="base",
                    help="the controller's form to compile: base (as committed) or candidates of _variants.py, "
                         "joined by '+'")
    ap.add_argument("--group", type=int, default=None, metavar="G",
                    help="run the batch's step G episodes at a time (loop.grouped_vmap, as "
                         "LoopConfig.controller_group does in the MJX loop); default: all at once")
    ap.add_argument("--live", type=int, default=None, metavar="L",
                    help="compile the step as the loops run it, grouped_vmap(live=True), and time it with the "
                         "first L episodes live and the rest done (their groups skipped)")
    ap.add_argument("--compare", type=Path, metavar="DIR",
                    help="with --time: check the commands bit for bit against DIR/controller_step_out.npz")
    a = ap.parse_args(argv)
    if a.batch < 1:
        raise SystemExit(f"--batch: allowed an integer >= 1; got {a.batch}")
    if a.time < 0:
        raise SystemExit(f"--time: allowed an integer >= 0 (0: do not run the step); got {a.time}")
    if a.group is not None and a.group < 1:
        raise SystemExit(f"--group: allowed an integer >= 1; got {a.group}")
    if a.compare is not None and not a.time:
        raise SystemExit("--compare: allowed only with --time REPS (the commands are those of a timed run)")
    if a.compare is not None and not (a.compare / "controller_step_out.npz").is_file():
        raise SystemExit(f"--compare: allowed a folder holding controller_step_out.npz; got {a.compare}")
    try:
        _variants.apply(a.variant)
    except ValueError as e:
        raise SystemExit(f"--{e}")
    B = a.batch
    ep = loop.Episodes(Cell("middle", 11, "cluttered", "constant", 0.08), "cpu", loop.LoopConfig.quality("full"))
    cfg = ep.cfg.agent
    init, step, abl1 = ep.controller("dbpf")

    def spec(shape, dtype=jnp.float32):
        return jax.ShapeDtypeStruct(shape, dtype)

    astate = jax.eval_shape(jax.vmap(init), spec((B, 7)), jax.eval_shape(jax.vmap(jax.random.PRNGKey),
                                                                         spec((B,), jnp.int32)))
    H, W = cfg.intr.height, cfg.intr.width
    obs = agent.DBPFObs(t=spec((B,)), q=spec((B, 7)), qd=spec((B, 7)), force=spec((B,)), attached=spec((B,), bool),
                        depth=spec((B, H, W)), marker=spec((B, 3)), has_marker=spec((B,), bool))
    abl = jax.tree_util.tree_map(lambda x: spec((B,) + jnp.shape(x), jnp.asarray(x).dtype), abl1)
    t0 = time.perf_counter()
    if a.live is not None and not 0 <= a.live <= B:
        raise SystemExit(f"--live: allowed 0..{B} (--batch); got {a.live}")
    v_step = loop.grouped_vmap(step, a.group, in_axes=(0, 0, 0, None), live=a.live is not None)
    live_args = () if a.live is None else (spec((B,), bool),)
    lowered = jax.jit(v_step).lower(*live_args, astate, obs, abl, spec((), bool))
    t_lower = time.perf_counter() - t0
    compiled = lowered.compile()
    t_compile = time.perf_counter() - t0
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, list) else ca
    flops, nbytes = float(ca["flops"]), float(ca["bytes accessed"])
    ma = compiled.memory_analysis()  # XLA's buffer assignment: the step's scratch memory, apart from its inputs
    temp_mb = None if ma is None else getattr(ma, "temp_size_in_bytes", 0) / 2**20
    c = cfg.controller.mppi
    res = dict(benchmark="controller_cost", variant=a.variant, device=jax.devices()[0].device_kind, batch=B,
               group=a.group, live=a.live,
               compile_s=t_compile, lower_s=t_lower,  # compile_s: tracing, lowering and XLA's compile together
               mppi_samples=c.num_samples, mppi_horizon=c.horizon, camera=[W, H],
               flops_per_episode=flops / B, bytes_per_episode=nbytes / B, flops_per_byte=flops / nbytes,
               temp_mb=temp_mb)
    a.out.mkdir(parents=True, exist_ok=True)
    if a.time:
        keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(B))
        q = jnp.tile(jnp.asarray(robot.Q_HOME, jnp.float32), (B, 1))
        state = jax.jit(jax.vmap(init))(q, keys)
        real = agent.DBPFObs(t=jnp.full(B, 3.0), q=q, qd=jnp.zeros_like(q), force=jnp.zeros(B),
                             attached=jnp.zeros(B, bool), depth=jnp.zeros((B, H, W)),
                             marker=jnp.tile(jnp.array([0.0, -0.5, 0.0]), (B, 1)), has_marker=jnp.ones(B, bool))
        args = (state, real, jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (B,) + jnp.shape(x)), abl1),
                jnp.asarray(False))
        if a.live is not None:
            args = (jnp.arange(B) < a.live, *args)
        first_s, med, best = timed(compiled, *args, reps=a.time)
        _, cmd = compiled(*args)
        out = {k: np.asarray(getattr(cmd, k)) for k in ("q", "qd", "mode", "d_dynamic", "cost")}
        np.savez_compressed(a.out / "controller_step_out.npz", **out)
        res.update(time_reps=a.time, first_call_s=first_s, median_ms=1e3 * med, min_ms=1e3 * best)
        if a.compare is not None:
            ref = np.load(a.compare / "controller_step_out.npz")
            res["compare"] = str(a.compare)
            res["same_bits"] = {k: bool(ref[k].shape == v.shape and np.array_equal(ref[k], v, equal_nan=True))
                                for k, v in out.items()}
            res["max_abs_diff"] = {k: float(np.max(np.abs(ref[k].astype(np.float64) - v), initial=0.0))
                                   for k, v in out.items() if ref[k].shape == v.shape}
    print(json.dumps(res))
    (a.out / "controller_cost.json").write_text(json.dumps(res, indent=1))
    if a.hlo:
        with gzip.open(a.out / "controller_step_hlo.txt.gz", "wt") as f:
            f.write(compiled.as_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
