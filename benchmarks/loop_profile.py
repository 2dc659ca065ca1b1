"""What one closed-loop tick costs, part by part, on MJX: env step, wrist depth frame, marker line of sight, and the
controller step with and without a depth frame (perception + TAMN selection vs Kalman + task model + MPPI).

Each part is the vmapped function `loop_mjx` runs, jitted alone over a batch of episodes at a reset state, timed
with benchmarks/_timing.timed (compile apart, blocked on the outputs). The per-tick share weighs each part by its
rate: env and controller every tick (50 Hz), marker 30 Hz, depth and perception 10 Hz. The robot-environment contact
check inside the env step (sim.robot_env_distances on the arm links' mesh points) is timed alone as well, as a row
with `within` set, not added to the tick. `--trace` then traces the two controller parts and the env step with
jax.profiler and reads the trace back per XLA op (benchmarks/_trace.py): how much of each call the device is busy,
how many ops a call runs, and which ops and source lines the time is in (`traces` in the JSON).

    python benchmarks/loop_profile.py --out DIR                 # CPU: batch 2, fast preset, 1 object
    python benchmarks/loop_profile.py --out DIR --full          # GPU: batch 500, full preset, 11 objects
    python benchmarks/loop_profile.py --out DIR --full --mjx-impl warp    # the same on MuJoCo Warp
    python benchmarks/loop_profile.py --out DIR --full --mjx-impl warp --trace    # and where the time goes, per op
    python benchmarks/loop_profile.py --out DIR --full --batch 8192 --controller-group 512    # the grouped parts
    python benchmarks/loop_profile.py --out DIR --full --batch 1 --trace --variant NAME    # a candidate form (benchmarks/_variants.py)

With --controller-group the controller step and the ray cast run in the loop's live groups (`grouped_vmap`), so each
part's compile time and memory plan are those of the loop's program at that batch and group.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import _variants  # noqa: E402
from _timing import timed  # noqa: E402
from _trace import op_profile  # noqa: E402
from dbpf_jax import agent, loop, sensors, sim, task  # noqa: E402
from dbpf_jax.experiments import Cell  # noqa: E402
from dbpf_jax.loop_mjx import _kinematics, _wrist_view, wrist_depth  # noqa: E402


TRACED = ("env step (5 physics steps)", "controller, no depth frame", "controller, depth frame (perception + TAMN)")


def planned_memory(f, *args) -> dict:
    """XLA's memory plan of the jitted part at these arguments (MB): its temporaries, and arguments + outputs +
    temporaries. Within the loop's one program the parts' temporaries do not add up (each op's are freed when it
    ends): the chunk's peak is about the carried state plus the largest part's temporaries, so these say which part
    sets the batch a card can hold. {} where XLA gives no analysis."""
    m = f.lower(*args).compile().memory_analysis()
    if m is None:
        return {}
    mb = 2.0**-20
    return dict(xla_temp_mb=m.temp_size_in_bytes * mb,
                xla_total_mb=(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes) * mb)


def batched(f, in_axes, group: int | None):
    """The controller step over the batch as the loop runs it: with group None, jit(vmap(f)); with a group, the
    loop's `grouped_vmap(f, group, live=True)`, called as f(live, *args) with the live mask an argument (all live
    here: every group runs). The ray cast's grouped form is built in `profile` (on the geom poses, as loop_mjx)."""
    if group is None:
        return jax.jit(jax.vmap(f, in_axes=in_axes))
    return jax.jit(loop.grouped_vmap(f, group, in_axes=in_axes, live=True))


