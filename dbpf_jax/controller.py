"""The jitted DBPF motion controller: MPPI over the DBPF costs, one 50 Hz tick at a time.

`make_controller(cfg, params) -> (init, step)` in the brax style: the robot model and the static scene are closed
over, `step(ctrl_state, obs) -> (ctrl_state, command)` is pure, jittable and vmappable over episodes. The paper
executes the first point q_1 of the optimised trajectory (Section III-D); here it is projected into the Franka
limits (position, velocity, and acceleration from the current state over one tick) whatever the samples were,
and a non-finite observation or solution turns into a safe stop (decelerate within limits), flagged in the
command. The command never holds NaN.
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from dbpf_jax import collision, costs, linalg, mppi, robot
from dbpf_jax.costs import CostWeights
from dbpf_jax.robot import Panda


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Static controller settings; defaults reproduce STORM's (K=500, H=30, 0.02 -> 0.2 s, max_acc 5).

    Attributes:
        mppi: the optimiser's settings; mppi.dt_first is also the control period (50 Hz).
        max_acc: bound of the sampled joint accelerations (rad/s^2), also capped at 95 % of the Franka limits.
        brake: fraction of the Franka acceleration limit assumed when braking before a position limit.
        task_noise: None (this class's default): the joint accelerations are sampled with isotropic noise, as
            STORM (DBPFConfig's controller sets 0.5). A number `lin` (m/rad): the noise is drawn in the tool's
            task space at the current joints instead and mapped by the damped pseudo-inverse of the tool Jacobian
            J (6 x 7), plus noise in J's null space:
            eps_q = sigma (J^+ diag(lin, lin, lin, 1, 1, 1) e_6 + task_noise_null (I - J^+ J) e_7), e ~ N(0, I).
            Isotropic joint noise moves the cup mostly along the arm's strong directions (the large eigenvectors
            of J J^T), so the weighted mean drifts along them wherever the cost is flat across the target
            (benchmarks/README.md).
        task_noise_null: with task_noise, the scale of the null-space part (the arm's self-motion).
        task_noise_damping: with task_noise, the damping lambda^2 of the pseudo-inverse (m^2):
            J^+ = J^T (J J^T + lambda^2 I)^-1. Along a weak direction of the arm (singular value s) the joint noise
            grows as s / (s^2 + lambda^2): that is what lets the cup descend along a weak direction, and what makes
            the samples noisy where the arm nears a singularity. 1e-3 (the default) keeps the descent;
            1e-2 steadies a K = 128 robot loop near the edge of the workspace but slows the descent (both
            measured: benchmarks/README.md, "Why the robot loop swings at K = 128").
    """

    mppi: mppi.MPPIConfig = mppi.MPPIConfig()
    max_acc: float = 5.0
    brake: float = 0.5
    task_noise: float | None = None
    task_noise_null: float = 1.0
    task_noise_damping: float = 1e-3

    @property
    def dt_ctrl(self) -> float:
        return self.mppi.dt_first

    def __post_init__(self):
        if self.max_acc <= 0:
            raise ValueError(f"ControllerConfig.max_acc must be > 0 rad/s^2, got {self.max_acc}")
        if not 0 < self.brake <= 1:
            raise ValueError(f"ControllerConfig.brake must be in (0, 1], got {self.brake}")
        if self.task_noise is not None and not 0 < self.task_noise <= 10:
            raise ValueError(f"ControllerConfig.task_noise must be None or in (0, 10] m/rad, got {self.task_noise}")
        if not 0 <= self.task_noise_null <= 10:
            raise ValueError(f"ControllerConfig.task_noise_null must be in [0, 10], got {self.task_noise_null}")
        if not 0 < self.task_noise_damping <= 1:
            raise ValueError("ControllerConfig.task_noise_damping must be in (0, 1] m^2, "
                             f"got {self.task_noise_damping}")


@flax.struct.dataclass
class ControllerParams:
    """What the controller closes over: the robot, the static scene (world frame), the bin model."""

    panda: Panda
    static: collision.Cuboids  # fixed obstacles in the world frame
    bin_cuboids: collision.Cuboids  # the bin's five cuboids in the bin frame
    bin_z: jax.Array  # height of the bin frame origin (floor underside) in the world (m)


