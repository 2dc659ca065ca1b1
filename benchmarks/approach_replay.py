"""Replay the Track and Approach of recorded trials with the motion controller alone: is a stalled or drifting
Approach the planner's own doing, and does a controller variant change it?

Reads a record written by contact_trace.py (its .npz: per tick the mode, the controller's target position and
approach axis, the commanded joints and the bin's true position) and, for every trial with an Approach, runs the
DBPF controller (MPPI over the DBPF costs, the full preset) from the commanded state at the start of the Track
that led to it, against the recorded targets, with a kinematic servo (the measured joints are the command: the
servos follow within ~4 mm, benchmarks/README.md). The targets ride with the bin's true motion; the Approach goes
on `--extra` seconds past its recorded start whatever the recorded outcome, so each variant gets the same time
to arrive. The target's x axis (the tool's turn about the approach axis) is the tool's own, projected: the record
keeps only the axis. No objects and no contact: "arrived" means the cup reached the recorded target's surface
point along its axis (press depth short of the press target), the lateral error is the cup's distance from the
approach line.

    python benchmarks/approach_replay.py --record RECORD.npz --config table3 --cell 6 \
        --variant base --variant controller.task_noise=None,approach_lateral=None --out benchmarks/results/cpu

(The committed approach_replay_table3_cell6_cpu.json predates the default's change: its "base" is
controller.task_noise=None,approach_lateral=None at today's default.)

Writes approach_replay_<config>_cell<N>_cpu.json: per variant and trial the arrival time, the largest lateral
error before it, the lateral error at it, the median pose error in Track and the arm's velocity transmission
along the approach axis at the Approach's start (1 / sqrt(n^T (J J^T)^-1 n), J the tool's linear Jacobian).
"""
import argparse
import json
import time
from pathlib import Path

import numpy as np

import _track


def transmission(J_lin: np.ndarray, n: np.ndarray) -> float:
    """The tool's velocity transmission along unit n (m/rad) for a (3, 7) linear Jacobian."""
    return float(1.0 / np.sqrt(n @ np.linalg.solve(J_lin @ J_lin.T, n)))


def replay(ep, agent_cfg, z: dict, i: int, extra: float, key: int = 0) -> dict:
    """One trial's Track and first Approach, re-planned by the controller of `agent_cfg` (see the module doc)."""
    import jax
    import jax.numpy as jnp

    from dbpf_jax import controller, robot
    from dbpf_jax.costs import CostWeights

    panda, dt, press = ep.panda, agent_cfg.controller.dt_ctrl, agent_cfg.task.press
    init, step = _compiled(ep, agent_cfg)
    mode, b = z["mode"][:, i], z["bin_pos"][:, i]
    a0 = int(np.flatnonzero(mode == 4)[0])  # the first Approach tick
    s = a0
    while s > 2 and mode[s - 1] == 2:  # back to the start of the Track that led to it
        s -= 1
    a_end = a0
    while a_end < len(mode) and mode[a_end] == 4:
        a_end += 1
    q = jnp.asarray(z["q_cmd"][s - 1, i])
    qd = jnp.asarray((z["q_cmd"][s - 1, i] - z["q_cmd"][s - 2, i]) / dt)
    st = init(q, jax.random.PRNGKey(key)).replace(q_cmd=q, qd_cmd=qd)
    w0 = CostWeights.default(eps_env=agent_cfg.eps_env)
    lat_w = agent_cfg.approach_lateral
    fk = jax.jit(lambda q: robot.tool_pose(panda, q))
    jac = jax.jit(lambda q: robot.jacobian(panda, q)[:3])
    rows, trans = [], None
    last = len(mode) - 6
    pose = np.asarray(fk(q))  # the tool's pose at the current joints: one FK a tick, carried to the next
    for t in range(s, a0 + int(round(extra / dt))):
        rec = min(t, a_end - 1)  # after the recorded Approach: its last target, carried by the bin
        approach = t >= a0
        p = z["tgt_pos"][rec, i] + (b[min(t, len(b) - 1)] - b[rec])
        n = z["tgt_z"][rec, i].astype(np.float64)
        x = pose[:3, 0]
        x = x - (x @ n) * n
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(n, x), n, p
        tb = min(max(t, 5), last)
        v_bin = (b[tb + 5] - b[tb - 5]) / (10 * dt)
        bp = b[min(t, len(b) - 1)]
        w = w0 if lat_w is None else w0.replace(pose_lateral=jnp.float32(lat_w if approach else 0.0))
        obs = controller.Observation(q=q, qd=qd, T_target=jnp.asarray(T, jnp.float32),
                                     v_bin=jnp.asarray(v_bin, jnp.float32),
                                     bin_pose=jnp.asarray([bp[0], bp[1], 0.0], jnp.float32), weights=w,
                                     alpha_v=jnp.float32(agent_cfg.task.alpha_v if approach else 0.0))
        if t == a0:
            trans = transmission(np.asarray(jac(q), np.float64), n)
        st, cmd = step(st, obs)
        q, qd = cmd.q, cmd.qd
        pose = np.asarray(fk(q))
        d = pose[:3, 3] - p
        a = d @ n
        rows.append((approach, np.linalg.norm(d - a * n), a, np.linalg.norm(d)))
    r = np.array(rows, float)
    track, app = r[r[:, 0] == 0], r[r[:, 0] == 1]
    hit = np.flatnonzero(app[:, 2] > -press)
    k = int(hit[0]) if len(hit) else None
    return dict(trial=int(z["trials"][i]), recorded_touch=bool(a_end < len(mode) and mode[a_end] == 5),
                transmission_at_approach=round(trans, 3),
                track_error_mm_median=round(float(np.median(track[:, 3])) * 1e3, 1) if len(track) else None,
                arrived_s=None if k is None else round(k * dt, 2),
                lateral_mm_max=round(float(app[: (k if k is not None else len(app)) + 1, 1].max()) * 1e3, 1),
                lateral_mm_at_arrival=None if k is None else round(float(app[k, 1]) * 1e3, 1))


