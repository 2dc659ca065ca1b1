"""Closed-loop episodes: the DBPF controller (agent.py) driving the simulated cell, batched.

Rates: control 50 Hz (one env step), marker 30 Hz (`sensors.marker_frame_due`), wrist depth 10 Hz (every
`DBPFConfig.depth_every` ticks). The tick counter is one scalar for the whole batch, so the depth branch is a
real branch under vmap.

Two back ends, one episode definition:
  * "mjx": the whole episode is jitted -- env step, ray-cast depth (mjx.ray), marker line of sight and the
    controller -- in `lax.scan` chunks over ticks, vmapped over episodes and sharded over all local devices.
  * "cpu": C MuJoCo physics (sim_cpu.CpuEnv, threads), depth by mj_multiRay and the marker ray test on the host,
    the same jitted, vmapped controller step. MJX is 40-60x slower than C MuJoCo on a CPU.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import time

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np

from dbpf_jax import agent, collision, robot, scene, sensors, sim, task
from dbpf_jax.experiments import BASELINES as BASELINE_METHODS
from dbpf_jax.experiments import Cell, SweepConfig
from dbpf_jax.sweep import TrialResult

log = logging.getLogger(__name__)

MAX_TIME = 20.0  # s of simulated time an episode may take


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    agent: agent.DBPFConfig = agent.DBPFConfig()
    env: sim.EnvConfig = sim.EnvConfig()
    max_time: float = MAX_TIME
    n_layouts: int = 8
    chunk_ticks: int = 50  # MJX: ticks per jitted scan call (the host checks for early exit between calls)
    mjx_impl: str = "jax"  # MJX back end: MJX's JAX implementation, or "warp" (MuJoCo Warp; PyPI warp-lang)
    # Episodes per controller call (both back ends). The controller step's scratch memory grows with the episodes
    # it runs at once (~22 MB an episode at the full preset on the GPU), the rest of the tick's far less; a group
    # bounds it: the tick's sensors and physics still run the whole batch at once, the controller ceil(B / group)
    # groups one after the other (`grouped_vmap`). None: the whole batch at once. On a 2-core CPU the grouped step
    # is also faster (its working set nearer the caches): CPU_CONTROLLER_GROUP, the CPU sweeps' default.
    controller_group: int | None = None

    def __post_init__(self):
        if self.mjx_impl not in ("jax", "warp"):
            raise ValueError(f"LoopConfig.mjx_impl: allowed 'jax', 'warp'; got {self.mjx_impl!r}")
        _check_group(self.controller_group, "LoopConfig.controller_group")

    @staticmethod
    def quality(name: str) -> "LoopConfig":
        if name == "full":
            return LoopConfig()
        if name == "fast":
            return LoopConfig(agent=agent.DBPFConfig.fast(), n_layouts=2)
        raise ValueError(f"quality: allowed 'full', 'fast'; got {name!r}")


def log_to_stderr() -> None:
    """dbpf_jax's loggers (the scenes' builds, the MJX chunk program's trace, lower and compile, each batch's wall
    times) at INFO to stderr, each line once (not again through a root handler an import may have set up); a second
    call adds no second handler."""
    root = logging.getLogger("dbpf_jax")
    if not any(getattr(h, "_dbpf_stderr", False) for h in root.handlers):
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("%(asctime)s %(name)s: %(message)s"))
        handler._dbpf_stderr = True
        root.addHandler(handler)
    root.setLevel(logging.INFO)
    root.propagate = False


def scenario_of(cell: Cell, n_layouts: int, seed: int = 0) -> scene.Scenario:
    return scene.Scenario(bin=cell.bin, n_objects=cell.objects, arrangement=cell.arrangement, motion=cell.motion,
                          speed=cell.speed, seed=seed, n_layouts=n_layouts)


def model_key(cell: Cell) -> str:
    """Cells with equal keys share one built scene, environment and compiled program: they differ only in the
    bin's motion profile and speed, which are arrays of the environment params (`Episodes.use_cell`)."""
    return json.dumps([cell.bin, cell.objects, cell.arrangement])


