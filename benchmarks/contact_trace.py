"""Where the cup touches in Approach and why a Pick fails to seal: per-tick cup-object geometry of one batch.

Runs the trials of one sweep cell as one batch (C MuJoCo, full preset; the batch decides the float rounding, so
the same --trials reproduce an agent_ab.py or task_trace.py run of them), and records every control tick: the
mode, the cup's distance to each object (mj_geomDistance) and the angle between the tool axis and the direction
from the cup sphere's centre to the object's nearest point (the contact normal the suction rule of sim.post_tick
tests against EnvConfig.align_max_deg), the tool pose and the controller's target. It then writes, for every
first tick of a Pick: the object touched and its geom type, that angle, the tool axis against the target's, and
how far beside the chosen point the cup touched (the lateral miss: the tool frame's offset from the target's
approach line) and how far the chosen point still lay ahead along that line (axial; negative: the cup is past
it, as where it touches the side of a round object below the chosen crest); and for every Approach the lateral
and axial error 0, 0.2, 0.5, 1 and 1.5 s in.

    python benchmarks/contact_trace.py --config table3 --cell 3 --trials 0,1,...,15 --out benchmarks/results/cpu
    python benchmarks/contact_trace.py ... --variant approach_lateral=200.0
    python benchmarks/contact_trace.py --summarise RECORD.npz --out ...   (a record already run)
"""
import argparse
import json
import time
from pathlib import Path

import numpy as np

import _track

GEOM_TYPES = {2: "sphere", 3: "capsule", 4: "ellipsoid", 5: "cylinder", 6: "box", 7: "mesh"}


def record(ep, cfg, cell, a, trials):
    """Run the batch with an on_tick recorder; returns (results, dict of (ticks, B, ...) arrays, object types)."""
    import mujoco

    ids = ep.ids
    cup_g, cup_b, site = int(ids["cup_geom"]), int(ids["cup_body"]), int(ids["tool_site"])
    obj_g, obj_b = [int(x) for x in ids["obj_geom"]], [int(x) for x in ids["obj_body"]]
    bin_g = [int(x) for x in ids["bin_geoms"]]
    arm_q = np.asarray(ids["arm_qpos"])
    rec = {k: [] for k in ("t", "mode", "cup_dist", "cup_cos", "cup_pos", "cup_z", "tgt_pos", "tgt_z", "force",
                           "bin_dist", "attached", "bin_pos", "d_dynamic", "q", "q_cmd", "cost")}
    types = []
    ft = np.zeros(6)

    def on_tick(k, state, cmd, depth):
        B, n = len(state.datas), len(obj_g)
        cd, cc, cp, cz, bd = np.zeros((B, n)), np.full((B, n), np.nan), np.zeros((B, 3)), np.zeros((B, 3)), np.zeros(B)
        for i, (m, d) in enumerate(zip(state.models, state.datas)):
            if k == 0:
                types.append([GEOM_TYPES.get(int(m.geom_type[g]), str(int(m.geom_type[g]))) for g in obj_g])
            c = d.geom_xpos[cup_g]
            cp[i], cz[i] = d.site_xpos[site], d.xmat[cup_b].reshape(3, 3)[:, 2]
            for j, g in enumerate(obj_g):
                cd[i, j] = mujoco.mj_geomDistance(m, d, cup_g, g, 0.3, ft)
                v = ft[3:] - c
                if cd[i, j] < 0.3:
                    cc[i, j] = (v / (np.linalg.norm(v) + 1e-12)) @ cz[i]
            bd[i] = min(mujoco.mj_geomDistance(m, d, cup_g, g, 0.3, ft) for g in bin_g)
        T = np.asarray(cmd.T_target)
        rec["t"].append(k * ep.dt)
        rec["mode"].append(np.asarray(cmd.mode).copy())
        rec["cup_dist"].append(cd)
        rec["cup_cos"].append(cc)
        rec["cup_pos"].append(cp)
        rec["cup_z"].append(cz)
        rec["tgt_pos"].append(T[:, :3, 3].copy())
        rec["tgt_z"].append(T[:, :3, 2].copy())
        rec["force"].append(np.array([d.sensordata[int(ids["force_adr"]) + 2] for d in state.datas]))
        rec["bin_dist"].append(bd)
        rec["attached"].append(np.asarray(state.tick.attached).copy())
        rec["bin_pos"].append(np.array([d.xpos[ep.bin_body] for d in state.datas]))
        rec["d_dynamic"].append(np.asarray(cmd.d_dynamic).copy())
        rec["q"].append(np.array([d.qpos[arm_q] for d in state.datas]))  # measured joints, and the command
        rec["q_cmd"].append(np.asarray(cmd.q).copy())
        rec["cost"].append(np.asarray(cmd.cost).copy())  # the plan's cost terms, costs.TERMS order

    results = _track.run(a, cfg, cell, ep, trials, on_tick)
    return results, {k: np.array(v) for k, v in rec.items()}, types


