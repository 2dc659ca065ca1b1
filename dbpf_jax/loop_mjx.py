"""The MJX back end of the closed loop: whole episodes jitted, vmapped over episodes, sharded over devices.

The twin of `loop.run_cpu`: the same episode (same keys, same sensor rates, same controller step), with the
physics, the wrist depth camera (`sensors.depth_image_mjx`) and the marker line of sight
(`sensors.marker_line_of_sight`) inside one jitted program. Structure:

  * `v_tick`: one 50 Hz control tick of the batch: `sense` (marker frame at 30 Hz, depth frame every
    `DBPFConfig.depth_every` ticks) and `act` (one env step) vmapped over the episodes, and between them
    `ep.step`, vmapped too, in groups of `LoopConfig.controller_group` episodes (`grouped_vmap`). The tick index
    k is shared by the batch, so the depth and marker flags are scalars and their `lax.cond`s stay real branches.
  * `chunk`: `lax.scan` of the vmapped tick over `LoopConfig.chunk_ticks` ticks. A tick runs only while
    k < n_ticks and some episode is not done (success or unstable), exactly where `run_cpu` would stop.
  * `run_mjx`: the host loop over chunks, which stops as soon as every episode is done.

The episode batch is padded to a multiple of the local device count and sharded over
`Mesh(jax.devices(), ("ep",))` with `NamedSharding(mesh, P("ep"))`; the padding is dropped from the results.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from dbpf_jax import agent, sensors, sim, task
from dbpf_jax.loop import Episodes, episode_keys, grouped_vmap, trace_once
from dbpf_jax.sweep import TrialResult

log = logging.getLogger(__name__)

DEPTH_KEY_OFFSET = 100000  # fold_in offset of the depth-noise keys (as run_cpu)
MEMORY_FRACTION = 0.8  # of each device's memory limit a compiled chunk may plan to use


def _camera_pose(cam_xpos: jax.Array, cam_xmat: jax.Array) -> jax.Array:
    """(4, 4) optical frame of a MuJoCo camera from mjx data (`sensors.camera_pose_from_data` in jnp)."""
    R = cam_xmat.reshape(3, 3) @ jnp.asarray(sensors.OPTICAL_TO_MUJOCO, cam_xmat.dtype)
    return jnp.eye(4, dtype=cam_xmat.dtype).at[:3, :3].set(R).at[:3, 3].set(cam_xpos)


def _kinematics(mx, d):
    """Positions of geoms and cameras at the current qpos (mjx.step leaves them one substep behind)."""
    from mujoco import mjx

    d = mjx.kinematics(mx, d)
    if mx.impl != mjx.Impl.WARP:
        return mjx.camlight(mx, d)
    return _fixed_cameras(mx, d)


def _fixed_cameras(mx, d):
    """cam_xpos, cam_xmat of cameras fixed to their bodies (the scene's cameras) from the body poses: what
    mjx.camlight computes, which MJX's Warp implementation does not provide."""
    b = np.asarray(mx.cam_bodyid)
    R_cam = jax.vmap(sim._quat_to_mat)(jnp.asarray(mx.cam_quat, d.xmat.dtype))  # (ncam, 3, 3)
    xmat = d.xmat[b].reshape(-1, 3, 3)
    pos = d.xpos[b] + jnp.einsum("cij,cj->ci", xmat, jnp.asarray(mx.cam_pos, d.xpos.dtype))
    return d.replace(cam_xpos=pos, cam_xmat=(xmat @ R_cam).reshape(d.cam_xmat.shape))


class _GeomPoses(NamedTuple):
    """What `mjx.ray` reads of the data (geom_xpos (G, 3), geom_xmat (G, 3, 3)): the ray cast's per-episode input,
    so it can run in groups without gathering the whole physics state into each."""
    geom_xpos: jax.Array
    geom_xmat: jax.Array


def _wrist_view(mx, data, wrist_cam: int) -> tuple[_GeomPoses, jax.Array]:
    """The geom poses and the wrist camera's (4, 4) optical frame of MJX data, kinematics brought up to qpos."""
    d = _kinematics(mx, data)
    return _GeomPoses(d.geom_xpos, d.geom_xmat), _camera_pose(d.cam_xpos[wrist_cam], d.cam_xmat[wrist_cam])


def wrist_depth(mx, data, wrist_cam: int, flange_body: int, intr) -> jax.Array:
    """Clean wrist depth image (H, W) of MJX data as the loop renders it (kinematics brought up to qpos first)."""
    poses, T_world_camera = _wrist_view(mx, data, wrist_cam)
    return sensors.depth_image_mjx(mx, poses, T_world_camera, intr, bodyexclude=flange_body)


def _tick_tables(ep: Episodes) -> tuple[np.ndarray, np.ndarray]:
    """(n_ticks,) float32 episode time and (n_ticks,) bool marker-frame flags, computed as run_cpu does."""
    t = jnp.asarray(np.arange(ep.n_ticks) * ep.dt)  # k * dt in float64, then float32 like jnp.asarray(k * dt)
    due = sensors.marker_frame_due(t, jnp.asarray(ep.dt), sensors.MarkerConfig().rate_hz)  # eager, op by op
    return np.asarray(t, np.float32), np.asarray(due, bool)


def _make_fns(ep: Episodes, record: bool):
    """The jitted (init, chunk) programs of one Episodes (built once, cached on it)."""
    cfg = ep.cfg.agent
    p0 = ep.env.params  # motion and speed come in as arguments (`dyn`): cells sharing the scene share the program
    intr = cfg.intr
    n_ticks, chunk_ticks = ep.n_ticks, ep.cfg.chunk_ticks
    bin_size = ep.sc.scenario.bin_size
    bin_z = float(ep.info["bin_z"])
    env_cam, wrist_cam = int(ep.env_cam), int(ep.wrist_cam)
    bin_body, flange_body = int(ep.bin_body), int(ep.flange_body)
    t_np, due_np = _tick_tables(ep)
    t_table, due_table = jnp.asarray(t_np), jnp.asarray(due_np)
    H, W = intr.height, intr.width

    def with_dyn(dyn):
        return p0.replace(motion=dyn[0], speed=dyn[1])

    def init_one(key, dyn, layouts, n_worlds):
        p = with_dyn(dyn).replace(layouts=layouts)  # the episode's arrangement's settled layouts
        k_env, k_ctrl, k_sens = jax.random.split(key, 3)
        es = sim.reset(p, k_env, n_worlds)
        q = sim.observe(p, es)["q"]
        return dict(env=es, agent=ep.init(jnp.asarray(q, jnp.float32), k_ctrl), marker_state=sensors.marker_init(),
                    marker=jnp.zeros(3, jnp.float32), k_sens=k_sens, mode_max=jnp.asarray(0, jnp.int32))

    def sense(k, c, dyn, depth):
        """One episode's observation at tick k (() int32, the batch's shared tick index) with its depth frame
        (H, W), and its marker filter."""
        p = with_dyn(dyn)
        es = c["env"]
        obs = sim.observe(p, es)
        t = t_table[k]

        def marker_frame(_):
            d = _kinematics(p.mx, es.data)
            xy = obs["bin_pose"][:2]
            T_world_bin = jnp.eye(4).at[:3, 3].set(jnp.array([xy[0], xy[1], bin_z]))
            vis = sensors.marker_line_of_sight(p.mx, d, d.cam_xpos[env_cam], T_world_bin, bin_size, bin_body)
            pose4 = jnp.array([xy[0], xy[1], bin_z, obs["bin_pose"][2]], jnp.float32)
            ms, z, seen = sensors.marker_observe(c["marker_state"], pose4, vis, jax.random.fold_in(c["k_sens"], k))
            return ms, z[jnp.array([0, 1, 3])].astype(jnp.float32), seen

        def no_marker_frame(_):
            return c["marker_state"], c["marker"], jnp.asarray(False)

        ms, marker, has_marker = jax.lax.cond(due_table[k], marker_frame, no_marker_frame, None)
        o = agent.DBPFObs(t=t, q=jnp.asarray(obs["q"], jnp.float32), qd=jnp.asarray(obs["qd"], jnp.float32),
                          force=jnp.asarray(obs["contact_force"], jnp.float32), attached=obs["attached"] >= 0,
                          depth=depth, marker=marker, has_marker=has_marker)
        return o, ms

    def act(c, dyn, astate, cmd, ms, marker, live):
        """One episode's env step under the controller's command, and the tick's new state and trace row. An
        episode already done (not live) stays as it is: its physics steps under a hold command (its own arm
        position, the vacuum as it was) and the result is dropped, so what it records ends at its own done tick
        whatever its batch mates do; its trace row is mode -1 and NaN commands."""
        p = with_dyn(dyn)
        es0 = c["env"]
        hold = sim.Command(q=jnp.asarray(es0.data.qpos[np.array(p.ids["arm_qpos"])], cmd.q.dtype),
                           qd=jnp.zeros_like(cmd.qd), vacuum=es0.vacuum)
        sent = sim.keep_where(live, sim.Command(q=cmd.q, qd=cmd.qd, vacuum=jnp.asarray(cmd.vacuum, bool)), hold)
        es = sim.step(p, es0, sent)
        rest = dict(agent=astate, marker_state=ms, marker=marker, k_sens=c["k_sens"],
                    mode_max=jnp.maximum(c["mode_max"], cmd.mode.astype(jnp.int32)))
        kept = sim.keep_where(live, rest, {k: c[k] for k in rest})
        kept["env"] = sim.EnvState(data=es.data.where(~live, es0.data),  # Warp's shared contact buffer left alone
                                   tick=sim.keep_where(live, es.tick, es0.tick),
                                   vacuum=jnp.where(live, es.vacuum, es0.vacuum))
        nan = jnp.asarray(jnp.nan, cmd.q.dtype)
        row = (jnp.where(live, cmd.mode, -1), kept["env"].data.qpos[np.array(p.ids["arm_qpos"])],
               jnp.where(live, cmd.T_target, nan), jnp.where(live, cmd.q, nan))
        return kept, row

    def view(c):  # one episode's geom poses and wrist camera frame
        return _wrist_view(p0.mx, c["env"].data, wrist_cam)

    def noisy_depth(poses, T_world_camera, k_sens, k):  # one episode's depth frame (H, W)
        return sensors.wrist_depth(p0.mx, poses, T_world_camera, jax.random.fold_in(k_sens, DEPTH_KEY_OFFSET + k),
                                   intr, bodyexclude=flange_body)

    # per episode: state, ablation switches, (motion, speed). The controller and the depth frame's ray cast run in
    # groups of ep.cfg.controller_group episodes (their scratch memory is most of the tick's: the ray cast's is a
    # distance per pixel per geom), the kinematics, the marker and the physics on the whole batch at once
    v_step = grouped_vmap(ep.step, ep.cfg.controller_group, in_axes=(0, 0, 0, None), live=True)
    v_depth = grouped_vmap(noisy_depth, ep.cfg.controller_group, in_axes=(0, 0, 0, None), live=True)

    def v_tick(k, c, abl, dyn):
        depth_tick = k % cfg.depth_every == 0  # shared by the batch: a real branch
        live = ~done(c)  # (B,): the episodes still running; the controller and ray cast skip groups of done ones

        def depth_frames(c):
            poses, T = jax.vmap(view)(c)
            return v_depth(live, poses, T, c["k_sens"], k)

        # Off depth ticks the controller does not read the image (its perception branch is skipped).
        B = c["k_sens"].shape[0]
        depth = jax.lax.cond(depth_tick, depth_frames, lambda c: jnp.zeros((B, H, W), jnp.float32), c)
        o, ms = jax.vmap(sense, in_axes=(None, 0, 0, 0))(k, c, dyn, depth)
        astate, cmd = v_step(live, c["agent"], o, abl, depth_tick)
        return jax.vmap(act)(c, dyn, astate, cmd, ms, o.marker, live)

    def done(c):  # (B,) an episode ends at its success or when its physics turns unstable
        m = c["env"].tick.metrics
        return m.success | m.unstable

    def all_done(c):
        return jnp.all(done(c))

    def chunk(carry, abl, dyn):
        """`chunk_ticks` ticks of the batch; carry = (k, n_run, batched state); abl and dyn = (motion, speed)
        per episode, so the ablations of Table I and cells differing in motion share one batch."""

        # the tick traced once (trace_once): the skipped branch's zero rows need its output shapes
        tick, (_, ys_shape) = trace_once(lambda k, c: v_tick(k, c, abl, dyn), carry[0], carry[2])
        no_ys = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), ys_shape)

        def body(cr, _):
            k, n_run, c = cr
            active = (k < n_ticks) & ~all_done(c)  # () shared by the batch: a real branch
            c, ys = jax.lax.cond(active, lambda c: tick(k, c), lambda c: (c, no_ys), c)
            return (k + 1, n_run + active.astype(jnp.int32), c), ((active, *ys) if record else None)

        return jax.lax.scan(body, carry, None, length=chunk_ticks)

    def init(keys, dyn, layouts):
        return jax.vmap(lambda k, d, lay: init_one(k, d, lay, keys.shape[0]))(keys, dyn, layouts)

    return jax.jit(init), jax.jit(chunk, donate_argnums=0)