def program_key(cell: Cell) -> str:
    """Cells with equal keys run in one MJX batch with one compiled program: the cells of one scene (`model_key`)
    and, where the neat objects keep their cluttered sizes (`scene.neat_keeps_sizes`), both arrangements of a bin
    and object count: their models are the same, and the settled layouts they differ in enter the batch as each
    episode's own (`loop_mjx.episode_layouts`)."""
    if _arrangements_share_model(cell.bin, cell.objects):
        return json.dumps([cell.bin, cell.objects])
    return model_key(cell)


@functools.lru_cache(maxsize=64)
def _arrangements_share_model(bin, objects: int) -> bool:
    return scene.neat_keeps_sizes(scenario_of(Cell(bin, objects, "neat", "static", 0.0), 1))


def episode_keys(seeds) -> jax.Array:
    """(B, 2) the key jax.random.PRNGKey(s) of each seed, made in one call: one PRNGKey call a seed and their
    stack took 64 s for 8,192 seeds on the CPU (a sweep's seeds, SweepConfig.trial_seed, lie in [0, 2^31))."""
    s = [int(x) for x in seeds]
    if s and all(0 <= x < 2**31 for x in s):
        return _keys_of(jnp.asarray(s, jnp.int32))
    return jnp.stack([jax.random.PRNGKey(x) for x in s])  # other seeds: as PRNGKey takes a Python int


_keys_of = jax.jit(jax.vmap(jax.random.PRNGKey))


def motion_arrays(cell: Cell) -> tuple[jax.Array, jax.Array]:
    """The motion code () int32 and speed (2,) (min, max) of a cell, as sim.Params holds them."""
    return sim.motion_arrays(cell.motion, cell.speed)


@functools.lru_cache(maxsize=16)
def _scene(sc: scene.Scenario) -> scene.Scene:
    return scene.build_scene(sc)


def _base_yaw(T: np.ndarray) -> float:
    return math.atan2(T[1, 0], T[0, 0])


@functools.lru_cache(maxsize=1)
def _tamn_scorer(T_world_base: tuple):
    import os

    from dbpf_jax.tamn import load_tamn, make_tamn_scorer

    # tamn_cell: trained on the picking region of the cell in scene.py (tamn.CELL_WORKSPACE)
    return make_tamn_scorer(load_tamn(os.environ.get("DBPF_TAMN_DIR"), name="tamn_cell"),
                            jnp.asarray(np.array(T_world_base).reshape(4, 4), jnp.float32))


