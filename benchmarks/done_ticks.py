"""How much of a batch's work goes to episodes that are already done, and that a done episode changes nothing.

    python benchmarks/done_ticks.py [--config table1 --cell 0 --trials 0,1,...,7] [--out FILE.json]
    python benchmarks/done_ticks.py --backend mjx [--mjx-impl warp] [--controller-group 25] --trials 0-99 ...

A batch (both back ends) runs until *all* of its episodes are done (success or unstable) or the tick limit: one
episode that never picks keeps the whole batch to the limit. An episode done stays as it ended (since
2026-12-24 11:00; before, it was stepped and controlled on, and its latched results could change after its done
tick): it is no longer stepped, sensed or controlled, and the controller and the depth frame's ray cast skip the
groups that hold only done episodes (`loop.grouped_vmap(live=True)`). This runs one cell's trials as one batch at
the full preset, on C MuJoCo (the sweeps' CPU batch) or MJX (`run_mjx` with its trace), and records per episode
the tick at which it was done and whether anything of it changed after that tick.

Reports: ticks the batch ran, each episode's done tick, the share of episode-ticks after done (what stepping done
episodes would have cost), the share of controller group-ticks skipped at --controller-group (the work the skip
saves), and the episodes whose results (C MuJoCo: collision, min_env_dist; MJX: arm joints, mode) changed after
done: zero, by construction, unless the freeze is broken.
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _track  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    _track.add_args(ap)
    ap.set_defaults(trials="0,1,2,3,4,5,6,7")
    ap.add_argument("--out", default=None, help="write the per-episode rows as JSON here")
    ap.add_argument("--backend", choices=("cpu", "mjx"), default="cpu")
    ap.add_argument("--mjx-impl", choices=("jax", "warp"), default="jax")
    ap.add_argument("--controller-group", type=int, default=None,
                    help="the loop's controller_group (default: the back end's, loop.default_controller_group)")
    a = ap.parse_args()
    if "-" in a.trials:  # "0-99": a range
        lo, hi = (int(x) for x in a.trials.split("-"))
        a.trials = ",".join(str(i) for i in range(lo, hi + 1))
    if a.backend == "mjx":
        return main_mjx(a)

    cfg, cell, trials, ep = _track.episodes(a)
    if a.controller_group is not None:
        import dataclasses

        from dbpf_jax import loop

        ep = loop.Episodes(cell, "cpu", dataclasses.replace(ep.cfg, controller_group=a.controller_group))
    n = len(trials)
    done_tick = np.full(n, -1)
    at_done: dict[int, dict] = {}
    last = {"k": -1}

    def on_tick(k, state, cmd, depth):
        m = state.tick.metrics
        done = np.asarray(m.success) | np.asarray(m.unstable)
        for i in np.flatnonzero(done & (done_tick < 0)):
            done_tick[i] = k
            at_done[int(i)] = dict(collision=bool(np.asarray(m.collision)[i]),
                                   min_env_dist=float(np.asarray(m.min_env_dist)[i]))
        last["k"] = k
        last["m"] = m

    res = _track.run(a, cfg, cell, ep, trials, on_tick)
    ran = last["k"] + 1
    m = last["m"]
    rows = []
    for i, t in enumerate(trials):
        d = at_done.get(i)
        rows.append(dict(trial=t, success=bool(res[i].success), total_time=res[i].total_time,
                         done_tick=int(done_tick[i]) if done_tick[i] >= 0 else None,
                         collision_after_done=bool(d and not d["collision"] and np.asarray(m.collision)[i]),
                         min_env_dist_at_done=d["min_env_dist"] if d else None,
                         min_env_dist_final=float(np.asarray(m.min_env_dist)[i])))
    summary = dict(config=a.config, cell=a.cell, method=a.method, backend="cpu", trials=trials,
                   **work_shares(done_tick, ran, ep),
                   collisions_after_done=sum(r["collision_after_done"] for r in rows),
                   min_env_dist_lowered_after_done=sum(
                       r["min_env_dist_at_done"] is not None and r["min_env_dist_final"] < r["min_env_dist_at_done"]
                       for r in rows))
    print(json.dumps(summary))
    for r in rows:
        print(r)
    if a.out:
        _track.write_json(Path(a.out).parent, Path(a.out).name, dict(summary=summary, episodes=rows))


def work_shares(done_tick, ran: int, ep) -> dict:
    """The batch's episode-ticks before and after done, and the controller group-ticks its groups skip: at tick k
    the L live episodes fill ceil(L / G) of the S groups (`loop.grouped_vmap(live=True)`)."""
    import math

    from dbpf_jax.loop import group_layout

    n = len(done_tick)
    # an episode's work ends at its done tick (inclusive); one never done works every tick the batch ran
    work = np.where(done_tick >= 0, done_tick + 1, ran)
    group = ep.cfg.controller_group
    S, G = group_layout(n, group)
    live = [int(np.sum(work > k)) for k in range(ran)]  # live episodes at the start of each tick
    run_groups = sum(math.ceil(L / G) for L in live)
    return dict(n_ticks_limit=int(ep.n_ticks), ticks_run=int(ran), episode_ticks=int(n * ran),
                episode_ticks_before_done=int(work.sum()), share_after_done=float(1 - work.sum() / (n * ran)),
                controller_group=group, groups=S, group_ticks=S * ran, group_ticks_run=run_groups,
                share_group_ticks_skipped=float(1 - run_groups / (S * ran)))


def main_mjx(a):
    """The trials as one run_mjx batch with its trace: an episode is done at the tick before its first row of
    mode -1; after it, its arm joints must stay bit for bit and its mode -1."""
    import dataclasses
    import time

    import jax

    from dbpf_jax import loop
    from dbpf_jax.loop_mjx import run_mjx

    cfg, cell, trials = _track.cell_trials(a)
    lc = dataclasses.replace(_track.loop_config(), mjx_impl=a.mjx_impl,
                             controller_group=a.controller_group or loop.default_controller_group("mjx"))
    ep = loop.Episodes(cell, "mjx", lc)
    t0 = time.perf_counter()
    res, trace = run_mjx(ep, a.method, [cfg.trial_seed(cell, a.method, i) for i in trials], record=True)
    wall = time.perf_counter() - t0
    mode = np.stack([t["mode"] for t in trace])  # (ticks, B)
    q = np.stack([t["q"] for t in trace])  # (ticks, B, 7)
    ran, n = mode.shape
    stopped = mode < 0
    first = np.where(stopped.any(0), stopped.argmax(0), -1)  # first tick of each episode's frozen rows
    done_tick = np.where(first >= 0, first - 1, -1)
    rows, changed = [], 0
    for i, t in enumerate(trials):
        f = first[i]
        ok = bool(f < 0 or (np.all(stopped[f:, i]) and np.all(q[f - 1:, i] == q[f - 1, i])))
        changed += not ok
        rows.append(dict(trial=t, success=bool(res[i].success), total_time=res[i].total_time,
                         done_tick=int(done_tick[i]) if f >= 0 else None, unchanged_after_done=ok))
    summary = dict(config=a.config, cell=a.cell, method=a.method, backend="mjx", mjx_impl=a.mjx_impl,
                   device=str(jax.devices()[0].device_kind), trials=trials, wall_s=wall,
                   timing=getattr(ep, "timing", None), **work_shares(done_tick, ran, ep),
                   picked=sum(r["success"] for r in rows), episodes_changed_after_done=changed)
    print(json.dumps(summary))
    for r in rows:
        print(r)
    if a.out:
        _track.write_json(Path(a.out).parent, Path(a.out).name, dict(summary=summary, episodes=rows))


if __name__ == "__main__":
    main()
