"""The task-level planning model (Fig. 3) and the resight policy (Alg. 1), in pure JAX.

Modes: Wait -> Observe -> Track / Surpass (resight policy on every depth frame) -> Approach (within d_thr of the
pre-grasp pose, velocity matching toward the surface) -> Pick (vacuum on at the detected axial contact force,
lift) -> Done. A failed approach or seal goes back to Observe.

The chosen suction pose is kept in the frame of the *estimated* bin, so between depth frames the target rides
with the Kalman prediction: s_tar = s_opt + r (Eq. 7) with r the predicted bin displacement over the look-ahead.
"""

from __future__ import annotations

import dataclasses
import enum

import flax.struct
import jax
import jax.numpy as jnp


class Mode(enum.IntEnum):
    WAIT = 0
    OBSERVE = 1
    TRACK = 2
    SURPASS = 3
    APPROACH = 4
    PICK = 5
    DONE = 6


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """Task-model constants. Alg. 1's thresholds are the paper's; n_min is scaled to the simulated camera.

    Attributes:
        n_min: point-count threshold N_min (paper: 1024 points of a 640x480 D435 cloud); the simulated camera
            has fewer pixels, so the default scales it by the pixel ratio (see `scaled_n_min`).
        eps_shift: shift threshold (m). m_min: TAM threshold. sigma_scale: surpass scale-up factor.
        d_thr: distance from the pre-grasp pose that starts the approach (m).
        rot_thr: orientation error (Eq. 8 rotation term, Frobenius) that still allows the approach.
        standoff: pre-grasp distance above the surface along the approach axis while tracking (m).
        observe_height: tool height above the bin floor while observing and surpassing (m).
        alpha_v: approach speed along the surface normal (m/s), Eq. 10.
        press: how far past the surface the approach target lies (m), so the cup presses on.
        seal_press: how far past the pose of the first contact the cup is held in Pick until the seal (m): the
            contact, not the perceived surface, says where the object is, and a light press does not push or
            tip it.
        f_contact: axial contact force that switches the vacuum on (N).
        lift: lift height above the contact point (m).
        approach_timeout, seal_timeout: seconds before a failed approach / seal returns to Observe.
        max_surpass: consecutive Surpass decisions after which the tracked target is given up, so the next
            good view is accepted without Alg. 1's shift test (the tracked object may have left the view for good).
        region_x: the picking region along world x (m); the bin centre must be inside to leave Wait.
        shift_needs_loss: Alg. 1's shift test reads as the FOV limitation it stands for: a jump of the chosen
            pose counts only when no usable candidate of the frame lies within ||r|| + eps_shift of the tracked
            target (the tracked object is out of view); a jump while it is still seen is a change of choice and
            is tracked. True (default) since the 300-trial GPU A/Bs of 2026-12-17 (benchmarks/README.md,
            "The shift test as a loss of view"): Table I's cell 80 % -> 90 %, Table III's small neat cell 54 % ->
            56 % (McNemar p 0.80). False: the paper's test as written, any jump.
    """

    n_min: int = 1024
    eps_shift: float = 0.05
    m_min: float = 0.3
    sigma_scale: float = 1.3
    d_thr: float = 0.03
    rot_thr: float = 0.25
    standoff: float = 0.10
    observe_height: float = 0.42
    alpha_v: float = 0.05
    press: float = 0.03
    seal_press: float = 0.005
    f_contact: float = 1.0
    lift: float = 0.25
    approach_timeout: float = 4.0
    seal_timeout: float = 1.0
    max_surpass: int = 10
    region_x: tuple[float, float] = (-0.35, 0.35)
    shift_needs_loss: bool = True

    def __post_init__(self):
        for f in ("eps_shift", "sigma_scale", "d_thr", "standoff", "observe_height", "alpha_v", "lift",
                  "approach_timeout", "seal_timeout"):
            if getattr(self, f) <= 0:
                raise ValueError(f"TaskConfig.{f} must be > 0, got {getattr(self, f)}")
        if self.max_surpass < 1:
            raise ValueError(f"TaskConfig.max_surpass must be >= 1, got {self.max_surpass}")
        if self.n_min < 1:
            raise ValueError(f"TaskConfig.n_min must be >= 1, got {self.n_min}")
        if not 0.0 <= self.m_min <= 1.0:
            raise ValueError(f"TaskConfig.m_min must be in [0, 1], got {self.m_min}")
        if self.region_x[0] >= self.region_x[1]:
            raise ValueError(f"TaskConfig.region_x must be (low, high) with low < high, got {self.region_x}")