class Episodes:
    """Everything one cell needs: the scene, the environment, the controller (compiled once per shape)."""

    def __init__(self, cell: Cell, backend: str, cfg: LoopConfig):
        self.cfg, self.cell, self.backend = cfg, cell, backend
        self.sc = _scene(scenario_of(cell, cfg.n_layouts))
        self.info = scene.cell_info(self.sc.scenario)
        Tb = self.info["T_world_base"]
        self.panda = robot.load_panda(self.sc.scenario.tool, tuple(Tb[:3, 3]), _base_yaw(Tb))
        if backend == "mjx":
            self.env = sim.MjxEnv(self.sc, cfg.env, impl=cfg.mjx_impl)
        else:
            from dbpf_jax.sim_cpu import CpuEnv

            self.env = CpuEnv(self.sc, cfg.env)
        a = cfg.agent
        # The pedestal carries link0, whose spheres reach into it; link0 cannot move, so it is left out.
        keep = [i for i, n in enumerate(self.info["static_names"]) if n != "pedestal"]
        params = agent.make_params(self.panda, self.sc.scenario.bin_size, self.info["bin_z"],
                                   self.info["static_centres"][keep], self.info["static_half"][keep],
                                   self.info["static_rot"][keep], a)
        self.init, self.step = agent.make_dbpf(a, params, _tamn_scorer(tuple(np.asarray(Tb, float).ravel())))
        self.params, self._baselines = params, {}
        self.ids = self.sc.ids
        self.n_ticks = int(round(cfg.max_time / a.controller.dt_ctrl))
        self.dt = a.controller.dt_ctrl
        m = self.sc.model
        self.env_cam = m.camera("env").id
        self.wrist_cam = m.camera("wrist").id
        self.bin_body = int(self.ids["bin_body"])
        self.flange_body = m.body("flange").id  # carries the camera housing the rays start in

    def controller(self, method: str):
        """(init, step, ablation) of a method: DBPF and its ablations, or a baseline (built once here)."""
        from dbpf_jax import baselines

        if method not in baselines.BASELINES:
            return self.init, self.step, task.Ablation.for_method(method)
        if method not in self._baselines:
            static = collision.make_cuboids(self.info["static_centres"], self.info["static_half"],
                                            self.info["static_rot"])  # pedestal included
            planner = baselines.make_planner(method, baselines.BaselineConfig(), self.panda, static, self.dt)
            Tb = tuple(np.asarray(self.info["T_world_base"], float).ravel())
            init, step = baselines.make_baseline(method, self.cfg.agent, self.params, _tamn_scorer(Tb), planner)
            self._baselines[method] = (init, step, baselines.ablation(method), planner)
        return self._baselines[method][:3]

    def use_cell(self, cell: Cell) -> None:
        """Run the next episodes in `cell`, which must share this one's scene (`model_key`): only the motion
        profile and speed change, so nothing is rebuilt or recompiled."""
        if model_key(cell) != model_key(self.cell):
            raise ValueError(f"cell: allowed a cell with the scene {model_key(self.cell)}; got {model_key(cell)}")
        if cell == self.cell:
            return
        motion, speed = motion_arrays(cell)
        params = self.env.params.replace(motion=motion, speed=speed)
        if self.backend == "cpu":
            self.env.set_params(params)  # CpuEnv's jitted pieces read the params when traced: rebuilt
        else:
            self.env.params = params  # run_mjx passes motion and speed as arguments
        self.cell = cell

    # ------------------------------------------------------------------------------------------- results
    def results(self, metrics, modes_max, n_ticks_run, agent_state=None) -> list[TrialResult]:
        """One TrialResult an episode from the latched metrics, the furthest mode reached and (when the method
        has Alg. 1's task state) the task model's decision counters."""
        m = jax.tree_util.tree_map(np.asarray, metrics)
        ts = getattr(agent_state, "task", None)
        counts = {k: np.asarray(getattr(ts, k)) for k in ("n_track", "n_surpass", "n_retry")} if ts is not None \
            else {}
        out = []
        for i in range(len(m.success)):
            succ = bool(m.success[i])
            tt = float(m.t_lift[i] - m.t_enter[i]) if succ and np.isfinite(m.t_enter[i]) else None
            if succ:
                why = ""
            elif m.unstable[i]:  # with the furthest mode reached, to tell where the physics blew up
                why = f"unstable_{task.Mode(int(modes_max[i])).name.lower()}"
            elif m.collision[i]:
                why = "collision"
            elif not np.isfinite(m.t_enter[i]):
                why = "bin_never_arrived"
            elif modes_max[i] < task.Mode.TRACK:
                why = "no_suction_pose"
            elif modes_max[i] < task.Mode.APPROACH:
                why = "never_reached_target"
            elif modes_max[i] < task.Mode.PICK:
                why = "no_contact"
            else:
                why = "no_seal_or_lift"
            out.append(TrialResult(success=succ, total_time=tt, collision=bool(m.collision[i]), failure=why,
                                   picked_object=int(m.picked[i]) if succ else None, unstable=bool(m.unstable[i]),
                                   min_env_dist=float(m.min_env_dist[i]) if np.isfinite(m.min_env_dist[i]) else None,
                                   **{k: int(v[i]) for k, v in counts.items()}))
        return out


def _check_group(group, name: str) -> None:
    if group is not None and (isinstance(group, bool) or not isinstance(group, int) or group < 1):
        raise ValueError(f"{name}: allowed None or an integer >= 1; got {group!r}")


def group_layout(B: int, group: int | None) -> tuple[int, int]:
    """(S, G): `grouped_vmap`'s S = ceil(B / group) groups of G = ceil(B / S) for a batch of B (one group of B
    where group is None or B <= group)."""
    S = 1 if group is None else math.ceil(B / group)
    return S, math.ceil(B / S)


def trace_once(f, *args):
    """(g, out_shapes): f traced once, at args (arrays or ShapeDtypeStructs), into a jaxpr; g(*args) evaluates that
    jaxpr (binds its equations again, without running f's Python), and out_shapes are f's outputs as
    ShapeDtypeStructs. For a `lax.cond` whose other branch needs f's output shapes: jax.eval_shape and then the
    branch would trace f twice (the controller step in live groups, lowered on this CPU: 16.1 s that way, 9.3 s
    traced once, 6.7 s as a plain vmap). Values f closes over, tracers of an enclosing trace included, stay closed
    over."""
    closed, shapes = jax.make_jaxpr(f, return_shape=True)(*args)
    as_fun = getattr(jax.extend.core, "jaxpr_as_fun", None) or jax.core.jaxpr_as_fun  # the public one where present
    run = as_fun(closed)
    tree = jax.tree_util.tree_structure(shapes)

    def g(*a):
        return jax.tree_util.tree_unflatten(tree, run(*jax.tree_util.tree_leaves(a)))

    return g, shapes