def _fns(ep: Episodes, record: bool):
    cache = ep.__dict__.setdefault("_mjx_fns", {})
    if record not in cache:
        cache[record] = _make_fns(ep, record)
    return cache[record]


def episode_args(ep: Episodes, methods, cells, B_pad: int):
    """Per-episode program arguments, padded to B_pad by repeating the last: the ablation switches
    (task.Ablation with (B_pad,) leaves) and dyn = (motion (B_pad,), speed (B_pad, 2)).

    methods: one name per episode (DBPF and its ablations); cells: None (ep.cell) or one per episode, each
    sharing ep's program (`loop.program_key`).
    """
    from dbpf_jax.loop import motion_arrays

    cells = _checked_cells(ep, cells, len(methods))
    pad = lambda xs: list(xs) + [xs[-1]] * (B_pad - len(xs))  # noqa: E731
    # each distinct method and motion built once and indexed per episode: one small array an episode and their
    # stack took seconds to minutes at 8,192 episodes (the initial carry's 220 s on an H200, 2026-12-24)
    abl = _gathered(pad(methods), task.Ablation.for_method)
    motion, speed = _gathered(pad(cells), motion_arrays)
    return abl, (motion, speed)


def episode_layouts(ep: Episodes, cells, B_pad: int) -> jax.Array:
    """(B_pad, L, nq) each episode's settled layouts, those of its cell's arrangement (padded with the last);
    cells: None (ep.cell) or one per episode sharing ep's program (`loop.program_key`). A cell of another
    arrangement is built as its own scene once (C MuJoCo settles its layouts), and its model must be ep's."""
    cells = _checked_cells(ep, cells, B_pad if cells is None else len(cells))
    cells = list(cells) + [cells[-1]] * (B_pad - len(cells))
    return _gathered(cells, lambda c: _layouts_of(ep, c))


