"""Environment throughput: physics env-steps per second against batch size, compile time apart, peak memory.

Scene: middle bin, 11 cluttered objects, conveyor at 8 cm/s, the arm holding its home pose. One control tick is
`substeps` physics steps; env-steps/s counts physics steps of all episodes (batch * ticks * substeps / run time).

    python benchmarks/env_throughput.py --out results/            # CPU sizes: MJX batch 1, 4; C MuJoCo 1..16
    python benchmarks/env_throughput.py --out results/ --full     # GPU sizes: 1 .. 8192 (MJX jax, warp if present)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from dbpf_jax import robot, scene, sim  # noqa: E402

SCENARIO = scene.Scenario(bin="middle", n_objects=11, arrangement="cluttered", motion="constant", speed=0.08,
                          n_layouts=4)


def _host_peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _gpu_peak_mb():
    try:
        stats = jax.devices()[0].memory_stats() or {}
        return stats.get("peak_bytes_in_use", 0) / 2**20 or None
    except Exception:  # CPU devices have no memory stats
        return None


def _hold(B: int) -> sim.Command:
    return sim.Command(q=jnp.tile(jnp.asarray(robot.Q_HOME, jnp.float32), (B, 1)), qd=jnp.zeros((B, 7)),
                       vacuum=jnp.zeros(B, bool))


def bench_mjx(impl: str, batches, ticks: int) -> list[dict]:
    env = sim.make_env(SCENARIO, "mjx", impl=impl)
    p = env.params
    substeps = p.substeps
    rows = []
    for B in batches:
        def run(keys, cmd):
            st = jax.vmap(lambda k: sim.reset(p, k, B))(keys)
            step = jax.vmap(lambda s, c: sim.step(p, s, c))
            st = jax.lax.fori_loop(0, ticks, lambda _, s: step(s, cmd), st)
            return st.tick.metrics.unstable, st.data.qpos

        keys = jax.random.split(jax.random.PRNGKey(0), B)
        cmd = _hold(B)
        t0 = time.perf_counter()
        compiled = jax.jit(run).lower(keys, cmd).compile()
        t_compile = time.perf_counter() - t0
        jax.block_until_ready(compiled(keys, cmd))  # warm
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(keys, cmd))
        t_run = time.perf_counter() - t0
        # the run includes one reset (one forward) per episode: negligible against ticks * substeps steps
        rows.append(dict(backend=f"mjx-{impl}", batch=B, ticks=ticks, substeps=substeps, compile_s=t_compile,
                         run_s=t_run, env_steps_per_s=B * ticks * substeps / t_run,
                         unstable=int(np.asarray(out[0]).sum()), host_peak_mb=_host_peak_mb(),
                         gpu_peak_mb=_gpu_peak_mb()))
        print(json.dumps(rows[-1]), flush=True)
    return rows


def bench_cpu(batches, ticks: int, threads: int) -> list[dict]:
    rows = []
    for B in batches:
        env = sim.make_env(SCENARIO, "cpu", threads=threads)
        keys = jax.random.split(jax.random.PRNGKey(0), B)
        cmd = _hold(B)
        t0 = time.perf_counter()
        st = env.step_batch(env.reset_batch(keys), cmd)  # compiles the shared jitted decision functions
        t_compile = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(ticks):
            st = env.step_batch(st, cmd)
        t_run = time.perf_counter() - t0
        rows.append(dict(backend="cpu", batch=B, ticks=ticks, substeps=env.params.substeps, threads=threads,
                         compile_s=t_compile, run_s=t_run, env_steps_per_s=B * ticks * env.params.substeps / t_run,
                         unstable=int(np.asarray(env.metrics(st).unstable).sum()), host_peak_mb=_host_peak_mb(),
                         gpu_peak_mb=None))
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="folder for env_throughput.json")
    ap.add_argument("--full", action="store_true", help="GPU scale: batches 1 .. 8192")
    ap.add_argument("--backends", default="mjx,cpu", help="comma list of mjx, cpu (default %(default)s)")
    ap.add_argument("--ticks", type=int, default=None, help="control ticks per timed run")
    ap.add_argument("--batches", default=None, help="comma list of batch sizes (overrides the defaults)")
    ap.add_argument("--impls", default=None,
                    help="comma list of MJX implementations, in order (default: jax, then warp if warp-lang imports)")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="C MuJoCo threads")
    args = ap.parse_args(argv)
    backends = args.backends.split(",")
    if not set(backends) <= {"mjx", "cpu"}:
        raise SystemExit(f"--backends: choose from mjx, cpu; got {args.backends!r}")
    mjx_batches = [1, 64, 256, 1024, 2048, 4096, 8192] if args.full else [1, 4]
    cpu_batches = [1, 16, 64, 256] if args.full else [1, 4, 16]
    if args.batches:
        mjx_batches = cpu_batches = [int(b) for b in args.batches.split(",")]
    rows = []
    if "mjx" in backends:
        if args.impls:
            impls = args.impls.split(",")
            if not set(impls) <= {"jax", "warp"}:
                raise SystemExit(f"--impls: choose from jax, warp; got {args.impls!r}")
        else:
            impls = ["jax"]
            try:
                import warp  # noqa: F401

                impls.append("warp")
            except ImportError:
                print("warp-lang not importable: MJX impl='warp' skipped", flush=True)
        for impl in impls:
            rows += bench_mjx(impl, mjx_batches, args.ticks or (50 if args.full else 2))
    if "cpu" in backends:
        rows += bench_cpu(cpu_batches, args.ticks or 50, args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result = dict(scenario=str(SCENARIO), device=str(jax.devices()[0].device_kind), platform=platform.platform(),
                  cpu_count=os.cpu_count(), jax=jax.__version__, rows=rows)
    (out / "env_throughput.json").write_text(json.dumps(result, indent=1))
    print(f"wrote {out / 'env_throughput.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
