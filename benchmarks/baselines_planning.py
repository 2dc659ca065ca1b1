"""Cost of the baselines' host-side planning (dbpf_jax/baselines/planning.py), what one plan call costs.

    python benchmarks/baselines_planning.py --out out/bench

Times, on the CPU, with the static scene of the Table II cell:
  * the LSPPA roadmap build (once per scene);
  * one SPA plan: OMPL RRT-Connect + shortcut + Ruckig time parameterisation, observe pose -> pre-grasp IK;
  * one LSPPA plan: seeded PRM query + Ruckig, first from rest, then blended from a moving state;
  * the jax.pure_callback round trip inside a jitted, vmapped step when no episode asks for a plan (the cost
    every depth tick pays), for 8 episodes.
The first plan of each kind (jit of the checker's batch sizes, OMPL import) is reported apart.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("out/bench"), help="folder for baselines_planning.json")
    ap.add_argument("--goals", type=int, default=10, help="pre-grasp goals planned to")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _timing import timed

    from dbpf_jax import collision, robot, scene
    from dbpf_jax.baselines import BaselineConfig, make_planner
    from dbpf_jax.tam import TamConfig, solve_ik

    info = scene.cell_info(scene.Scenario(bin="middle", n_objects=1, motion="static"))
    panda = robot.load_panda()
    static = collision.make_cuboids(info["static_centres"], info["static_half"], info["static_rot"])
    bc = BaselineConfig()
    t0 = time.perf_counter()
    prm = make_planner("lsppa", bc, panda, static, 0.02)
    build_s = time.perf_counter() - t0
    rrt = make_planner("spa", bc, panda, static, 0.02)

    rng = np.random.default_rng(0)
    goals = []
    q_obs, _, _, _ = solve_ik(panda, jnp.asarray(_down(0.0, -0.5, 0.45)), TamConfig(free_yaw=False))
    while len(goals) < args.goals:
        x, y = rng.uniform(-0.2, 0.2), rng.uniform(-0.6, -0.4)
        q, ok, _, _ = solve_ik(panda, jnp.asarray(_down(x, y, rng.uniform(0.12, 0.25))), TamConfig(free_yaw=False))
        if bool(ok):
            goals.append(np.asarray(q, float))
    q_obs = np.asarray(q_obs, float)
    z = np.zeros(7)

    def plan_times(pl, blend: bool):
        first = None
        for g in goals:
            qd0 = np.full(7, 0.3) if blend else z
            pl.plan_one(q_obs, qd0, z, g, None)
            if first is None:
                first = pl.times[-1]
                pl.times.clear()
        return first, np.array(pl.times)

    spa_first, spa = plan_times(rrt, False)
    lsppa_first, lsppa = plan_times(prm, False)
    _, lsppa_blend = plan_times(prm, True)

    B = 8
    shapes = (jax.ShapeDtypeStruct((), jnp.bool_), jax.ShapeDtypeStruct((prm.n_traj, 7), jnp.float32),
              jax.ShapeDtypeStruct((prm.n_traj, 7), jnp.float32), jax.ShapeDtypeStruct((), jnp.int32),
              jax.ShapeDtypeStruct((prm.n_wp, 7), jnp.float32), jax.ShapeDtypeStruct((), jnp.int32))

    def one(need, q):
        return jax.pure_callback(prm.plan_batch, shapes, need, q, q, q, q, jnp.zeros((prm.n_wp, 7)),
                                 jnp.int32(0), vmap_method="broadcast_all")

    f = jax.jit(jax.vmap(one))
    idle_compile, idle_med, _ = timed(f, jnp.zeros(B, bool), jnp.zeros((B, 7)), reps=50)

    ms = lambda a: round(1e3 * float(a), 2)  # noqa: E731
    out = {
        "device": f"{jax.default_backend()}:{jax.devices()[0].device_kind}",
        "roadmap": {"build_s": round(build_s, 2), "nodes": len(prm.roadmap.nodes), "edges": prm.roadmap.n_edges},
        "spa_rrt_connect_ms": {"first": ms(spa_first), "median": ms(np.median(spa)), "max": ms(spa.max())},
        "lsppa_prm_ms": {"first": ms(lsppa_first), "median": ms(np.median(lsppa)), "max": ms(lsppa.max())},
        "lsppa_prm_blended_ms": {"median": ms(np.median(lsppa_blend)), "max": ms(lsppa_blend.max())},
        "callback_idle_ms_batch8": {"compile": ms(idle_compile), "median": ms(idle_med)},
        "goals": len(goals),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "baselines_planning.json").write_text(json.dumps(out, indent=2))
    print(json.dumps(out, indent=2))
    return 0


def _down(x, y, z):
    import numpy as np

    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (x, y, z)
    return T.astype(np.float32)


if __name__ == "__main__":
    raise SystemExit(main())