def _layouts_of(ep: Episodes, cell) -> np.ndarray:
    """The settled layouts of cell's arrangement on ep's model, built and checked once an arrangement (the layouts
    do not depend on the motion, so the scene is built with ep's: one build for all of the arrangement's cells)."""
    from dbpf_jax.loop import _scene, model_key, scenario_of

    own = np.asarray(ep.env.params.layouts)
    if model_key(cell) == model_key(ep.cell):
        return own
    built = ep.__dict__.setdefault("_arrangement_layouts", {})
    if cell.arrangement not in built:
        sc = _scene(scenario_of(dataclasses.replace(ep.cell, arrangement=cell.arrangement), ep.cfg.n_layouts))
        if not _same_model(sc.model, ep.sc.model):
            raise ValueError(f"cells: {model_key(cell)} builds a model other than {model_key(ep.cell)}'s; allowed "
                             "cells of one model")
        built[cell.arrangement] = np.asarray(sc.layouts, own.dtype)
    return built[cell.arrangement]


def _same_model(a, b) -> bool:
    """Two MjModels with the same array fields, value for value."""
    names = [n for n in dir(a) if not n.startswith("_") and isinstance(getattr(a, n), np.ndarray)]
    return all(np.array_equal(getattr(a, n), getattr(b, n)) for n in names)