_CACHE = {}


def _compiled(ep, agent_cfg):
    import jax

    from dbpf_jax import controller

    key = repr(agent_cfg.controller)
    if key not in _CACHE:
        init, step = controller.make_controller(agent_cfg.controller, ep.params.ctrl)
        _CACHE[key] = (init, jax.jit(step))
    return _CACHE[key]


def summary(rows: list[dict]) -> dict:
    got = [r for r in rows if r["arrived_s"] is not None]
    med = lambda v: round(float(np.median(v)), 2) if len(v) else None  # noqa: E731
    return dict(arrived=len(got), of=len(rows), arrived_s_median=med([r["arrived_s"] for r in got]),
                lateral_mm_max_median=med([r["lateral_mm_max"] for r in rows]),
                lateral_mm_at_arrival_median=med([r["lateral_mm_at_arrival"] for r in got]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--record", required=True, help="a contact_trace.py record (.npz)")
    ap.add_argument("--config", default="table3")
    ap.add_argument("--cell", type=int, required=True, help="the record's cell (its scene and bin)")
    ap.add_argument("--variant", action="append", default=None,
                    help="controller overrides as in agent_ab.py (repeatable; default: base)")
    ap.add_argument("--extra", type=float, default=1.5, help="seconds of Approach replayed (default 1.5)")
    ap.add_argument("--out", required=True, help="folder for approach_replay_<config>_cell<N>_cpu.json")
    a = ap.parse_args(argv)
    if not Path(a.record).is_file():
        raise SystemExit(f"--record: allowed an existing contact_trace.py .npz; got {a.record!r}")
    if not 0.1 <= a.extra <= 10.0:
        raise SystemExit(f"--extra: allowed 0.1..10 s; got {a.extra}")
    z = dict(np.load(a.record, allow_pickle=False))
    missing = {"mode", "tgt_pos", "tgt_z", "q_cmd", "bin_pos", "trials"} - set(z)
    if missing:
        raise SystemExit(f"--record: {a.record} lacks {sorted(missing)}; allowed: a record of contact_trace.py")

    from dbpf_jax import loop

    cfg, cell = _track.sweep_cell(a.config, a.cell)
    out = dict(config=a.config, cell=cell.label(), record=Path(a.record).name, extra_s=a.extra, variants={})
    for spec in a.variant or ["base"]:
        lc = _track.loop_config(spec)
        ep = loop.Episodes(cell, "cpu", lc)
        t0 = time.perf_counter()
        rows = [replay(ep, lc.agent, z, i, a.extra) for i in range(z["mode"].shape[1]) if (z["mode"][:, i] == 4).any()]
        out["variants"][spec] = dict(summary=summary(rows), run_s=round(time.perf_counter() - t0, 1), trials=rows)
        print(spec, json.dumps(out["variants"][spec]["summary"]), flush=True)
    _track.write_json(a.out, f"approach_replay_{a.config}_cell{a.cell}_cpu.json", out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
