"""Latency and throughput of one DBPF control step (MPPI, all costs), compile time apart.

Latency: one episode in closed loop (kinematic stand-in: q <- commanded q), the jitted step timed per tick with
jax.block_until_ready on its outputs; p50 and p99 over the ticks. Throughput: the step vmapped over a batch of
episodes, episode-ticks per second. All costs are on: pose, velocity matching, bounds, a static table, the bin's
five cuboids at their predicted pose, and self-collision.

    python benchmarks/mppi.py [--out DIR] [--full]

--full is the GPU scale (K = 500 and batches up to 1,024 episodes); the default is sized for a 2-core CPU.
--config dbpf (the default) times the step DBPF runs: DBPFConfig.controller's settings (sigma, beta, task-space
noise) with K and H set, and the Approach phase's weights (CostWeights.pose_lateral = DBPFConfig.approach_lateral
times the task model's pose weight, 1 here; agent.py traces the term in every phase, 0 outside the Approach).
--config storm times a bare ControllerConfig (STORM's sigma and beta, isotropic joint noise, no lateral term),
the configuration of the rows before 2026-12-18; --task-noise LIN adds ControllerConfig.task_noise = LIN to it
(the sampling noise mapped by the tool Jacobian's pseudo-inverse; its extra work is one 6 x 7 Jacobian and a
6 x 6 inverse a tick). --variant NAME times one of benchmarks/_variants.py's forms of the controller in place of the
committed one (its file then mppi_dbpf_NAME.json), so a single episode's latency, the real-robot loop's, is
compared between program forms that were chosen on a batched step.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dbpf_jax import controller as C, mppi, robot
from dbpf_jax.agent import DBPFConfig
from dbpf_jax.costs import CostWeights

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _variants  # noqa: E402

TABLE = (np.array([[0.55, 0.0, -0.05]]), np.array([[0.3, 0.4, 0.05]]))


CONFIG = "dbpf"  # --config
TASK_NOISE = None  # --task-noise (with --config storm)


def controller_config(K, H=30) -> C.ControllerConfig:
    if CONFIG == "dbpf":
        return DBPFConfig.controller_sized(K, H)
    return C.ControllerConfig(mppi=mppi.MPPIConfig(num_samples=K, horizon=H), task_noise=TASK_NOISE)


def weights() -> CostWeights:
    """The cost weights of the step timed; with --config dbpf those of the Approach (agent.py sets the same)."""
    w = CostWeights.default()
    if CONFIG == "dbpf" and DBPFConfig.approach_lateral is not None:
        w = w.replace(pose_lateral=jnp.float32(DBPFConfig.approach_lateral))  # times w_pose = 1
    return w


def make(panda, K, H=30):
    return C.make_controller(controller_config(K, H), C.make_params(panda, "middle", 0.0, *TABLE))


def target_pose(panda, q0, t):
    T = np.array(robot.tool_pose(panda, jnp.asarray(q0, jnp.float32)))
    T[:3, 3] += np.array([0.0, 0.1, 0.0]) * t
    return T


def latency(panda, K, ticks, H=30):
    init, step = make(panda, K, H)
    step = jax.jit(step)
    q = np.asarray(robot.Q_HOME, np.float32) + np.array([-0.4, 0, 0, 0, 0, 0, 0], np.float32)
    qd = np.zeros(7, np.float32)
    w = weights()
    s = init(q, jax.random.PRNGKey(0))
    q_start = q.copy()
    obs = lambda k: C.make_observation(q, qd, target_pose(panda, q_start, 0.02 * k), v_bin=(0.0, 0.1, 0.0),  # noqa
                                       bin_pose=(0.5, 0.05 + 0.002 * k, 0.0), weights=w)
    t0 = time.perf_counter()
    jax.block_until_ready(step(s, obs(0)))
    compile_s = time.perf_counter() - t0
    lat, cpu = [], []
    for k in range(ticks):
        o = obs(k)
        t0, c0 = time.perf_counter(), time.process_time()
        s, cmd = step(s, o)
        jax.block_until_ready(cmd)
        lat.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        q, qd = np.asarray(cmd.q), np.asarray(cmd.qd)
    lat, cpu = np.array(lat) * 1e3, np.array(cpu) * 1e3
    return {"K": K, "H": H, "compile_s": compile_s, "cpu_p50_ms": float(np.percentile(cpu, 50)),
            "cpu_p99_ms": float(np.percentile(cpu, 99)), "p50_ms": float(np.percentile(lat, 50)),
            "p99_ms": float(np.percentile(lat, 99)), "mean_ms": float(lat.mean()), "ticks": ticks}


def throughput(panda, K, batch, reps, H=30):
    init, step = make(panda, K, H)
    vstep = jax.jit(jax.vmap(step))
    q0 = np.asarray(robot.Q_HOME, np.float32)
    rng = np.random.default_rng(0)
    q = jnp.asarray(q0 + rng.normal(0, 0.1, (batch, 7)).astype(np.float32))
    T = jnp.asarray(np.stack([target_pose(panda, q0, 0.0)] * batch), jnp.float32)
    w = jax.tree.map(lambda a: jnp.broadcast_to(a, (batch,)), weights())
    obs = C.Observation(q=q, qd=jnp.zeros((batch, 7)), T_target=T, v_bin=jnp.tile(jnp.array([0.0, 0.1, 0.0]),
                        (batch, 1)), bin_pose=jnp.tile(jnp.array([0.5, 0.05, 0.0]), (batch, 1)), weights=w,
                        alpha_v=jnp.zeros(batch))
    s = jax.vmap(init)(q, jax.random.split(jax.random.PRNGKey(0), batch))
    t0 = time.perf_counter()
    s, cmd = vstep(s, obs)
    jax.block_until_ready(cmd)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(reps):
        s, cmd = vstep(s, obs.replace(q=cmd.q, qd=cmd.qd))
    jax.block_until_ready(cmd)
    dt = (time.perf_counter() - t0) / reps
    return {"K": K, "H": H, "batch": batch, "compile_s": compile_s, "step_ms": dt * 1e3,
            "episode_ticks_per_s": batch / dt}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="folder for mppi.json")
    ap.add_argument("--full", action="store_true", help="GPU scale: K=500, batches up to 1024")
    ap.add_argument("--samples", type=int, nargs="*", help="latency only for these K (skips the batch runs)")
    ap.add_argument("--config", choices=("dbpf", "storm"), default="dbpf",
                    help="dbpf: DBPFConfig's controller and Approach weights; storm: a bare ControllerConfig")
    ap.add_argument("--task-noise", type=float, default=None, metavar="LIN",
                    help="with --config storm: ControllerConfig.task_noise (default None, isotropic joint noise)")
    ap.add_argument("--variant", default="base",
                    help="the controller's form: base (as committed) or candidates of _variants.py joined by '+'")
    args = ap.parse_args()
    try:
        _variants.apply(args.variant)
    except ValueError as e:
        ap.error(f"--{e}")
    if args.task_noise is not None and args.config != "storm":
        ap.error("--task-noise: only with --config storm (--config dbpf takes DBPFConfig.controller.task_noise)")
    global CONFIG, TASK_NOISE
    CONFIG, TASK_NOISE = args.config, args.task_noise
    panda = robot.load_panda()
    device = str(jax.devices()[0].device_kind if hasattr(jax.devices()[0], "device_kind") else jax.devices()[0])
    timed = controller_config(500)  # the settings every step below runs, at K = 500
    res = {"device": device, "backend": jax.default_backend(), "cpu_count": os.cpu_count(),
           "load_avg_start": os.getloadavg()[0], "xla_flags": os.environ.get("XLA_FLAGS", ""), "config": args.config,
           "variant": args.variant, "controller": repr(timed),
           "lateral": weights().pose_lateral is not None, "task_noise": timed.task_noise, "latency": [],
           "throughput": []}
    lat_ks = tuple(args.samples) if args.samples else ((500, 256, 128, 64) if not args.full else (500, 1000))
    for K in lat_ks:
        r = latency(panda, K, ticks=100 if not args.full else 500)
        res["latency"].append(r)
        print(f"latency  K={K:4d} H=30: p50 {r['p50_ms']:7.2f} ms  p99 {r['p99_ms']:7.2f} ms  "
              f"CPU time p50 {r['cpu_p50_ms']:7.2f} ms (compile {r['compile_s']:.1f} s)", flush=True)
    tp_full = [(500, 1), (500, 64), (500, 256), (500, 1024), (256, 1024)]
    tp = [] if args.samples else [(128, 4), (128, 16)] if not args.full else tp_full
    for K, B in tp:
        r = throughput(panda, K, B, reps=10 if not args.full else 50)
        res["throughput"].append(r)
        print(f"batch    K={K:4d} B={B:5d}: {r['step_ms']:8.2f} ms a step, {r['episode_ticks_per_s']:9.0f} "
              f"episode-ticks/s (compile {r['compile_s']:.1f} s)", flush=True)
    res["load_avg_end"] = os.getloadavg()[0]
    print(f"device {device}; 1-min load average {res['load_avg_start']:.1f} -> {res['load_avg_end']:.1f} "
          f"on {os.cpu_count()} cores (other processes share the CPU: wall-clock times include their load)")
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        name = ("mppi_dbpf" if args.config == "dbpf" else "mppi" if args.task_noise is None
                else f"mppi_task_noise_{args.task_noise:g}")
        name += ("" if args.variant == "base" else f"_{args.variant}") + ".json"
        (args.out / name).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