def scaled_n_min(width: int, height: int, n_min_paper: int = 1024) -> int:
    """Alg. 1's N_min scaled from the D435's 640 x 480 depth image to a width x height simulated one."""
    return max(16, int(round(n_min_paper * width * height / (640 * 480))))


@flax.struct.dataclass
class Ablation:
    """Switches of Table I as arrays (1.0 = on), so the ablations share one compiled program."""

    vm: jax.Array  # velocity matching (off: open-loop approach to the predicted pose)
    rs: jax.Array  # resight policy (off: always Track)
    do: jax.Array  # dynamic obstacles (off: the bin is not in the collision cost)
    tam: jax.Array  # TAM terms of the pose selection metric

    @staticmethod
    def for_method(name: str) -> "Ablation":
        flags = {"dbpf": (1, 1, 1, 1), "dbpf-no-vm": (0, 1, 1, 1), "dbpf-no-rs": (1, 0, 1, 1),
                 "dbpf-no-do": (1, 1, 0, 1), "dbpf-no-tam": (1, 1, 1, 0)}
        if name not in flags:
            raise ValueError(f"method: allowed {sorted(flags)}, got {name!r}")
        return Ablation(*(jnp.asarray(float(v)) for v in flags[name]))


@flax.struct.dataclass
class TaskState:
    mode: jax.Array  # () int32, a Mode
    t_mode: jax.Array  # () seconds in the current mode
    s_bin: jax.Array  # (4, 4) target suction pose in the estimated bin frame
    has_target: jax.Array  # () bool
    s_prev: jax.Array  # (4, 4) tracked target s_{t-1} in the world frame, at the estimated bin pose now
    has_prev: jax.Array  # () bool: s_{t-1} was accepted by Alg. 1 (Track), so the shift test applies
    T_open_loop: jax.Array  # (4, 4) frozen approach target (no-VM ablation)
    n_track: jax.Array  # () int32 decisions for Track
    n_surpass: jax.Array  # () int32 decisions for Surpass
    n_retry: jax.Array  # () int32 returns to Observe
    surpass_run: jax.Array  # () int32 consecutive Surpass decisions
    T_contact: jax.Array  # (4, 4) tool pose at the first contact of this Pick, in the estimated bin frame


def init_task() -> TaskState:
    z = jnp.asarray(0, jnp.int32)
    return TaskState(mode=jnp.asarray(int(Mode.WAIT), jnp.int32), t_mode=jnp.asarray(0.0), s_bin=jnp.eye(4),
                     has_target=jnp.asarray(False), s_prev=jnp.eye(4), has_prev=jnp.asarray(False),
                     T_open_loop=jnp.eye(4), n_track=z, n_surpass=z, n_retry=z, surpass_run=z,
                     T_contact=jnp.eye(4))


@flax.struct.dataclass
class Perception:
    """What one depth frame gave the task model (all arrays; `fresh` false between depth frames)."""

    fresh: jax.Array  # () bool: a new depth frame was processed this tick
    found: jax.Array  # () bool: a valid s_opt exists
    s_opt: jax.Array  # (4, 4) selected suction pose, world frame, at the frame's time
    n_points: jax.Array  # () int32 valid points of the cropped cloud
    m_tam: jax.Array  # () the TAM part of M(s_opt) used by Alg. 1
    target_seen: jax.Array  # () bool: a usable candidate lies within ||r|| + eps_shift of the tracked target


@flax.struct.dataclass
class TaskInputs:
    t: jax.Array  # () episode time (s)
    dt: jax.Array  # () control period (s)
    T_tool: jax.Array  # (4, 4) current tool pose (FK)
    force: jax.Array  # () axial contact force at the cup (N, pressing positive)
    attached: jax.Array  # () bool: the sim/robot reports a sealed object (vacuum sensor)
    bin_seen: jax.Array  # () bool: the Kalman filter has been initialised from the marker
    T_bin: jax.Array  # (4, 4) estimated bin pose now
    r: jax.Array  # (3,) predicted bin displacement over the look-ahead (Eq. 7)
    v_bin: jax.Array  # (3,) estimated bin velocity
    perception: Perception


