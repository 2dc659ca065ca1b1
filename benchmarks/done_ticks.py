"""How much of a batch's work goes to episodes that are already done, and what they change after it.

    python benchmarks/done_ticks.py [--config table1 --cell 0 --trials 0,1,...,7] [--out FILE.json]

A batch (both back ends) runs every episode, the controller and the physics, until *all* of them are done
(success or unstable) or the tick limit: one episode that never picks keeps the whole batch to the limit. This
runs one cell's trials as one batch on C MuJoCo (the full preset, the sweeps' CPU batch) and records, per
episode, the tick at which it was done, and which of its latched results changed after that tick (a collision
latched after the success, a smaller min_env_dist): what freezing a done episode would change in the results.

Reports: ticks the batch ran, each episode's done tick, the share of episode-ticks spent after done (the work an
early exit per episode could save), and the episodes whose collision or min_env_dist changed after done.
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
    a = ap.parse_args()

    cfg, cell, trials, ep = _track.episodes(a)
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
    # an episode's work ends at its done tick (inclusive); one never done works every tick the batch ran
    work = np.where(done_tick >= 0, done_tick + 1, ran)
    summary = dict(config=a.config, cell=a.cell, method=a.method, trials=trials, n_ticks_limit=int(ep.n_ticks),
                   ticks_run=int(ran), episode_ticks=int(n * ran), episode_ticks_before_done=int(work.sum()),
                   share_after_done=float(1 - work.sum() / (n * ran)),
                   collisions_after_done=sum(r["collision_after_done"] for r in rows),
                   min_env_dist_lowered_after_done=sum(
                       r["min_env_dist_at_done"] is not None and r["min_env_dist_final"] < r["min_env_dist_at_done"]
                       for r in rows))
    print(json.dumps(summary))
    for r in rows:
        print(r)
    if a.out:
        _track.write_json(Path(a.out).parent, Path(a.out).name, dict(summary=summary, episodes=rows))


if __name__ == "__main__":
    main()