def _checked_cells(ep: Episodes, cells, n: int) -> list:
    from dbpf_jax.loop import program_key

    cells = [ep.cell] * n if cells is None else list(cells)
    if len(cells) != n:
        raise ValueError(f"cells: allowed one per episode ({n}); got {len(cells)}")
    for c in dict.fromkeys(cells):
        if program_key(c) != program_key(ep.cell):
            raise ValueError(f"cells: allowed cells of the program {program_key(ep.cell)}; got {program_key(c)}")
    return cells


def _gathered(items, make):
    """make(item) of each of the list items as one batched pytree (leading axis len(items)), make called once a
    distinct item."""
    at = {x: i for i, x in enumerate(dict.fromkeys(items))}
    distinct, index = list(at), np.array([at[x] for x in items])
    rows = jax.tree_util.tree_map(lambda *x: np.stack([np.asarray(v) for v in x]), *[make(x) for x in distinct])
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a[index]), rows)


def _shardings(devices) -> tuple[NamedSharding, NamedSharding, int]:
    """(episodes split over the devices along "ep", replicated, the device count) for devices (None: all local
    ones): where a batch's chunk call takes its per-episode leaves and its tick and run counters."""
    devices = list(jax.devices() if devices is None else devices)
    mesh = Mesh(np.array(devices), ("ep",))
    return NamedSharding(mesh, P("ep")), NamedSharding(mesh, P()), len(devices)


