"""Does the wrist camera's resolution let bad seals through? The seal score from depth against the true geometry.

    python benchmarks/seal_resolution.py --trials 0,1,2,3 [--sizes 96x54,192x108,384x216] [--out FILE.json]

The closed loop runs on C MuJoCo (Table I's cell, full preset, the shipped 96 x 54 camera). At every depth frame
of an episode in Track, at the Track target (its Kalman look-ahead taken back off, as in normal_error.py) and its
approach axis:
  - perceived seal: `perception.score_candidates` on a depth image rendered from the wrist camera's pose at each
    size in --sizes (clean, and with the D435 noise model), the same code and frame the controller uses;
  - true seal: the same SuctionNet formula (`perception.seal_score`) on the same ring and disc sample points, but
    each point read by a MuJoCo ray (`mj_ray`) cast along the axis onto the scene's real geometry (robot geoms
    skipped), so it has the surface at the ring exactly instead of interpolated from 6 mm pixels.
Frames where the surface is not within 1 cm of the target (Track holding the observe pose) are skipped.
A miss is a frame whose perceived seal is >= --good while the true one is < --bad: the controller holds a target
that the cup cannot seal. The table gives, per size, the miss rate, the mean |perceived - true| and the Pearson
correlation over the same frames.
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
    ap.add_argument("--sizes", default="96x54,192x108,384x216", help="comma-separated WxH depth sizes to score at")
    ap.add_argument("--good", type=float, default=0.5, help="a perceived seal at or above this counts as accepted")
    ap.add_argument("--bad", type=float, default=0.2, help="a true seal below this counts as one the cup fails")
    ap.add_argument("--out", default=None, help="write the per-frame scores as JSON here")
    a = ap.parse_args()
    try:
        sizes = [tuple(int(v) for v in s.lower().split("x")) for s in a.sizes.split(",")]
        if any(len(s) != 2 or min(s) < 8 for s in sizes):
            raise ValueError
    except ValueError:
        raise SystemExit(f"--sizes: allowed comma-separated WxH with W, H >= 8 (e.g. 96x54); got {a.sizes!r}")

    import jax
    import jax.numpy as jnp
    import mujoco

    from dbpf_jax import sensors
    from dbpf_jax import perception as perc

    cfg, cell, trials, ep = _track.episodes(a)
    m = ep.sc.model
    pcfg = ep.cfg.agent.perception
    robot_root = int(m.body_rootid[ep.flange_body])
    robot_geom = np.array([int(m.body_rootid[m.geom_bodyid[g]]) == robot_root for g in range(m.ngeom)])
    standoff = ep.cfg.agent.task.standoff
    skipped = [0]
    offsets = perc.seal_offsets(pcfg)  # (S, 2)
    intrs = {s: perc.d435_depth(*s) for s in sizes}
    score = {s: jax.jit(lambda d, T, p, n, i=intrs[s]: perc.score_candidates(d, i, T, p[None], n[None], p[None],
                                                                              pcfg)[0][0]) for s in sizes}
    noise = {s: jax.jit(lambda d, k, i=intrs[s]: sensors.add_depth_noise(d, k, i)) for s in sizes}
    true_seal = jax.jit(lambda q, ok: perc.seal_score(q, ok, pcfg.suction))
    rows = []

    def ray(d, start, z):
        """First non-robot hit along z from start: distance (inf if none within 0.1 m)."""
        gid, skip = np.zeros(1, np.int32), 0.0
        for _ in range(4):
            dist = mujoco.mj_ray(m, d, start + skip * z, z, None, 1, -1, gid, None)
            if dist < 0:
                return math.inf
            if not robot_geom[gid[0]]:
                return skip + dist if skip + dist <= 0.1 else math.inf
            skip += dist + 1e-4
        return math.inf

    def on_tick(k, state, cmd, _depth):
        for i, d, z, p_hover in _track.track_targets(ep, k, state, cmd):
            p = p_hover + standoff * z  # Track's target is the hover pose, `standoff` back along the axis
            if abs(ray(d, p - 0.05 * z, z) - 0.05) > 0.01:  # Track without a target holds the observe pose
                skipped[0] += 1
                continue
            n = -z
            R = np.asarray(perc.tangent_frame(jnp.asarray(n, jnp.float32)), np.float64)
            pts = p + offsets @ R[:, :2].T  # (S, 3) tangent-plane points, as score_candidates places them
            dist = np.array([ray(d, q - 0.05 * z, z) for q in pts])
            hit = pts - 0.05 * z + np.where(np.isfinite(dist), dist, 0.0)[:, None] * z
            local = (hit - p) @ R
            ok = np.isfinite(dist) & (local[:, 2] > -pcfg.max_drop)  # as score_candidates masks them
            rho = np.linalg.norm(local[:, :2], axis=-1)
            row = dict(trial=trials[i], tick=k,
                       true=float(true_seal(jnp.asarray(local, jnp.float32), jnp.asarray(ok))),
                       true_read_frac=float(ok.mean()),
                       true_collide=bool(np.any(ok & (rho < pcfg.suction.cup_radius)
                                                & (local[:, 2] > pcfg.suction.collision_height))),
                       true_h_range=[float(local[ok, 2].min()), float(local[ok, 2].max())] if ok.any() else None)
            Tc = sensors.camera_pose_from_data(d.cam_xpos[ep.wrist_cam], d.cam_xmat[ep.wrist_cam])
            args = (jnp.asarray(Tc, jnp.float32), jnp.asarray(p, jnp.float32), jnp.asarray(n, jnp.float32))
            row["cam_range"] = float((p - Tc[:3, 3]) @ Tc[:3, 2])
            for s in sizes:
                clean = jnp.asarray(sensors.depth_image_mujoco(m, d, Tc, intrs[s], bodyexclude=ep.flange_body))
                noisy = noise[s](clean, jax.random.PRNGKey(1000 * trials[i] + k))
                row[f"{s[0]}x{s[1]}"] = float(score[s](clean, *args))
                row[f"{s[0]}x{s[1]}_noisy"] = float(score[s](noisy, *args))
            rows.append(row)

    res = _track.run(a, cfg, cell, ep, trials, on_tick)
    tru = np.array([r["true"] for r in rows])
    table = {}
    for s in sizes:
        for kind in ("", "_noisy"):
            key = f"{s[0]}x{s[1]}{kind}"
            per = np.array([r[key] for r in rows])
            table[key] = dict(
                miss_rate=float(np.mean((per >= a.good) & (tru < a.bad))),
                accepted=int(np.sum(per >= a.good)),
                accepted_bad=int(np.sum((per >= a.good) & (tru < a.bad))),
                mean_abs_err=float(np.mean(np.abs(per - tru))),
                pearson=float(np.corrcoef(per, tru)[0, 1]) if per.std() > 0 and tru.std() > 0 else float("nan"))
    summary = dict(trials=trials, success=[bool(r.success) for r in res], frames=len(rows), skipped=skipped[0],
                   true_bad=int(np.sum(tru < a.bad)), good=a.good, bad=a.bad, sizes=table)
    print(json.dumps(summary, indent=1))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(dict(summary=summary, frames=rows), f, indent=1)


if __name__ == "__main__":
    main()