def command_positions(q_cmd: np.ndarray) -> np.ndarray:
    """Tool positions (ticks, B, 3) of the commanded joints (ticks, B, 7), by the controller's own FK."""
    import jax
    import jax.numpy as jnp

    from dbpf_jax import robot

    panda = robot.load_panda()
    fk = jax.jit(jax.vmap(lambda q: robot.tool_pose(panda, q)[:3, 3]))
    flat = np.asarray(fk(jnp.asarray(q_cmd.reshape(-1, 7), jnp.float32)))
    return flat.reshape(q_cmd.shape[:-1] + (3,))


def summarise(z: dict, press: float) -> list[dict]:
    """Per trial: outcome, every Pick's first touch and every Approach's errors (see the module docstring)."""
    from dbpf_jax import task
    from dbpf_jax.costs import TERMS

    t, mode, cp = z["t"], z["mode"], z["cup_pos"]
    APP, PICK = int(task.Mode.APPROACH), int(task.Mode.PICK)

    def split(k, i, pos=cp):  # the target's surface point is the press pose backed off along its axis
        """(lateral error vector (3,), axial error) of the tool at `pos` against the target at tick k."""
        tz = z["tgt_z"][k, i]
        e = z["tgt_pos"][k, i] - press * tz - pos[k, i]
        along = float(e @ tz)
        return e - along * tz, along

    def errors(k, i, pos=cp):
        lat, along = split(k, i, pos)
        return float(np.linalg.norm(lat)), along

    def motion_split(k, i, n=5):
        """The lateral miss's component along the bin's motion over the last n ticks (mm; positive: the target
        lies ahead of the cup, the cup lags the bin); None while the bin moves slower than 5 mm/s."""
        k0 = max(k - n, 0)
        v = (z["bin_pos"][k, i] - z["bin_pos"][k0, i]) / max(t[k] - t[k0], 1e-9)
        v[2] = 0.0
        if k == k0 or np.linalg.norm(v) < 0.005:
            return None
        return round(1000 * float(split(k, i)[0] @ (v / np.linalg.norm(v))), 1)

    out = []
    for i, trial in enumerate(z["trials"]):
        touches, approaches = [], []
        for k in range(1, len(t)):
            if mode[k, i] == PICK and mode[k - 1, i] == APP:
                j = int(np.argmin(z["cup_dist"][k, i]))
                lat, along = errors(k - 1, i)
                tool_vs_tgt = np.degrees(np.arccos(np.clip(z["cup_z"][k, i] @ z["tgt_z"][k - 1, i], -1, 1)))
                touch = dict(t=round(float(t[k]), 2), object=j, geom=str(z["types"][i][j]),
                             normal_vs_tool_deg=round(float(np.degrees(np.arccos(np.clip(
                                 z["cup_cos"][k, i, j], -1, 1)))), 1),
                             tool_vs_target_deg=round(float(tool_vs_tgt), 1),
                             lateral_miss_mm=round(1000 * lat, 1), axial_mm=round(1000 * along, 1))
                if "bin_pos" in z:  # records from before the bin's pose was kept have no motion split
                    touch["miss_along_motion_mm"] = motion_split(k - 1, i)
                touches.append(touch)
            if mode[k, i] == APP and mode[k - 1, i] != APP:
                end = k
                while end + 1 < len(t) and mode[end + 1, i] == APP:
                    end += 1
                at = {}
                for s in (0.0, 0.2, 0.5, 1.0, 1.5):
                    kk = k + int(round(s / (t[1] - t[0])))
                    if kk <= end:
                        lat, along = errors(kk, i)
                        at[str(s)] = [round(1000 * lat, 1), round(1000 * along, 1)]
                app = dict(t=round(float(t[k]), 2), duration=round(float(t[end] - t[k]), 2),
                           touched=bool(end + 1 < len(t) and mode[end + 1, i] == PICK), lateral_axial_mm=at)
                app["lateral_mm_median"] = round(1000 * float(np.median([errors(kk, i)[0]
                                                                         for kk in range(k, end + 1)])), 1)
                if "cmd_pos" in z:  # the commanded tool (FK of the command): the plan's own lateral error, and
                    # how far the measured tool is from the command it was sent the tick before (the servo's gap)
                    cmd = z["cmd_pos"]
                    app["plan_lateral_mm_median"] = round(1000 * float(np.median(
                        [errors(kk, i, cmd)[0] for kk in range(k, end + 1)])), 1)
                    app["servo_gap_mm_median"] = round(1000 * float(np.median(
                        [np.linalg.norm(cp[kk, i] - cmd[kk - 1, i]) for kk in range(max(k, 1), end + 1)])), 1)
                if "d_dynamic" in z:  # the planner's smallest arm-bin distance along its mean trajectory
                    dd = z["d_dynamic"][k:end + 1, i]
                    app["d_dynamic_mm_min"] = round(1000 * float(dd.min()), 1)
                    app["d_dynamic_mm_median"] = round(1000 * float(np.median(dd)), 1)
                    app["plan_in_bin_frac"] = round(float(np.mean(dd < 0.0)), 3)
                if "cost" in z:  # the plan's cost terms (costs.TERMS), median over the Approach's ticks
                    c = z["cost"][k:end + 1, i]
                    app["plan_cost_median"] = {n: round(float(np.median(c[:, j])), 2) for j, n in enumerate(TERMS)}
                    app["plan_bounds_frac"] = round(float(np.mean(c[:, TERMS.index("bounds")] > 1e-6)), 3)
                approaches.append(app)
        out.append(dict(trial=int(trial), success=bool(z["success"][i]), failure=str(z["failure"][i]),
                        touches=touches, approaches=approaches))
    return out


