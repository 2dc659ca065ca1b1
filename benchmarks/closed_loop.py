"""Closed-loop throughput: episode-ticks per second of the whole DBPF loop on MJX against batch size.

One episode-tick is one 50 Hz control tick of one episode: the env step (`substeps` physics steps), the marker
frame (30 Hz), the wrist depth frame by ray casting (every `depth_every` ticks) and the controller step
(Kalman filter, perception + TAMN on depth ticks, task model, one MPPI iteration). Scene: middle bin, cluttered,
conveyor at 8 cm/s; method "dbpf". The batch is sharded over all local devices (loop_mjx.run_mjx's layout).
Compile time (lower + compile of one `chunk_ticks` chunk) is reported apart from the run time of `--chunks`
chunks after one warm-up chunk; the clock stops on jax.block_until_ready.

    python benchmarks/closed_loop.py --out results/           # CPU sizes: batch 1, 2; fast controller, 1 object
    python benchmarks/closed_loop.py --out results/ --full    # GPU sizes: batch 64 .. 4096; full controller, 11 objects
    python benchmarks/closed_loop.py --out results/ --full --variant NAME    # a candidate form (_variants.py)
    python benchmarks/closed_loop.py --out results/ --full --batches 8192 --controller-group 512    # the
        controller 512 episodes at a time (its scratch memory is most of the loop's), physics on all 8,192
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import numpy as np  # noqa: E402

import _variants  # noqa: E402

from dbpf_jax import loop, loop_mjx  # noqa: E402
from dbpf_jax.commands.sweep import add_deterministic_arguments, apply_deterministic  # noqa: E402
from dbpf_jax.experiments import Cell  # noqa: E402


def _host_peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _device_peak_mb():
    """Peak bytes in use over all local devices (MiB); None where the device keeps no statistics (CPU)."""
    peaks = []
    for d in jax.local_devices():
        try:
            stats = d.memory_stats() or {}
        except Exception:  # noqa: BLE001 - CPU devices have no memory stats
            stats = {}
        if "peak_bytes_in_use" in stats:
            peaks.append(stats["peak_bytes_in_use"] / 2**20)
    return max(peaks) if peaks else None


def bench(ep: loop.Episodes, batches, chunks: int) -> list[dict]:
    rows = []
    for B in batches:
        t0 = time.perf_counter()
        carry, B_pad, (abl, dyn) = loop_mjx.initial_carry(ep, list(range(B)))
        jax.block_until_ready(carry)
        print(json.dumps(dict(batch=B, initial_carry_s=time.perf_counter() - t0)), flush=True)  # before the compile
        t0 = time.perf_counter()
        compiled = loop_mjx.compiled_chunk(ep, B_pad)  # the executable run_mjx runs (the memory fit's)
        t_compile = time.perf_counter() - t0
        carry, _ = compiled(carry, abl, dyn)  # warm-up chunk
        jax.block_until_ready(carry)
        n0 = int(carry[1])
        t0 = time.perf_counter()
        for _ in range(chunks):
            carry, _ = compiled(carry, abl, dyn)
        jax.block_until_ready(carry)
        t_run = time.perf_counter() - t0
        ticks = int(carry[1]) - n0  # ticks that ran (all episodes done stops the loop early)
        met = jax.tree_util.tree_map(np.asarray, carry[2]["env"].tick.metrics)
        rows.append(dict(batch=B, batch_padded=B_pad, devices=len(jax.devices()), ticks=ticks,
                         chunk_ticks=ep.cfg.chunk_ticks, compile_s=t_compile, run_s=t_run,
                         episode_ticks_per_s=B_pad * ticks / t_run if ticks else None,
                         realtime_factor=B_pad * ticks * ep.dt / t_run if ticks else None,
                         unstable=int(met.unstable[:B].sum()), successes=int(met.success[:B].sum()),
                         host_peak_mb=_host_peak_mb(), device_peak_mb=_device_peak_mb()))
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--full", action="store_true", help="GPU sizes: batch 64..4096, full controller, 11 objects")
    ap.add_argument("--batches", type=int, nargs="*", help="override the batch sizes")
    ap.add_argument("--chunks", type=int, default=None, help="timed chunks of chunk_ticks ticks (default 4 / 1)")
    ap.add_argument("--chunk-ticks", type=int, default=None, help="ticks per jitted call (default 50 / 5)")
    ap.add_argument("--mjx-impl", choices=("jax", "warp"), default="jax", help="MJX's JAX or Warp implementation")
    ap.add_argument("--variant", default="base",
                    help="the controller's form: base (as committed) or candidates of _variants.py joined by '+'")
    ap.add_argument("--controller-group", type=int, default=None, metavar="G",
                    help="the controller step G episodes at a time (LoopConfig.controller_group; default: the batch)")
    add_deterministic_arguments(ap, "what a bit-reproducible run costs")
    ap.add_argument("--out", type=Path, help="directory for closed_loop.json")
    a = ap.parse_args(argv)
    apply_deterministic(a)  # before JAX's first computation
    if a.controller_group is not None and a.controller_group < 1:
        raise SystemExit(f"--controller-group: allowed an integer >= 1; got {a.controller_group}")
    try:
        _variants.apply(a.variant)
    except ValueError as e:
        raise SystemExit(f"--{e}")
    if a.full:
        cell, lc = Cell("middle", 11, "cluttered", "constant", 0.08), loop.LoopConfig.quality("full")
        batches, chunks, chunk_ticks = a.batches or [64, 256, 1024, 4096], a.chunks or 4, a.chunk_ticks or 50
    else:
        cell, lc = Cell("middle", 1, "cluttered", "constant", 0.08), loop.LoopConfig.quality("fast")
        batches, chunks, chunk_ticks = a.batches or [1, 2], a.chunks or 1, a.chunk_ticks or 5
    lc = dataclasses.replace(lc, chunk_ticks=chunk_ticks, mjx_impl=a.mjx_impl, controller_group=a.controller_group)
    loop.log_to_stderr()  # the chunk program's trace + lower and compile times as they end
    t0 = time.perf_counter()
    ep = loop.Episodes(cell, "mjx", lc)
    t_build = time.perf_counter() - t0
    rows = bench(ep, batches, chunks)
    dev = jax.devices()[0]
    c = lc.agent
    res = dict(benchmark="closed_loop", device=f"{dev.platform}:{dev.device_kind}", n_devices=len(jax.devices()),
               host=platform.processor() or platform.machine(), cpu_count=os.cpu_count(),
               load_avg=os.getloadavg(), full=a.full, mjx_impl=a.mjx_impl, variant=a.variant,
               controller_group=a.controller_group, deterministic=a.deterministic,
               deterministic_max_records=a.deterministic_max_records,
               cell=dataclasses.asdict(cell),
               camera=[c.intr.width, c.intr.height], mppi_samples=c.controller.mppi.num_samples,
               mppi_horizon=c.controller.mppi.horizon, build_s=t_build, rows=rows)
    if a.out:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "closed_loop.json").write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