def _padded(n: int, n_dev: int) -> int:
    """A batch of n episodes padded to a multiple of the device count."""
    return math.ceil(n / n_dev) * n_dev


def _keys_and_sharding(seeds, devices):
    sharding, _, n_dev = _shardings(devices)
    B_pad = _padded(len(seeds), n_dev)
    keys = episode_keys(seeds + [seeds[-1]] * (B_pad - len(seeds)))  # (B_pad, 2)
    return keys, sharding, B_pad


def device_memory_limit(devices=None) -> int | None:
    """Smallest memory limit (bytes) of the devices, None where they report none (CPU)."""
    try:
        lims = [(d.memory_stats() or {}).get("bytes_limit") for d in (devices or jax.devices())]
    except Exception:  # noqa: BLE001  (CPU devices have no memory stats)
        return None
    return min(lims) if lims and all(lims) else None


def compiled_chunk(ep: Episodes, B_pad: int, record: bool = False, devices=None):
    """The chunk program of a B_pad batch compiled ahead of time for the shardings `initial_carry` places its
    arguments in, once per (batch, record, devices) and kept on `ep`: the memory fit and every chunk of the run
    use this one executable. (Calling the jitted chunk instead compiles it again for the first call's argument
    placements, and a third time for the second call's, whose carry comes back from the first with XLA's output
    shardings.)"""
    devices = list(jax.devices() if devices is None else devices)
    cache = ep.__dict__.setdefault("_mjx_compiled", {})
    key = (B_pad, record, tuple(str(d) for d in devices))
    if key not in cache:
        sharding, rep, _ = _shardings(devices)
        init, chunk = _fns(ep, record)
        abl, dyn = episode_args(ep, ["dbpf"] * B_pad, None, B_pad)
        spec = lambda x, sh: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sh)  # noqa: E731
        keys = jax.ShapeDtypeStruct((B_pad, 2), jnp.uint32)
        lay = ep.env.params.layouts
        layouts = jax.ShapeDtypeStruct((B_pad, *lay.shape), lay.dtype)
        state = jax.tree_util.tree_map(lambda x: spec(x, sharding), jax.eval_shape(init, keys, dyn, layouts))
        scalar = jax.ShapeDtypeStruct((), jnp.int32, sharding=rep)
        args = jax.tree_util.tree_map(lambda x: spec(x, sharding), (abl, dyn))
        t0 = time.perf_counter()
        lowered = chunk.lower((scalar, scalar, state), *args)
        t1 = time.perf_counter()
        cache[key] = lowered.compile()
        log.info("MJX chunk program of %d episodes%s on %d device(s): traced and lowered in %.1f s, compiled in "
                 "%.1f s (XLA, or the JAX cache)", B_pad, " with the trace" if record else "", len(devices), t1 - t0,
                 time.perf_counter() - t1)
    return cache[key]