def grouped_vmap(f, group: int | None, in_axes=0, live: bool = False):
    """`jax.vmap(f, in_axes)` that runs at most `group` elements of the batch at once: the batch (B > group) is
    cut into S = ceil(B / group) groups of ceil(B / S) and a `lax.scan` runs them one after the other, so f's
    intermediates live for one group at a time (XLA's scratch memory scales with the group, not the batch).

    Group s holds elements s, s + S, s + 2 S, ... (strided, not contiguous): a batch sharded contiguously over
    devices keeps every group spread over all of them, so each device runs its share of every group. A batch that
    is no whole number of groups is padded with copies of its last element, and the padding dropped. in_axes:
    0 or None for each positional argument (a pytree per argument, mapped along its leading axis, or closed
    over); outputs are mapped along their leading axis. group None, or B <= group: plain vmap.

    live=True: the function takes a (B,) bool mask first, `run(live, *args)`, and runs only the groups that hold
    a live element, the live elements gathered into the first ceil(L / G) groups and the rest skipped by a
    `lax.cond`; an element that is not live gets f's outputs where its group ran and zeros where it was skipped,
    so the caller keeps its own value for it (`jnp.where(live, out, old)`). Each live element's outputs are f's on
    its own arguments whichever group it lands in; with all live, the groups are those above, element for element
    and place for place. The gather is global: once some are done, on a batch sharded over several devices XLA
    moves the gathered elements between them.
    """
    _check_group(group, "group")
    vf = jax.vmap(f, in_axes=in_axes)
    if group is None and not live:
        return vf

    def parse(args):
        axes = (in_axes,) * len(args) if not isinstance(in_axes, (tuple, list)) else tuple(in_axes)
        if len(axes) != len(args) or any(a not in (0, None) for a in axes):
            raise ValueError(f"in_axes: allowed 0 or None per argument ({len(args)}); got {in_axes!r}")
        mapped = [i for i, a in enumerate(axes) if a == 0]
        leaves = jax.tree_util.tree_leaves([args[i] for i in mapped])
        if not leaves:
            raise ValueError("in_axes: allowed at least one mapped argument; got none")
        return mapped, leaves[0].shape[0]

    def with_mapped(args, mapped, xs):
        full = list(args)
        for i, x in zip(mapped, xs):
            full[i] = x
        return full

    def run(*args):
        mapped, B = parse(args)
        if B <= group:
            return vf(*args)
        S, G = group_layout(B, group)

        def split(x):  # (B, ...) -> (S, G, ...): group s = elements s, s + S, ...
            if S * G > B:
                x = jnp.concatenate([x, jnp.repeat(x[-1:], S * G - B, axis=0)])
            return x.reshape(G, S, *x.shape[1:]).swapaxes(0, 1)

        def one(_, xs):
            return None, vf(*with_mapped(args, mapped, xs))

        _, ys = jax.lax.scan(one, None, [jax.tree_util.tree_map(split, args[i]) for i in mapped])
        return jax.tree_util.tree_map(lambda y: y.swapaxes(0, 1).reshape(S * G, *y.shape[2:])[:B], ys)

    def run_live(live, *args):
        mapped, B = parse(args)
        live = jnp.asarray(live, bool)
        if live.shape != (B,):
            raise ValueError(f"live: allowed a bool mask of the batch's shape ({B},); got {live.shape}")
        S, G = group_layout(B, group)
        # The S G slots of `run`'s layout (slot e < B: element e; e >= B: a copy of the last) ranked live first,
        # each part in that layout's order (slot e = j S + s is group s's j-th): with all live the groups are
        # `run`'s, element for element and place for place, and as episodes end the live ones fill the first
        # groups. A copy's target, B, is dropped by the scatter.
        e = jnp.arange(S * G, dtype=jnp.int32)
        src = jnp.minimum(e, B - 1)
        tgt = jnp.where(e < B, e, B)
        order = jnp.argsort(jnp.where(live[src], 0, S * G) + (e % S) * G + e // S)
        idx, flat = src[order].reshape(S, G), tgt[order]
        runs = jnp.any((live[src] & (e < B))[order].reshape(S, G), axis=1)  # (S,)

        def take(s):  # group s's mapped arguments
            return [jax.tree_util.tree_map(lambda x: jnp.take(x, idx[s], axis=0, mode="clip"), args[i])
                    for i in mapped]

        group_args = [jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct((G, *x.shape[1:]), x.dtype), args[i])
                      for i in mapped]
        f_group, shapes = trace_once(lambda xs: vf(*with_mapped(args, mapped, xs)), group_args)
        zeros = lambda: jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)  # noqa: E731

        def one(_, s):
            return None, jax.lax.cond(runs[s], lambda: f_group(take(s)), zeros)

        _, ys = jax.lax.scan(one, None, jnp.arange(S))  # (S, G, ...) a leaf
        return jax.tree_util.tree_map(
            lambda y: jnp.zeros((B, *y.shape[2:]), y.dtype).at[flat].set(y.reshape(S * G, *y.shape[2:]),
                                                                         mode="drop"), ys)

    return run_live if live else run


