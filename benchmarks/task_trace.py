"""What the task model does in a closed-loop trial, method against method: Alg. 1's decisions and the modes.

Runs the same trials of one sweep cell for each method (C MuJoCo, full preset, one batch a method) and, from the
per-tick trace, writes for every trial: the outcome; the task model's counters (Track and Surpass decisions,
retries); the mode timeline (each stay in a mode, merged); when the first Approach began; and every Surpass
decision with its reason by Alg. 1's order of tests: too few points (N_pcl <= N_min), a shift of the chosen pose
(the distance from the tracked target is given), or a low TAM score (M <= M_min).

    python benchmarks/task_trace.py --config table1 --methods dbpf,dbpf-no-rs --trials 10,15,26 \
        --out benchmarks/results/cpu
    python benchmarks/task_trace.py --config table1 --methods dbpf --variant task.max_surpass=3 --trials ...
"""
import argparse
import json
import time

import numpy as np

import _track


def segments(t: np.ndarray, modes: np.ndarray) -> list[tuple[str, float, float]]:
    """(mode name, start s, duration s) of each stay in a mode, from a trace's per-tick modes."""
    from dbpf_jax import task

    out = []
    start = 0
    for k in range(1, len(modes) + 1):
        if k == len(modes) or modes[k] != modes[start]:
            end = t[k] if k < len(modes) else t[-1] + (t[1] - t[0] if len(t) > 1 else 0.0)
            out.append((task.Mode(int(modes[start])).name, round(float(t[start]), 2), round(float(end - t[start]), 2)))
            start = k
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    _track.add_args(ap)
    ap.add_argument("--methods", default="dbpf,dbpf-no-rs", help="comma-separated methods, each run on the trials")
    ap.add_argument("--variant", default="base",
                    help="controller overrides as in agent_ab.py, e.g. task.max_surpass=3 (default: none)")
    ap.add_argument("--out", required=True, help="folder for task_trace_<config>[_<variant>]_cpu.json")
    a = ap.parse_args(argv)

    from dbpf_jax import loop, task

    cfg, cell, trials, ep = _track.episodes(a, a.variant)
    tc = ep.cfg.agent.task
    decide_from = {int(task.Mode.OBSERVE), int(task.Mode.TRACK), int(task.Mode.SURPASS)}
    out = dict(config=a.config, cell=cell.label(), trials=trials, variant=a.variant, n_min=tc.n_min, m_min=tc.m_min,
               methods={})
    for method in a.methods.split(","):
        t0 = time.perf_counter()
        seeds = [cfg.trial_seed(cell, method, i) for i in trials]
        results, trace = loop.run_cpu(ep, method, seeds, record=True)
        run_s = time.perf_counter() - t0
        t = np.array([x["t"] for x in trace])
        modes = np.stack([x["mode"] for x in trace])  # (ticks, B), after each tick's step
        rows = []
        for i, (trial, r) in enumerate(zip(trials, results)):
            surpass = []  # the trace runs on until the batch ends; a trial that is done stays in DONE
            for k in range(1, len(t)):
                if k % ep.cfg.agent.depth_every or modes[k - 1, i] not in decide_from:
                    continue
                if modes[k, i] != task.Mode.SURPASS or not bool(trace[k]["found"][i]):
                    continue
                n_pts, m_tam = int(trace[k]["n_points"][i]), float(trace[k]["m_tam"][i])
                shift = float(np.linalg.norm(trace[k]["s_opt"][i][:3, 3] - trace[k]["s_prev"][i][:3, 3]))
                why = "points" if n_pts <= tc.n_min else "tam" if m_tam <= tc.m_min else "shift"
                surpass.append(dict(t=round(float(t[k]), 2), why=why, n_points=n_pts, m_tam=round(m_tam, 3),
                                    shift_mm=round(1000 * shift, 1)))
            seg = segments(t, modes[:, i])
            first_app = next((s for name, s, _ in seg if name == "APPROACH"), None)
            rows.append(dict(trial=trial, seed=seeds[i], success=r.success, failure=r.failure,
                             total_time=r.total_time, n_track=r.n_track, n_surpass=r.n_surpass, n_retry=r.n_retry,
                             first_approach_t=first_app,
                             approaches=sum(name == "APPROACH" for name, _, _ in seg),
                             picks=sum(name == "PICK" for name, _, _ in seg),
                             surpass_why={w: sum(s["why"] == w for s in surpass) for w in ("points", "shift", "tam")},
                             surpass=surpass, modes=seg))
        out["methods"][method] = dict(run_s=round(run_s, 1), picked=sum(r["success"] for r in rows), trials=rows)
        print(json.dumps(dict(method=method, picked=out["methods"][method]["picked"], of=len(rows),
                              run_s=round(run_s, 1),
                              surpass_why={w: sum(r["surpass_why"][w] for r in rows) for w in ("points", "shift",
                                                                                                  "tam")},
                              retries=sum(r["n_retry"] for r in rows))), flush=True)
    _track.write_json(a.out, f"task_trace_{a.config}{_track.variant_tag(a.variant)}_cpu.json", out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