def make_params(panda: Panda, bin_size, bin_z: float, static_centres=np.zeros((0, 3)),
                static_halves=np.zeros((0, 3)), static_rotations=None) -> ControllerParams:
    """Host-side constructor: static cuboids (N, 3), (N, 3), (N, 3, 3) in the world; bin size name or (l, w, h)."""
    return ControllerParams(panda=panda, static=collision.make_cuboids(static_centres, static_halves,
                                                                       static_rotations),
                            bin_cuboids=collision.bin_local(bin_size), bin_z=jnp.asarray(bin_z, jnp.float32))


@flax.struct.dataclass
class Observation:
    """One tick's inputs.

    q, qd: (7,) measured joint state. T_target: (4, 4) target tool pose s_tar (world).
    v_bin: (3,) bin velocity (world). bin_pose: (3,) planar bin pose (x, y, yaw). weights: the cost weights.
    alpha_v: approach speed of Eq. 10 (m/s) along the target's z axis.
    """

    q: jax.Array
    qd: jax.Array
    T_target: jax.Array
    v_bin: jax.Array
    bin_pose: jax.Array
    weights: CostWeights
    alpha_v: jax.Array


def make_observation(q, qd, T_target, v_bin=(0.0, 0.0, 0.0), bin_pose=(10.0, 0.0, 0.0), weights=None,
                     alpha_v=0.0, xp=jnp) -> Observation:
    """Host-side constructor with shape checks (the default bin pose parks the bin far away).

    xp=np keeps the arrays on the host (NumPy float32; `weights` as given), for PackedStep.observation."""
    f = lambda x: xp.asarray(x, xp.float32)  # noqa: E731
    obs = Observation(q=f(q), qd=f(qd), T_target=f(T_target), v_bin=f(v_bin), bin_pose=f(bin_pose),
                      weights=weights if weights is not None else CostWeights.default(), alpha_v=f(alpha_v))
    for name, shape in (("q", (7,)), ("qd", (7,)), ("T_target", (4, 4)), ("v_bin", (3,)), ("bin_pose", (3,)),
                        ("alpha_v", ())):
        if getattr(obs, name).shape != shape:
            raise ValueError(f"Observation.{name} must have shape {shape}, got {getattr(obs, name).shape}")
    return obs


@flax.struct.dataclass
class CtrlState:
    """mppi: optimiser state (mean (H, 7), key); q_cmd, qd_cmd: (7,) last command; tick: int32 counter."""

    mppi: mppi.MPPIState
    q_cmd: jax.Array
    qd_cmd: jax.Array
    tick: jax.Array


@flax.struct.dataclass
class Command:
    """q, qd: (7,) targets for the next tick. safe_stop: bool, the solution or observation was not finite.

    cost: (5,) terms of the mean trajectory summed over the horizon, in costs.TERMS order.
    d_static, d_dynamic, d_self: smallest distances (m) along the mean trajectory.
    t_dynamic: time from now (s) of the mean trajectory's state closest to the bin (where d_dynamic is).
    pen_frac: fraction of the K samples whose trajectory enters the estimated bin's walls (a sphere-bin distance
        below zero at some step): 1 means no sampled plan kept clear, so the optimiser had none to prefer.
    n_bad: number of samples with a non-finite cost.
    """

    q: jax.Array
    qd: jax.Array
    safe_stop: jax.Array
    cost: jax.Array
    d_static: jax.Array
    d_dynamic: jax.Array
    d_self: jax.Array
    t_dynamic: jax.Array
    pen_frac: jax.Array
    n_bad: jax.Array


def project_command(panda: Panda, q: jax.Array, qd: jax.Array, qd_des: jax.Array, dt: float,
                    brake: float = 0.5) -> tuple[jax.Array, jax.Array]:
    """Joint targets (q', qd') one tick ahead that respect the Franka limits, as close to qd_des as they allow.

    qd' lies within the velocity limits, within what still lets the joint stop before its position limit at
    `brake` times its acceleration limit, and within qd +- qdd_max dt; q' = clip(q + qd' dt) (Eq. 6).
    All arrays (7,).
    """
    a = brake * panda.qdd_max
    room_hi = jnp.maximum(panda.q_max - q, 0.0)
    room_lo = jnp.maximum(q - panda.q_min, 0.0)
    stop = lambda d: a * (jnp.sqrt((0.5 * dt) ** 2 + 2.0 * d / a) - 0.5 * dt)  # noqa: E731  v dt + v^2/2a <= d
    v_hi = jnp.minimum(panda.qd_max, stop(room_hi))
    v_lo = jnp.maximum(-panda.qd_max, -stop(room_lo))
    v = jnp.clip(qd_des, v_lo, v_hi)
    v = jnp.clip(v, qd - panda.qdd_max * dt, qd + panda.qdd_max * dt)
    return jnp.clip(q + v * dt, panda.q_min, panda.q_max), v