def chunk_memory(ep: Episodes, batch: int, record: bool = False, devices=None) -> int | None:
    """Bytes per device the compiled chunk program of `batch` episodes plans to use (XLA's memory analysis:
    arguments + outputs - donated aliases + temporaries), None where XLA gives no analysis. Compiles the
    program (`compiled_chunk`, kept for the run) but allocates nothing."""
    B_pad = _padded(batch, _shardings(devices)[2])
    m = compiled_chunk(ep, B_pad, record, devices).memory_analysis()
    if m is None:
        return None
    return int(m.argument_size_in_bytes + m.output_size_in_bytes - m.alias_size_in_bytes + m.temp_size_in_bytes)


def fit_batch(ep: Episodes, want: int, record: bool = False, devices=None) -> tuple[int, int | None]:
    """The largest episode batch <= want (a multiple of the device count) whose chunk program fits
    MEMORY_FRACTION of each device's memory, and its planned bytes per device. Where the devices report no
    limit (CPU), `want`. Memory grows about linearly in the batch, so one or two compiles settle it. record: the
    program with the trace is fitted, the one run_mjx(record=True) runs (fitting the other compiled both: on the
    GPU 2026-12-24, ~70 s more)."""
    n_dev = len(devices or jax.devices())
    limit = device_memory_limit(devices)
    batch = max(n_dev, _padded(want, n_dev))
    if limit is None:
        return want, None
    budget, seen = MEMORY_FRACTION * limit, []
    while True:
        need = chunk_memory(ep, batch, record, devices)  # the program the run uses (with its trace or not)
        if need is None or need <= budget or batch <= n_dev:
            return min(want, batch), need
        seen.append((batch, need))
        if len(seen) >= 2:  # a line through the last two: fixed cost + cost per episode
            (b1, m1), (b2, m2) = seen[-2:]
            per = (m1 - m2) / (b1 - b2)
            new = (budget - (m2 - per * b2)) / per if per > 0 else batch * budget / need
        else:
            new = batch * budget / need
        batch = max(n_dev, min(batch - n_dev, int(new) // n_dev * n_dev))


def initial_carry(ep: Episodes, seeds, record: bool = False, devices=None, methods="dbpf", cells=None):
    """The first carry (k, n_run, batched state) of len(seeds) episodes, padded to a multiple of the device count
    and sharded over the devices (default: all local ones), and its per-episode arguments: (carry, B_pad, (abl,
    dyn)); see `episode_args` for methods and cells. `compiled_chunk(ep, B_pad, record, devices)` runs it."""
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds: allowed a non-empty list of integers; got []")
    keys, sharding, B_pad = _keys_and_sharding(seeds, devices)
    init, _ = _fns(ep, record)
    if isinstance(methods, str):
        methods = [methods] * len(seeds)
    abl, dyn = jax.device_put(episode_args(ep, methods, cells, B_pad), sharding)
    layouts = jax.device_put(episode_layouts(ep, cells, B_pad), sharding)
    state = jax.device_put(init(jax.device_put(keys, sharding), dyn, layouts), sharding)
    k, n_run = jax.device_put((jnp.int32(0), jnp.int32(0)), _shardings(devices)[1])  # two buffers: donated
    return (k, n_run, state), B_pad, (abl, dyn)


def run_mjx(ep: Episodes, method, seeds, record: bool = False, devices=None,
            cells=None) -> tuple[list[TrialResult], list[dict]]:
    """Run len(seeds) episodes on the MJX back end, sharded over all local devices.

    Args:
        ep: a loop.Episodes built with backend "mjx".
        method: a task.Ablation method name ("dbpf", "dbpf-no-vm", ...), or one per episode.
        cells: None (ep.cell), or one Cell per episode sharing ep's scene (`loop.model_key`).
        seeds: one integer seed per episode (the same seed gives the same episode as run_cpu).
        record: also return a per-tick trace as run_cpu does: t, mode (B,), q (B, 7) after the step,
            T_target (B, 4, 4), and the joint command q_cmd (B, 7).
        devices: the devices the batch is sharded over (default: all local devices).

    The batch is run in pieces where it does not fit the device memory (`fit_batch`); `ep.batch_used` tells.
    `ep.timing` holds the last piece's wall times: setup_s (resets, sharding and, where no memory fit compiled it,
    the chunk program's compile) and chunk_s (each `chunk_ticks` scan call).

    Returns:
        (results, trace): one TrialResult per seed, and the trace ([] unless record).
    """
    if ep.backend != "mjx":
        raise ValueError(f"ep.backend: run_mjx needs 'mjx'; got {ep.backend!r}")
    seeds = [int(s) for s in seeds]
    methods = [method] * len(seeds) if isinstance(method, str) else list(method)
    cells = [ep.cell] * len(seeds) if cells is None else list(cells)
    if len(methods) != len(seeds) or len(cells) != len(seeds):
        raise ValueError(f"method, cells: allowed one or one per seed ({len(seeds)}); got {len(methods)}, "
                         f"{len(cells)}")
    fits = ep.__dict__.setdefault("_fit_batch", {})
    if (len(seeds), record) not in fits:
        fits[(len(seeds), record)] = fit_batch(ep, len(seeds), record, devices)[0]
    B_fit = fits[(len(seeds), record)]
    ep.batch_used = B_fit
    if B_fit < len(seeds):  # the batch does not fit the device memory: run it in pieces that do
        fits[(B_fit, record)] = B_fit
        results, trace = [], []
        for i in range(0, len(seeds), B_fit):
            n = len(seeds[i:i + B_fit])
            pad = lambda xs: xs[i:i + n] + [xs[i + n - 1]] * (B_fit - n)  # noqa: E731  (one shape for all)
            r, tr = run_mjx(ep, pad(methods), pad(seeds), record, devices, pad(cells))
            results += r[:n]
            trace += tr
        return results, trace
    B = len(seeds)
    t0 = time.perf_counter()
    carry, B_pad, (abl, dyn) = initial_carry(ep, seeds, record, devices, methods, cells)
    chunk = compiled_chunk(ep, B_pad, record, devices)  # the memory fit's executable: no compile here
    jax.block_until_ready(carry)
    ep.timing = dict(setup_s=time.perf_counter() - t0, chunk_s=[])  # wall times of this batch's parts
    trace = []
    while True:
        k0 = int(carry[0])
        t0 = time.perf_counter()
        carry, ys = chunk(carry, abl, dyn)
        if record:
            active, mode, q, T, q_cmd = (np.asarray(y) for y in ys)
            for j in np.flatnonzero(active):
                trace.append(dict(t=(k0 + int(j)) * ep.dt, mode=mode[j, :B], q=q[j, :B], T_target=T[j, :B],
                                  q_cmd=q_cmd[j, :B]))
        met = carry[2]["env"].tick.metrics
        finished = bool(jnp.all(met.success | met.unstable)) or int(carry[0]) >= ep.n_ticks  # blocks on the chunk
        ep.timing["chunk_s"].append(time.perf_counter() - t0)
        if finished:
            break
    c = jax.tree_util.tree_map(lambda x: np.asarray(x)[:B], carry[2])
    return ep.results(c["env"].tick.metrics, c["mode_max"], int(carry[1]), c["agent"]), trace