def totals(rows: list[dict], align_max_deg: float) -> dict:
    touches = [x for r in rows for x in r["touches"]]
    lat = [x["lateral_miss_mm"] for x in touches]
    along = [x["miss_along_motion_mm"] for x in touches if x.get("miss_along_motion_mm") is not None]
    return dict(picked=sum(r["success"] for r in rows), of=len(rows),
                failures={f: sum(r["failure"] == f for r in rows) for f in sorted({r["failure"] for r in rows} - {""})},
                touches=len(touches), lateral_miss_mm_median=round(float(np.median(lat)), 1) if lat else None,
                **({} if not along else dict(miss_along_motion_mm_median=round(float(np.median(along)), 1))),
                tilted_touches=sum(x["normal_vs_tool_deg"] > align_max_deg for x in touches),
                tilted_by_geom={g: sum(x["normal_vs_tool_deg"] > align_max_deg and x["geom"] == g for x in touches)
                                for g in sorted({x["geom"] for x in touches})},
                approach_timeouts=sum(not ap["touched"] and ap["duration"] >= 3.99 for r in rows
                                      for ap in r["approaches"]),
                **_approach_totals([ap for r in rows for ap in r["approaches"]]))


def _approach_totals(aps: list[dict]) -> dict:
    """Medians over the Approaches of their per-tick lateral error, and the means of the plan fractions."""
    if not aps:
        return {}
    out = dict(approach_lateral_mm_median=round(float(np.median([a["lateral_mm_median"] for a in aps])), 1))
    for k in ("plan_lateral_mm", "servo_gap_mm"):
        if all(k + "_median" in a for a in aps):
            out[k + "_median"] = round(float(np.median([a[k + "_median"] for a in aps])), 1)
    for k in ("plan_in_bin_frac", "plan_bounds_frac"):
        if all(k in a for a in aps):
            out[k + "_mean"] = round(float(np.mean([a[k] for a in aps])), 3)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    _track.add_args(ap)
    ap.add_argument("--variant", default="base", help="controller overrides as in agent_ab.py (default: none)")
    ap.add_argument("--summarise", default=None, help="summarise this record (.npz) instead of running")
    ap.add_argument("--out", required=True, help="folder for contact_trace_<config>_cell<N>[_<variant>]_cpu.json")
    a = ap.parse_args(argv)

    from dbpf_jax import loop, sim

    cfg, cell, trials = _track.cell_trials(a)
    lc = _track.loop_config(a.variant)
    dest = Path(a.out)
    dest.mkdir(parents=True, exist_ok=True)
    stem = dest / f"contact_trace_{a.config}_cell{a.cell}{_track.variant_tag(a.variant)}_cpu"
    run_s = None
    if a.summarise:
        z = dict(np.load(a.summarise, allow_pickle=False))
        if "types" not in z:
            raise SystemExit(f"--summarise: {a.summarise} has no 'types' (object geom types); allowed: a record "
                             "written by this script")
    else:
        ep = loop.Episodes(cell, "cpu", lc)
        t0 = time.perf_counter()
        results, z, types = record(ep, cfg, cell, a, trials)
        run_s = round(time.perf_counter() - t0, 1)
        z.update(trials=np.array(trials), success=np.array([r.success for r in results]),
                 failure=np.array([r.failure for r in results]), types=np.array(types))
        np.savez_compressed(f"{stem}.npz", **z)
    if "q_cmd" in z:
        z["cmd_pos"] = command_positions(z["q_cmd"])
    rows = summarise(z, lc.agent.task.press)
    align = sim.EnvConfig().align_max_deg
    out = dict(config=a.config, cell=cell.label(), trials=[int(x) for x in z["trials"]], variant=a.variant,
               run_s=run_s, align_max_deg=align, totals=totals(rows, align), trials_detail=rows)
    Path(f"{stem}.json").write_text(json.dumps(out, indent=1))
    print(json.dumps(out["totals"]))
    print("wrote", f"{stem}.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
