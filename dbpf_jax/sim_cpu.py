"""C MuJoCo back end of the environment: the same model, motion profiles, suction rule and metrics as the MJX
back end (sim.py), with a batch of MjData stepped by a thread pool (mj_step releases the GIL).

The per-tick decisions run through the same jitted functions as on MJX (sim.bin_velocity, sim.post_tick), vmapped
over the batch; only the physics differs. Each episode owns a copy of the MjModel because the weld's relative
pose (eq_data) is a model field.
"""

from __future__ import annotations

import concurrent.futures
import copy
import os

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from dbpf_jax import robot, scene
from dbpf_jax.sim import (Command, EnvConfig, Metrics, Physics, Tick, arm_ctrl, bin_velocity, init_tick,
                          initial_qpos, keep_where, make_params, post_tick)


_BAD_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                 mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADCTRL)


@flax.struct.dataclass
class CpuState:
    """Batched host state. `datas`/`models` are per-episode C MuJoCo objects (not a pytree leaf); `tick` holds
    (B, ...) arrays. step() advances the MjData in place and returns a new CpuState."""

    tick: Tick
    vacuum: np.ndarray  # (B,) bool
    datas: tuple = flax.struct.field(pytree_node=False, default=())
    models: tuple = flax.struct.field(pytree_node=False, default=())