def task_noise_map(panda: Panda, q: jax.Array, linear: float, null: float, damping: float = 1e-3) -> jax.Array:
    """(7, 13) noise map of ControllerConfig.task_noise at joints q: [J^+ diag(linear x3, 1 x3), null N], with
    J^+ = J^T (J J^T + damping I)^-1 the damped pseudo-inverse of the tool Jacobian and N = I - J^+ J."""
    J = robot.jacobian(panda, q)
    Jp = J.T @ linalg.inv(J @ J.T + damping * jnp.eye(6, dtype=J.dtype))  # (7, 6)
    S = jnp.asarray([linear] * 3 + [1.0] * 3, J.dtype)
    N = jnp.eye(7, dtype=J.dtype) - Jp @ J
    return jnp.concatenate([Jp * S[None], null * N], axis=1)


def make_controller(cfg: ControllerConfig, params: ControllerParams):
    """Build the pure (init, step) pair.

    Returns:
        init(q (7,), key) -> CtrlState; step(CtrlState, Observation) -> (CtrlState, Command).
    """
    panda = params.panda
    mcfg = cfg.mppi
    dt = cfg.dt_ctrl
    u_max = jnp.minimum(cfg.max_acc, 0.95 * panda.qdd_max)
    t_states = jnp.asarray(np.cumsum(mppi.dt_schedule(mcfg)), jnp.float32)  # (H,) the rollout's state times (s)

    def init(q: jax.Array, key: jax.Array) -> CtrlState:
        q = jnp.asarray(q, jnp.float32)
        return CtrlState(mppi=mppi.init(7, mcfg, key), q_cmd=q, qd_cmd=jnp.zeros_like(q),
                         tick=jnp.zeros((), jnp.int32))

    def step(state: CtrlState, obs: Observation) -> tuple[CtrlState, Command]:
        obs_ok = jnp.all(jnp.isfinite(obs.q)) & jnp.all(jnp.isfinite(obs.qd))
        q = jnp.where(obs_ok, obs.q, state.q_cmd)
        qd = jnp.where(obs_ok, obs.qd, state.qd_cmd)
        inputs_ok = (jnp.all(jnp.isfinite(obs.T_target)) & jnp.all(jnp.isfinite(obs.v_bin))
                     & jnp.all(jnp.isfinite(obs.bin_pose)) & jnp.isfinite(obs.alpha_v))
        # Non-finite task inputs: plan against harmless stand-ins, then stop (flagged) below.
        T_target = jnp.where(inputs_ok, obs.T_target, jnp.eye(4))
        v_bin = jnp.where(inputs_ok, obs.v_bin, 0.0)
        bin_pose = jnp.where(inputs_ok, obs.bin_pose, jnp.array([10.0, 0.0, 0.0]))
        alpha_v = jnp.where(inputs_ok, obs.alpha_v, 0.0)

        def cost_fn(roll: mppi.Rollout):
            c, aux = costs.stage_costs(panda, params.static, params.bin_cuboids, params.bin_z, roll.q, roll.qd,
                                       roll.qdd, roll.t, T_target, bin_pose, v_bin, alpha_v, obs.weights)
            pen = jnp.any(aux["d_dynamic"] < 0.0, axis=-1)  # (K,) the sample enters the bin's walls
            # mppi.iterate keeps sample 0's aux (the mean's): the samples' share goes in as the same value in each
            return c, dict(aux, pen_frac=jnp.broadcast_to(jnp.mean(pen.astype(c.dtype)), pen.shape))

        noise_map = None
        if cfg.task_noise is not None:  # static: without it nothing is traced
            noise_map = task_noise_map(panda, q, cfg.task_noise, cfg.task_noise_null, cfg.task_noise_damping)
        ms, sample_costs, aux = mppi.iterate(state.mppi, q, qd, cost_fn, mcfg, -u_max, u_max, noise_map)
        n_bad = jnp.sum(~jnp.all(jnp.isfinite(sample_costs), axis=-1))
        mean_ok = jnp.all(jnp.isfinite(ms.mean))
        safe_stop = ~(obs_ok & inputs_ok & mean_ok)
        qd_des = jnp.where(safe_stop, 0.0, qd + jnp.where(mean_ok, ms.mean[0], 0.0) * dt)
        q_cmd, qd_cmd = project_command(panda, q, qd, qd_des, dt, cfg.brake)
        ms = ms.replace(mean=jnp.where(mean_ok & ~safe_stop, ms.mean, 0.0))
        ms = mppi.shift(ms)
        cmd = Command(q=q_cmd, qd=qd_cmd, safe_stop=safe_stop,
                      cost=jnp.stack([jnp.sum(aux[k]) for k in costs.TERMS]),
                      d_static=jnp.min(aux["d_static"]), d_dynamic=jnp.min(aux["d_dynamic"]),
                      d_self=jnp.min(aux["d_self"]), t_dynamic=t_states[jnp.argmin(aux["d_dynamic"])],
                      pen_frac=aux["pen_frac"], n_bad=n_bad)
        return CtrlState(mppi=ms, q_cmd=q_cmd, qd_cmd=qd_cmd, tick=state.tick + 1), cmd

    return init, step


