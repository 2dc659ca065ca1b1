"""The whole DBPF controller of Fig. 2 as one pure, jitted step (it never imports the simulator).

One 50 Hz tick, as data:
  1. Kalman filter update with the marker measurement (30 Hz; missing -> predict only) -> v_bin, r.
  2. On a depth tick (10 Hz; `depth_tick` is a scalar shared by the whole batch, so `lax.cond` stays a real
     branch under vmap): crop the cloud to the estimated bin, suction candidates with U(s), M(s) with TAMN
     (Eq. 4) -> s_opt, and the resight policy (Alg. 1) in the task model.
  3. The task model picks the mode, the target s_tar = s_opt + r (Eq. 7) and the cost weights (arrays).
  4. One MPPI iteration over the DBPF costs; the command is projected into the Franka limits.
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp

from dbpf_jax import collision, predict, robot, task
from dbpf_jax import perception as perc
from dbpf_jax import select as sel
from dbpf_jax.controller import ControllerConfig, ControllerParams, Observation, make_controller
from dbpf_jax.costs import CostWeights
from dbpf_jax.mppi import MPPIConfig

# DBPFConfig fields added after sweeps had recorded their settings, each at the value that runs the program those
# sweeps ran (env_weight: the STORM weight it had been, hard-coded; env_brake None traces nothing): a resumed sweep
# whose recorded settings lack one reads it as this value (loop.make_batch_runner, sweep.run_sweep)
ADDED_NEUTRAL = {"env_weight": 5000.0, "env_brake": None}


@dataclasses.dataclass(frozen=True)
class DBPFConfig:
    """Static configuration of the full controller (defaults: the paper's rates and Alg. 1 constants).

    Attributes:
        lookahead: look-ahead of the Kalman prediction r (s): perception + planning latency.
        depth_every: control ticks between depth frames (50 Hz / 10 Hz = 5).
        eps_env: env-collision threshold (m); smaller than STORM's 0.05 m so the cup reaches into the bin.
        env_weight: Eq. 14's weight of the environment-collision cost (CostWeights.env; STORM's 5000). On the
            hand-pushed bin the plan accepts a wall at 20 mm margin in 4-5 % of trials; a 30 mm margin halves that
            and costs picks and time (benchmarks/README.md, "The planner margin on Disturbed static"); four times
            this weight left 3 of the 14 traced contact seeds touching, as the default does (C MuJoCo).
        env_brake: CostWeights.env_brake, a margin on the bin's walls that grows with the speed a sphere closes on
            them (s; None, the default: Eq. 14's fixed margin). At the traced contacts the tool closed on the wall
            at 20-27 cm/s and every MPPI sample entered it (benchmarks/README.md).
        The MPPI noise is sigma = 0.5 rad/s^2 instead of STORM's sqrt(0.005): with STORM's, the mean follows a
        moving target too slowly (about 3.5 s to cross the cell, against 2 s); the selection keeps its choice
        more strongly (w_consistency 0.15) so the target does not jump between equally good candidates.
        MPPI's temperature is beta = 10, not STORM's 1: the samples' costs differ by tens to thousands, so at 1
        the softmax is an argmin over 500 noisy samples and the mean plan jumps from tick to tick (through the
        estimated bin in 12-16 % of Approach ticks, past a soft joint bound in 43-45 %; at 10: 5 % and 3-5 %).
        Paired A/Bs on Table III's cells 3, 6, 18, 22 and Table I's cell, 16 seeds each, C MuJoCo: 56 -> 73 of
        80 picked, 2 / 19 discordant, exact McNemar p 2e-4, no cell worse (benchmarks/README.md).
        The MPPI noise is drawn in the tool's task space (controller.task_noise = 0.5 m/rad; STORM's, None, is
        isotropic in the joints) and Approach weighs the position error across the approach axis
        (approach_lateral = 50): with isotropic joint noise the weighted mean moves the cup along the arm's
        strong directions, so it drifts sideways on the way down and stalls beside the bin wall. Paired A/Bs on
        all 24 of Table III's cells and Table I's cell, 16 seeds each, C MuJoCo: 386 -> 394 of 400 picked
        (5 / 13 discordant, exact McNemar p 0.10), and on the 368 trials both picked with a time (cell 6 kept
        none) 5.23 -> 4.08 s (sooner in 297, later in 69, sign test p 8e-35; least on the large bin); no
        collision in either (benchmarks/README.md, "Task-space noise and the lateral weight are the default"
        and the cells after it).
        reanchor_q: the optimiser plans from the last command while the measured joints stay within this
            (rad) of it, and from the measurement otherwise.
        grasp_clearance: candidates whose wrist (link 7, flange, tool and camera spheres: rigid with the tool
            pose) comes closer than this (m) to the estimated bin at the pressed pose (grasp_depth, m past the
            surface), the contact pose or backed off along the approach (grasp_backoff, m) are dropped
            (collision.grasp_clearance), unless the bin is out of the collision cost (no-DO). The planner's margin
            eps_env would hold the cup short of them.
        yaw_options: turns of the tool about a candidate's approach axis the clearance test may try before it
            drops the candidate (select.select_pose; 1: none, the tool x axis follows p_t's as in the paper;
            4: 0, +90, -90, 180 deg). The round cup does not care; the wrist camera, 7 cm off the tool axis, does
            when the target is low by a wall.
        approach_lateral: in Approach, the weight of the pose cost's term across the target's approach axis
            (CostWeights.pose_lateral; default 50). With Eq. 8's ||d|| alone, a cup
            descending onto the pressed target drifts sideways: on Table III's small varying cell it touched
            6-46 mm beside the chosen point, and every failed seal there was on the lying capsule (r 33 mm),
            where 20-23 mm off its crest tilts the contact normal 27-36 deg, past the 25 deg seal limit.
            At 50 and beta 10 it halves that miss; alone (joint noise) five cells of 16 seeds pick 1 / 4
            discordant (p 0.38) with one hover stall; with the task-space noise it is the default (above).
            None: Eq. 8 as written.
        approach_funnel: in Approach, the lateral error (m) at which the descent stops (task.funnel: the press
            target's depth and the approach speed alpha_v scale down linearly from the axis to this distance
            from it, so the cup converges sideways before it goes on down). None, the default: the press target
            as Alg. 1 gives it. At 0.02 on Table III's small varying cell: 6 of 16 picked (12 without), 21
            Approaches timed out: the plan's own lateral wander (20-60 mm, benchmarks/README.md) keeps the cup
            outside the funnel; the miss is not a lag the funnel could remove.
        A quarter of the depth frame's candidates are drawn near the tracked target (perception.n_focus), so the
        choice can stay on it: with uniform draws only, the target's object often had no candidate that passed
        the filters, the choice jumped, and Alg. 1 answered Surpass (109 Surpass entries in 32 Table I episodes;
        85 with the focus; the same success rate).
    """

    controller: ControllerConfig = ControllerConfig(mppi=MPPIConfig(sigma=0.5, beta=10.0), task_noise=0.5)
    task: task.TaskConfig = task.TaskConfig(n_min=task.scaled_n_min(96, 54))  # Alg. 1's 1024 at 640 x 480
    select: sel.SelectConfig = sel.SelectConfig(w_consistency=0.15)
    perception: perc.PerceptionConfig = perc.PerceptionConfig(n_focus=16)
    kalman: predict.KalmanConfig = predict.KalmanConfig()
    intr: perc.Intrinsics = perc.d435_depth(96, 54)
    lookahead: float = 0.1
    depth_every: int = 5
    eps_env: float = 0.02
    env_weight: float = 5000.0
    env_brake: float | None = None
    reanchor_q: float = 0.05
    grasp_clearance: float = 0.01
    grasp_backoff: tuple = (0.05, 0.10)
    grasp_depth: float = 0.015
    yaw_options: int = 1
    approach_lateral: float | None = 50.0
    approach_funnel: float | None = None

    def __post_init__(self):
        if self.task.n_min > self.intr.width * self.intr.height:
            raise ValueError(f"DBPFConfig.task.n_min ({self.task.n_min}) exceeds the camera's "
                             f"{self.intr.width} x {self.intr.height} pixels; use task.scaled_n_min")
        if self.depth_every < 1:
            raise ValueError(f"DBPFConfig.depth_every must be >= 1 tick, got {self.depth_every}")
        if not 0.0 <= self.grasp_clearance <= 0.1:
            raise ValueError(f"DBPFConfig.grasp_clearance must be in [0, 0.1] m, got {self.grasp_clearance}")
        if not 0.0 <= self.grasp_depth <= 0.1:
            raise ValueError(f"DBPFConfig.grasp_depth must be in [0, 0.1] m, got {self.grasp_depth}")
        if type(self.yaw_options) is not int or not 1 <= self.yaw_options <= 16:
            raise ValueError(f"DBPFConfig.yaw_options must be an int in [1, 16], got {self.yaw_options!r}")
        if not all(0.0 < b <= 0.5 for b in self.grasp_backoff):
            raise ValueError(f"DBPFConfig.grasp_backoff entries must be in (0, 0.5] m, got {self.grasp_backoff}")
        if self.approach_lateral is not None and not 0.0 <= self.approach_lateral <= 1e4:
            raise ValueError(f"DBPFConfig.approach_lateral must be None or in [0, 1e4], got {self.approach_lateral}")
        if self.approach_funnel is not None and not 0.001 <= self.approach_funnel <= 0.2:
            raise ValueError(f"DBPFConfig.approach_funnel must be None or in [0.001, 0.2] m, "
                             f"got {self.approach_funnel}")
        if not 0.0 <= self.lookahead <= 2.0:
            raise ValueError(f"DBPFConfig.lookahead must be in [0, 2] s, got {self.lookahead}")
        if not 0.0 <= self.env_weight <= 1e6:
            raise ValueError(f"DBPFConfig.env_weight must be in [0, 1e6], got {self.env_weight}")
        if self.env_brake is not None and not 0.0 <= self.env_brake <= 1.0:
            raise ValueError(f"DBPFConfig.env_brake must be None or in [0, 1] s, got {self.env_brake}")

    @staticmethod
    def controller_sized(num_samples: int, horizon: int = 30) -> ControllerConfig:
        """DBPF's controller settings (the default's sigma, beta and task-space noise) with K and H set; the noise
        knots are min(8, horizon). For code that runs DBPF's MPPI step on its own (benchmarks, a robot loop)."""
        mppi = dataclasses.replace(DBPFConfig.controller.mppi, num_samples=num_samples, horizon=horizon,
                                   knots=min(DBPFConfig.controller.mppi.knots, horizon))
        return dataclasses.replace(DBPFConfig.controller, mppi=mppi)

    @staticmethod
    def fast(width: int = 64, height: int = 36, particles: int = 128, horizon: int = 20) -> "DBPFConfig":
        """A small preset for CPU tests and demos: low camera resolution and few MPPI samples."""
        intr = perc.d435_depth(width, height)
        return DBPFConfig(controller=DBPFConfig.controller_sized(particles, horizon),
                          task=task.TaskConfig(n_min=task.scaled_n_min(width, height)),
                          perception=perc.PerceptionConfig(n_candidates=32, n_focus=8), intr=intr)