class CpuEnv:
    """reset_batch(keys) / step_batch(state, cmd) / observe_batch(state), and single-episode reset/step/observe
    (a batch of one), with the interface of sim.MjxEnv."""

    backend = "cpu"

    def __init__(self, sc: scene.Scene, cfg: EnvConfig = EnvConfig(), threads: int | None = None):
        self.scene = sc
        self.ids = sc.ids
        self._pool = concurrent.futures.ThreadPoolExecutor(threads or min(8, os.cpu_count() or 1))
        self._welds = np.asarray(sc.ids["weld"])
        self.set_params(make_params(sc, cfg))

    def set_params(self, p) -> None:
        """Use the sim.Params `p` (e.g. another motion profile of the same scene) from the next reset on; the
        jitted pieces read the params when traced, so they are rebuilt here."""
        self.params = p
        self._pre = jax.jit(jax.vmap(self._pre_one))
        self._post = jax.jit(jax.vmap(lambda t, ph, v, bad: post_tick(p, t, ph, v, bad)))
        self._init = jax.jit(jax.vmap(lambda k: self._init_one(k)))

    # -- jitted pieces shared with the MJX back end
    def _init_one(self, key):
        qpos, x0, k_plan = initial_qpos(self.params, key)
        return qpos, init_tick(self.params, k_plan, x0)

    def _pre_one(self, tick, time, bin_xy, cmd):
        p = self.params
        ctrl = jnp.concatenate([arm_ctrl(p, cmd), bin_velocity(p, tick, time, bin_xy)])
        n = len(p.ids["weld"])
        return ctrl, jnp.arange(n) == tick.attached

    # -- physics
    def _physics(self, d: mujoco.MjData) -> dict:
        a = self.ids["force_adr"]
        return dict(time=d.time, qpos=d.qpos.copy(), qvel=d.qvel.copy(), geom_xpos=d.geom_xpos.copy(),
                    geom_xmat=d.geom_xmat.reshape(-1, 3, 3).copy(), xpos=d.xpos.copy(), xquat=d.xquat.copy(),
                    force=d.sensordata[a:a + 3].copy())

    def _batch_physics(self, datas) -> Physics:
        rows = [self._physics(d) for d in datas]
        return Physics(**{k: np.stack([r[k] for r in rows]).astype(np.float32) for k in rows[0]})

    def _advance(self, i, m, d, ctrl, eq_active, eq_rows):
        m.eq_data[self._welds] = eq_rows
        d.ctrl[:] = ctrl
        d.eq_active[self._welds] = eq_active
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        backup = np.empty(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, d, backup, spec)
        warned0 = sum(d.warning[w].number for w in _BAD_WARNINGS)
        for _ in range(self.params.substeps):
            mujoco.mj_step(m, d)
        # MuJoCo resets the data by itself on NaN/inf (and warns): count such a reset as a blow-up too
        warned = sum(d.warning[w].number for w in _BAD_WARNINGS)
        bad = warned > warned0 or not (
            np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel)) and np.abs(d.qvel).max() < 1e3)
        if bad:
            mujoco.mj_setState(m, d, backup, spec)
            mujoco.mj_forward(m, d)
        return bad

    # -- interface
    def reset_batch(self, keys) -> CpuState:
        keys = jnp.asarray(keys)
        qpos, tick = self._init(keys)
        qpos = np.asarray(qpos, np.float64)
        kp = np.asarray(self.params.kp)
        models, datas = [], []
        for b in range(len(qpos)):
            m = copy.copy(self.scene.model)
            d = mujoco.MjData(m)
            d.qpos[:] = qpos[b]
            d.ctrl[:7] = kp * np.asarray(robot.Q_HOME)
            mujoco.mj_forward(m, d)
            models.append(m)
            datas.append(d)
        ph = self._batch_physics(datas)
        ob, cup = np.asarray(self.ids["obj_body"]), self.ids["cup_body"]
        tick = tick.replace(rel_prev=jnp.asarray(ph.xpos[:, ob] - ph.xpos[:, cup][:, None]))
        return CpuState(tick=tick, vacuum=np.zeros(len(datas), bool), datas=tuple(datas), models=tuple(models))

    def step_batch(self, state: CpuState, cmd: Command, live=None) -> CpuState:
        """One control tick of the batch. live: (B,) bool, the episodes to step (None: all); the others keep
        their physics, tick state and vacuum as they are (an episode done stays done as it ended)."""
        datas, models = state.datas, state.models
        live = np.ones(len(datas), bool) if live is None else np.asarray(live, bool)
        if live.shape != (len(datas),):
            raise ValueError(f"live: allowed a bool mask of the batch's shape ({len(datas)},); got {live.shape}")
        bq = np.asarray(self.ids["bin_qpos"])
        time = np.array([d.time for d in datas], np.float32)
        bin_xy = np.asarray(self.params.bin_start) + np.stack([d.qpos[bq] for d in datas])
        ctrl, eq_active = self._pre(state.tick, time, bin_xy.astype(np.float32), cmd)
        ctrl, eq_active = np.asarray(ctrl, np.float64), np.asarray(eq_active)
        eq_rows = np.asarray(state.tick.eq_data, np.float64)
        futs = {i: self._pool.submit(self._advance, i, models[i], datas[i], ctrl[i], eq_active[i], eq_rows[i])
                for i in np.flatnonzero(live)}
        bad = np.array([futs[i].result() if i in futs else False for i in range(len(datas))])
        bad = bad | np.asarray(state.tick.metrics.unstable)
        vacuum = np.where(live, np.asarray(cmd.vacuum, bool), state.vacuum)
        tick = self._post(state.tick, self._batch_physics(datas), vacuum, bad)
        if not live.all():
            tick = keep_where(live, tick, state.tick)
        return CpuState(tick=tick, vacuum=vacuum, datas=datas, models=models)

    def observe_batch(self, state: CpuState) -> dict:
        ids = self.ids
        aq, ad, bq, bd = (np.asarray(ids[k]) for k in ("arm_qpos", "arm_dof", "bin_qpos", "bin_dof"))
        xy = np.asarray(self.params.bin_start) + np.stack([d.qpos[bq] for d in state.datas])
        v = np.stack([d.qvel[bd] for d in state.datas])
        z = np.zeros((len(xy), 1))
        return dict(q=np.stack([d.qpos[aq] for d in state.datas]), qd=np.stack([d.qvel[ad] for d in state.datas]),
                    contact_force=np.array([d.sensordata[ids["force_adr"] + 2] for d in state.datas]),
                    bin_pose=np.concatenate([xy, z], 1), bin_vel=np.concatenate([v, z], 1),
                    time=np.array([d.time for d in state.datas]), vacuum=state.vacuum,
                    attached=np.asarray(state.tick.attached))

    def metrics(self, state: CpuState) -> Metrics:
        return state.tick.metrics

    def reset(self, key) -> CpuState:
        return self.reset_batch(jnp.asarray(key)[None])

    def step(self, state: CpuState, cmd: Command) -> CpuState:
        return self.step_batch(state, jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], cmd))

    def observe(self, state: CpuState) -> dict:
        return {k: v[0] for k, v in self.observe_batch(state).items()}

    def object_positions(self, state: CpuState) -> np.ndarray:
        """(B, n_obj, 3) world object centres (privileged; for tests and scripted controllers)."""
        ob = np.asarray(self.ids["obj_body"])
        return np.stack([d.xpos[ob] for d in state.datas])


