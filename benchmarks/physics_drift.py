"""How far MJX's Warp implementation drifts from C MuJoCo, against C MuJoCo's own chaos floor.

Physics only (env_throughput.py's scene: middle bin, 11 objects, 8 cm/s, the arm holding its home pose), from the
same resets: the objects' positions after --ticks control ticks on Warp against C MuJoCo, and C MuJoCo against
itself started 1 um off (every third object coordinate). Also the first wrist depth frame (t = 0) of Table I's
cell on both back ends, from the sweep's reset keys. --config/--cell put both checks on a sweep cell's scene
instead (its bin, objects, arrangement and motion; the physics run from its own resets).

    python benchmarks/physics_drift.py --out benchmarks/results/cpu     (runs Warp on the CPU; a GPU works too)
    python benchmarks/physics_drift.py --config table3 --cell 0 --out /tmp/drift   (Table III's small neat bin)
"""
import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

import _track


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="folder for physics_drift.json")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--ticks", type=int, default=250, help="control ticks (50 Hz) of physics")
    ap.add_argument("--config", default=None, help="sweep config of --cell (default: env_throughput's scene "
                    "for the physics, Table I's cell for the depth frames)")
    ap.add_argument("--cell", type=int, default=0, help="index of the cell in --config")
    a = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from env_throughput import SCENARIO, _hold

    from dbpf_jax import loop, loop_mjx, sensors, sim

    B, ticks = a.batch, a.ticks
    cfg, cell = _track.sweep_cell(a.config or "table1", a.cell if a.config else 0)
    lc = loop.LoopConfig.quality("full")
    scenario = loop.scenario_of(cell, lc.n_layouts) if a.config else SCENARIO
    keys = jax.random.split(jax.random.PRNGKey(7), B)
    envc = sim.make_env(scenario, "cpu", threads=2)
    p = sim.make_env(scenario, "mjx", impl="warp").params
    ob = np.asarray(p.ids["obj_body"])

    t0 = time.perf_counter()
    run = jax.jit(lambda k, c: jax.lax.fori_loop(
        0, ticks, lambda _, s: jax.vmap(lambda s_, c_: sim.step(p, s_, c_))(s, c),
        jax.vmap(lambda kk: sim.reset(p, kk, B))(k)))
    x_warp = np.asarray(jax.block_until_ready(run(keys, _hold(B))).data.xpos)[:, ob]
    t_warp = time.perf_counter() - t0

    def c_run(perturb: float):
        st = envc.reset_batch(keys)
        for d in st.datas:
            i = np.arange(d.qpos.size)
            d.qpos[:] = d.qpos + perturb * ((i % 3 == 0) & (i >= 7))  # the objects' coordinates, not the arm's
        for _ in range(ticks):
            st = envc.step_batch(st, _hold(B))
        return np.stack([d.xpos[ob] for d in st.datas])

    x_c, x_c_perturbed = c_run(0.0), c_run(1e-6)
    d_warp = np.linalg.norm(x_warp - x_c, axis=-1) * 1e3
    d_floor = np.linalg.norm(x_c_perturbed - x_c, axis=-1) * 1e3
    stat = lambda d: dict(median_mm=round(float(np.median(d)), 3), max_mm=round(float(d.max()), 2))  # noqa: E731

    ep_c = loop.Episodes(cell, "cpu", lc)
    ep_w = loop.Episodes(cell, "mjx", dataclasses.replace(lc, mjx_impl="warp"))
    pw, intr = ep_w.env.params, lc.agent.intr

    first_depth = jax.jit(lambda k_env: loop_mjx.wrist_depth(pw.mx, sim.reset(pw, k_env, 1).data,
                                                             int(ep_w.wrist_cam), int(ep_w.flange_body), intr))

    depth = []
    for t in range(3):
        k_env = jax.random.split(jax.random.PRNGKey(cfg.trial_seed(cell, "dbpf", t)), 3)[0]  # as the loops split
        dw = np.asarray(first_depth(k_env))
        st = ep_c.env.reset_batch(k_env[None])
        m, d = st.models[0], st.datas[0]
        Tc = sensors.camera_pose_from_data(d.cam_xpos[ep_c.wrist_cam], d.cam_xmat[ep_c.wrist_cam])
        dc = sensors.depth_image_mujoco(m, d, Tc, intr, bodyexclude=ep_c.flange_body)
        both = (dw > 0) & (dc > 0)
        depth.append(dict(trial=t, hits_warp=int((dw > 0).sum()), hits_c=int((dc > 0).sum()),
                          max_abs_diff_m=float(np.abs(dw - dc)[both].max())))

    result = dict(scenario=str(scenario), depth_cell=cell.key, device=str(jax.devices()[0].device_kind), batch=B,
                  ticks=ticks, seconds=ticks * 0.02, warp_vs_c=stat(d_warp), c_vs_c_perturbed_1um=stat(d_floor),
                  warp_s=round(t_warp, 1), first_depth_frame=depth)
    print(json.dumps(result, indent=1))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "physics_drift.json").write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
