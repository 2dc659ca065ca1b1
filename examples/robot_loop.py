"""The jitted DBPF controller driving a C MuJoCo Panda at 1 kHz, as it would drive the real robot.

The stand-in robot is a MuJoCo model of the arm built here from the kinematic numbers of dbpf_jax.robot
(joint origins and axes read from the example-robot-data URDF) with the collision spheres as geoms (their
volume gives the link masses), gravity compensated, and one position servo per joint. It is stepped at 1 kHz.
Every 20 ms the controller takes the commanded joint state (as STORM does on a real Franka), runs one jitted MPPI
step, and hands its (q, qd) target to Ruckig, which produces the 1 kHz jerk-limited position and velocity
commands that the servos track; the tracking error is measured on the simulated arm.
The step is called as controller.PackedStep (one array each way). The target tool pose moves at 10 cm/s; the
report gives the latency of the jitted step (p50, p99; compile time apart), of the controller's whole tick (the
observation in, the command out), and the tracking error of the simulated arm.

    python examples/robot_loop.py [--seconds 6] [--samples 128] [--config dbpf|storm] [--seed 0] [--out DIR]

--config dbpf (the default) runs DBPF's controller settings (DBPFConfig.controller_sized: its sigma, beta and
task-space noise) with K = --samples; --config storm a bare ControllerConfig (STORM's sigma and beta, isotropic
joint noise), the configuration of the figures before 2026-12-18.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from dbpf_jax import controller as C, mppi, robot
from dbpf_jax.agent import DBPFConfig
from dbpf_jax.costs import CostWeights
from dbpf_jax.realtime import JointInterpolator


def _pose_attr(T) -> str:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.asarray(T[:3, :3], np.float64).ravel())
    return "pos='{:.9g} {:.9g} {:.9g}' quat='{:.9g} {:.9g} {:.9g} {:.9g}'".format(*T[:3, 3], *quat)


def arm_mjcf(panda: robot.Panda, kp: float = 4000.0, kv: float = 200.0) -> str:
    """MJCF of the Panda chain: hinge joints with the Franka ranges, sphere geoms, and per joint a PD servo
    tracking the commanded position and velocity (position actuators kp, velocity actuators kv)."""
    Tp, axis = np.asarray(panda.T_parent_joint, float), np.asarray(panda.axis)
    link, centre = np.asarray(panda.sphere_link), np.asarray(panda.sphere_center)
    radius = np.asarray(panda.sphere_radius)
    lo, hi = np.asarray(panda.q_min), np.asarray(panda.q_max)

    def geoms(li):
        return "".join(f"<geom type='sphere' size='{radius[s]:.6g}' pos='{centre[s, 0]:.6g} {centre[s, 1]:.6g} "
                       f"{centre[s, 2]:.6g}'/>" for s in np.nonzero(link == li)[0])

    body = f"<body name='link8' {_pose_attr(Tp[7])} gravcomp='1'>{geoms(8)}</body>"
    for i in range(6, -1, -1):
        body = (f"<body name='link{i + 1}' {_pose_attr(Tp[i])} gravcomp='1'><joint name='j{i + 1}' "
                f"axis='{axis[i, 0]:g} {axis[i, 1]:g} {axis[i, 2]:g}' range='{lo[i]:.6g} {hi[i]:.6g}' "
                f"damping='1' armature='0.1'/>{geoms(i + 1)}{body}</body>")
    acts = "".join(f"<position joint='j{i + 1}' kp='{kp:g}'/>" for i in range(7))
    acts += "".join(f"<velocity joint='j{i + 1}' kv='{kv:g}'/>" for i in range(7))
    return (f"<mujoco model='panda_spheres'><compiler angle='radian'/>"
            f"<option timestep='0.001' integrator='implicitfast'/>"
            f"<default><geom contype='0' conaffinity='0' density='1000'/></default>"
            f"<worldbody><body name='link0' {_pose_attr(np.asarray(panda.T_world_base))}>{geoms(0)}{body}</body>"
            f"</worldbody><actuator>{acts}</actuator></mujoco>")


def loop_config(config: str, samples: int) -> C.ControllerConfig:
    """--config's controller settings at K = samples: "dbpf" DBPFConfig's, "storm" a bare ControllerConfig's."""
    if config == "dbpf":
        return DBPFConfig.controller_sized(samples)
    return C.ControllerConfig(mppi=mppi.MPPIConfig(num_samples=samples))


