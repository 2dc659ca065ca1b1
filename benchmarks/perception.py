"""Perception tick speed: wrist depth by ray casting (mjx.ray) + suction candidates, one episode and a batch.

    python benchmarks/perception.py --out results/            # CPU scale: batch 1,024 in chunks of 32
    python benchmarks/perception.py --out results/ --full     # GPU scale: batch 4,096 in one vmapped call

One tick = `sensors.wrist_depth` (vmapped mjx.ray over the pixels of the default cell, D435 noise) followed by
`perception.perceive` (crop at the bin pose, normals, 64 candidates, seal/wrench, NMS). Also timed: the C MuJoCo
depth image (mj_multiRay), perceive alone, and the 30 Hz marker model + Kalman update for the whole batch.
Compile time is reported apart from run time; every timing blocks on the outputs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import timed  # noqa: E402


_time = timed  # benchmarks/_timing.py


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="folder for perception.json")
    p.add_argument("--full", action="store_true", help="GPU scale: batch 4096, no chunking")
    p.add_argument("--batch", type=int, default=None, help="episodes (default 1024; 4096 with --full)")
    p.add_argument("--chunk", type=int, default=None,
                   help="episodes per vmapped call (default 32; the whole batch with --full)")
    p.add_argument("--width", type=int, default=128)
    p.add_argument("--height", type=int, default=75)
    p.add_argument("--reps", type=int, default=None, help="timed repetitions (default 20 single / 2 batch)")
    a = p.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np
    from mujoco import mjx

    from dbpf_jax import perception, predict, robot, scene, sensors
    from dbpf_jax.commands.cloud import Q_LOOK

    batch = a.batch or (4096 if a.full else 1024)
    chunk = a.chunk or (batch if a.full else 32)
    if batch % chunk:
        raise SystemExit(f"--batch ({batch}) must be a multiple of --chunk ({chunk})")
    reps1, repsb = (a.reps or 20), (a.reps or (5 if a.full else 2))

    sc = scene.Scenario(n_objects=5, n_layouts=1)
    cell = scene.build_scene(sc)
    m, ids = cell.model, cell.ids
    d = mujoco.MjData(m)
    d.qpos[:] = cell.layouts[0]
    d.qpos[ids["arm_qpos"]] = Q_LOOK
    shift = -scene.BIN_START_X
    d.qpos[ids["bin_qpos"]] = [shift, 0.0]
    for adr in ids["obj_qpos"]:
        d.qpos[adr] += shift
    mujoco.mj_forward(m, d)
    intr = perception.d435_depth(a.width, a.height)
    flange = m.body("flange").id
    panda = robot.load_panda(sc.tool)
    T_cam = robot.camera_pose(panda, jnp.asarray(Q_LOOK, jnp.float32))
    T_bin = jnp.asarray(np.block([[d.xmat[ids["bin_body"]].reshape(3, 3), d.xpos[ids["bin_body"]][:, None]],
                                  [np.zeros((1, 3)), np.ones((1, 1))]]), jnp.float32)
    lo, hi = perception.bin_box(sc.bin_size)
    mx = mjx.put_model(m)
    dx = mjx.put_data(m, d)

    def tick(dx, T_cam, T_bin, key):
        k1, k2 = jax.random.split(key)
        depth = sensors.wrist_depth(mx, dx, T_cam, k1, intr, bodyexclude=flange)
        out = perception.perceive(depth, T_cam, T_bin, lo, hi, k2, intr)
        return out.candidates, out.n_points

    res = dict(device=str(jax.devices()[0]), platform=platform.platform(), jax=jax.__version__,
               width=a.width, height=a.height, n_candidates=perception.PerceptionConfig().n_candidates,
               ngeom=int(m.ngeom), batch=batch, chunk=chunk)

    one = jax.jit(tick)
    c, med, best = _time(one, dx, T_cam, T_bin, jax.random.key(0), reps=reps1)
    res["single_tick"] = dict(compile_s=c, median_ms=med * 1e3, min_ms=best * 1e3)
    depth_only = jax.jit(lambda dx, T: sensors.depth_image_mjx(mx, dx, T, intr, flange))
    c, med, best = _time(depth_only, dx, T_cam, reps=reps1)
    res["single_depth_mjx"] = dict(compile_s=c, median_ms=med * 1e3, min_ms=best * 1e3)
    depth = depth_only(dx, T_cam)
    perc = jax.jit(lambda dep, key: perception.perceive(dep, T_cam, T_bin, lo, hi, key, intr).candidates)
    c, med, best = _time(perc, depth, jax.random.key(1), reps=reps1)
    res["single_perceive"] = dict(compile_s=c, median_ms=med * 1e3, min_ms=best * 1e3)
    T_np = np.asarray(T_cam, np.float64)
    ts = []
    for _ in range(reps1):
        t0 = time.perf_counter()
        sensors.depth_image_mujoco(m, d, T_np, intr, bodyexclude=flange)
        ts.append(time.perf_counter() - t0)
    res["single_depth_c_mujoco"] = dict(median_ms=float(np.median(ts)) * 1e3, min_ms=float(np.min(ts)) * 1e3)

    # a batch: every episode has its own bin position (kinematics per episode) and key
    bx = jnp.linspace(-0.05, 0.05, batch)
    qpos = jnp.tile(jnp.asarray(d.qpos, jnp.float32), (batch, 1)).at[:, int(ids["bin_qpos"][0])].add(bx)
    dxb = jax.jit(jax.vmap(lambda q: mjx.kinematics(mx, dx.replace(qpos=q))))(qpos)
    T_bins = jnp.tile(T_bin, (batch, 1, 1)).at[:, 0, 3].add(bx)
    keys = jax.random.split(jax.random.key(2), batch)

    # chunks of `chunk` episodes, one vmapped call each, looped on the host (compiled once for the chunk shape)
    vtick = jax.jit(jax.vmap(tick, in_axes=(0, None, 0, 0)))

    # split once, untimed, by one jitted reshape and a jitted take (eager slicing would compile one kernel per
    # distinct slice and data field)
    n = batch // chunk
    split = jax.jit(lambda t: jax.tree.map(lambda x: x.reshape((n, chunk) + x.shape[1:]), t))
    take = jax.jit(lambda t, i: jax.tree.map(lambda x: jax.lax.dynamic_index_in_dim(x, i, keepdims=False), t))
    stacked = split((dxb, T_bins, keys))
    chunks = [take(stacked, jnp.asarray(i, jnp.int32)) for i in range(n)]
    jax.block_until_ready(chunks)

    def batched(chunks):
        return [vtick(dxc, T_cam, Tc, kc) for dxc, Tc, kc in chunks]

    c, med, best = _time(batched, chunks, reps=repsb)
    res["batch_tick"] = dict(compile_s=c - med, median_s=med, min_s=best, episode_ticks_per_s=batch / med,
                             note="compile_s = first call minus the median run")

    # 30 Hz marker model + Kalman update for the batch (no ray test)
    kf = jax.vmap(lambda _: predict.init())(jnp.arange(batch))
    ms = jax.vmap(lambda _: sensors.marker_init())(jnp.arange(batch))
    poses = jnp.zeros((batch, 4))

    def marker_kf(kf, ms, poses, keys):
        ms, z, seen = jax.vmap(sensors.marker_observe)(ms, poses, jnp.ones(batch, bool), keys)
        kf = jax.vmap(predict.update, in_axes=(0, 0, 0, None))(kf, z[:, jnp.array([0, 1, 3])], seen, 1 / 30)
        return jax.vmap(predict.predict, in_axes=(0, None))(kf, 0.2)

    c, med, best = _time(jax.jit(marker_kf), kf, ms, poses, keys, reps=max(repsb, 5))
    res["batch_marker_kf"] = dict(compile_s=c, median_ms=med * 1e3, min_ms=best * 1e3)

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "perception.json").write_text(json.dumps(res, indent=2))
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