class MeshProbe:
    """C MuJoCo's own distance (mj_geomDistance) between the arm links' collision meshes (links 1-7, convex hulls
    of example-robot-data's collision STLs) and the bin's cuboids plus the static ones: the reference for the
    sim's robot-environment contact check (sim.robot_env_distances). A probe model holds one mocap body a mesh and
    one a box; __call__ places them as an episode's MjData has them.

    Args:
        model: the scene's MjModel (for the bin geoms' sizes and the link bodies).
        p: the scene's sim.Params (the static cuboids).
    """

    def __init__(self, model: mujoco.MjModel, p):
        links = robot.ARM_LINKS[1:8]
        self._bin = np.asarray(p.ids["bin_geoms"])
        self._bodies = [model.body(n).id for n in links]
        self._static_c, self._static_R = np.asarray(p.box_c), np.asarray(p.box_R)
        box_h = np.concatenate([model.geom_size[self._bin], np.asarray(p.box_h)])
        assets = "".join(f'<mesh name="{n}" vertex="{scene._f(robot.mesh_vertices(n))}"/>' for n in links)
        bodies = "".join(f'<body name="{n}" mocap="true"><geom name="{n}" type="mesh" mesh="{n}" contype="0" '
                         f'conaffinity="0"/></body>' for n in links)
        bodies += "".join(f'<body name="box{i}" mocap="true"><geom name="box{i}" type="box" size="{scene._f(h)}" '
                          f'contype="0" conaffinity="0"/></body>' for i, h in enumerate(box_h))
        self.model = mujoco.MjModel.from_xml_string(
            f"<mujoco><asset>{assets}</asset><worldbody>{bodies}</worldbody></mujoco>")
        self.data = mujoco.MjData(self.model)
        self.n_links, self.n_boxes = len(links), len(box_h)

    def __call__(self, d: mujoco.MjData, distmax: float = 0.2) -> np.ndarray:
        """(7, B) signed distances (m; distmax where farther) of the link meshes to the boxes (bin geoms, then the
        static cuboids), at the poses of the episode's data `d` (after its kinematics)."""
        m, pd = self.model, self.data
        pos = np.concatenate([d.xpos[self._bodies], d.geom_xpos[self._bin], self._static_c])
        mats = np.concatenate([d.xmat[self._bodies].reshape(-1, 3, 3), d.geom_xmat[self._bin].reshape(-1, 3, 3),
                               self._static_R])
        for i, (x, R) in enumerate(zip(pos, mats)):
            pd.mocap_pos[i] = x
            mujoco.mju_mat2Quat(pd.mocap_quat[i], np.ascontiguousarray(R, dtype=float).ravel())
        mujoco.mj_kinematics(m, pd)
        return np.array([[mujoco.mj_geomDistance(m, pd, i, self.n_links + j, distmax, None)
                          for j in range(self.n_boxes)] for i in range(self.n_links)])
