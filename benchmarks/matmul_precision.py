"""How far JAX's default float32 matmul precision moves the controller's numbers on this device.

On NVIDIA Ampere and later GPUs, JAX's default precision lets XLA run float32 matmuls in TF32 (a 10-bit mantissa);
nothing in dbpf_jax sets a precision. This probe runs the same jitted functions traced under the default and under
``jax.default_matmul_precision("highest")`` (true float32) on the same inputs and reports the differences:

- forward kinematics: tool positions of 4,096 random configurations (mm) and their rotations (mrad);
- the planner's collision spheres of the same configurations (mm);
- TAMN: scores of 4,096 workspace poses (absolute, on [-1, 1]) and how often the best direction changes;
- one MPPI step (K = 500, H = 30, all costs) from the same state and key: the commanded joint positions (mrad).

On a CPU the two are the same program (no TF32), which makes the CPU run the check that the probe itself is exact.

    python benchmarks/matmul_precision.py [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import mppi as mppi_bench  # noqa: E402  (benchmarks/mppi.py: the controller and target of its latency run)

from dbpf_jax import controller as C, robot, tamn  # noqa: E402
from dbpf_jax.costs import CostWeights  # noqa: E402

N = 4096


def _both(make_fn, *args):
    """The outputs of make_fn() jitted and run under the default precision and under "highest", as NumPy."""
    out = {}
    for name, prec in (("default", None), ("highest", "highest")):
        with jax.default_matmul_precision(prec):
            f = jax.jit(make_fn())
            out[name] = jax.tree.map(np.asarray, jax.block_until_ready(f(*args)))
    return out["default"], out["highest"]


def _stats(d: np.ndarray, scale: float) -> dict:
    d = np.abs(d).ravel() * scale
    return {"max": float(d.max()), "p99": float(np.percentile(d, 99)), "mean": float(d.mean())}


def _rot_angle(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle between rotations, from ||Ra - Rb||_F = 2 sqrt(2) sin(theta / 2) (exact near 0, unlike arccos)."""
    d = np.linalg.norm(Ra.astype(np.float64) - Rb.astype(np.float64), axis=(-2, -1))
    return 2.0 * np.arcsin(np.clip(d / (2.0 * np.sqrt(2.0)), 0.0, 1.0))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="folder for matmul_precision.json")
    args = ap.parse_args()
    panda = robot.load_panda()
    rng = np.random.default_rng(0)
    q = jnp.asarray(rng.uniform(panda.q_min, panda.q_max, (N, 7)), jnp.float32)
    res = {"device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(), "n": N}

    def save():  # after each part: a call cut by its time limit keeps what was measured
        print(json.dumps(res), flush=True)
        if args.out:
            args.out.mkdir(parents=True, exist_ok=True)
            (args.out / "matmul_precision.json").write_text(json.dumps(res, indent=1))

    T_d, T_h = _both(lambda: jax.vmap(lambda x: robot.tool_pose(panda, x)), q)
    res["tool_position_mm"] = _stats(T_d[:, :3, 3] - T_h[:, :3, 3], 1e3)
    res["tool_rotation_mrad"] = _stats(_rot_angle(T_d[:, :3, :3], T_h[:, :3, :3]), 1e3)
    S_d, S_h = _both(lambda: jax.vmap(lambda x: robot.sphere_positions(panda, x)), q)
    res["sphere_position_mm"] = _stats(np.linalg.norm(S_d - S_h, axis=-1), 1e3)
    save()

    model = tamn.load_tamn()
    poses = tamn.sample_poses(jax.random.PRNGKey(0), N, model.workspace)
    y_d, y_h = _both(lambda: tamn.make_tamn_scorer(model), poses)
    res["tamn_score_abs"] = _stats(y_d - y_h, 1.0)
    valid = y_h.max(-1) > -1.0
    res["tamn_best_direction_changed"] = float(np.mean(y_d.argmax(-1)[valid] != y_h.argmax(-1)[valid]))
    save()

    K = 500
    q0 = np.asarray(robot.Q_HOME, np.float32) + np.array([-0.4, 0, 0, 0, 0, 0, 0], np.float32)
    obs = C.make_observation(q0, np.zeros(7, np.float32), mppi_bench.target_pose(panda, q0, 0.0),
                             v_bin=(0.0, 0.1, 0.0), bin_pose=(0.5, 0.05, 0.0), weights=CostWeights.default())

    def make_step():
        init, step = mppi_bench.make(panda, K)

        def ten_steps(q_start, key):  # 10 ticks, each fed the last command (the benchmark's kinematic stand-in)
            def tick(carry, _):
                s, o = carry
                s, cmd = step(s, o)
                return (s, o.replace(q=cmd.q, qd=cmd.qd)), cmd.q

            return jax.lax.scan(tick, (init(q_start, key), obs), None, length=10)[1]

        return ten_steps

    c_d, c_h = _both(make_step, jnp.asarray(q0), jax.random.PRNGKey(0))
    res["mppi_command_mrad_by_tick"] = [float(x) for x in np.abs(c_d - c_h).max(-1) * 1e3]
    res["mppi_step_motion_mrad"] = float(np.abs(np.diff(c_h, axis=0)).max() * 1e3)  # the scale to read it against
    save()


if __name__ == "__main__":
    main()
