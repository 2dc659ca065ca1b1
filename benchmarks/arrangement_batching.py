"""Does a batch's make-up change an episode? Table III's neat and cluttered cells of a bin share one MJX batch and
program (`loop.program_key`); this runs the same episodes three ways and compares each episode's state after T
ticks, leaf by leaf, bit for bit:

  mixed:  one batch [cluttered seed A, neat seed B] on the cluttered cell's Episodes (the sweep's shared batch)
  own:    [cluttered A, cluttered B] on the cluttered cell's Episodes, [neat A, neat B] on the neat cell's own
          (each arrangement apart, as the sweep batched them before 2026-12-24 17:00)

The cluttered episode of `mixed` is checked against lane 0 of the cluttered batch, the neat one against lane 1 of
the neat batch. MJX's Warp implementation keeps one contact buffer for all the worlds of a batch, so this is where
a batch-mate could reach an episode. On a GPU a batch need not repeat itself (the contact kernels' atomics), so
`--repeat` also runs the cluttered batch a second time: the bar the other comparisons are held to.
`--deterministic` runs it all in sim.make_deterministic's mode: on a GPU the repeat should then be bit-equal, and
the mixed batch is checked bit for bit as on a CPU.

    python benchmarks/arrangement_batching.py --out DIR [--impl warp|jax] [--ticks 100] [--quality fast|full]
        [--repeat] [--deterministic [run_to_run|gpu_to_gpu]] [--deterministic-max-records N]
"""

import argparse
import dataclasses
import json
import os
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from dbpf_jax import loop, loop_mjx  # noqa: E402
from dbpf_jax.commands.sweep import add_deterministic_arguments, apply_deterministic  # noqa: E402
from dbpf_jax.experiments import Cell  # noqa: E402


def run(ep: loop.Episodes, seeds, cells, ticks: int) -> dict[str, np.ndarray]:
    """The batch's state after `ticks` ticks (whole chunks): host arrays by leaf path."""
    carry, B_pad, (abl, dyn) = loop_mjx.initial_carry(ep, seeds, cells=cells)
    chunk = loop_mjx.compiled_chunk(ep, B_pad)
    while int(carry[0]) < ticks:
        carry, _ = chunk(carry, abl, dyn)
    return {jax.tree_util.keystr(k): np.asarray(x) for k, x in jax.tree_util.tree_leaves_with_path(carry[2])}


def lane_diff(a: dict, i: int, b: dict, j: int, batch: int) -> dict:
    """How episode i of state a differs from episode j of state b (both of `batch` episodes): the per-episode
    leaves (leading axis the batch) not bit-equal, and the largest absolute difference over the float ones; leaves
    of another leading size (MJX Warp's buffers shared by the batch's worlds, empty ones) are counted apart, not
    compared."""
    differ, worst, shared = [], 0.0, 0
    for name, x in a.items():
        y = b[name]
        if x.ndim == 0 or x.shape[0] != batch:
            shared += 1
            continue
        u, v = x[i], y[j]
        if not np.array_equal(u, v, equal_nan=np.issubdtype(u.dtype, np.floating)):
            differ.append(name)
            if np.issubdtype(u.dtype, np.floating):
                worst = max(worst, float(np.nanmax(np.abs(u.astype(np.float64) - v.astype(np.float64)))))
    return dict(leaves=len(a) - shared, leaves_differ=len(differ), max_abs_diff=worst, not_per_episode=shared,
                differ=differ[:8])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--impl", choices=("warp", "jax"), default="warp", help="MJX implementation")
    p.add_argument("--quality", choices=("fast", "full"), default="fast")
    p.add_argument("--ticks", type=int, default=100, help="ticks to run (rounded up to whole chunks of 25)")
    p.add_argument("--bin", default="small", choices=("small", "middle", "large"))
    p.add_argument("--repeat", action="store_true", help="also run the cluttered batch again (the GPU's bar)")
    add_deterministic_arguments(p, "with --repeat on a GPU, whether the batch then repeats bit for bit")
    args = p.parse_args(argv)
    apply_deterministic(args)  # before JAX's first computation
    if args.ticks < 1:
        raise SystemExit(f"--ticks: allowed an integer >= 1; got {args.ticks}")
    lc = dataclasses.replace(loop.LoopConfig.quality(args.quality), mjx_impl=args.impl, chunk_ticks=25)
    cell = lambda a: Cell(args.bin, 5, a, "constant", 0.08)  # noqa: E731  (Table III's bins hold 5 objects)
    clut, neat = cell("cluttered"), cell("neat")
    if loop.program_key(clut) != loop.program_key(neat):
        raise SystemExit(f"--bin {args.bin}: its arrangements do not share a program")
    seeds = [11, 12]
    B = len(seeds)
    t0 = time.perf_counter()
    ep_c = loop.Episodes(clut, "mjx", lc)
    ep_n = loop.Episodes(neat, "mjx", lc)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    mixed = run(ep_c, seeds, [clut, neat], args.ticks)
    own_c = run(ep_c, seeds, [clut, clut], args.ticks)
    own_n = run(ep_n, seeds, [neat, neat], args.ticks)
    out = dict(benchmark="arrangement_batching", device=f"{jax.default_backend()}:{jax.devices()[0].device_kind}",
               impl=args.impl, quality=args.quality, bin=args.bin, seeds=seeds, ticks=int(args.ticks),
               deterministic=args.deterministic, deterministic_max_records=args.deterministic_max_records,
               build_s=build_s,
               cluttered_mixed_vs_own=lane_diff(mixed, 0, own_c, 0, B),
               neat_mixed_vs_own=lane_diff(mixed, 1, own_n, 1, B),
               arrangements_differ=lane_diff(own_c, 1, own_n, 1, B))  # the same seed, two layouts: not equal
    if args.repeat:
        out["cluttered_repeat"] = lane_diff(own_c, 0, run(ep_c, seeds, [clut, clut], args.ticks), 0, B)
    out["run_s"] = time.perf_counter() - t0
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "arrangement_batching.json"), "w") as f:
        json.dump(out, f, indent=1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