# ----------------------------------------------------------------------------------------- CPU back end


def run_cpu(ep: Episodes, method: str, seeds, record: bool = False, on_tick=None):
    """Run len(seeds) episodes of one method on the C MuJoCo back end. Returns (results, trace).

    on_tick(k, env_state, command, depth) is called after every control tick (for videos).
    """
    import mujoco

    cfg = ep.cfg.agent
    c_init, c_step, abl = ep.controller(method)  # DBPF, an ablation, or a baseline
    keys = episode_keys(seeds)
    # each key split as alone, in one call (not one split and one stack an episode)
    k_env, k_ctrl, k_sens = jnp.moveaxis(jax.vmap(lambda k: jax.random.split(k, 3))(keys), 1, 0)
    state = ep.env.reset_batch(k_env)
    obs = ep.env.observe_batch(state)
    B = len(seeds)
    astate = jax.jit(jax.vmap(c_init))(jnp.asarray(obs["q"], jnp.float32), k_ctrl)
    mstate = jax.vmap(lambda _: sensors.marker_init())(jnp.arange(B))
    step = jax.jit(grouped_vmap(c_step, ep.cfg.controller_group, in_axes=(0, 0, None, None), live=True))
    keep = jax.jit(sim.keep_where)  # an episode done stays as it was
    m_obs = jax.jit(jax.vmap(sensors.marker_observe))
    noise = jax.jit(jax.vmap(lambda d, k: sensors.add_depth_noise(d, k, cfg.intr)))
    H, W = cfg.intr.height, cfg.intr.width
    depth = np.zeros((B, H, W), np.float32)
    marker = np.zeros((B, 3), np.float32)
    has_marker = np.zeros(B, bool)
    bin_size = ep.sc.scenario.bin_size
    bin_z = ep.info["bin_z"]
    modes_max = np.zeros(B, int)
    trace = []
    live = np.ones(B, bool)  # episodes not yet done: a done one is no longer sensed, controlled or stepped
    for k in range(ep.n_ticks):
        t = k * ep.dt
        datas, models = state.datas, state.models
        if bool(sensors.marker_frame_due(jnp.asarray(t), jnp.asarray(ep.dt), sensors.MarkerConfig().rate_hz)):
            vis = np.zeros(B, bool)
            for i, (m, d) in enumerate(zip(models, datas)):
                Tb = np.eye(4)
                Tb[:3, 3] = [obs["bin_pose"][i][0], obs["bin_pose"][i][1], bin_z]
                vis[i] = sensors.marker_line_of_sight_mujoco(m, d, d.cam_xpos[ep.env_cam], Tb, bin_size,
                                                             ep.bin_body)
            pose4 = np.concatenate([obs["bin_pose"][:, :2], np.full((B, 1), bin_z), obs["bin_pose"][:, 2:3]], 1)
            ks = jax.vmap(lambda kk: jax.random.fold_in(kk, k))(k_sens)
            new_mstate, z, seen = m_obs(mstate, jnp.asarray(pose4, jnp.float32), jnp.asarray(vis), ks)
            mstate = keep(jnp.asarray(live), new_mstate, mstate)
            marker = np.asarray(z)[:, [0, 1, 3]]
            has_marker = np.asarray(seen)
        else:
            has_marker = np.zeros(B, bool)
        depth_tick = k % cfg.depth_every == 0
        if depth_tick:
            for i in np.flatnonzero(live):
                m, d = models[i], datas[i]
                Tc = sensors.camera_pose_from_data(d.cam_xpos[ep.wrist_cam], d.cam_xmat[ep.wrist_cam])
                depth[i] = sensors.depth_image_mujoco(m, d, Tc, cfg.intr, bodyexclude=ep.flange_body)
            ks = jax.vmap(lambda kk: jax.random.fold_in(kk, 100000 + k))(k_sens)
            depth_in = noise(jnp.asarray(depth), ks)
        else:
            depth_in = jnp.asarray(depth)
        o = agent.DBPFObs(t=jnp.full(B, t, jnp.float32), q=jnp.asarray(obs["q"], jnp.float32),
                          qd=jnp.asarray(obs["qd"], jnp.float32),
                          force=jnp.asarray(obs["contact_force"], jnp.float32),
                          attached=jnp.asarray(obs["attached"]) >= 0, depth=depth_in,
                          marker=jnp.asarray(marker), has_marker=jnp.asarray(has_marker))
        new_astate, cmd = step(jnp.asarray(live), astate, o, abl, jnp.asarray(depth_tick))
        astate = keep(jnp.asarray(live), new_astate, astate)
        modes = np.where(live, np.asarray(cmd.mode), -1)
        modes_max = np.maximum(modes_max, modes)
        state = ep.env.step_batch(state, sim.Command(q=cmd.q, qd=cmd.qd, vacuum=cmd.vacuum), live)
        obs = ep.env.observe_batch(state)
        met = state.tick.metrics
        if on_tick is not None:
            on_tick(k, state, cmd, np.asarray(depth_in))
        if record:
            trace.append(dict(t=t, mode=modes.copy(), q=np.asarray(obs["q"]).copy(),
                              T_target=np.where(live[:, None, None], np.asarray(cmd.T_target), np.nan),
                              d_dynamic=np.where(live, np.asarray(cmd.d_dynamic), np.nan),
                              force=np.asarray(obs["contact_force"]).copy(),
                              bin_pose=np.asarray(obs["bin_pose"]).copy(), depth=np.asarray(depth_in).copy()
                              if depth_tick else None,
                              **({k: np.asarray(getattr(astate.perception, k)).copy()
                                  for k in ("n_points", "m_tam", "found", "s_opt")} if hasattr(astate, "perception")
                                 else {}),
                              **({"s_prev": np.asarray(astate.task.s_prev).copy()} if hasattr(astate, "task")
                                 else {}),
                              has_marker=has_marker.copy(),
                              **({"kf_x": np.asarray(astate.kf.x).copy(),
                                  "n_maneuvers": np.asarray(astate.kf.n_maneuvers).copy()} if hasattr(astate, "kf")
                                 else {})))
        live = ~(np.asarray(met.success) | np.asarray(met.unstable))
        if not live.any():
            break
    return ep.results(state.tick.metrics, modes_max, k + 1, astate), trace


