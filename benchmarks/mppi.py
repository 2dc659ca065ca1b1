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
compared between program forms that were chosen on a batched step. --gc on,freeze,off --rounds N runs the latency
rows N times over those settings of Python's garbage collector in turn, in one process after one compile (freeze:
gc.freeze() after a full collection, as a real-time loop does once it is warm; off: disabled as well); each row keeps
its ticks' latencies (lat_ms), its tail (p90, p99, max, ticks over 1 ms) and the collections that ran in it.
--io pytree,packed times the step also inside a jit that takes and returns one vector for the state and one for
the observation or command (2 arrays in, 2 out, against 23 and 15), and every row an end-to-end tick (e2e: from the
observation's NumPy arrays to the command's). --floor adds what a call with no work costs, timed the same way
(call_floor: the step's signature, zeros out; one array in and out): the step's latency less the first is its
kernels' and their gaps' share.
"""

from __future__ import annotations

import argparse
import gc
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


GC_MODES = ("on", "freeze", "off")


def _gc_set(mode):
    """Python's collector for a timed run: on (as Python starts), freeze (gc.freeze() after a full collection: the
    objects alive then, JAX's traces and caches among them, are never scanned again, so a collection scans only
    what the loop made), off (gc.disable() as well). Returns the function that puts it back."""
    if mode == "on":
        return lambda: None
    gc.collect()
    gc.freeze()
    if mode == "off":
        gc.disable()

    def restore():
        gc.enable()
        gc.unfreeze()
    return restore


IO_MODES = ("pytree", "packed", "packed_donate", "packed_pinned")
PACKED = {"packed": {"donate": False, "io_memory": "device"}, "packed_donate": {"donate": True, "io_memory": "device"},
          "packed_pinned": {"donate": True, "io_memory": "pinned_host"}}  # io mode -> PackedStep's (the default)


def latency(panda, K, ticks, H=30, gc_modes=("on",), rounds=1, io_modes=("pytree",)):
    """One episode's step timed tick by tick, `rounds` times over io_modes x gc_modes in turn (one compile each, one
    process: the forms alternate on the same machine state). A row a round, form and mode.

    io "pytree": the step as the library returns it, jitted: CtrlState and Observation in (23 arrays, the
    observation's put on the device before the clock starts, as make_observation does), CtrlState and Command out
    (15). io "packed": controller.PackedStep, the same step inside a jit that takes the state as one uint32 vector
    and the observation as one float32 vector, and returns the state and the command as one uint32 vector each
    (2 in, 2 out; the observation's vector put on the device before the clock starts); packed_donate donates the
    state vector; packed_pinned as well, and keeps the observation and command vectors in pinned host memory
    (PackedStep's io_memory="pinned_host": the program copies them). p50/p99: the call until its
    command is ready. e2e: a real-robot loop's tick, from the observation's NumPy arrays (the target poses made
    before the loop) to the command's q and qd as NumPy arrays; obs and cmd: its two ends, the observation made and
    put on the device, the command read back.
    """
    init, step = make(panda, K, H)
    q_start = np.asarray(robot.Q_HOME, np.float32) + np.array([-0.4, 0, 0, 0, 0, 0, 0], np.float32)
    w = weights()
    targets = [target_pose(panda, q_start, 0.02 * k) for k in range(ticks)]
    scene = lambda k: dict(v_bin=(0.0, 0.1, 0.0), bin_pose=(0.5, 0.05 + 0.002 * k, 0.0), weights=w)  # noqa: E731
    obs = lambda k, q, qd: C.make_observation(q, qd, targets[k], **scene(k))  # noqa: E731
    s0 = init(q_start, jax.random.PRNGKey(0))
    o0 = obs(0, q_start, np.zeros(7, np.float32))
    forms = {io: jax.jit(step) if io == "pytree" else C.PackedStep(step, s0, o0, **PACKED[io]) for io in io_modes}

    def obs_vec(ps, k, q, qd):
        return ps.put(ps.observation(q, qd, targets[k], **scene(k)))

    compile_s = {}
    for io, f in forms.items():
        t0 = time.perf_counter()
        if io == "pytree":
            jax.block_until_ready(f(s0, o0))
        else:
            jax.block_until_ready(f(f.state(s0), obs_vec(f, 0, q_start, np.zeros(7, np.float32))))
        compile_s[io] = time.perf_counter() - t0
    rows = []
    for rnd in range(rounds):
        for io in io_modes:
            f = forms[io]
            for mode in gc_modes:
                q, qd = q_start.copy(), np.zeros(7, np.float32)
                s = s0 if io == "pytree" else f.state(s0)
                lat, cpu, e2e, t_obs, t_cmd = [], [], [], [], []
                restore = _gc_set(mode)
                n_gc = [st["collections"] for st in gc.get_stats()]
                for k in range(ticks):
                    te = time.perf_counter()
                    o = obs(k, q, qd) if io == "pytree" else obs_vec(f, k, q, qd)
                    t0, c0 = time.perf_counter(), time.process_time()
                    s, cmd = f(s, o)
                    jax.block_until_ready(cmd)
                    t1 = time.perf_counter()
                    lat.append(t1 - t0)
                    cpu.append(time.process_time() - c0)
                    if io == "pytree":
                        q, qd = np.asarray(cmd.q), np.asarray(cmd.qd)
                    else:
                        c = f.command(cmd)
                        q, qd = c.q, c.qd
                    e2e.append(time.perf_counter() - te)
                    t_obs.append(t0 - te)
                    t_cmd.append(time.perf_counter() - t1)
                n_gc = [st["collections"] - n for st, n in zip(gc.get_stats(), n_gc)]
                restore()
                lat, cpu, e2e, t_obs, t_cmd = (np.array(x) * 1e3 for x in (lat, cpu, e2e, t_obs, t_cmd))
                pc = lambda x, p: float(np.percentile(x, p))  # noqa: E731
                rows.append({"K": K, "H": H, "io": io, "gc": mode, "round": rnd, "compile_s": compile_s[io],
                             "cpu_p50_ms": pc(cpu, 50), "cpu_p99_ms": pc(cpu, 99), "p50_ms": pc(lat, 50),
                             "p90_ms": pc(lat, 90), "p99_ms": pc(lat, 99), "max_ms": float(lat.max()),
                             "mean_ms": float(lat.mean()), "ticks_over_1ms": int(np.sum(lat > 1.0)),
                             "e2e_p50_ms": pc(e2e, 50), "e2e_p99_ms": pc(e2e, 99), "obs_p50_ms": pc(t_obs, 50),
                             "cmd_p50_ms": pc(t_cmd, 50), "gc_collections": n_gc,
                             "ticks": ticks, "q_final": [float(x) for x in q],
                             "lat_ms": [round(float(x), 4) for x in lat]})
    return rows


def call_floor(panda, K, ticks, H=30):
    """What a call costs with no work in it, timed as `latency` times the step: a jitted function with the step's
    inputs and outputs (23 and 15 arrays) that only fills its outputs with zeros, and one with a single (64,) array
    in and out. The step's latency less the first is what its kernels and their gaps cost."""
    init, step = make(panda, K, H)
    q = np.asarray(robot.Q_HOME, np.float32)
    w = weights()
    s = init(q, jax.random.PRNGKey(0))
    obs = lambda k: C.make_observation(q, np.zeros(7), target_pose(panda, q, 0.0), v_bin=(0.0, 0.1, 0.0),  # noqa
                                       bin_pose=(0.5, 0.05 + 0.002 * k, 0.0), weights=w)
    shapes = jax.eval_shape(step, s, obs(0))
    same = jax.jit(lambda s, o: jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes))
    one = jax.jit(lambda x: x + 1.0)
    rows = []
    for name, f, arg in (("same_signature", same, lambda k: (s, obs(k))),
                         ("one_array", lambda s, x: (s, one(x)), lambda k: (s, np.full(64, k, np.float32)))):
        jax.block_until_ready(f(*arg(0)))
        lat = []
        for k in range(ticks):
            a = arg(k)
            t0 = time.perf_counter()
            out = f(*a)
            jax.block_until_ready(out)
            lat.append(time.perf_counter() - t0)
        lat = np.array(lat) * 1e3
        rows.append({"call": name, "ticks": ticks, "p50_ms": float(np.percentile(lat, 50)),
                     "p99_ms": float(np.percentile(lat, 99)), "max_ms": float(lat.max())})
    return rows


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
    ap.add_argument("--gc", default="on", metavar="MODES",
                    help="Python's collector in the latency runs, comma-separated modes run in turn: on (Python's "
                         "default), freeze (gc.freeze() after the compile), off (frozen and disabled)")
    ap.add_argument("--io", default="pytree", metavar="FORMS",
                    help="how the latency runs call the step, comma-separated, in turn: pytree (CtrlState and "
                         "Observation in, CtrlState and Command out), packed (controller.PackedStep: one vector "
                         "each way for each), packed_donate (the state donated), packed_pinned (donated, the "
                         "observation and command in pinned host memory)")
    ap.add_argument("--rounds", type=int, default=1, help="latency runs of each --io form and --gc mode, alternating")
    ap.add_argument("--floor", action="store_true",
                    help="also time a call with no work: the step's signature with zeros out, and one array in and out")
    args = ap.parse_args()
    def modes(flag, value, allowed):
        bad = [m for m in value.split(",") if m not in allowed]
        if bad:
            ap.error(f"--{flag}: allowed {', '.join(allowed)} (comma-separated), got {', '.join(bad)}")
        return tuple(value.split(","))

    gc_modes, io_modes = modes("gc", args.gc, GC_MODES), modes("io", args.io, IO_MODES)
    if args.rounds < 1:
        ap.error(f"--rounds: at least 1, got {args.rounds}")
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
        for r in latency(panda, K, ticks=100 if not args.full else 500, gc_modes=gc_modes, rounds=args.rounds,
                         io_modes=io_modes):
            res["latency"].append(r)
            print(f"latency  K={K:4d} H=30 {r['io']:6s} gc {r['gc']:6s} round {r['round']}: p50 {r['p50_ms']:7.2f} ms"
                  f"  p99 {r['p99_ms']:7.2f} ms  max {r['max_ms']:7.2f} ms  e2e p50 {r['e2e_p50_ms']:6.2f} p99 "
                  f"{r['e2e_p99_ms']:6.2f} ms  CPU p50 {r['cpu_p50_ms']:6.2f} ms  collections {r['gc_collections']}"
                  f" (compile {r['compile_s']:.1f} s)", flush=True)
    if args.floor:
        res["call_floor"] = call_floor(panda, lat_ks[0], ticks=100 if not args.full else 500)
        for r in res["call_floor"]:
            print(f"floor    {r['call']:14s}: p50 {r['p50_ms']:7.3f} ms  p99 {r['p99_ms']:7.3f} ms  "
                  f"max {r['max_ms']:7.3f} ms", flush=True)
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