@flax.struct.dataclass
class TaskOutput:
    T_target: jax.Array  # (4, 4) tool pose the optimiser should reach
    v_ref: jax.Array  # (3,) reference tool velocity (Eq. 10)
    w_pose: jax.Array  # () weight multiplier of f_pose
    w_vel: jax.Array  # () weight multiplier of f_vel
    w_bin: jax.Array  # () weight multiplier of the dynamic (bin) collision term
    vacuum: jax.Array  # () bool
    mode: jax.Array  # () int32


def _inv(T):
    R, p = T[:3, :3], T[:3, 3]
    return jnp.eye(4).at[:3, :3].set(R.T).at[:3, 3].set(-R.T @ p)


def _shift(T, d):
    return T.at[:3, 3].add(d)


def _shift_limit(cfg: TaskConfig, r: jax.Array) -> jax.Array:
    """Alg. 1's shift threshold: the bin's look-ahead displacement plus eps_shift."""
    return jnp.linalg.norm(r) + cfg.eps_shift


def target_seen(usable: jax.Array, positions: jax.Array, st: TaskState, r: jax.Array, cfg: TaskConfig) -> jax.Array:
    """Whether the tracked target is still in view: a usable candidate (usable (N,) bool, positions (N, 3)) lies
    within the shift threshold of it. False with no tracked target."""
    d = jnp.linalg.norm(positions - st.s_prev[:3, 3], axis=-1)
    return st.has_prev & jnp.any(usable & (d < _shift_limit(cfg, r)))


def resight(cfg: TaskConfig, p: Perception, s_prev: jax.Array, has_prev: jax.Array, r: jax.Array):
    """Alg. 1: Track if the view is good, else Surpass.

    Good view: enough points (N_pcl > N_min), no jump of the chosen pose (||r(s_opt) - r(s_{t-1})|| <
    ||r|| + eps_shift; skipped for the first choice, and with `shift_needs_loss` while the tracked target is still
    seen) and M (TAM part) > M_min. s_prev is the tracked target
    carried with the estimated bin to now, so a Surpass target does not compound frame after frame.

    Returns:
        (track (), s_tar (4, 4)): s_tar = s_opt + r when tracking, (s_{t-1} + sigma r) + r when surpassing.
    """
    shift = jnp.linalg.norm(p.s_opt[:3, 3] - s_prev[:3, 3])
    consistent = jnp.logical_or(~has_prev, shift < _shift_limit(cfg, r))
    if cfg.shift_needs_loss:  # a jump while the tracked object is still seen is a change of choice, not lost view
        consistent = consistent | p.target_seen
    track = p.found & (p.n_points > cfg.n_min) & consistent & (p.m_tam > cfg.m_min)
    s_track = _shift(p.s_opt, r)
    s_surpass = _shift(s_prev, cfg.sigma_scale * r + r)
    # no previous target yet: surpass from the current choice (or hold it when nothing was found)
    s_surpass = jnp.where(has_prev, s_surpass, _shift(p.s_opt, cfg.sigma_scale * r + r))
    return track, jnp.where(track, s_track, s_surpass)


def _observe_pose(cfg: TaskConfig, T_bin: jax.Array, x_tool: jax.Array) -> jax.Array:
    """Tool pointing straight down above the bin centre, camera over the bin."""
    z = jnp.array([0.0, 0.0, -1.0])
    x = x_tool - jnp.dot(x_tool, z) * z
    x = jnp.where(jnp.linalg.norm(x) < 1e-3, jnp.array([1.0, 0.0, 0.0]), x)
    x = x / jnp.linalg.norm(x)
    T = jnp.eye(4).at[:3, 0].set(x).at[:3, 1].set(jnp.cross(z, x)).at[:3, 2].set(z)
    return T.at[:3, 3].set(T_bin[:3, 3] + jnp.array([0.0, 0.0, cfg.observe_height]))