@flax.struct.dataclass
class DBPFParams:
    ctrl: ControllerParams
    bin_lo: jax.Array  # (3,) bin interior, bin frame
    bin_hi: jax.Array  # (3,)
    select: sel.SelectParams


@flax.struct.dataclass
class DBPFObs:
    """One tick's sensor data, as a real cell or the simulator gives it."""

    t: jax.Array  # () episode time (s)
    q: jax.Array  # (7,)
    qd: jax.Array  # (7,)
    force: jax.Array  # () axial contact force at the cup (N, pressing positive)
    attached: jax.Array  # () bool vacuum sensor: an object is sealed to the cup
    depth: jax.Array  # (H, W) wrist depth image (read on depth ticks only)
    marker: jax.Array  # (3,) measured bin pose x, y, yaw (world)
    has_marker: jax.Array  # () bool


@flax.struct.dataclass
class DBPFState:
    kf: predict.KFState
    task: task.TaskState
    ctrl: object  # controller.CtrlState
    perception: task.Perception
    key: jax.Array
    n_frames: jax.Array  # () int32 depth frames processed
    n_empty: jax.Array  # () int32 depth frames without a usable candidate (masked, counted)


@flax.struct.dataclass
class DBPFCommand:
    q: jax.Array  # (7,) joint position target
    qd: jax.Array  # (7,) joint velocity target
    vacuum: jax.Array  # () bool
    mode: jax.Array  # () int32 task.Mode
    T_target: jax.Array  # (4, 4) s_tar given to the optimiser
    safe_stop: jax.Array  # () bool
    d_dynamic: jax.Array  # () smallest sphere-bin distance along the plan (m)
    t_dynamic: jax.Array  # () when along the plan (s from now) d_dynamic is (NaN: no optimiser)
    pen_frac: jax.Array  # () share of the optimiser's samples that enter the bin's walls (NaN: no optimiser)
    cost: jax.Array  # (5,) the plan's terms summed over the horizon, costs.TERMS order (NaN: no optimiser)


