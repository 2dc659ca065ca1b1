"""Why MJX episodes blow up: physics only (the arm holds its home pose), one variant of the physics at a time.

Scene: Table I's cell (middle bin, 11 cluttered objects, conveyor at 8 cm/s, the sweeps' 8 settled layouts).
Every variant steps the same episode keys for `--ticks` control ticks and records, per episode, the tick at which
`sim.step` masked it as unstable, and for the tick before: the largest |qvel| (and its dof) and the deepest
contact (its distance and geom pair). The episodes MJX masks are then stepped on the C MuJoCo back end from the
same keys, to tell a float32 / MJX collision effect from a layout that is unstable in any engine.

    python benchmarks/mjx_stability.py --out DIR [--batch 2048] [--ticks 150] [--variants base,iter,dt2,...]

Variants: base (C MuJoCo's solver settings, 4 iterations / 6 line-search steps, put on MJX as they are; MJX
itself now uses 12 / 12, sim.mjx_model), iter (12 / 12), dt2 (2 ms x 10 substeps), static (no conveyor), soft
(contact solref 0.008 -> 0.02), margin (1 mm contact margin on objects), elliptic (elliptic friction cones).
Run with JAX_ENABLE_X64=1 for the float64 row (a separate process).
Writes DIR/mjx_stability[_x64].json.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from dbpf_jax import robot, scene, sim  # noqa: E402

BASE = scene.Scenario(bin="middle", n_objects=11, arrangement="cluttered", motion="constant", speed=0.08,
                      n_layouts=8)
VARIANTS = ("base", "iter", "dt2", "static", "soft", "margin", "elliptic")


def _variant(name: str):
    """(scenario, model edit) of a variant; the edit changes the compiled MjModel before mjx.put_model."""
    sc = BASE
    edit = None
    if name == "dt2":
        sc = dataclasses.replace(BASE, physics=dataclasses.replace(BASE.physics, dt=0.002, substeps=10))
    elif name == "static":
        sc = dataclasses.replace(BASE, motion="static")
    elif name == "iter":
        def edit(m):
            m.opt.iterations, m.opt.ls_iterations = 12, 12
    elif name == "soft":
        def edit(m):
            m.geom_solref[:, 0] = 0.02
    elif name == "margin":
        def edit(m):
            m.geom_margin[m.geom_contype == scene.OBJ] = 0.001
    elif name == "elliptic":
        def edit(m):
            m.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    elif name != "base":
        raise SystemExit(f"--variants: unknown variant {name!r}; choose from {', '.join(VARIANTS)}")
    return sc, edit


def probe(name: str, batch: int, ticks: int, impl: str) -> tuple[dict, jax.Array]:
    from mujoco import mjx

    scenario, edit = _variant(name)
    built = scene.build_scene(scenario)
    model = built.model
    if edit is not None:  # build_scene caches its scene: edit a copy
        model = copy.deepcopy(model)
        edit(model)
    p = sim.make_params(built, sim.EnvConfig(), mjx.put_model(model, impl=impl))
    wide = lambda tree: tree  # noqa: E731
    if jax.config.jax_enable_x64:  # the float64 row: every float32 array of the params and the state widened
        wide = lambda tree: jax.tree_util.tree_map(  # noqa: E731
            lambda x: x.astype(jnp.float64) if getattr(x, "dtype", None) == jnp.float32 else x, tree)
        p = wide(p)
    q_home = jnp.asarray(robot.Q_HOME, jnp.zeros(()).dtype)
    cmd1 = sim.Command(q=q_home, qd=jnp.zeros(7), vacuum=jnp.bool_(False))

    def one(key):
        st = wide(sim.reset(p, key))

        def body(st, _):
            nxt = sim.step(p, st, cmd1)
            d = st.data
            qv = jnp.abs(d.qvel)
            con = getattr(d, "_impl", d).contact
            dist = jnp.minimum(con.dist, 1e9)
            i = jnp.argmin(dist)
            geom = con.geom[i]
            rec = (nxt.tick.metrics.unstable, jnp.max(qv), jnp.argmax(qv), dist[i], geom)
            return nxt, rec

        st, rec = jax.lax.scan(body, st, None, length=ticks)
        return rec

    keys = jax.random.split(jax.random.PRNGKey(1), batch)
    t0 = time.perf_counter()
    fn = jax.jit(jax.vmap(one)).lower(keys).compile()
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    unstable, qmax, qarg, dmin, geom = jax.block_until_ready(fn(keys))
    t_run = time.perf_counter() - t0
    unstable, qmax, qarg, dmin, geom = map(np.asarray, (unstable, qmax, qarg, dmin, geom))
    bad = np.flatnonzero(unstable[:, -1])
    events = []
    for b in bad:
        k = int(np.argmax(unstable[b]))  # first masked tick; the record of tick k is the state before it
        gi, gj = (int(g) for g in geom[b, k])
        events.append(dict(episode=int(b), tick=k, qvel_max_before=float(qmax[b, k]), qvel_dof=int(qarg[b, k]),
                           qvel_max_prev=float(qmax[b, max(k - 1, 0)]), contact_dist=float(dmin[b, k]),
                           geoms=[mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, gi),
                                  mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, gj)]))
    row = dict(variant=name, impl=impl, batch=batch, ticks=ticks, dtype=str(jnp.asarray(0.0).dtype),
               compile_s=t_compile, run_s=t_run, env_steps_per_s=batch * ticks * p.substeps / t_run,
               unstable=len(bad), unstable_frac=len(bad) / batch, events=events)
    print(json.dumps({k: v for k, v in row.items() if k != "events"}), flush=True)
    for e in events[:8]:
        print("   ", json.dumps(e), flush=True)
    return row, keys[bad]


def check_cpu(keys, ticks: int) -> dict:
    """The MJX-unstable episodes on C MuJoCo from the same keys (base variant)."""
    if len(keys) == 0:
        return dict(episodes=0, unstable=0)
    env = sim.make_env(BASE, "cpu")
    B = len(keys)
    cmd = sim.Command(q=jnp.tile(jnp.asarray(robot.Q_HOME, jnp.float32), (B, 1)), qd=jnp.zeros((B, 7)),
                      vacuum=jnp.zeros(B, bool))
    st = env.reset_batch(keys)
    for _ in range(ticks):
        st = env.step_batch(st, cmd)
    n = int(np.asarray(env.metrics(st).unstable).sum())
    out = dict(episodes=B, unstable=n, ticks=ticks)
    print("C MuJoCo on the MJX-unstable keys:", json.dumps(out), flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--batch", type=int, default=2048)
    ap.add_argument("--ticks", type=int, default=150)
    ap.add_argument("--variants", default="base,iter,dt2,static,soft")
    ap.add_argument("--impl", default="jax", choices=("jax", "warp"))
    ap.add_argument("--cpu-check", action="store_true", help="step the base variant's unstable keys on C MuJoCo")
    args = ap.parse_args(argv)
    rows, cpu = [], None
    for name in args.variants.split(","):
        row, bad_keys = probe(name, args.batch, args.ticks, args.impl)
        rows.append(row)
        if name == "base" and args.cpu_check:
            cpu = check_cpu(bad_keys, args.ticks)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    x64 = "_x64" if jax.config.jax_enable_x64 else ""
    res = dict(scenario=str(BASE), device=jax.devices()[0].device_kind, jax=jax.__version__, rows=rows,
               cpu_check=cpu)
    (out / f"mjx_stability{x64}.json").write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
