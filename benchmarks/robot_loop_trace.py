"""Why the robot loop's tool swings at K = 128: examples/robot_loop.py's loop traced tick by tick, and the descent
that task-space noise exists for, under the pseudo-inverse's damping (ControllerConfig.task_noise_damping).

    python benchmarks/robot_loop_trace.py loop [--config dbpf|storm] [--samples 128] [--seeds 0 1 2 3 4 5]
        [--seconds 6] [--damping 0.001 0.01] [--out FILE.json]
    python benchmarks/robot_loop_trace.py descent [--samples 128 500] [--damping 0.001 0.004 0.01] [--out FILE.json]

loop: per tick the tool's error against the 10 cm/s target, the MPPI weights' effective sample size
(1 / sum w^2) and the median of the samples' discounted costs (both read through a jax.debug.callback wrapped
around mppi.weights, so the traced step is not bit-identical to robot_loop.py's and a seed's trajectory differs
from its run there), and the measured joints' Jacobian's smallest singular value (how near a singularity the arm
is). Summarised per 1.5 s window. descent: the 12 cm descent along the tool axis of tests/test_controller.py (a
posture whose weakest direction is mostly that axis), DBPF's MPPI with task-space noise over six noise keys,
100 ticks of a kinematic stand-in robot (q <- commanded q): when the cup arrives within 10 mm, its largest lateral
excursion from the straight line, and its final error.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

from robot_loop import loop_config, run_loop  # noqa: E402

from dbpf_jax import controller as C, mppi, robot  # noqa: E402

_TICK: list = []  # (ess, median discounted cost) of the last mppi.weights call
_weights = mppi.weights


def _traced_weights(costs, cfg):
    w = _weights(costs, cfg)
    total = jnp.sum(costs * jnp.asarray(cfg.gamma ** np.arange(cfg.horizon), costs.dtype), axis=-1)
    jax.debug.callback(lambda e, m: _TICK.append((float(e), float(m))), 1.0 / jnp.sum(w ** 2), jnp.median(total))
    return w


def controller(config: str, samples: int, damping: float | None) -> C.ControllerConfig:
    cfg = loop_config(config, samples)
    return cfg if damping is None else dataclasses.replace(cfg, task_noise_damping=damping)


def trace_loop(panda, cfg, seed: int, seconds: float) -> dict:
    rows = []

    def on_tick(t, q, e, cmd):
        J = np.asarray(robot.jacobian(panda, jnp.asarray(q, jnp.float32)))
        rows.append(dict(t=t, err_mm=float(np.linalg.norm(e) * 1e3), ess=_TICK[-1][0], cost_median=_TICK[-1][1],
                         s_min=float(np.linalg.svd(J, compute_uv=False)[-1])))

    mppi.weights = _traced_weights
    try:
        t0 = time.perf_counter()
        run_loop(panda, cfg, seed, seconds, on_tick)
        wall = time.perf_counter() - t0
    finally:
        mppi.weights = _weights
    n = len(rows)
    win = [(i, min(i + 75, n)) for i in range(0, n, 75)]  # 1.5 s windows of 50 Hz ticks
    col = lambda k, a, b: np.array([r[k] for r in rows[a:b]])  # noqa: E731
    return dict(seed=seed, wall_s=wall,
                steady_error_mean_mm=float(col("err_mm", n // 2, n).mean()),
                steady_error_max_mm=float(col("err_mm", n // 2, n).max()),
                ess_median=float(np.median(col("ess", 0, n))),
                windows=[dict(t0=rows[a]["t"] - cfg.dt_ctrl, t1=rows[b - 1]["t"],
                              err_max_mm=float(col("err_mm", a, b).max()),
                              cost_median=float(np.median(col("cost_median", a, b))),
                              s_min_end=rows[b - 1]["s_min"]) for a, b in win])


def descent(panda, samples: int, damping: float, keys: int = 6) -> dict:
    q0 = np.array([0.26, -0.14, -1.73, -2.4, -0.15, 2.34, -0.55], np.float32)
    tool = jax.jit(jax.vmap(lambda q: robot.tool_pose(panda, q)))
    T0 = np.asarray(tool(q0[None]))[0]
    T_goal = T0.copy()
    T_goal[:3, 3] += 0.12 * T0[:3, 2]
    cfg = C.ControllerConfig(mppi=mppi.MPPIConfig(num_samples=samples, sigma=0.5, beta=10.0), task_noise=0.5,
                             task_noise_damping=damping)
    init, step = C.make_controller(cfg, C.make_params(panda, "middle", 0.0))

    def sim(key):
        def tick(c, _):
            s, q, qd = c
            s, cmd = step(s, C.make_observation(q, qd, T_goal))
            return (s, cmd.q, cmd.qd), cmd.q
        return jax.lax.scan(tick, (init(jnp.asarray(q0), key), jnp.asarray(q0), jnp.zeros(7)), None, length=100)[1]

    t0 = time.perf_counter()
    Q = np.asarray(jax.block_until_ready(jax.jit(jax.vmap(sim))(jax.random.split(jax.random.PRNGKey(0), keys))))
    wall = time.perf_counter() - t0
    p = np.asarray(tool(jnp.asarray(Q.reshape(-1, 7)))).reshape(keys, -1, 4, 4)[..., :3, 3]
    d = p - T0[:3, 3]
    lateral = np.linalg.norm(d - (d @ T0[:3, 2])[..., None] * T0[:3, 2], axis=-1).max(axis=1)
    err = np.linalg.norm(p - T_goal[:3, 3], axis=-1)
    arrive = [int(np.argmax(e < 0.01)) if (e < 0.01).any() else None for e in err]
    return dict(samples=samples, damping=damping, wall_s_with_compile=wall, arrive_tick=arrive,
                lateral_max_mm=(lateral * 1e3).astype(float).round(1).tolist(),
                final_error_mm=(err[:, -1] * 1e3).astype(float).round(1).tolist())


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("loop", "descent"))
    ap.add_argument("--config", choices=("dbpf", "storm"), default="dbpf", help="loop: the controller's settings")
    ap.add_argument("--samples", type=int, nargs="+", default=None, help="K (loop: 128; descent: 128 500)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5], help="loop: MPPI noise keys")
    ap.add_argument("--seconds", type=float, default=6.0, help="loop: length of a run (s)")
    ap.add_argument("--damping", type=float, nargs="+", default=None,
                    help="ControllerConfig.task_noise_damping values (default: the config's, 1e-3; descent: "
                         "0.001 0.004 0.01)")
    ap.add_argument("--out", type=Path, default=None, help="JSON file for the results")
    args = ap.parse_args()
    panda = robot.load_panda()
    out = dict(device=str(jax.devices()[0]), mode=args.mode, runs=[])
    if args.mode == "loop":
        for damping in args.damping or [None]:
            for K in args.samples or [128]:
                cfg = controller(args.config, K, damping)
                for seed in args.seeds:
                    r = trace_loop(panda, cfg, seed, args.seconds)
                    out["runs"].append(dict(config=args.config, samples=K, controller=repr(cfg), **r))
                    print(f"{args.config} K={K} damping={cfg.task_noise_damping} seed={seed}: last half mean "
                          f"{r['steady_error_mean_mm']:.1f} max {r['steady_error_max_mm']:.1f} mm, ESS median "
                          f"{r['ess_median']:.1f}; per 1.5 s: max error "
                          f"{[round(w['err_max_mm'], 1) for w in r['windows']]} mm, median sample cost "
                          f"{[round(w['cost_median']) for w in r['windows']]}, s_min "
                          f"{[round(w['s_min_end'], 3) for w in r['windows']]}", flush=True)
    else:
        for K in args.samples or [128, 500]:
            for damping in args.damping or [1e-3, 4e-3, 1e-2]:
                r = descent(panda, K, damping)
                out["runs"].append(r)
                print(f"descent K={K} damping={damping}: arrive {r['arrive_tick']}, lateral max "
                      f"{r['lateral_max_mm']} mm, final {r['final_error_mm']} mm", flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out))


if __name__ == "__main__":
    main()
