"""The baselines of Table II (Section IV-C) as controllers with DBPF's signature: (init, step).

What they share with DBPF, for a fair comparison: the marker + Kalman filter (predict.py), the suction pose
generation and selection (perception.perceive, select.select_pose with the same TAMN scorer as a reachability
gate), the task model (task.task_step: Wait, Observe, Track, Approach with the contact-force vacuum, Pick with the
lift; PBVS and LSPPA retry after a failed approach, SPA does not), the approach speed and the projection of every
command into the Franka limits (controller.project_command, the same maximum joint velocity). What differs is how
the tool is moved while tracking, and what the task model sees:

  * "spa" (Sense-Plan-Act): the picking pose is taken once a trial, from the first depth frame with a reachable
    candidate once the bin is at rest (Kalman speed below 1 cm/s; after 6 s of observing a bin that does not
    stop, as in the fully dynamic scene, it senses anyway); the world is then assumed static (the bin frame is
    frozen at the sensing time, no prediction). OMPL RRT-Connect plans offline from the current joints to the IK
    of the pre-grasp pose against the static scene only (table, conveyor, pedestal: not the bin), Ruckig
    time-parameterises it, and it runs open loop; then the open-loop straight approach and the pick. A failed
    plan senses again; a failed pick does not (the trial is lost).
  * "pbvs" (position-based visual servoing): every depth frame gives a new pose (no resight, no TAM terms); the
    tool servos to the predicted pre-grasp pose, twist = K (pose error) + the Kalman bin velocity, joint velocity
    by the damped Jacobian pseudo-inverse; then the open-loop approach to the predicted pose over the last 10 cm.
  * "lsppa" (Loop-Sense-Predict-Plan-Act, after Akinola et al. 2021): every depth frame's pose (Eq. 4 with TAMN:
    TAMN in place of their reachability check) is predicted by the Kalman filter and re-planned online with the
    PRM over a roadmap built once (static collision only), seeded with the previous solution; the new trajectory
    starts from the state of the one being executed (blending: continuous in q and qd, qdd taken from the old
    trajectory's samples); open-loop approach to
    the predicted pose when close.

The approach of all three is the task model's no-VM approach (Ablation vm = 0): a straight line, timed, to the
pose predicted for the end of the approach; no velocity matching and no bin in any collision model.

Planning runs on the host (OMPL, scipy, Ruckig) through `jax.pure_callback` with vmap_method "broadcast_all":
inside the jitted, vmapped step, on depth ticks only (the tick flag is shared by the batch, so that `lax.cond`
is a real branch), one host call sees the whole batch and plans only the episodes that asked for a plan.
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from dbpf_jax import perception as perc
from dbpf_jax import predict, robot, task
from dbpf_jax import select as sel
from dbpf_jax.controller import project_command
from dbpf_jax.tam import TamConfig, ik_seeds, solve_ik

BASELINES = ("spa", "pbvs", "lsppa")
PLANNED = ("spa", "lsppa")
FAR = 10.0


def ablation(name: str) -> task.Ablation:
    """The task-model switches of a baseline: no velocity matching (open-loop approach), no resight, no dynamic
    obstacles; TAM terms in the selection for LSPPA only."""
    if name not in BASELINES:
        raise ValueError(f"baseline: allowed {list(BASELINES)}, got {name!r}")
    tam = 1.0 if name == "lsppa" else 0.0
    return task.Ablation(vm=jnp.asarray(0.0), rs=jnp.asarray(0.0), do=jnp.asarray(0.0), tam=jnp.asarray(tam))


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """Motion settings of the baselines (the task, perception and filter settings are DBPFConfig's).

    Attributes:
        k_pos, k_rot: servo gains (1/s) on the position and orientation error.
        v_lin_max: largest commanded tool speed (m/s); w_max: largest angular speed (rad/s), Franka's 2.5.
        damping: lambda of the damped pseudo-inverse J^T (J J^T + lambda^2 I)^-1.
        k_posture: null-space pull toward Q_HOME (1/s).
        max_acc: acceleration bound of the planned trajectories (rad/s^2), DBPF's sampled-acceleration bound,
            also capped at 95 % of the Franka limits; the velocity bound is the Franka limit, as DBPF's.
        jerk_scale: fraction of the Franka jerk limits used by the time parameterisation.
        traj_seconds: longest trajectory kept (s); n_wp: most waypoints of a path.
        rrt_time: RRT-Connect time budget per plan (s).
        spa_rest_speed, spa_settle_updates, spa_wait: SPA senses when the Kalman bin speed is below
            spa_rest_speed (m/s) after spa_settle_updates marker fixes, or after spa_wait s of observing a bin
            that does not stop (fully dynamic).
        prm_nodes, prm_k: roadmap size and neighbours.
    """

    k_pos: float = 3.0
    k_rot: float = 3.0
    v_lin_max: float = 0.6
    w_max: float = 2.5
    damping: float = 0.05
    k_posture: float = 0.3
    max_acc: float = 5.0
    jerk_scale: float = 0.1
    traj_seconds: float = 8.0
    n_wp: int = 16
    rrt_time: float = 2.0
    spa_rest_speed: float = 0.01
    spa_settle_updates: int = 15
    spa_wait: float = 6.0
    prm_nodes: int = 300
    prm_k: int = 8

    def __post_init__(self):
        for f in ("k_pos", "k_rot", "v_lin_max", "w_max", "damping", "max_acc", "jerk_scale", "traj_seconds",
                  "rrt_time"):
            if not getattr(self, f) > 0:
                raise ValueError(f"BaselineConfig.{f} must be > 0, got {getattr(self, f)}")
        if self.n_wp < 2 or self.prm_nodes < 10 or self.prm_k < 1:
            raise ValueError("BaselineConfig: n_wp >= 2, prm_nodes >= 10 and prm_k >= 1 are needed")


@flax.struct.dataclass
class Plan:
    """The trajectory being executed, at the control period. T = samples, W = waypoints."""

    q: jax.Array  # (T, 7)
    qd: jax.Array  # (T, 7)
    n: jax.Array  # () int32 valid samples
    i: jax.Array  # () int32 next sample to command
    wp: jax.Array  # (W, 7) the path's waypoints (seed of the next LSPPA query)
    n_wp: jax.Array  # () int32
    ok: jax.Array  # () bool: a plan exists for the current target
    n_plans: jax.Array  # () int32 plans asked
    n_failed: jax.Array  # () int32 plans that failed


@flax.struct.dataclass
class BaselineState:
    kf: predict.KFState
    task: task.TaskState
    perception: task.Perception
    key: jax.Array
    q_cmd: jax.Array  # (7,) last command
    qd_cmd: jax.Array  # (7,)
    tick: jax.Array  # () int32
    plan: Plan
    T_bin_hold: jax.Array  # (4, 4) SPA: bin pose frozen at the sensing time
    q_goal: jax.Array  # (7,) IK of the pre-grasp pose of the last depth frame's choice
    goal_ok: jax.Array  # () bool
    T_app_start: jax.Array  # (4, 4) tool pose when the approach started
    T_lift: jax.Array  # (4, 4) the lift target, held after the task model says Done (it then holds the tool)
    n_frames: jax.Array  # () int32
    n_empty: jax.Array  # () int32


def _rotvec(R: jax.Array) -> jax.Array:
    """Rotation vector (3,) of a rotation matrix (3, 3) (axis * angle), stable near 0 and below pi."""
    w = jnp.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = 0.5 * jnp.linalg.norm(w)
    c = jnp.clip(0.5 * (jnp.trace(R) - 1.0), -1.0, 1.0)
    ang = jnp.arctan2(s, c)
    return jnp.where(s > 1e-6, w * ang / jnp.maximum(2.0 * s, 1e-9), 0.5 * w)


def _cap(v: jax.Array, m) -> jax.Array:
    n = jnp.linalg.norm(v)
    return v * jnp.minimum(1.0, m / jnp.maximum(n, 1e-9))


def servo_velocity(panda: robot.Panda, bc: BaselineConfig, q: jax.Array, T_ref: jax.Array, v_ff: jax.Array,
                   v_max) -> jax.Array:
    """PBVS: joint velocity (7,) that drives the tool toward T_ref (4, 4).

    twist = [K_p (p_ref - p) + v_ff, K_r rotvec(R_ref R^T)] (capped at v_max, w_max);
    qd = J^+ twist + (I - J^+ J) k (q_home - q), J^+ = J^T (J J^T + lambda^2 I)^-1.
    """
    T_links = robot.link_poses(panda, q)
    T = T_links[8] @ panda.T_flange_tool
    v = _cap(bc.k_pos * (T_ref[:3, 3] - T[:3, 3]) + v_ff, v_max)
    w = _cap(bc.k_rot * _rotvec(T_ref[:3, :3] @ T[:3, :3].T), bc.w_max)
    J = robot.jacobian(panda, q, T_links)  # (6, 7)
    Jp = J.T @ jnp.linalg.inv(J @ J.T + bc.damping ** 2 * jnp.eye(6))  # (7, 6)
    null = (jnp.eye(7) - Jp @ J) @ (bc.k_posture * (jnp.asarray(robot.Q_HOME, q.dtype) - q))
    return Jp @ jnp.concatenate([v, w]) + null


def make_planner(name: str, bc: BaselineConfig, panda: robot.Panda, static, dt: float):
    """Host planner of a planned baseline (None for PBVS): an RRT-Connect planner, or the PRM roadmap (built now)."""
    if name not in PLANNED:
        return None
    from dbpf_jax.baselines import planning

    checker = planning.StaticChecker(panda, static)
    a_max = np.minimum(bc.max_acc, 0.95 * np.asarray(panda.qdd_max))
    roadmap = planning.Roadmap(checker, bc.prm_nodes, bc.prm_k) if name == "lsppa" else None
    return planning.Planner(kind="rrt" if name == "spa" else "prm", checker=checker, dt=dt,
                            n_traj=int(round(bc.traj_seconds / dt)), n_wp=bc.n_wp,
                            v_max=np.asarray(panda.qd_max, float), a_max=a_max,
                            j_max=bc.jerk_scale * np.asarray(panda.qddd_max, float), roadmap=roadmap,
                            rrt_time=bc.rrt_time)


def make_baseline(name: str, cfg, params, scorer, planner=None, bc: BaselineConfig = BaselineConfig()):
    """Build (init, step) of one baseline, with the signature of agent.make_dbpf.

    Args:
        name: "spa", "pbvs" or "lsppa".
        cfg: agent.DBPFConfig (task, perception, filter, camera, rates).
        params: agent.DBPFParams (robot, static scene, bin model, selection weights).
        scorer: the TAMN scorer (tool poses (B, 4, 4) -> (B, 128)).
        planner: planning.Planner for "spa" / "lsppa" (`make_planner`); unused by "pbvs".

    Returns:
        init(q (7,), key) -> BaselineState; step(state, obs: DBPFObs, ablation, depth_tick) -> (state, DBPFCommand).
    """
    from dbpf_jax.agent import DBPFCommand

    if name not in BASELINES:
        raise ValueError(f"baseline: allowed {list(BASELINES)}, got {name!r}")
    planned = name in PLANNED
    if planned and planner is None:
        raise ValueError(f"baseline {name!r} needs a planner (baselines.make_planner)")
    panda = params.ctrl.panda
    dt = cfg.controller.dt_ctrl
    tc = cfg.task
    n_traj = planner.n_traj if planned else 1
    n_wp = planner.n_wp if planned else 2
    ik_cfg = TamConfig(n_seeds=4, iters=60, free_yaw=False)  # the task model checks the full orientation
    seeds0 = ik_seeds(panda, ik_cfg)[1:]  # (3, 7) fixed; the current joints are the first seed
    t_app = tc.standoff / tc.alpha_v

    def init(q: jax.Array, key: jax.Array) -> BaselineState:
        q = jnp.asarray(q, jnp.float32)
        none = task.Perception(fresh=jnp.asarray(False), found=jnp.asarray(False), s_opt=jnp.eye(4),
                               n_points=jnp.asarray(0, jnp.int32), m_tam=jnp.asarray(0.0),
                               target_seen=jnp.asarray(False))
        z = jnp.asarray(0, jnp.int32)
        plan = Plan(q=jnp.broadcast_to(q, (n_traj, 7)), qd=jnp.zeros((n_traj, 7)), n=z, i=z,
                    wp=jnp.zeros((n_wp, 7)), n_wp=z, ok=jnp.asarray(False), n_plans=z, n_failed=z)
        return BaselineState(kf=predict.init(cfg.kalman), task=task.init_task(), perception=none, key=key,
                             q_cmd=q, qd_cmd=jnp.zeros(7), tick=z, plan=plan, T_bin_hold=jnp.eye(4), q_goal=q,
                             goal_ok=jnp.asarray(False), T_app_start=jnp.eye(4), T_lift=jnp.eye(4),
                             n_frames=z, n_empty=z)

    def step(state: BaselineState, obs, abl: task.Ablation, depth_tick) -> tuple[BaselineState, object]:
        key, k_perc = jax.random.split(state.key)
        obs_ok = jnp.all(jnp.isfinite(obs.q)) & jnp.all(jnp.isfinite(obs.qd))
        q_meas = jnp.where(obs_ok, obs.q, state.q_cmd)
        qd_meas = jnp.where(obs_ok, obs.qd, state.qd_cmd)
        kf = predict.update(state.kf, obs.marker, obs.has_marker, jnp.asarray(dt))
        r, v_bin = predict.predict(kf, jnp.asarray(cfg.lookahead))
        T_bin_kf = perc.planar_pose_matrix(kf.x[0], kf.x[1], params.ctrl.bin_z, kf.x[2])
        T_tool = robot.tool_pose(panda, q_meas)
        mode = state.task.mode
        sensing = (mode == task.Mode.WAIT) | (mode == task.Mode.OBSERVE)
        if name == "spa":  # a static world: the bin frozen at the sensing time, no prediction
            # sense once a trial: when the bin is at rest (or has not come to rest after spa_wait s of
            # observing), and again only if no plan was found (nothing executed yet)
            at_rest = (kf.n_updates >= bc.spa_settle_updates) & (jnp.linalg.norm(v_bin[:2]) < bc.spa_rest_speed)
            waited = (mode == task.Mode.OBSERVE) & (state.task.t_mode >= bc.spa_wait)
            first = state.task.n_retry == 0
            replan = (mode == task.Mode.TRACK) & ~state.plan.ok
            sense_ok = (sensing & first & (at_rest | waited)) | replan
            T_bin = jnp.where(sensing | replan, T_bin_kf, state.T_bin_hold)
            r_task, v_task = jnp.zeros(3), jnp.zeros(3)
        else:
            T_bin, r_task, v_task = T_bin_kf, r, v_bin

        def run_perception(_):
            T_cam = robot.camera_pose(panda, q_meas)
            out = perc.perceive(obs.depth, T_cam, T_bin_kf, params.bin_lo, params.bin_hi, k_perc, cfg.intr,
                                cfg.perception)
            sp = params.select.replace(w=params.select.w * jnp.array([abl.tam, abl.tam, 1.0, 1.0, 1.0]))
            s = sel.select_pose(sp, scorer, out.candidates, T_tool, state.task.s_prev, state.task.has_prev,
                                v_task, jnp.asarray(tc.alpha_v))
            found = s.found & kf.initialized
            if planned:  # the pre-grasp pose the task model will hover at, and its IK (the plan's goal)
                hover = s.T_opt.at[:3, 3].add(r_task - tc.standoff * s.T_opt[:3, 2])
                q_goal, ok, _, _ = solve_ik(panda, hover, ik_cfg, jnp.concatenate([q_meas[None], seeds0]))
                found = found & ok
            else:
                q_goal, ok = state.q_goal, jnp.asarray(False)
            if name == "spa":
                found = found & sense_ok
            p = task.Perception(fresh=jnp.asarray(True), found=found, s_opt=s.T_opt, n_points=out.n_points,
                                m_tam=jnp.where(abl.tam > 0.5, s.M_tam_opt, 1.0),
                                target_seen=task.target_seen(s.usable, out.candidates.position, state.task, r, tc))
            return p, q_goal, ok

        def skip(_):
            return state.perception.replace(fresh=jnp.asarray(False)), state.q_goal, state.goal_ok

        p, q_goal, goal_ok = jax.lax.cond(depth_tick, run_perception, skip, None)
        u = task.TaskInputs(t=obs.t, dt=jnp.asarray(dt), T_tool=T_tool, force=obs.force, attached=obs.attached,
                            bin_seen=kf.initialized, T_bin=T_bin, r=r_task, v_bin=v_task, perception=p)
        ts, out = task.task_step(tc, abl, state.task, u)
        new_mode = out.mode
        tracking_ref = (jnp.max(jnp.abs(q_meas - state.q_cmd)) < cfg.reanchor_q) & (state.tick > 0)
        q_base = jnp.where(tracking_ref, state.q_cmd, q_meas)
        qd_base = jnp.where(tracking_ref, state.qd_cmd, qd_meas)

        # ---- planning (host) on a new accepted pose while tracking
        plan = state.plan
        if planned:
            decided = p.fresh & p.found & (new_mode == task.Mode.TRACK)
            need = decided & ((mode != task.Mode.TRACK) | (name == "lsppa") | ~plan.ok)
            executing = plan.ok & (mode == task.Mode.TRACK) & (plan.i < plan.n)
            j = jnp.clip(plan.i - 1, 0, n_traj - 2)
            q0 = jnp.where(executing & (plan.i > 0), plan.q[j], q_base)  # blend: start on the old trajectory
            qd0 = jnp.where(executing & (plan.i > 0), plan.qd[j], jnp.where(tracking_ref, qd_base, 0.0))
            qdd0 = jnp.where(executing & (plan.i > 0), (plan.qd[j + 1] - plan.qd[j]) / dt, 0.0)
            shapes = (jax.ShapeDtypeStruct((), jnp.bool_), jax.ShapeDtypeStruct((n_traj, 7), jnp.float32),
                      jax.ShapeDtypeStruct((n_traj, 7), jnp.float32), jax.ShapeDtypeStruct((), jnp.int32),
                      jax.ShapeDtypeStruct((n_wp, 7), jnp.float32), jax.ShapeDtypeStruct((), jnp.int32))

            def call(_):
                return jax.pure_callback(planner.plan_batch, shapes, need, q0, qd0, qdd0, q_goal, plan.wp,
                                         plan.n_wp, vmap_method="broadcast_all")

            def no_call(_):
                return (jnp.asarray(False), plan.q, plan.qd, plan.n, plan.wp, plan.n_wp)

            ok, Q, QD, n, W, n_w = jax.lax.cond(depth_tick, call, no_call, None)
            got = need & ok
            plan = Plan(q=jnp.where(got, Q, plan.q), qd=jnp.where(got, QD, plan.qd), n=jnp.where(got, n, plan.n),
                        i=jnp.where(got, 0, plan.i), wp=jnp.where(got, W, plan.wp),
                        n_wp=jnp.where(got, n_w, plan.n_wp), ok=jnp.where(need, ok, plan.ok),
                        n_plans=plan.n_plans + need, n_failed=plan.n_failed + (need & ~ok))
            plan = plan.replace(ok=plan.ok & (new_mode == task.Mode.TRACK))

        # ---- motion
        start_app = (new_mode == task.Mode.APPROACH) & (mode != task.Mode.APPROACH)
        T_app_start = jnp.where(start_app, T_tool, state.T_app_start)
        # the open-loop approach: a straight line, timed, to the frozen target (the pose predicted for its end)
        frac = jnp.clip((ts.t_mode + dt) / t_app, 0.0, 1.0)
        p_line = T_app_start[:3, 3] + frac * (out.T_target[:3, 3] - T_app_start[:3, 3])
        T_line = out.T_target.at[:3, 3].set(p_line)
        v_line = jnp.where(frac < 1.0, (out.T_target[:3, 3] - T_app_start[:3, 3]) / t_app, 0.0)
        approach = new_mode == task.Mode.APPROACH
        v_ff = jnp.where(approach, v_line, jnp.where(new_mode == task.Mode.PICK, 0.0, v_task))
        done = new_mode == task.Mode.DONE
        T_lift = jnp.where(new_mode == task.Mode.PICK, out.T_target, state.T_lift)
        T_ref = jnp.where(approach, T_line, jnp.where(done, T_lift, out.T_target))
        v_cap = jnp.where(approach | (new_mode == task.Mode.PICK) | done, 0.25, bc.v_lin_max)
        qd_servo = servo_velocity(panda, bc, q_base, T_ref, v_ff, v_cap)
        qd_servo = jnp.where(new_mode == task.Mode.WAIT, 0.0, qd_servo)
        if planned:
            on_plan = (new_mode == task.Mode.TRACK)
            k = jnp.clip(plan.i, 0, jnp.maximum(plan.n - 1, 0))
            qd_plan = jnp.where(plan.ok, (plan.q[k] - q_base) / dt, 0.0)  # open loop: follow the samples
            qd_des = jnp.where(on_plan, qd_plan, qd_servo)
            plan = plan.replace(i=jnp.where(on_plan & plan.ok, jnp.minimum(plan.i + 1, plan.n), plan.i))
        else:
            qd_des = qd_servo
        safe_stop = ~obs_ok | ~jnp.all(jnp.isfinite(qd_des))
        qd_des = jnp.where(safe_stop, 0.0, qd_des)
        q_cmd, qd_cmd = project_command(panda, q_base, qd_base, qd_des, dt, cfg.controller.brake)

        n_empty = state.n_empty + (depth_tick & ~p.found).astype(jnp.int32)
        new = BaselineState(kf=kf, task=ts, perception=p, key=key, q_cmd=q_cmd, qd_cmd=qd_cmd, tick=state.tick + 1,
                            plan=plan, T_bin_hold=T_bin, q_goal=q_goal, goal_ok=goal_ok, T_app_start=T_app_start,
                            T_lift=T_lift, n_frames=state.n_frames + jnp.asarray(depth_tick, jnp.int32),
                            n_empty=n_empty)
        cmd = DBPFCommand(q=q_cmd, qd=qd_cmd, vacuum=out.vacuum, mode=new_mode, T_target=out.T_target,
                          safe_stop=safe_stop, d_dynamic=jnp.asarray(FAR), t_dynamic=jnp.asarray(jnp.nan),
                          pen_frac=jnp.asarray(jnp.nan), cost=jnp.full(5, jnp.nan))
        return new, cmd

    return init, step