# ----------------------------------------------------------------------------------------- batch runner


# Episodes per controller call of the CPU sweeps (2-core CPU, full preset, controller_cost.py --time 10, median
# of 10: batch 8 whole 294-323 ms a step, groups of 1 175, 2 184-196, 4 221 ms; batch 16 whole 618-663, 4 367-370,
# 2 345 ms; groups of 2 at batch 8 give the whole batch's commands bit for bit, 2026-12-24)
CPU_CONTROLLER_GROUP = 2


def default_controller_group(backend: str) -> int | None:
    """LoopConfig.controller_group where none is asked for: CPU_CONTROLLER_GROUP on the C MuJoCo back end ("cpu"),
    the whole batch (None) on MJX."""
    return CPU_CONTROLLER_GROUP if backend == "cpu" else None


def make_batch_runner(cfg: SweepConfig, backend: str = "auto", batch: int | None = None, quality: str = "full",
                      mjx_impl: str = "jax", controller_group: int | None = None, share_arrangements: bool = True):
    """A `sweep.BatchRunner` for `cfg`, and the back end, device name and batch size it uses (mjx_impl: MJX's
    "jax" or "warp" implementation; controller_group: `LoopConfig.controller_group`, default None on MJX and
    CPU_CONTROLLER_GROUP on the C MuJoCo back end; share_arrangements: on MJX, batch both arrangements of one
    model together (`program_key`), or, False, each arrangement apart (`model_key`, as before 2026-12-24 17:00:
    the A/B of the two))."""
    platform = jax.default_backend()
    if backend == "auto":
        backend = "mjx" if platform == "gpu" else "cpu"
    if backend not in ("mjx", "cpu"):
        raise ValueError(f"backend: allowed 'auto', 'mjx', 'cpu'; got {backend!r}")
    if controller_group is None:
        controller_group = default_controller_group(backend)
    lc = dataclasses.replace(LoopConfig.quality(quality), mjx_impl=mjx_impl, controller_group=controller_group)
    device = f"{platform}:{jax.devices()[0].device_kind}"
    if batch is None:
        batch = 8 if backend == "cpu" else 1024
    if batch < 1:
        raise ValueError(f"batch: allowed an integer >= 1; got {batch}")
    cache: dict = {}
    mjx_key = program_key if share_arrangements else model_key

    def backend_of(method: str) -> str:
        # the baselines' planners are host code (OMPL through pure_callback): they run on the C MuJoCo back end
        # even where DBPF runs on MJX (their jitted controller step still runs on the default device)
        return "cpu" if method in BASELINE_METHODS else backend

    def episodes(cell: Cell, be: str) -> Episodes:
        # cells differing only in motion and speed share the scene (and on MJX the compiled programs, as do the
        # arrangements of one model: program_key); on the CPU use_cell rebuilds CpuEnv's jitted pieces, which read
        # the params when first traced
        key = (be, model_key(cell) if be == "cpu" else mjx_key(cell))
        if key not in cache:
            cache.clear()
            t0 = time.perf_counter()
            cache[key] = Episodes(cell, be, lc)
            log.info("scene %s (%s): built in %.1f s", key[1], be, time.perf_counter() - t0)
        return cache[key]

    def run_batch(cells, methods, seeds):
        be = backend_of(methods[0])
        ep = episodes(cells[0], be)
        if be == "cpu":  # one cell and method a batch (the C MuJoCo env holds one motion profile)
            ep.use_cell(cells[0])
            return run_cpu(ep, methods[0], seeds)[0]
        from dbpf_jax.loop_mjx import run_mjx

        out = run_mjx(ep, list(methods), seeds, cells=list(cells))[0]
        run_batch.batch_used = max(getattr(run_batch, "batch_used", 0) or 0, ep.batch_used)
        tm = ep.timing
        log.info("MJX batch of %d: setup %.1f s (with the chunk program's compile where the memory fit did not "
                 "make it), %d chunks of %d ticks %.2f s each (median; the first %.2f s, the slowest %.2f s)",
                 len(seeds), tm["setup_s"], len(tm["chunk_s"]), lc.chunk_ticks, float(np.median(tm["chunk_s"])),
                 tm["chunk_s"][0], max(tm["chunk_s"]))
        return out

    def group(cell: Cell, method: str):
        """MJX: one batch for every cell of a program (`program_key`; `model_key` where share_arrangements is
        False) and every DBPF variant (they share one program)."""
        if backend_of(method) == "cpu":
            return cell.key, method
        return mjx_key(cell), "dbpf"

    run_batch.group = group
    # what the episodes' outcomes depend on, for the sweep's check that a resumed run adds trials of the same
    # settings (the MJX implementation is recorded per trial, as the back end; the controller group, like the
    # batch, is how the episodes are run, not what they are)
    run_batch.settings = {k: v for k, v in json.loads(json.dumps(dataclasses.asdict(lc), default=repr)).items()
                          if k not in ("mjx_impl", "controller_group")}
    run_batch.controller_group = lc.controller_group  # recorded in the run's note
    run_batch.arrangements_apart = backend == "mjx" and not share_arrangements  # so is this
    run_batch.settings_absent = {f"agent.{k}": v for k, v in agent.ADDED_NEUTRAL.items()}
    return run_batch, backend, device, batch
