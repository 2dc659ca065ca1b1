"""How far the bin filter's estimate is from the true bin in closed-loop episodes, under variants of its settings.

Runs trials of one sweep cell on the C MuJoCo back end (full preset, one batch a variant, `loop.run_cpu` with its
trace) and, per trial, compares the filter's planar position at each tick (`kf_x`, the estimate the controller
plans with) with the bin's true position at that tick's start, from the bin's first fused marker frame on:
median, 95th percentile and maximum of the error, the maneuver detections (`KFState.n_maneuvers`) and the outcome.

    python benchmarks/filter_error.py --config table2 --cell 1 --trials 0,1,2,3,4 \
        --variant base --variant kalman.latency=0.0666667 --out benchmarks/results/cpu
"""
import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

import _track
from agent_ab import apply_overrides


def errors(trace, i: int) -> np.ndarray:
    """|estimate - truth| (m) of episode i at every tick after the filter's first fused frame."""
    out = []
    for prev, r in zip(trace, trace[1:]):
        kx = r["kf_x"][i]
        if not np.any(kx[:2]):  # not yet initialised
            continue
        truth = prev["bin_pose"][i]  # after the previous step: the pose at this tick's start
        out.append(np.hypot(kx[0] - truth[0], kx[1] - truth[1]))
    return np.asarray(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    _track.add_args(ap)
    ap.add_argument("--variant", action="append", required=True,
                    help="'base' or 'path=value,...' of agent.DBPFConfig (repeat), as agent_ab.py")
    ap.add_argument("--out", required=True, help="folder for filter_error_cpu.json")
    a = ap.parse_args(argv)

    from dbpf_jax import loop

    cfg, cell, trials = _track.cell_trials(a)  # each variant builds its own Episodes
    seeds = [cfg.trial_seed(cell, a.method, t) for t in trials]
    base = loop.LoopConfig.quality("full")
    result = dict(config=a.config, cell=cell.key, method=a.method, trials=trials, backend="cpu", variants=[])
    for name in a.variant:
        lc = dataclasses.replace(base, agent=apply_overrides(base.agent, name))
        t0 = time.perf_counter()
        res, trace = loop.run_cpu(loop.Episodes(cell, "cpu", lc), a.method, seeds, record=True)
        rows = []
        for i, (t, r) in enumerate(zip(trials, res)):
            e = errors(trace, i) * 1e3
            rows.append(dict(trial=t, success=bool(r.success), collision=bool(r.collision), total_time=r.total_time,
                             n_maneuvers=int(trace[-1]["n_maneuvers"][i]), err_median_mm=float(np.median(e)),
                             err_p95_mm=float(np.percentile(e, 95)), err_max_mm=float(e.max())))
            print(json.dumps(dict(variant=name, **rows[-1])), flush=True)
        result["variants"].append(dict(variant=name, wall_s=round(time.perf_counter() - t0, 1), trials=rows))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "filter_error_cpu.json").write_text(json.dumps(result, indent=1))
    print(f"wrote {out / 'filter_error_cpu.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