def make_params(panda: robot.Panda, bin_size, bin_z: float, static_centres, static_halves, static_rot,
                cfg: DBPFConfig = DBPFConfig()) -> DBPFParams:
    from dbpf_jax.controller import make_params as ctrl_params

    lo, hi = perc.bin_box(bin_size)
    return DBPFParams(ctrl=ctrl_params(panda, bin_size, bin_z, static_centres, static_halves, static_rot),
                      bin_lo=lo, bin_hi=hi, select=cfg.select.params())


def make_dbpf(cfg: DBPFConfig, params: DBPFParams, scorer):
    """Build (init, step) of the full DBPF controller.

    Args:
        cfg: static configuration.
        params: robot, static scene, bin model and selection weights (closed over).
        scorer: tool poses (B, 4, 4) -> TAM scores (B, 128), e.g. tamn.make_tamn_scorer(load_tamn()).

    Returns:
        init(q (7,), key) -> DBPFState;
        step(state, obs: DBPFObs, ablation: task.Ablation, depth_tick: () bool, unbatched) ->
        (state, DBPFCommand).
    """
    panda = params.ctrl.panda
    c_init, c_step = make_controller(cfg.controller, params.ctrl)
    dt = cfg.controller.dt_ctrl
    tc = cfg.task
    grasp_offsets = jnp.asarray((cfg.grasp_depth, 0.0) + tuple(-b for b in cfg.grasp_backoff))
    wrist = collision.wrist_spheres(panda)

    def init(q: jax.Array, key: jax.Array) -> DBPFState:
        k1, k2 = jax.random.split(key)
        none = task.Perception(fresh=jnp.asarray(False), found=jnp.asarray(False), s_opt=jnp.eye(4),
                               n_points=jnp.asarray(0, jnp.int32), m_tam=jnp.asarray(0.0),
                               target_seen=jnp.asarray(False))
        return DBPFState(kf=predict.init(cfg.kalman), task=task.init_task(), ctrl=c_init(q, k1), perception=none,
                         key=k2, n_frames=jnp.asarray(0, jnp.int32), n_empty=jnp.asarray(0, jnp.int32))

    def bin_pose_matrix(kf_state):
        x = kf_state.x
        return perc.planar_pose_matrix(x[0], x[1], params.ctrl.bin_z, x[2])

    def step(state: DBPFState, obs: DBPFObs, abl: task.Ablation, depth_tick) -> tuple[DBPFState, DBPFCommand]:
        key, k_perc = jax.random.split(state.key)
        kf = predict.update(state.kf, obs.marker, obs.has_marker, jnp.asarray(dt))
        r, v_bin = predict.predict(kf, jnp.asarray(cfg.lookahead))
        T_bin = bin_pose_matrix(kf)
        T_tool = robot.tool_pose(panda, obs.q)

        def run_perception(_):
            T_cam = robot.camera_pose(panda, obs.q)
            out = perc.perceive(obs.depth, T_cam, T_bin, params.bin_lo, params.bin_hi, k_perc, cfg.intr,
                                cfg.perception, focus=state.task.s_prev[:3, 3], has_focus=state.task.has_prev)
            def clear(S):  # the wrist fits at the candidate (no-DO: the bin is not in the planner's cost)
                d = collision.grasp_clearance(wrist, params.ctrl.bin_cuboids, kf.x[:3], params.ctrl.bin_z, S,
                                              grasp_offsets)
                return (d >= cfg.grasp_clearance) | (abl.do < 0.5)

            sp = params.select.replace(w=params.select.w * jnp.array([abl.tam, abl.tam, 1.0, 1.0, 1.0]))
            s = sel.select_pose(sp, scorer, out.candidates, T_tool, state.task.s_prev, state.task.has_prev,
                                v_bin, jnp.asarray(tc.alpha_v), pose_ok=clear, yaw_options=cfg.yaw_options)
            m_tam = jnp.where(abl.tam > 0.5, s.M_tam_opt, 1.0)  # no-TAM: Alg. 1 has no TAM test
            found = s.found & kf.initialized
            seen = task.target_seen(s.usable, out.candidates.position, state.task, r, tc)
            return task.Perception(fresh=jnp.asarray(True), found=found, s_opt=s.T_opt, n_points=out.n_points,
                                   m_tam=m_tam, target_seen=seen)

        def skip(_):
            return state.perception.replace(fresh=jnp.asarray(False))

        p = jax.lax.cond(depth_tick, run_perception, skip, None)
        u = task.TaskInputs(t=obs.t, dt=jnp.asarray(dt), T_tool=T_tool, force=obs.force, attached=obs.attached,
                            bin_seen=kf.initialized, T_bin=T_bin, r=r, v_bin=v_bin, perception=p)
        ts, out = task.task_step(tc, abl, state.task, u)
        approach = out.mode == task.Mode.APPROACH
        w = CostWeights.default(eps_env=cfg.eps_env, env=cfg.env_weight, env_brake=cfg.env_brake)
        w = w.replace(pose_rot=w.pose_rot * out.w_pose, pose_pos=w.pose_pos * out.w_pose, vel=w.vel * out.w_vel,
                      phi_dynamic=w.phi_dynamic * out.w_bin)
        if cfg.approach_lateral is not None:  # static: without it the term is not traced
            w = w.replace(pose_lateral=jnp.where(approach, jnp.float32(cfg.approach_lateral), 0.0) * out.w_pose)
        bin_pose = jnp.where(kf.initialized, kf.x[:3], jnp.array([10.0, 0.0, 0.0]))
        # Plan from the reference (the last command) while the servos track it: re-planning from the measured
        # state, which lags the reference, feeds the lag back as extra velocity every tick (a ratchet).
        prev_q, prev_qd = state.ctrl.q_cmd, state.ctrl.qd_cmd
        tracking = (jnp.max(jnp.abs(obs.q - prev_q)) < cfg.reanchor_q) & (state.ctrl.tick > 0)
        q_plan = jnp.where(tracking, prev_q, obs.q)
        qd_plan = jnp.where(tracking, prev_qd, obs.qd)
        T_target, alpha_v = out.T_target, jnp.where(approach, tc.alpha_v, 0.0)
        if cfg.approach_funnel is not None:  # static: without it nothing is traced
            T_f, g = task.funnel(out.T_target, T_tool[:3, 3], jnp.float32(cfg.approach_funnel))
            T_target, alpha_v = jnp.where(approach, T_f, T_target), alpha_v * g
        o = Observation(q=q_plan, qd=qd_plan, T_target=T_target, v_bin=jnp.where(out.w_vel > 0, v_bin, 0.0),
                        bin_pose=bin_pose, weights=w, alpha_v=alpha_v)
        cs, cmd = c_step(state.ctrl, o)
        n_empty = state.n_empty + (depth_tick & ~p.found).astype(jnp.int32)
        new = DBPFState(kf=kf, task=ts, ctrl=cs, perception=p, key=key,
                        n_frames=state.n_frames + jnp.asarray(depth_tick, jnp.int32), n_empty=n_empty)
        return new, DBPFCommand(q=cmd.q, qd=cmd.qd, vacuum=out.vacuum, mode=out.mode, T_target=out.T_target,
                                safe_stop=cmd.safe_stop, d_dynamic=cmd.d_dynamic, t_dynamic=cmd.t_dynamic,
                                pen_frac=cmd.pen_frac, cost=cmd.cost)

    return init, step