def _pack32(tree) -> jax.Array:
    """A pytree of 32-bit and bool arrays as one uint32 vector, bit for bit (bools as 0 / 1)."""
    def as_u32(a):
        return a.astype(jnp.uint32) if a.dtype == jnp.bool_ else jax.lax.bitcast_convert_type(a, jnp.uint32)
    return jnp.concatenate([as_u32(a).ravel() for a in jax.tree.leaves(tree)])


def _layout(like):
    """The treedef of `like` (arrays or ShapeDtypeStructs) and each leaf's (shape, dtype, size), for _unpack32."""
    leaves, treedef = jax.tree.flatten(like)
    return treedef, [(a.shape, np.dtype(a.dtype), int(np.prod(a.shape))) for a in leaves]


def _unpack32(vec, layout, xp=jnp):
    """_pack32's inverse to a _layout; xp=np for a NumPy uint32 vector on the host (the leaves are then views of it)."""
    treedef, leaves = layout
    out, i = [], 0
    for shape, dtype, n in leaves:
        v = vec[i:i + n].reshape(shape)
        i += n
        if dtype == np.bool_:
            out.append(v != 0)
        else:
            out.append(v.view(dtype) if xp is np else jax.lax.bitcast_convert_type(v, dtype))
    return jax.tree.unflatten(treedef, out)