def funnel(T_press: jax.Array, p_tool: jax.Array, width: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Approach target that converges across its axis before it descends (DBPFConfig.approach_funnel).

    With e the tool's distance from the press target's approach line (its z axis through it) and
    g = clip(1 - e / width, 0, 1), the target keeps its lateral place and orientation, and its depth along the
    axis is the tool's own plus g of the rest: on the line (g = 1) the press target itself, `width` or more
    beside it (g = 0) the point on the line at the tool's depth, so the cup moves only sideways until it is back
    within the funnel. g also scales the approach speed of Eq. 10's v_appr.

    Args:
        T_press: (4, 4) the Approach (press) target; p_tool: (3,) tool position; width: () m, > 0.
    Returns:
        (T (4, 4), g ()).
    """
    n = T_press[:3, 2]
    d = p_tool - T_press[:3, 3]
    a = jnp.dot(d, n)  # tool depth against the press point along the axis (< 0: short of it)
    e = jnp.sqrt(jnp.maximum(jnp.dot(d, d) - a * a, 0.0))
    g = jnp.clip(1.0 - e / width, 0.0, 1.0)
    return T_press.at[:3, 3].add((1.0 - g) * a * n), g


def task_step(cfg: TaskConfig, abl: Ablation, st: TaskState, u: TaskInputs) -> tuple[TaskState, TaskOutput]:
    """One 50 Hz tick of the task model. Pure; vmappable over episodes."""
    mode = st.mode
    p = u.perception
    T_bin_inv = _inv(u.T_bin)
    s_now = u.T_bin @ st.s_bin  # target pose at the estimated bin pose now
    s_tar = _shift(s_now, u.r)  # Eq. 7
    n_z = s_tar[:3, 2]
    standoff_T = _shift(s_tar, -cfg.standoff * n_z)

    # --- new depth frame: pose decision (Observe, Track, Surpass)
    deciding = p.fresh & p.found & ((mode == Mode.OBSERVE) | (mode == Mode.TRACK) | (mode == Mode.SURPASS))
    track, _ = resight(cfg, p, s_now, st.has_prev, u.r)
    track = jnp.where(abl.rs > 0.5, track, p.found)  # no-RS: always Track
    new_mode_dec = jnp.where(track, int(Mode.TRACK), int(Mode.SURPASS))
    # Track: s_opt becomes the tracked target. Surpass: the tracked target stays (the Surpass target is derived
    # from it below); with none yet, s_opt is held provisionally, without the shift test on the next frame.
    accept = deciding & (track | ~st.has_prev)
    s_bin_dec = T_bin_inv @ p.s_opt  # stored in the bin frame, without the look-ahead shift

    # --- transitions that do not need a depth frame
    err_pos = jnp.linalg.norm(u.T_tool[:3, 3] - standoff_T[:3, 3])
    err_rot = jnp.linalg.norm(jnp.eye(3) - standoff_T[:3, :3].T @ u.T_tool[:3, :3])
    near = (err_pos < cfg.d_thr) & (err_rot < cfg.rot_thr)
    in_region = (u.T_bin[0, 3] > cfg.region_x[0]) & (u.T_bin[0, 3] < cfg.region_x[1])
    contact = u.force > cfg.f_contact

    new_mode = mode
    new_mode = jnp.where((mode == Mode.WAIT) & u.bin_seen & in_region, int(Mode.OBSERVE), new_mode)
    new_mode = jnp.where(deciding, new_mode_dec, new_mode)
    new_mode = jnp.where((mode == Mode.TRACK) & ~deciding & near & st.has_target, int(Mode.APPROACH), new_mode)
    new_mode = jnp.where((mode == Mode.APPROACH) & contact, int(Mode.PICK), new_mode)
    approach_failed = (mode == Mode.APPROACH) & ~contact & (st.t_mode > cfg.approach_timeout)
    seal_failed = (mode == Mode.PICK) & ~u.attached & (st.t_mode > cfg.seal_timeout)
    lifted = (mode == Mode.PICK) & u.attached & (u.T_tool[2, 3] > s_now[2, 3] + 0.8 * cfg.lift)
    new_mode = jnp.where(approach_failed | seal_failed, int(Mode.OBSERVE), new_mode)
    new_mode = jnp.where(lifted, int(Mode.DONE), new_mode)
    new_mode = new_mode.astype(jnp.int32)

    s_bin = jnp.where(accept, s_bin_dec, st.s_bin)
    surpassed = deciding & ~track
    surpass_run = jnp.where(deciding, jnp.where(track, 0, st.surpass_run + 1), st.surpass_run)
    give_up = surpass_run >= cfg.max_surpass
    surpass_run = jnp.where(give_up, 0, surpass_run).astype(jnp.int32)
    has_prev = (st.has_prev | (deciding & track)) & ~(surpassed & give_up)
    has_target = st.has_target | deciding
    retry = approach_failed | seal_failed
    has_prev = has_prev & ~retry
    start_approach = (new_mode == Mode.APPROACH) & (mode != Mode.APPROACH)
    # no-VM: the approach target is frozen at the pose predicted for the end of the approach
    t_app = cfg.standoff / cfg.alpha_v
    T_ol = _shift(s_tar, t_app * u.v_bin + cfg.press * n_z)
    T_open_loop = jnp.where(start_approach, T_ol, st.T_open_loop)
    start_pick = (new_mode == Mode.PICK) & (mode != Mode.PICK)
    T_contact = jnp.where(start_pick, T_bin_inv @ u.T_tool, st.T_contact)

    s_now2 = u.T_bin @ s_bin
    st2 = TaskState(mode=new_mode, t_mode=jnp.where(new_mode == mode, st.t_mode + u.dt, 0.0), s_bin=s_bin,
                    has_target=has_target, s_prev=s_now2, has_prev=has_prev, T_open_loop=T_open_loop,
                    n_track=st.n_track + (deciding & track), n_surpass=st.n_surpass + surpassed,
                    n_retry=st.n_retry + retry, surpass_run=surpass_run, T_contact=T_contact)

    # --- what the optimiser gets in the new mode
    s_tar2 = _shift(s_now2, u.r)
    n_z2 = s_tar2[:3, 2]
    hover = _shift(s_tar2, -cfg.standoff * n_z2)
    observe = _observe_pose(cfg, u.T_bin, u.T_tool[:3, 0])
    # Alg. 1's Surpass: s_tar = (s_{t-1} + sigma r) + r at the hover distance, so the wrist camera, which sits
    # behind the cup, passes over the target and sees it from a new perspective; s_{t-1} rides with the bin,
    # so the target leads it by (sigma + 1) r and does not run away frame after frame
    surpass = _shift(hover, cfg.sigma_scale * u.r)
    press = _shift(s_tar2, cfg.press * n_z2)
    press = jnp.where(abl.vm > 0.5, press, st2.T_open_loop)
    lift = _shift(s_now2, jnp.array([0.0, 0.0, cfg.lift]) + u.r)
    # Pick: keep the cup lightly pressed where it first touched, moving with the bin, until the vacuum sensor
    # reports the seal; only then lift (lifting at once pulls the cup off before the seal forms)
    contact_now = _shift(u.T_bin @ T_contact, u.r)
    seal_hold = _shift(contact_now, cfg.seal_press * contact_now[:3, 2])
    lift = jnp.where(u.attached, lift, seal_hold)
    hold = u.T_tool
    m = new_mode
    T_target = jnp.select(
        [m == Mode.WAIT, m == Mode.OBSERVE, m == Mode.TRACK, m == Mode.SURPASS, m == Mode.APPROACH,
         m == Mode.PICK],
        [hold, observe, hover, surpass, press, lift], hold)
    T_target = jnp.where((m == Mode.TRACK) & ~has_target, observe, T_target)
    sync = (m == Mode.OBSERVE) | (m == Mode.TRACK) | (m == Mode.SURPASS) | (m == Mode.APPROACH) | (m == Mode.PICK)
    v_ref = jnp.where(sync, u.v_bin, 0.0) + jnp.where(m == Mode.APPROACH, cfg.alpha_v * n_z2, 0.0)
    w_vel = jnp.where(sync, abl.vm, 0.0)
    w_pose = jnp.where(m == Mode.DONE, 0.0, 1.0)
    # the cup must reach the object: the bin term stays on (the cup tip sphere is excluded by the planner)
    w_bin = abl.do
    vacuum = (m == Mode.PICK) | (m == Mode.DONE)
    return st2, TaskOutput(T_target=T_target, v_ref=v_ref, w_pose=w_pose, w_vel=w_vel, w_bin=w_bin,
                           vacuum=vacuum, mode=m)
