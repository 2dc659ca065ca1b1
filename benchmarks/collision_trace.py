"""Where a closed-loop trial touches the bin: the task mode, the robot part and the bin's motion at the first contact.

Runs trials of one sweep cell on the C MuJoCo back end (full preset) and, at each trial's first collision tick
(`sim.Metrics.t_collision`: a robot capsule's signed distance to a bin wall, the table, pedestal or conveyor below
`collision_tol`), records the commanded task mode, whether an object was attached, the robot geom and the box it
met, the bin's true velocity (a push is a step in it) and the tool's (`v_tool_cm_s`), the planner's own smallest
sphere-bin distance along its plan (`DBPFCommand.d_dynamic`, computed on the *estimated* bin) and the plan's cost
terms summed over its horizon (`DBPFCommand.cost`: pose, vel, bounds, env, self), when along the plan d_dynamic is
(`t_dynamic_s`) and the share of MPPI's samples that enter the bin's walls (`pen_frac`: 1, no sample kept clear).
d_dynamic > 0 at a real contact means the estimate or the tracking was off, or that the sim's body is larger than
the planner's.

Beside the sim's own check (points on the arm links' collision meshes, `sim.robot_env_distances`), the script
measures the meshes exactly with C MuJoCo (`sim_cpu.MeshProbe`, mj_geomDistance on their convex hulls) against the
same boxes, with the camera, tool and cup as they are: `min_mesh_dist_mm` and the first tick where that distance is
below zero, both while the trial is running (before its first contact or its success).

    python benchmarks/collision_trace.py --config table2 --cell 5 --trials 9,76,2,12 --out benchmarks/results/cpu

`--variant` runs the trials under agent_ab.py's controller overrides (e.g. `grasp_clearance=0.02`), to see whether a
change removes a traced contact.
"""
import argparse
import json
import time
from pathlib import Path

import numpy as np

import _track


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    _track.add_args(ap)
    ap.add_argument("--out", required=True, help="folder for collision_trace[_VARIANT]_cpu.json")
    ap.add_argument("--variant", default="base",
                    help="controller overrides as in agent_ab.py (e.g. grasp_clearance=0.02); the file name gains them")
    a = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import mujoco

    from dbpf_jax import costs, robot, sim, sim_cpu, task

    cfg, cell, trials, ep = _track.episodes(a, a.variant)
    p = ep.env.params
    rg, bg = np.array(p.ids["robot_geoms"]), np.array(p.ids["bin_geoms"])
    distances = jax.jit(lambda gx, gm: sim.robot_env_distances(p, gx, gm))  # (robot capsules, boxes)

    first, d_min = {}, np.full(len(trials), np.inf)
    probe = sim_cpu.MeshProbe(ep.sc.model, p)
    n_links = probe.n_links  # rows of `dist`: the links' meshes, then the camera, tool and cup (the sim's shapes)
    mesh_min, mesh_first = np.full(len(trials), np.inf), {}
    vel6 = np.zeros(6)

    def tool_velocity(model, d) -> list[float]:  # the tool capsule's linear velocity in the world frame (cm/s)
        gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "tool_c")
        mujoco.mj_objectVelocity(model, d, mujoco.mjtObj.mjOBJ_GEOM, gid, vel6, 0)  # [angular, linear]
        return [round(float(v) * 100, 2) for v in vel6[3:]]

    def on_tick(k, state, cmd, depth):
        coll = np.asarray(state.tick.metrics.collision)
        for i, (model, d) in enumerate(zip(state.models, state.datas)):
            dist = np.asarray(distances(jnp.asarray(d.geom_xpos), jnp.asarray(d.geom_xmat.reshape(-1, 3, 3))))
            d_min[i] = min(d_min[i], float(dist.min()))
            if i in first or bool(np.asarray(state.tick.metrics.success)[i]):
                continue  # the trial has ended
            dm = probe(d)
            dmin = min(float(dm.min()), float(dist[n_links:].min()))
            mesh_min[i] = min(mesh_min[i], dmin)
            if dmin < 0 and i not in mesh_first:
                li, bi = np.unravel_index(np.argmin(dm), dm.shape)
                mesh_first[i] = dict(t=round(k * ep.dt, 3), mode=task.Mode(int(np.asarray(cmd.mode)[i])).name,
                                     part=(robot.ARM_LINKS[1 + li] if dm.min() <= dist[n_links:].min()
                                           else "camera/tool/cup"), depth_mm=round(-dmin * 1e3, 2))
            if coll[i] and i not in first:
                gi, bi = np.unravel_index(np.argmin(dist), dist.shape)
                box = (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(bg[bi])) or f"bin geom {bi}"
                       if bi < len(bg) else f"static box {bi - len(bg)}")
                first[i] = dict(t=round(k * ep.dt, 3), mode=task.Mode(int(np.asarray(cmd.mode)[i])).name,
                                attached=bool(np.asarray(state.tick.attached)[i] >= 0),
                                robot_geom=(robot.ARM_LINKS[1 + gi] if gi < n_links  # a link's mesh
                                            else mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(rg[gi]))),
                                box=box, depth_mm=round(float(-dist.min() * 1e3), 2),
                                v_bin_cm_s=[round(float(v) * 100, 2) for v in d.qvel[np.asarray(p.ids["bin_dof"])]],
                                v_tool_cm_s=tool_velocity(model, d),
                                d_dynamic_mm=round(float(np.asarray(cmd.d_dynamic)[i] * 1e3), 2),
                                t_dynamic_s=round(float(np.asarray(cmd.t_dynamic)[i]), 3),
                                pen_frac=round(float(np.asarray(cmd.pen_frac)[i]), 4),
                                plan_cost={name: round(float(c), 2)
                                           for name, c in zip(costs.TERMS, np.asarray(cmd.cost)[i])},
                                mesh_dist_mm=round(dmin * 1e3, 2))

    t0 = time.perf_counter()
    res = _track.run(a, cfg, cell, ep, trials, on_tick)
    rows = []
    for i, (t, r) in enumerate(zip(trials, res)):
        rows.append(dict(trial=t, success=bool(r.success), failure=r.failure, collision=bool(r.collision),
                         min_env_dist_mm=float(d_min[i] * 1e3), first_contact=first.get(i),
                         min_mesh_dist_mm=float(mesh_min[i] * 1e3), first_mesh_contact=mesh_first.get(i)))
        print(json.dumps(rows[-1]), flush=True)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    result = dict(config=a.config, cell=cell.key, method=a.method, variant=a.variant, backend="cpu", device="cpu",
                  wall_s=round(time.perf_counter() - t0, 1), trials=rows)
    name = f"collision_trace{_track.variant_tag(a.variant)}_cpu.json"
    (out / name).write_text(json.dumps(result, indent=1))
    print(f"wrote {out / name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