def run_loop(panda: robot.Panda, cfg: C.ControllerConfig, seed: int = 0, seconds: float = 6.0, on_tick=None):
    """The loop: the controller at 50 Hz, Ruckig and the servos at 1 kHz, the target moving at 10 cm/s.

    on_tick(t, q (7,) measured joints, e (3,) tool minus target (m), cmd) is called after each tick.
    Returns (latencies of the jitted step (s), tool errors (m), safe stops, Ruckig errors, compile time (s),
    latencies of the controller's whole tick (s): the observation made and put on the device, the step, the
    command read back).
    """
    init, step = C.make_controller(cfg, C.make_params(panda, "middle", 0.0))

    m = mujoco.MjModel.from_xml_string(arm_mjcf(panda))
    d = mujoco.MjData(m)
    q0 = np.array(robot.Q_HOME) + np.array([-0.4, 0, 0, 0, 0, 0, 0])
    d.qpos[:] = q0
    d.ctrl[:7] = q0
    mujoco.mj_forward(m, d)
    interp = JointInterpolator(panda, q0)
    tool = jax.jit(lambda q: robot.tool_pose(panda, q))
    T0 = np.asarray(tool(jnp.asarray(q0, jnp.float32)))
    v = np.array([0.0, 0.1, 0.0])  # the target moves at 10 cm/s
    weights = CostWeights.default()

    # One array each way (C.PackedStep: the state donated, the observation and command in pinned host memory): at
    # one episode the host's cost of the pytree step's 23 inputs and 15 outputs and their transfers is most of a
    # tick's (benchmarks/mppi.py --io pytree,packed_pinned).
    state0 = init(jnp.asarray(q0, jnp.float32), jax.random.PRNGKey(seed))
    step = C.PackedStep(step, state0, C.make_observation(q0, np.zeros(7), T0, v_bin=v, weights=weights))
    t0 = time.perf_counter()  # the compile, on a state vector of its own (the call donates the one it is given)
    jax.block_until_ready(step(step.state(state0),
                               step.put(step.observation(q0, np.zeros(7), T0, v_bin=v, weights=weights))))
    compile_s = time.perf_counter() - t0
    state = step.state(state0)

    n_ticks = int(round(seconds / cfg.dt_ctrl))
    lat, tick_lat, err, stops = [], [], [], 0
    for k in range(n_ticks):
        t = k * cfg.dt_ctrl
        T = T0.copy()
        T[:3, 3] += v * t
        # The controller plans from the commanded state (as STORM does on the real Franka); the measured state
        # only serves the error report.
        q_c, qd_c = np.array(interp.inp.current_position), np.array(interp.inp.current_velocity)
        t1 = time.perf_counter()
        obs = step.put(step.observation(q_c, qd_c, T, v_bin=v, weights=weights))
        t2 = time.perf_counter()
        state, cmd = step(state, obs)
        jax.block_until_ready(cmd)
        lat.append(time.perf_counter() - t2)
        cmd = step.command(cmd)
        tick_lat.append(time.perf_counter() - t1)
        stops += int(cmd.safe_stop)
        interp.set_target(cmd.q, cmd.qd)
        for _ in range(int(round(cfg.dt_ctrl / m.opt.timestep))):  # 20 physics steps of 1 ms
            q_cmd, qd_cmd, _ = interp.step()
            d.ctrl[:7], d.ctrl[7:] = q_cmd, qd_cmd
            mujoco.mj_step(m, d)
        e = np.asarray(tool(jnp.asarray(d.qpos, jnp.float32)))[:3, 3] - (T0[:3, 3] + v * (t + cfg.dt_ctrl))
        err.append(float(np.linalg.norm(e)))
        if on_tick is not None:
            on_tick(t + cfg.dt_ctrl, np.array(d.qpos[:7]), e, cmd)
    return lat, err, stops, interp.errors, compile_s, tick_lat


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=6.0, help="length of the run (s)")
    ap.add_argument("--samples", type=int, default=128, help="MPPI samples K (the config's num_samples)")
    ap.add_argument("--config", choices=("dbpf", "storm"), default="dbpf",
                    help="dbpf: DBPFConfig's controller settings; storm: a bare ControllerConfig")
    ap.add_argument("--seed", type=int, default=0, help="the MPPI noise's PRNG key")
    ap.add_argument("--out", type=Path, default=None, help="folder for robot_loop_<config>.json")
    args = ap.parse_args()

    panda = robot.load_panda()
    cfg = loop_config(args.config, args.samples)
    lat, err, stops, ruckig_errors, compile_s, tick_lat = run_loop(panda, cfg, args.seed, args.seconds)
    n_ticks = len(lat)
    lat_ms, tick_ms = np.array(lat) * 1e3, np.array(tick_lat) * 1e3
    steady = np.array(err[n_ticks // 2:])
    report = {
        "device": str(jax.devices()[0]), "config": args.config, "controller": repr(cfg),
        "samples": args.samples, "seed": args.seed, "horizon": cfg.mppi.horizon,
        "compile_s": compile_s, "step_p50_ms": float(np.percentile(lat_ms, 50)),
        "step_p99_ms": float(np.percentile(lat_ms, 99)), "step_max_ms": float(lat_ms.max()),
        "tick_p50_ms": float(np.percentile(tick_ms, 50)), "tick_p99_ms": float(np.percentile(tick_ms, 99)),
        "ticks": n_ticks, "over_20ms": int(np.sum(lat_ms > 20.0)),
        "steady_error_mean_mm": float(steady.mean() * 1e3), "steady_error_max_mm": float(steady.max() * 1e3),
        "safe_stops": stops, "ruckig_errors": ruckig_errors,
    }
    print(f"robot loop: {n_ticks} ticks at 50 Hz, MuJoCo at 1 kHz, K={args.samples}, H={cfg.mppi.horizon}, "
          f"--config {args.config}, {report['device']}")
    print(f"  jitted step: p50 {report['step_p50_ms']:.2f} ms, p99 {report['step_p99_ms']:.2f} ms, "
          f"max {report['step_max_ms']:.2f} ms, {report['over_20ms']} ticks over 20 ms (compile {compile_s:.1f} s); "
          f"with the observation in and the command out p50 {report['tick_p50_ms']:.2f} ms, "
          f"p99 {report['tick_p99_ms']:.2f} ms")
    print(f"  tool vs target moving at 10 cm/s (last half): mean {report['steady_error_mean_mm']:.1f} mm, "
          f"max {report['steady_error_max_mm']:.1f} mm; safe stops {stops}, Ruckig errors {ruckig_errors}")
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / f"robot_loop_{args.config}.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