class PackedStep:
    """make_controller's step with one array each way, for a real-robot loop (one episode, one call a tick).

    The step as make_controller returns it takes 23 arrays (CtrlState, Observation) and returns 15 (CtrlState,
    Command), and the host pays for every one of them on each call, which at one episode is most of what the call
    costs. Here the same step runs inside a jit that takes the state as one uint32 vector (kept on the device from
    tick to tick, donated) and the observation as one float32 vector made on the host, and returns the state and the
    command as one uint32 vector each, the observation and command in pinned host memory, so their copies are the
    program's own. On an H100 at K = 500, H = 30 this cut one episode's step from p50 1.43-1.47 / p99 1.94-2.10 ms
    to 0.58-0.67 / 0.81-0.93 ms, and the tick with the observation made and the command read from 4.9-5.0 to
    1.07-1.17 ms (benchmarks/mppi.py --io pytree,packed,packed_donate,packed_pinned). The state is packed bit for bit
    (the PRNG key and tick counter included), so the step computes what the pytree step computes; only XLA's
    fusion of the program around it differs, and with it the last bits of float32 rounding.

    Args:
        step: make_controller's step (not jitted).
        state: a CtrlState (init's) and obs: an Observation, the templates of the shapes, and of the weights'
            structure (CostWeights.pose_lateral / env_brake given or None) every later observation must share.
        donate: the state vector passed in is donated (its buffer becomes the new state's; the old vector is
            deleted by the call, so pass each one once, as a loop does). False keeps it (ctrl_state can read it).
        io_memory: where the observation and command vectors live: "pinned_host" (page-locked host memory; the
            copies are then the program's own, at its start and end), or "device" (each copied by a transfer of
            its own: on that H100 0.35-0.45 ms more a step, 1.1-1.2 ms more a tick with the observation made and
            the command read).

    Usage (one tick): ``s = ps.state(init(q, key))`` once, then ``s, c = ps(s, ps.put(ps.observation(q, qd, T,
    ...)))`` and ``cmd = ps.command(c)`` (a Command of NumPy arrays).
    """

    IO_MEMORY = ("device", "pinned_host")

    def __init__(self, step, state: CtrlState, obs: Observation, donate: bool = True,
                 io_memory: str = "pinned_host"):
        if io_memory not in self.IO_MEMORY:
            raise ValueError(f"PackedStep io_memory: allowed {', '.join(self.IO_MEMORY)}, got {io_memory!r}")
        self._state = _layout(jax.tree.map(lambda a: jax.ShapeDtypeStruct(jnp.shape(a), jnp.asarray(a).dtype), state))
        self._obs = _layout(jax.tree.map(lambda a: jax.ShapeDtypeStruct(jnp.shape(a), jnp.float32), obs))
        self._cmd = _layout(jax.eval_shape(step, state, obs)[1])
        self._weights_def = jax.tree.structure(obs.weights)
        self._weights = None  # (the CostWeights last seen, its leaves as host float32 arrays)
        self._default_weights = CostWeights.default()  # weights=None: one object, so read back once
        leaf = jax.tree.leaves(state)[0]
        device = min(leaf.devices(), key=lambda d: d.id) if isinstance(leaf, jax.Array) else jax.devices()[0]
        on_device = jax.sharding.SingleDeviceSharding(device)
        self._io = jax.sharding.SingleDeviceSharding(device, memory_kind=io_memory)
        pinned = io_memory == "pinned_host"

        def packed(state_vec, obs_vec):  # (S,) uint32, (O,) float32 -> (S,) uint32, (C,) uint32
            if pinned:
                obs_vec = jax.device_put(obs_vec, on_device)
            s, cmd = step(_unpack32(state_vec, self._state),
                          _unpack32(jax.lax.bitcast_convert_type(obs_vec, jnp.uint32), self._obs))
            cmd_vec = _pack32(cmd)
            return _pack32(s), (jax.device_put(cmd_vec, self._io) if pinned else cmd_vec)

        # Shardings fixed both ways: a committed and an uncommitted input would otherwise compile the step twice.
        self._step = jax.jit(packed, donate_argnums=(0,) if donate else (), in_shardings=(on_device, self._io),
                             out_shardings=(on_device, self._io))
        self._pack = jax.jit(_pack32, out_shardings=on_device)
        self._unpack = jax.jit(lambda v: _unpack32(v, self._state))

    def put(self, obs_vec: np.ndarray) -> jax.Array:
        """The observation vector copied to where the step reads it (io_memory)."""
        return jax.device_put(obs_vec, self._io)

    def state(self, state: CtrlState) -> jax.Array:
        """A CtrlState as the packed state vector (on the device)."""
        return self._pack(state)

    def ctrl_state(self, state_vec: jax.Array) -> CtrlState:
        """The packed state vector as a CtrlState (on the device)."""
        return self._unpack(state_vec)

    def observation(self, q, qd, T_target, v_bin=(0.0, 0.0, 0.0), bin_pose=(10.0, 0.0, 0.0), weights=None,
                    alpha_v=0.0) -> np.ndarray:
        """make_observation's arguments (and checks) as the packed observation vector, made on the host. The
        weights' leaves are read back once for each new CostWeights object."""
        weights = weights if weights is not None else self._default_weights
        if self._weights is None or self._weights[0] is not weights:  # checked and read back once an object
            if jax.tree.structure(weights) != self._weights_def:
                raise ValueError("PackedStep.observation weights: must have the structure of the template's (the "
                                 f"same CostWeights fields given or None), got {jax.tree.structure(weights)}")
            self._weights = (weights, jax.tree.map(lambda a: np.asarray(a, np.float32), weights))
        obs = make_observation(q, qd, T_target, v_bin, bin_pose, self._weights[1], alpha_v, xp=np)
        return np.concatenate([np.ravel(a) for a in jax.tree.leaves(obs)]).astype(np.float32, copy=False)

    def __call__(self, state_vec: jax.Array, obs_vec) -> tuple[jax.Array, jax.Array]:
        """One tick: (packed state, packed observation) -> (packed state on the device, packed command in
        io_memory)."""
        return self._step(state_vec, obs_vec)

    def command(self, cmd_vec) -> Command:
        """The packed command as a Command of NumPy arrays (one copy from the device)."""
        return _unpack32(np.asarray(cmd_vec), self._cmd, xp=np)
