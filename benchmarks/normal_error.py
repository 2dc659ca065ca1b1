"""How far the tracked suction pose's axis is from the true surface normal, in the closed loop (C MuJoCo).

    python benchmarks/normal_error.py --trials 24,25,0,7 [--method dbpf] [--config table1]

Every 5th tick (a depth frame) of each episode in Track, a MuJoCo ray (mj_ray, which returns the hit geom's
normal) is cast along the target pose's approach axis from 1 cm past it, with the Kalman look-ahead taken back
off (the Track target leads the bin by r = v_bin * lookahead, about 8 mm at 8 cm/s; here the bin's true velocity
is used). The angle between the axis and the hit surface's inward normal is what the seal rule tests
(EnvConfig.align_max_deg = 25 deg) when the cup lands at the chosen point. A centre ray does not see the rim.
"""
import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _track  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    _track.add_args(ap)
    ap.add_argument("--out", default=None, help="write the per-frame errors as JSON here")
    a = ap.parse_args()

    import mujoco

    cfg, cell, trials, ep = _track.episodes(a)
    m = ep.sc.model
    obj_geoms = {int(g) for g in np.asarray(ep.env.ids["obj_geom"])}
    rows = []

    def on_tick(k, state, cmd, depth):
        for i, d, z, p in _track.track_targets(ep, k, state, cmd):
            gid, nrm = np.zeros(1, np.int32), np.zeros(3)
            dist = mujoco.mj_ray(m, d, p + 0.01 * z, z, None, 1, -1, gid, nrm)
            if 0 <= dist <= 0.2 and int(gid[0]) in obj_geoms:
                rows.append(dict(trial=trials[i], tick=k, error_deg=math.degrees(math.acos(np.clip(-nrm @ z, -1, 1)))))

    res = _track.run(a, cfg, cell, ep, trials, on_tick)
    e = np.array([r["error_deg"] for r in rows])
    summary = dict(trials=trials, success=[bool(r.success) for r in res], frames=len(e),
                   median_deg=float(np.median(e)), p90_deg=float(np.percentile(e, 90)), max_deg=float(e.max()),
                   over_25deg=float(np.mean(e > 25)))
    print(json.dumps(summary))
    for t in trials:
        print(t, [round(r["error_deg"], 1) for r in rows if r["trial"] == t])
    if a.out:
        with open(a.out, "w") as f:
            json.dump(dict(summary=summary, frames=rows), f, indent=1)


if __name__ == "__main__":
    main()