def profile(ep: loop.Episodes, B: int, reps: int, trace: bool = False, group: int | None = None) -> dict:
    """The tick's parts at B episodes; group: the controller step and the ray cast in the loop's live groups of
    that many episodes (LoopConfig.controller_group), as `loop_mjx` runs them: their compile time, run time and
    memory plan at that group."""
    p, cfg = ep.env.params, ep.cfg.agent
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(B)])
    es = jax.jit(jax.vmap(lambda k: sim.reset(p, k, len(keys))))(keys)
    q = jax.vmap(lambda s: sim.observe(p, s)["q"])(es).astype(jnp.float32)
    astate = jax.jit(jax.vmap(ep.init))(q, keys)
    cmd = sim.Command(q=q, qd=jnp.zeros_like(q), vacuum=jnp.zeros(B, bool))
    abl = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (B,)), task.Ablation.for_method("dbpf"))
    wrist, env_cam = int(ep.wrist_cam), int(ep.env_cam)
    bin_z, bin_size = float(ep.info["bin_z"]), ep.sc.scenario.bin_size

    env_step = jax.jit(jax.vmap(lambda s, c: sim.step(p, s, c)))

    def depth_one(s):
        return wrist_depth(p.mx, s.data, wrist, int(ep.flange_body), cfg.intr)

    def marker_one(s):
        d = _kinematics(p.mx, s.data)
        xy = sim.observe(p, s)["bin_pose"][:2]
        T_bin = jnp.eye(4).at[:3, 3].set(jnp.array([xy[0], xy[1], bin_z]))
        return sensors.marker_line_of_sight(p.mx, d, d.cam_xpos[env_cam], T_bin, bin_size, int(ep.bin_body))

    live = (jnp.ones(B, bool),) if group is not None else ()  # the grouped parts' first argument
    if group is None:
        depth = jax.jit(jax.vmap(depth_one))
    else:  # as loop_mjx: the kinematics on the whole batch, the ray cast on the geom poses in groups
        ray = loop.grouped_vmap(lambda poses, T: sensors.depth_image_mjx(p.mx, poses, T, cfg.intr,
                                                                           bodyexclude=int(ep.flange_body)),
                                group, live=True)
        depth = jax.jit(lambda live, es: ray(live, *jax.vmap(lambda s: _wrist_view(p.mx, s.data, wrist))(es)))
    marker = jax.jit(jax.vmap(marker_one))
    t0 = time.perf_counter()
    img = jax.block_until_ready(depth(*live, es))  # the controller's input: the depth part's compile is this call's
    depth_first_s = time.perf_counter() - t0
    obs = agent.DBPFObs(t=jnp.full(B, 3.0), q=q, qd=jnp.zeros_like(q), force=jnp.zeros(B),
                        attached=jnp.zeros(B, bool), depth=img, marker=jnp.tile(jnp.array([0.0, -0.5, 0.0]), (B, 1)),
                        has_marker=jnp.ones(B, bool))
    step = batched(ep.step, (0, 0, 0, None), group)
    contact = jax.jit(jax.vmap(lambda s: sim.robot_env_distances(p, s.data.geom_xpos, s.data.geom_xmat)))
    parts = {
        "env step (5 physics steps)": (env_step, (es, cmd), 1.0),
        "marker line of sight": (marker, (es,), 30.0 / 50.0),
        "wrist depth frame (ray cast)": (depth, (*live, es), 1.0 / cfg.depth_every),
        "controller, no depth frame": (step, (*live, astate, obs, abl, jnp.asarray(False)),
                                       1.0 - 1.0 / cfg.depth_every),
        "controller, depth frame (perception + TAMN)": (step, (*live, astate, obs, abl, jnp.asarray(True)),
                                                        1.0 / cfg.depth_every),
    }
    rows = []
    for name, (f, args, rate) in parts.items():
        c, med, best = timed(f, *args, reps=reps)
        c = depth_first_s if f is depth else c  # its first call came before (its compile_s there, not here)
        rows.append(dict(part=name, compile_s=c, median_ms=1e3 * med, min_ms=1e3 * best, per_tick_weight=rate,
                         per_tick_ms=1e3 * med * rate, **planned_memory(f, *args)))
        print(json.dumps(rows[-1]), flush=True)
    total = sum(r["per_tick_ms"] for r in rows)
    for r in rows:
        r["share"] = r["per_tick_ms"] / total
    # timed alone, not added to the tick: the robot-environment contact check sim.step runs once a tick on the arm
    # links' mesh points (sim.robot_env_distances), the part of the env step that is not physics
    c, med, best = timed(contact, es, reps=reps)
    rows.append(dict(part="robot-env contact check (inside env step)", within="env step (5 physics steps)",
                     compile_s=c, median_ms=1e3 * med, min_ms=1e3 * best, **planned_memory(contact, es)))
    print(json.dumps(rows[-1]), flush=True)
    traces = {}
    for name in TRACED if trace else ():
        f, args, _ = parts[name]
        traces[name] = op_profile(f, *args, reps=reps)
        print(json.dumps(dict(part=name, **{k: v for k, v in traces[name].items() if k != "top"},
                              top=traces[name].get("top", [])[:8])), flush=True)
    return dict(batch=B, controller_group=group, device=jax.devices()[0].device_kind, platform=platform.node(),
                rows=rows, per_tick_ms=total, episode_ticks_per_s=B / (total / 1e3),
                **(dict(traces=traces) if trace else {}))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--full", action="store_true", help="GPU sizes: batch 500, full preset, 11 objects")
    ap.add_argument("--batch", type=int, default=None)
    ap.add_argument("--reps", type=int, default=None)
    ap.add_argument("--mjx-impl", choices=("jax", "warp"), default="jax", help="MJX's JAX or Warp implementation")
    ap.add_argument("--trace", action="store_true", help="also trace the controller and env step per XLA op")
    ap.add_argument("--controller-group", type=int, default=None,
                    help="the controller step and the ray cast in the loop's live groups of this many episodes")
    ap.add_argument("--variant", default="base",
                    help="the controller's form: base (as committed) or candidates of _variants.py joined by '+'")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    try:
        _variants.apply(a.variant)
    except ValueError as e:
        raise SystemExit(f"--{e}")
    if a.full:
        cell, lc, B, reps = Cell("middle", 11, "cluttered", "constant", 0.08), loop.LoopConfig.quality("full"), 500, 5
    else:
        cell, lc, B, reps = Cell("middle", 1, "cluttered", "constant", 0.08), loop.LoopConfig.quality("fast"), 2, 2
    B, reps = a.batch or B, a.reps or reps
    lc = dataclasses.replace(lc, mjx_impl=a.mjx_impl)
    out = dict(profile(loop.Episodes(cell, "mjx", lc), B, reps, a.trace, a.controller_group), mjx_impl=a.mjx_impl,
               variant=a.variant)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "loop_profile.json").write_text(json.dumps(out, indent=1))
    print(json.dumps({k: v for k, v in out.items() if k not in ("rows", "traces")}))


if __name__ == "__main__":
    main()
