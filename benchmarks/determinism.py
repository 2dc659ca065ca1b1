"""Does MJX Warp's physics repeat bit for bit from one process to the next, with and without sim.make_deterministic?

Physics only (env_throughput.py's scene: middle bin, 11 cluttered objects, 8 cm/s, the arm holding its home pose):
each of --modes runs in a child process of its own (the mode is process-wide), from the same resets, for --ticks
control ticks, and saves its final state; then every pair of runs is compared leaf by leaf (the leaves not
bit-equal, the largest difference of the objects' positions) and each run's env-steps/s is reported (compile
apart, blocked on the output), so the mode's cost in physics is here too; mode "xla" sets XLA's half of it alone,
"nocapture" runs MJX Warp without graph capture and no mode (the capture's share of the cost).
On a GPU two runs without the mode part (the atomics' order); with it they should be bit-equal. On a CPU all are
(checked 2026-12-24: 25 ticks, 5 objects), but Warp applies the mode on CUDA devices only, so that shows the
plumbing alone.

In the mode MJX Warp runs without CUDA-graph capture (sim.put_mjx_model: Warp checks its deterministic buffers for
overflow only outside a capture); --graph-capture keeps the capture, as the H100 run of 2026-12-24 had it (15x
slower physics, half the episodes blown up, no repeat). --max-records N raises Warp's per-thread record bound
(deterministic_max_records) where an overflow is reported.

    python benchmarks/determinism.py --out DIR [--modes off,off,run_to_run,run_to_run] [--batch 256] [--ticks 100]
        [--max-records N] [--graph-capture]
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

# xla: XLA's flag alone (sim.XLA_DETERMINISTIC_FLAG), no Warp mode; nocapture: neither, MJX Warp without CUDA-graph
# capture (as the mode runs it): the capture's share of the mode's cost
MODES = ("off", "xla", "nocapture", "run_to_run", "gpu_to_gpu")


def child(mode: str, batch: int, ticks: int, objects: int, out: str, max_records: int = 0,
          graph_capture: bool = False) -> None:
    """One run in this process: the mode first (before JAX starts), then the physics; its state to `out` (.npz)
    and its timing to `out`.json."""
    if mode == "xla":  # what XLA's half of the mode costs and changes, apart from Warp's
        from dbpf_jax.sim import add_xla_deterministic_flag

        add_xla_deterministic_flag()
    elif mode == "nocapture":  # what running without the capture costs, apart from the mode
        from dbpf_jax import sim

        sim.WARP_GRAPH_CAPTURE = False
    elif mode != "off":
        from dbpf_jax.sim import make_deterministic

        make_deterministic(mode, max_records=max_records, graph_capture=graph_capture)
    import dataclasses

    import jax
    import warp as wp  # its deterministic_max_records in effect, recorded (0 where the mode never set it)

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from env_throughput import SCENARIO, _hold

    from dbpf_jax import sim

    p = sim.make_env(dataclasses.replace(SCENARIO, n_objects=objects), "mjx", impl="warp").params
    keys = jax.random.split(jax.random.PRNGKey(7), batch)

    def run(keys, cmd):
        st = jax.vmap(lambda k: sim.reset(p, k, batch))(keys)
        return jax.lax.fori_loop(0, ticks, lambda _, s: jax.vmap(lambda s_, c_: sim.step(p, s_, c_))(s, cmd), st)

    cmd = _hold(batch)
    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(keys, cmd).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    st = jax.block_until_ready(compiled(keys, cmd))
    run_s = time.perf_counter() - t0  # the first run: Warp's kernels load (and compile) inside it
    t0 = time.perf_counter()
    st = jax.block_until_ready(compiled(keys, cmd))  # again from the same resets: the timed run, and the state kept
    timed_s = time.perf_counter() - t0
    leaves = {jax.tree_util.keystr(k): np.asarray(x) for k, x in jax.tree_util.tree_leaves_with_path(st)}
    np.savez(out, **{f"leaf{i}": v for i, v in enumerate(leaves.values())}, names=np.array(list(leaves)))
    dev = jax.devices()[0]
    Path(out + ".json").write_text(json.dumps(dict(
        mode=mode, graph_mode=p.mx.opt._impl.graph_mode.name,
        max_records=int(wp.config.deterministic_max_records), device=f"{dev.platform}:{dev.device_kind}",
        compile_s=compile_s, first_run_s=run_s,
        run_s=timed_s, env_steps_per_s=batch * ticks * p.substeps / timed_s,
        unstable=int(np.asarray(st.tick.metrics.unstable).sum()))))


def compare(a: str, b: str) -> dict:
    """Two saved states leaf by leaf: how many leaves are not bit-equal, and the largest difference of qpos."""
    x, y = np.load(a), np.load(b)
    names = list(x["names"])
    differ, worst = [], 0.0
    for i, name in enumerate(names):
        u, v = x[f"leaf{i}"], y[f"leaf{i}"]
        if not np.array_equal(u, v, equal_nan=np.issubdtype(u.dtype, np.floating)):
            differ.append(name)
            if "qpos" in name:
                worst = max(worst, float(np.nanmax(np.abs(u.astype(np.float64) - v.astype(np.float64)))))
    return dict(leaves=len(names), leaves_differ=len(differ), qpos_max_abs_diff=worst, differ=differ[:8])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="folder for determinism.json")
    ap.add_argument("--modes", default="off,off,run_to_run,run_to_run",
                    help=f"comma list of {MODES}, a child process each (default %(default)s)")
    ap.add_argument("--batch", type=int, default=256, help="episodes (worlds)")
    ap.add_argument("--ticks", type=int, default=100, help="control ticks (50 Hz) of physics")
    ap.add_argument("--objects", type=int, default=11, help="objects in the middle bin")
    ap.add_argument("--max-records", type=int, default=0,
                    help="in the mode: Warp's deterministic_max_records (default 0: Warp's static bound)")
    ap.add_argument("--graph-capture", action="store_true",
                    help="in the mode: keep MJX Warp's CUDA-graph capture (overflows then go unchecked)")
    ap.add_argument("--child", nargs=2, metavar=("MODE", "FILE"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    for name, v, lo in (("--batch", a.batch, 1), ("--ticks", a.ticks, 1), ("--objects", a.objects, 1),
                         ("--max-records", a.max_records, 0)):
        if v < lo:
            raise SystemExit(f"{name}: allowed an integer >= {lo}; got {v}")
    if a.child:
        child(a.child[0], a.batch, a.ticks, a.objects, a.child[1], a.max_records, a.graph_capture)
        return 0
    modes = [m.strip() for m in a.modes.split(",") if m.strip()]
    if len(modes) < 2 or not set(modes) <= set(MODES):
        raise SystemExit(f"--modes: allowed a comma list of at least two of {MODES}; got {a.modes!r}")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = []
    for i, mode in enumerate(modes):
        f = str(out / f"state_{i}_{mode}.npz")
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, __file__, "--out", a.out, "--batch", str(a.batch), "--ticks",
                            str(a.ticks), "--objects", str(a.objects), "--max-records", str(a.max_records),
                            *(["--graph-capture"] if a.graph_capture else []), "--child", mode, f], capture_output=True,
                           text=True)
        if r.returncode != 0:
            raise SystemExit(f"run {i} ({mode}) failed:\n{r.stderr[-3000:]}")
        runs.append(dict(json.loads(Path(f + ".json").read_text()), process_s=time.perf_counter() - t0, file=f))
        print(json.dumps(runs[-1]), flush=True)
    pairs = [dict(a=i, b=j, modes=[modes[i], modes[j]], **compare(runs[i]["file"], runs[j]["file"]))
             for i, j in itertools.combinations(range(len(modes)), 2)]
    res = dict(benchmark="determinism", device=runs[0]["device"], batch=a.batch, ticks=a.ticks, objects=a.objects,
               xla_flags=os.environ.get("XLA_FLAGS", ""), runs=runs, pairs=pairs)
    for f in out.glob("state_*.npz*"):
        f.unlink()  # the states are large at GPU batches; the comparison is what is kept
    for r in runs:
        del r["file"]
    (out / "determinism.json").write_text(json.dumps(res, indent=1))
    for pr in pairs:
        print(json.dumps({k: pr[k] for k in ("modes", "leaves", "leaves_differ", "qpos_max_abs_diff")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
