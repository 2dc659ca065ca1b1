"""Batched bin-picking environment on MuJoCo MJX: pure `reset(key)` / `step(state, command)` / `observe(state)`.

One control tick = 20 ms (50 Hz) = `PhysicsConfig.substeps` physics steps of `PhysicsConfig.dt` (4 ms x 5).
The command holds the joint position target q* (7,), velocity target qd* (7,) and vacuum on/off; the servos apply
tau = kp (q* - q) + kv (qd* - qd) (scene.py).

Everything that decides an episode's outcome -- bin motion, suction, metrics -- is in the backend-independent
functions `bin_velocity` and `post_tick`, which the C MuJoCo back end (sim_cpu.py) calls on the same arrays, so
both back ends follow one rule. `make_env(scenario, backend="mjx"|"cpu")` returns either.

Batched sweeps over scenarios with equal object counts: `stack_params([env_a, env_b, ...])` returns
(params_batch, in_axes) with only the differing model fields batched; vmap `step_fn` over them.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from dbpf_jax import bins, robot, scene

MOTION_CODE = {name: i for i, name in enumerate(scene.MOTIONS)}
N_SEGMENTS = 64  # varying-speed segments
N_PUSHES = 6  # disturbances per episode


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Suction, metric and motion-profile parameters.

    Attributes:
        seal_dist: the cup counts as touching an object when their distance is below this (m).
        align_max_deg: largest angle between the tool axis and the contact normal for a seal.
        rel_speed_max: largest cup-object relative speed for attaching (m/s).
        hold_time: a lifted object must stay attached this long for success (s).
        lift_clearance: the object's lowest point must be this far above the rim (m).
        collision_tol: robot-environment penetration counted as a collision (m).
        varying_period: seconds per random speed segment of the "varying" profile.
        stop_x: where a "dynamic_to_static" bin stops (world x, m); also the "static"/"disturbed" bin place.
        push_delay: (min, max) s between the robot starting to move and the first push, and between pushes.
        push_dist: (min, max) displacement of one push (m); push_time (min, max) its duration (s).
        push_y_max: pushes keep the bin within this lateral offset from the conveyor centre (m).
        start_jitter: uniform jitter of the bin's start x (m).
    """

    seal_dist: float = 0.001
    align_max_deg: float = 25.0
    rel_speed_max: float = 0.05
    hold_time: float = 0.3
    lift_clearance: float = 0.01
    collision_tol: float = 0.0
    varying_period: float = 1.0
    stop_x: float = 0.0
    push_delay: tuple = (0.5, 2.5)
    push_dist: tuple = (0.03, 0.08)
    push_time: tuple = (0.4, 0.8)
    push_y_max: float = 0.08
    start_jitter: float = 0.02

    def __post_init__(self):
        if not 0.0 < self.align_max_deg <= 90.0:
            raise ValueError(f"EnvConfig.align_max_deg must be in (0, 90], got {self.align_max_deg}")
        for f in ("seal_dist", "rel_speed_max", "hold_time", "varying_period"):
            if getattr(self, f) <= 0:
                raise ValueError(f"EnvConfig.{f} must be > 0, got {getattr(self, f)}")


@flax.struct.dataclass
class Metrics:
    """Per-episode outcome, latched inside the step. Times in s of simulated time (inf = not yet)."""

    success: jax.Array  # () bool: an object lifted clear of the rim and held for hold_time
    t_lift: jax.Array  # () time the successful lift began
    t_enter: jax.Array  # () time the bin entered the picking region
    collision: jax.Array  # () bool: robot or tool touched the bin, conveyor or table
    t_collision: jax.Array  # ()
    picked: jax.Array  # () int32 object id of the success, -1 none
    unstable: jax.Array  # () bool: NaN / blow-up; the episode's physics is frozen from then on
    min_env_dist: jax.Array  # () smallest robot-environment distance seen (m)


@flax.struct.dataclass
class Tick:
    """Backend-independent episode state carried between control ticks."""

    attached: jax.Array  # () int32 object welded to the cup, -1 none
    eq_data: jax.Array  # (n_obj, 11) weld rows: anchor, relpos, relquat, torquescale
    rel_prev: jax.Array  # (n_obj, 3) p_obj - p_tool at the previous tick
    lift_since: jax.Array  # () start of the current lift (inf if not lifted)
    t_robot_start: jax.Array  # () first time the arm moved (inf before)
    plan_speed: jax.Array  # (N_SEGMENTS,) varying profile
    push_t0: jax.Array  # (N_PUSHES,) push start offsets after the robot starts
    push_v: jax.Array  # (N_PUSHES, 2) push velocities
    push_dt: jax.Array  # (N_PUSHES,) push durations
    metrics: Metrics


@flax.struct.dataclass
class Params:
    """Everything per scenario, batchable over scenarios with the same model structure."""

    mx: object  # mjx.Model
    layouts: jax.Array  # (L, nq)
    motion: jax.Array  # () int32 MOTION_CODE
    speed: jax.Array  # (2,) min, max (equal unless varying)
    bin_start: jax.Array  # (2,) x, y of the bin frame at zero joint displacement
    rim_z: jax.Array  # () world z of the bin rim
    obj_radius: jax.Array  # (n_obj,) bounding radius of each object
    obj_size: jax.Array  # (n_obj, 3) MuJoCo geom size of each object (box half sizes; capsule r, half length;
    #   sphere r)
    cup_radius: jax.Array  # () radius of the cup sphere
    box_c: jax.Array  # (S, 3) static obstacle centres
    box_h: jax.Array  # (S, 3)
    box_R: jax.Array  # (S, 3, 3)
    link_pts: jax.Array  # (P, 3) points on the arm links' collision meshes, each in its link capsule's geom frame,
    #   link by link (links 1-7 = ids["robot_geoms"][:7]): link k's are link_pts[link_ends[k - 1]:link_ends[k]]
    kp: jax.Array  # (7,)
    kv: jax.Array  # (7,)
    q_min: jax.Array  # (7,)
    q_max: jax.Array  # (7,)
    ids: dict = flax.struct.field(pytree_node=False)
    cfg: EnvConfig = flax.struct.field(pytree_node=False)
    link_ends: tuple = flax.struct.field(pytree_node=False)  # (7,) ints: where each link's points end in link_pts
    substeps: int = flax.struct.field(pytree_node=False, default=5)
    dt: float = flax.struct.field(pytree_node=False, default=0.004)
    # MJX impl="warp" only: the MjModel that mjx.make_data allocates from
    host_model: object = flax.struct.field(pytree_node=False, default=None)


WARP_NCON = 128  # MJX impl="warp": contacts allocated per world (C MuJoCo: at most 31 in a settled 11-object pile)
WARP_NJ = 640  # MJX impl="warp": constraint rows allocated per world (C MuJoCo: at most 124 in the same pile)
# mujoco_warp OverflowType bits that mean a buffer was too small (NEFC, NJMAX_NNZ, BROADPHASE, NARROWPHASE, CCD,
# NVMAX, EPA_HORIZON); the solver's iteration-limit bits are not errors
WARP_CAPACITY_OVERFLOW = (1 << 0) | (1 << 1) | (1 << 2) | (1 << 3) | (1 << 4) | (1 << 7) | (1 << 8)


def _static_ids(ids: dict) -> dict:
    return {k: (tuple(int(x) for x in v) if isinstance(v, np.ndarray) else int(v)) for k, v in ids.items()}


def motion_arrays(motion: str, speed) -> tuple[jax.Array, jax.Array]:
    """Params.motion () int32 and Params.speed (2,) (min, max) of a motion name and a speed (m/s or (min, max))."""
    lo, hi = speed if isinstance(speed, tuple) else (speed, speed)
    return jnp.int32(MOTION_CODE[motion]), jnp.asarray([lo, hi], jnp.float32)


def mjx_host_model(sc: scene.Scene):
    """A copy of the scene's MjModel with MJX's own solver iterations (PhysicsConfig.mjx_iterations,
    _ls_iterations).

    MJX's float32 Newton solver does not converge in C MuJoCo's 4 iterations / 6 line-search steps for the
    11-object pile: 4.5 % of the episodes blew up within 3 s with the arm at rest (0 of the same 92 episodes on C
    MuJoCo), and 0 of 2,048 with 12 / 12 (benchmarks/mjx_stability.py, benchmarks/README.md).
    """
    ph = sc.scenario.physics
    m = copy.deepcopy(sc.model)
    m.opt.iterations, m.opt.ls_iterations = ph.mjx_iterations, ph.mjx_ls_iterations
    return m


def mjx_model(sc: scene.Scene, impl: str = "jax"):
    """The scene's model on MJX (`impl` "jax" or "warp"), with MJX's solver iterations (mjx_host_model)."""
    return put_mjx_model(mjx_host_model(sc), impl)


def put_mjx_model(m, impl: str = "jax"):
    """mjx.put_model of an MjModel (mjx_host_model's), on MJX's `impl`.

    On Warp, without CUDA-graph capture where WARP_GRAPH_CAPTURE is False, as make_deterministic sets it unless
    asked to keep the capture: Warp checks its deterministic record buffers for overflow only
    outside a capture, so under MJX Warp's default capture (GraphMode.WARP on a GPU) an overflow would drop records
    silently; without it the overflow raises, naming the kernel. (Set False without the mode, it times the
    capture's absence alone: benchmarks/determinism.py's mode "nocapture".)
    """
    from mujoco import mjx

    kw = {}
    if impl == "warp" and not WARP_GRAPH_CAPTURE:
        from mujoco.mjx.warp.types import GraphMode

        kw["graph_mode"] = GraphMode.NONE
    return mjx.put_model(m, impl=impl, **kw)


def is_warp(p: Params) -> bool:
    return p.host_model is not None


DETERMINISTIC_MODES = ("run_to_run", "gpu_to_gpu")
XLA_DETERMINISTIC_FLAG = "--xla_gpu_exclude_nondeterministic_ops=true"
# MJX Warp's CUDA-graph capture kept (MJX's default) by put_mjx_model; make_deterministic turns it off
WARP_GRAPH_CAPTURE = True


def make_deterministic(mode: str = "run_to_run", max_records: int = 0, graph_capture: bool = False) -> int:
    """Make this process's MJX Warp physics and XLA GPU programs repeat bit for bit, run to run.

    On a GPU neither does so by default: MJX Warp's kernels hand out contact slots and sum into shared arrays with
    atomics whose order CUDA does not fix, and XLA may lower a scatter-add to atomics, so one batch run twice
    parts after a few ticks and a trial's outcome owes little to its seed (benchmarks/README.md, "Table III's
    arrangements A/B on one H100, twice"). Warp's deterministic mode (`warp.config.deterministic`, warp-lang >=
    1.15) lowers those atomics to a record, sort and reduce in a fixed order: "run_to_run" repeats on one GPU
    architecture, "gpu_to_gpu" aims to across them. XLA's `XLA_DETERMINISTIC_FLAG` keeps nondeterministic ops
    out of its GPU programs. Both are process-wide.

    Experimental, and slow: on an H100 (2026-12-24, warp-lang 1.18, MJX Warp under its default CUDA-graph
    capture) the mode ran MJX Warp's physics 15x slower and half of 1,024 episodes blew up (none without it), and
    two runs in the mode did not repeat (benchmarks/README.md, "Warp's deterministic mode on an H100"). Warp sizes
    each atomic site's record buffer from a static bound (`max_records` per thread raises it; MuJoCo Warp's contact
    loops are data-dependent) and checks it for overflow only outside a graph capture, so an overflow there drops
    records without a word. Hence put_mjx_model builds Warp models without graph capture in this mode
    (`graph_capture` True keeps it, to reproduce that run), where an overflow raises a RuntimeError naming the
    kernel. So it did on an H100 on 2026-12-25 at 1,024 episodes with Warp's static bound ("Deterministic scatter
    buffer overflow in kernel '_M'"); with max_records=256 two processes of 64 episodes, 100 ticks, repeated bit for
    bit, none unstable, at 1,262 env-steps/s against 53,375 without the mode (42x slower: 14.8x of it the graph
    capture's absence, 3,612 env-steps/s without the mode or the capture), and at 1,024 episodes two such runs did
    not end within 575 s. max_records=256 with the capture kept fails at once (Warp sizes a buffer past int32).
    On an H200 (2026-12-25) in the mode with max_records=256 a closed-loop batch repeated itself bit for bit and a
    bin's mixed neat-and-cluttered batch left each episode bit-equal to its own cell's batch (benchmarks/
    arrangement_batching.py); XLA's flag alone did not make the physics repeat (the differences are Warp's).

    Call it before JAX's first computation (XLA reads its flags once, when its first backend starts) and before
    MJX Warp's first step and mjx_model: the Warp modules already created (those of `import mujoco.mjx`) get the
    options here, those created later from `warp.config`. Their kernels compile again for it (not from a kernel
    cache made without it: 386 s for the physics on a fresh H100, >= 579 s for the closed loop on a fresh H200).
    Warp applies the mode on CUDA devices only, so on a CPU it changes nothing (a CPU check shows the plumbing,
    not the mode).

    Args:
        mode: "run_to_run" or "gpu_to_gpu".
        max_records: Warp's `deterministic_max_records`, records a thread may write per atomic site (0: Warp's
            static bound, which MJX Warp's physics overflows; 256 held on an H100 at 64 episodes, above).
        graph_capture: keep MJX Warp's CUDA-graph capture (overflows then go unchecked).

    Returns:
        How many existing Warp modules were given the options (0 where warp-lang is not installed: then only XLA's
        flag is set, all that MJX's JAX implementation needs).

    Raises:
        ValueError: `mode` is not one of DETERMINISTIC_MODES, or `max_records` not an integer >= 0.
        RuntimeError: JAX's backends have started without XLA's flag in XLA_FLAGS (too late to add it).
    """
    import numbers

    if mode not in DETERMINISTIC_MODES:
        raise ValueError(f"mode: allowed one of {DETERMINISTIC_MODES}; got {mode!r}")
    # an int or a NumPy integer, as Warp takes it; not a bool
    if isinstance(max_records, bool) or not isinstance(max_records, numbers.Integral) or max_records < 0:
        raise ValueError(f"max_records: allowed an integer >= 0; got {max_records!r}")
    max_records = int(max_records)
    add_xla_deterministic_flag()
    global WARP_GRAPH_CAPTURE
    WARP_GRAPH_CAPTURE = bool(graph_capture)
    try:
        import warp as wp
    except ImportError:  # no MJX Warp in this environment: XLA's flag is all there is to set
        return 0
    from warp._src.context import user_modules  # warp-lang 1.18 (pinned): every Warp module by name

    opts = {"deterministic": wp.DeterministicMode[mode.upper()], "deterministic_max_records": max_records}
    wp.config.deterministic, wp.config.deterministic_max_records = opts["deterministic"], max_records
    changed = 0
    for module in list(user_modules.values()):
        if any(module.options.get(k) != v for k, v in opts.items()):
            wp.set_module_options(opts, module=module)
            changed += 1
    return changed


def add_xla_deterministic_flag() -> None:
    """XLA's half of make_deterministic alone: XLA_DETERMINISTIC_FLAG into XLA_FLAGS, before JAX's backends start.

    Raises:
        RuntimeError: JAX's backends have started without the flag (XLA reads its flags once).
    """
    import os

    from jax._src import xla_bridge

    flags = os.environ.get("XLA_FLAGS", "")
    if XLA_DETERMINISTIC_FLAG not in flags.split():
        if xla_bridge.backends_are_initialized():
            raise RuntimeError(f"make_deterministic: JAX's backends already started without {XLA_DETERMINISTIC_FLAG} "
                               "in XLA_FLAGS; call it before JAX's first computation, or set the flag in XLA_FLAGS")
        os.environ["XLA_FLAGS"] = f"{flags} {XLA_DETERMINISTIC_FLAG}".strip()


MESH_SPACING = 0.008  # m, sample spacing on the links' collision meshes for the contact check (robot_env_distances)


def _link_points(sc: scene.Scene) -> tuple[np.ndarray, tuple[int, ...]]:
    """Points on the collision meshes of arm links 1-7 (robot.mesh_surface_points, MESH_SPACING), moved from each
    link's frame into the frame of its capsule geom (the geom robot_env_distances is given poses of), link after
    link; and where each link's points end (Params.link_ends)."""
    m = sc.model
    pts = []
    for name, g in zip(robot.ARM_LINKS[1:8], np.asarray(sc.ids["robot_geoms"])[:7]):
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, m.geom_quat[g])
        v = robot.mesh_surface_points(name, MESH_SPACING)
        pts.append((v - m.geom_pos[g]) @ R.reshape(3, 3))  # body -> geom frame: R^T (v - pos)
    return np.concatenate(pts), tuple(int(e) for e in np.cumsum([len(v) for v in pts]))


def make_params(sc: scene.Scene, cfg: EnvConfig = EnvConfig(), mx=None) -> Params:
    """Host side: the arrays of a built scene (mx: an mjx.Model of sc.model, mjx_model(sc) if None)."""
    s, info = sc.scenario, sc.info
    ph = s.physics
    urdf = robot.parse_urdf(robot.description_dir() / "urdf" / "panda.urdf")
    motion, speed = motion_arrays(s.motion, s.speed)
    link_pts, link_ends = _link_points(sc)
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return Params(
        mx=mjx_model(sc) if mx is None else mx, layouts=f(sc.layouts),
        motion=motion, speed=speed,
        bin_start=f(info["bin_start"][:2]), rim_z=f(scene.BIN_Z + s.bin_size[2]),
        obj_radius=f([np.linalg.norm(o["half"]) for o in sc.objects]),
        obj_size=f(sc.model.geom_size[sc.ids["obj_geom"]]), cup_radius=f(sc.model.geom_size[sc.ids["cup_geom"], 0]),
        box_c=f(info["static_centres"]), box_h=f(info["static_half"]), box_R=f(info["static_rot"]),
        link_pts=f(link_pts), link_ends=link_ends,
        kp=f(ph.kp), kv=f(ph.kv), q_min=f(urdf["q_min"]), q_max=f(urdf["q_max"]),
        ids=_static_ids(sc.ids), cfg=cfg, substeps=ph.substeps, dt=ph.dt)


# ----------------------------------------------------------------------------------------- geometry


def _vec_mat(v: jax.Array, M: jax.Array) -> jax.Array:
    """v @ M for vectors v (..., 3) and one (3, 3) M, as three multiply-adds: elementwise, so XLA fuses it with
    what reads it (a K = 3 matmul is a kernel of its own on a GPU, writes its (..., 3) products, and runs in
    TF32 there by default: ~0.5 mm at a metre)."""
    return v[..., 0:1] * M[0] + v[..., 1:2] * M[1] + v[..., 2:3] * M[2]


def box_sdf(p: jax.Array, c: jax.Array, R: jax.Array, h: jax.Array) -> jax.Array:
    """Signed distance of points p (..., 3) to a box (centre c (3,), rotation R (3, 3), half sizes h (3,))."""
    return _sdf_in_frame(p - c, R, h)


def _sdf_in_frame(x: jax.Array, A: jax.Array, h: jax.Array, b: jax.Array | None = None) -> jax.Array:
    """Box SDF (half sizes h (3,)) of points x (..., 3) taken into the box's frame as x A (+ b), written per
    coordinate with no reduction over the last axis of 3: every op is elementwise over the points, so a reduction
    over them fuses the whole SDF into itself."""
    q = []
    for i in range(3):
        y = x[..., 0] * A[0, i] + x[..., 1] * A[1, i] + x[..., 2] * A[2, i]
        q.append(jnp.abs(y if b is None else y + b[i]) - h[i])
    o = [jnp.maximum(v, 0.0) for v in q]
    inside = jnp.minimum(jnp.maximum(jnp.maximum(q[0], q[1]), q[2]), 0.0)
    return jnp.sqrt(o[0] * o[0] + o[1] * o[1] + o[2] * o[2]) + inside


def cup_contact(p: Params, geom_xpos: jax.Array, geom_xmat: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Signed distance (n_obj,) between the cup sphere and each object, and the unit normal (n_obj, 3) from the
    cup into the object, in closed form from the geom poses (G, 3), (G, 3, 3).

    The cup is a sphere and every object a box, capsule or sphere, so the distance and normal are exact: what
    C MuJoCo's sphere-box, sphere-capsule and sphere-sphere collision functions give for a contact (checked in
    tests/test_sim.py), but defined at any distance, and the same on every physics back end -- MJX's JAX and
    Warp implementations store contacts differently (Warp: one buffer for all worlds), C MuJoCo reports none
    beyond the margin.
    """
    import mujoco

    ids = p.ids
    og = np.asarray(ids["obj_geom"])
    c = geom_xpos[ids["cup_geom"]]
    o, R, size = geom_xpos[og], geom_xmat[og].reshape(-1, 3, 3), p.obj_size
    q = jnp.einsum("nji,nj->ni", R, c - o)  # cup centre in each object's frame
    # box: nearest point of the box; a centre inside the box leaves through the nearest face
    clip = jnp.clip(q, -size, size)
    out = jnp.linalg.norm(q - clip, axis=-1)
    face = jnp.argmax(jnp.abs(q) - size, axis=-1)
    depth = jnp.max(jnp.abs(q) - size, axis=-1)
    inside = out <= 1e-9
    n_in = -jnp.sign(jnp.take_along_axis(q, face[:, None], -1)) * jax.nn.one_hot(face, 3, dtype=q.dtype)
    n_box = jnp.where(inside[:, None], n_in, (clip - q) / jnp.maximum(out, 1e-12)[:, None])
    d_box = jnp.where(inside, depth, out)
    # capsule: nearest point of the segment along the geom's z; sphere: the centre
    seg = jnp.zeros_like(q).at[:, 2].set(jnp.clip(q[:, 2], -size[:, 1], size[:, 1]))
    is_cap = np.asarray(ids["obj_type"]) == int(mujoco.mjtGeom.mjGEOM_CAPSULE)
    centre = jnp.where(is_cap[:, None], seg, jnp.zeros_like(q))
    v = centre - q
    r_v = jnp.linalg.norm(v, axis=-1)
    n_round = v / jnp.maximum(r_v, 1e-12)[:, None]
    is_box = np.asarray(ids["obj_type"]) == int(mujoco.mjtGeom.mjGEOM_BOX)
    dist = jnp.where(is_box, d_box, r_v - size[:, 0]) - p.cup_radius
    n_local = jnp.where(is_box[:, None], n_box, n_round)
    return dist, jnp.einsum("nij,nj->ni", R, n_local)


def capsule_box_distance(a, b, r, c, R, h, iters: int = 24) -> jax.Array:
    """Signed distance between capsules (a, b (C, 3), r (C,)) and boxes (c (B, 3), R (B, 3, 3), h (B, 3)).

    The box SDF is convex along a segment, so a golden-section search over the segment parameter finds the
    nearest point (to 0.618^iters of the segment length). Returns (C, B).
    """
    def one(a, b, r, c, R, h):
        g = 0.5 * (math.sqrt(5.0) - 1.0)
        fn = lambda t: box_sdf(a + t * (b - a), c, R, h)  # noqa: E731

        def body(_, lohi):
            lo, hi = lohi
            t1, t2 = hi - g * (hi - lo), lo + g * (hi - lo)
            left = fn(t1) < fn(t2)
            return jnp.where(left, lo, t1), jnp.where(left, t2, hi)

        lo, hi = jax.lax.fori_loop(0, iters, body, (0.0, 1.0))
        d = jnp.minimum(jnp.minimum(fn(0.5 * (lo + hi)), fn(0.0)), fn(1.0))
        return d - r

    inner = jax.vmap(one, in_axes=(None, None, None, 0, 0, 0))
    return jax.vmap(inner, in_axes=(0, 0, 0, None, None, None))(a, b, r, c, R, h)


def robot_env_distance(p: Params, geom_xpos, geom_xmat) -> jax.Array:
    """Smallest signed distance (scalar, m) between the robot (arm links' collision meshes, camera housing, tool,
    cup) and the bin walls plus the static cuboids (pedestal, table, conveyor). geom_xpos (G, 3), geom_xmat
    (G, 3, 3)."""
    return jnp.min(robot_env_distances(p, geom_xpos, geom_xmat))


def robot_env_distances(p: Params, geom_xpos, geom_xmat) -> jax.Array:
    """The pairs behind robot_env_distance: (C, B) signed distances of the robot parts ids["robot_geoms"] (arm
    links 1-7, camera housing, tool, cup) to the bin geoms ids["bin_geoms"] followed by the static cuboids (box_c).

    The arm links are measured as their collision meshes (example-robot-data's convex hulls, what the planner's
    spheres cover), through points on them (p.link_pts, MESH_SPACING apart) in the box SDF: the points lie on the
    surface, so a distance is at most about MESH_SPACING / sqrt(2) too large, and a contact shallower than that can
    be missed (tests/test_sim.py checks against C MuJoCo's mj_geomDistance). The scene's capsule of a link covers
    its mesh loosely (up to 4 cm beyond it across the forearm, link 5), so it is drawn but not measured. The camera
    housing, tool and cup are measured as their own capsules and sphere.
    """
    rg = np.array(p.ids["robot_geoms"])
    bg = np.array(p.ids["bin_geoms"])
    c = jnp.concatenate([geom_xpos[bg], p.box_c])
    R = jnp.concatenate([geom_xmat[bg], p.box_R])
    h = jnp.concatenate([p.mx.geom_size[bg], p.box_h])
    tg = rg[7:]  # camera housing, tool, cup
    size = p.mx.geom_size[tg]  # (C, 3): capsule radius, half length; sphere radius
    half_len = jnp.where(jnp.asarray(p.mx.geom_type)[tg] == 3, size[:, 1], 0.0)
    axis = geom_xmat[tg][:, :, 2]
    a = geom_xpos[tg] - axis * half_len[:, None]
    b = geom_xpos[tg] + axis * half_len[:, None]
    d_tool = capsule_box_distance(a, b, size[:, 0], c, R, h)
    return jnp.concatenate([_links_to_boxes(p, geom_xpos[rg[:7]], geom_xmat[rg[:7]], c, R, h), d_tool])


LINK_CHUNK = 1024  # link points a reduction on the GPU (_links_to_boxes_chunks)


def _links_to_boxes(p: Params, link_xpos, link_xmat, c, R, h) -> jax.Array:
    """(7, B) smallest signed distance of each arm link's mesh points (p.link_pts) to each box (c (B, 3),
    R (B, 3, 3), h (B, 3)), given the links' capsule geom poses link_xpos (7, 3), link_xmat (7, 3, 3), in the form
    the platform compiles well (`lax.platform_dependent`: only that platform's form reaches XLA): the CPU's is
    _links_to_boxes_fused, one reduction a link, every other's (the GPU's) _links_to_boxes_chunks, a scan over chunks
    of LINK_CHUNK points. Both give the same floats (a minimum of the same distances).

    On the GPU the fused form's seven reductions over 1,643-5,554 points each compiled for minutes: the check alone
    at 512 episodes 50.2 s on an H200 (over 200 s on an H100 with five other compiles beside it), the chunks' 5.1 s;
    the loop's chunk program spent 310-316 s in XLA's compile (the H100 grid, ten processes at once, each reporting
    "Very slow compile" of those reductions). Padding the points to multiples of 1,024 (54.8 s), reducing over the
    points with the boxes minor (50.7 s), or passing the points as an argument or behind an optimization barrier
    instead of constants (over 200 s, with the constants' form) did not help; LLVM's optimisation off did not
    (50.4 s), ptxas's a little (41.5 s) (benchmarks/compile_probe.py; benchmarks/README.md, 2026-12-24 13:56)."""
    return jax.lax.platform_dependent(link_xpos, link_xmat, c, R, h,
                                      cpu=functools.partial(_links_to_boxes_fused, p),
                                      default=functools.partial(_links_to_boxes_chunks, p))


def _link_spans(p: Params) -> list[tuple[int, int]]:
    return list(zip((0, *p.link_ends[:-1]), p.link_ends))


def _min_box_sdf(L, M, t, c, R, h):
    """Smallest box SDF (box c, R, h) of points L (P, 3) given in a link's frame (rotation M, origin t): each point
    straight into the box's frame as L A + b, A = M^T R, b = (t - c) R (no K = 3 matmul)."""
    A = M[0][:, None] * R[0] + M[1][:, None] * R[1] + M[2][:, None] * R[2]
    return _sdf_in_frame(L, A, h, _vec_mat(t - c, R)).min()


def _links_to_boxes_fused(p: Params, link_xpos, link_xmat, c, R, h) -> jax.Array:
    """_links_to_boxes with each link's points reduced in one expression."""
    # each link's points by a static slice: no per-point gather of the link's pose, and no segment_min, which
    # lowers to a scatter-min (here ~3,900 updates into each link-box pair). The points go straight from the link's
    # frame (constants) into each box's, q = L (M^T R) + (t - c) R per coordinate, and are reduced to the link's
    # minimum in the same expression: no per-point array has two consumers, so XLA fuses the whole SDF into the
    # reduction and writes nothing per point. Before (2026-12-24): the (P, B, 3) offsets and the (P, B) distances
    # of all P = 27,579 points (full preset), 3.4 MB of scratch an episode on the CPU (27 GB at 8,192 episodes);
    # the check over 16 episodes 176 -> 7.1 ms on the CPU, distances within 1.2e-7 m
    def link_min(k, lo, hi):  # (B,) smallest distance of link k's points to each box
        L, M, t = p.link_pts[lo:hi], link_xmat[k], link_xpos[k]  # L (Pg, 3) in the link's frame: constants
        return jax.vmap(functools.partial(_min_box_sdf, L, M, t))(c, R, h)

    return jnp.stack([link_min(k, lo, hi) for k, (lo, hi) in enumerate(_link_spans(p))])


def _links_to_boxes_chunks(p: Params, link_xpos, link_xmat, c, R, h) -> jax.Array:
    """_links_to_boxes as a running minimum over chunks of LINK_CHUNK of each link's points (a lax.scan; the last
    chunk filled with copies of the link's last point, which leave the minimum as it is): each reduction is over
    LINK_CHUNK points, and still writes nothing per point."""
    def link_min(k, lo, hi):
        L, M, t = p.link_pts[lo:hi], link_xmat[k], link_xpos[k]
        pad = -L.shape[0] % LINK_CHUNK
        chunks = jnp.concatenate([L, jnp.repeat(L[-1:], pad, axis=0)]).reshape(-1, LINK_CHUNK, 3)

        def body(m, Lk):
            return jnp.minimum(m, jax.vmap(functools.partial(_min_box_sdf, Lk, M, t))(c, R, h)), None

        return jax.lax.scan(body, jnp.full(c.shape[0], jnp.inf, c.dtype), chunks)[0]

    return jnp.stack([link_min(k, lo, hi) for k, (lo, hi) in enumerate(_link_spans(p))])


def _quat_conj(q):
    return q * jnp.array([1.0, -1.0, -1.0, -1.0])


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return jnp.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


# ----------------------------------------------------------------------------------------- shared rules


@flax.struct.dataclass
class Command:
    q: jax.Array  # (7,) joint position target (rad), clipped to the URDF limits
    qd: jax.Array  # (7,) joint velocity target (rad/s)
    vacuum: jax.Array  # () bool


@flax.struct.dataclass
class Physics:
    """What a back end reports after the substeps of one tick (one episode)."""

    time: jax.Array  # ()
    qpos: jax.Array  # (nq,)
    qvel: jax.Array  # (nv,)
    geom_xpos: jax.Array  # (G, 3)
    geom_xmat: jax.Array  # (G, 3, 3)
    xpos: jax.Array  # (nbody, 3)
    xquat: jax.Array  # (nbody, 4)
    force: jax.Array  # (3,) cup force sensor (site frame)


def sample_plan(p: Params, key: jax.Array):
    """Per-episode motion profile: varying speeds (N_SEGMENTS,), pushes (start offsets, velocities, durations)."""
    cfg = p.cfg
    k1, k2, k3, k4, k5 = jax.random.split(key, 5)
    speeds = jax.random.uniform(k1, (N_SEGMENTS,), minval=p.speed[0], maxval=p.speed[1])
    delay = jax.random.uniform(k2, (N_PUSHES,), minval=cfg.push_delay[0], maxval=cfg.push_delay[1])
    dur = jax.random.uniform(k3, (N_PUSHES,), minval=cfg.push_time[0], maxval=cfg.push_time[1])
    ang = jax.random.uniform(k4, (N_PUSHES,), minval=-math.pi, maxval=math.pi)
    dist = jax.random.uniform(k5, (N_PUSHES,), minval=cfg.push_dist[0], maxval=cfg.push_dist[1])
    disp = dist[:, None] * jnp.stack([jnp.cos(ang), jnp.sin(ang)], 1)  # (N_PUSHES, 2)

    def keep_on_belt(off, d):  # flip a push that would carry the bin off the belt's centre band
        dy = jnp.where(jnp.abs(off[1] + d[1]) > cfg.push_y_max, -d[1], d[1])
        dx = jnp.where(jnp.abs(off[0] + d[0]) > 2 * cfg.push_y_max, -d[0], d[0])
        d = jnp.array([dx, dy])
        return off + d, d

    _, disp = jax.lax.scan(keep_on_belt, jnp.zeros(2), disp)
    t0 = jnp.cumsum(delay) + jnp.concatenate([jnp.zeros(1), jnp.cumsum(dur)[:-1]])
    return speeds, t0, disp / dur[:, None], dur


def start_x(p: Params, key: jax.Array) -> jax.Array:
    """World x of the bin frame at reset: upstream for moving profiles, at stop_x for static ones."""
    jit = jax.random.uniform(key, (), minval=-p.cfg.start_jitter, maxval=p.cfg.start_jitter)
    static = (p.motion == MOTION_CODE["static"]) | (p.motion == MOTION_CODE["disturbed"])
    return jnp.where(static, p.cfg.stop_x, p.bin_start[0]) + jit


def bin_velocity(p: Params, tick: Tick, time: jax.Array, bin_xy: jax.Array) -> jax.Array:
    """Commanded bin velocity (2,) at `time` for the scenario's motion profile (world xy, m/s)."""
    cfg = p.cfg
    s = time / cfg.varying_period
    i = jnp.clip(jnp.floor(s).astype(jnp.int32), 0, N_SEGMENTS - 2)
    frac = jnp.clip(s - i, 0.0, 1.0)
    v_vary = tick.plan_speed[i] * (1 - frac) + tick.plan_speed[i + 1] * frac
    v_stop = jnp.clip(2.0 * (cfg.stop_x - bin_xy[0]), 0.0, p.speed[0])
    tau = time - tick.t_robot_start - tick.push_t0  # (N_PUSHES,)
    active = (tau >= 0) & (tau < tick.push_dt)
    v_push = jnp.sum(jnp.where(active[:, None], tick.push_v, 0.0), 0)
    vx = jnp.select([p.motion == MOTION_CODE[m] for m in ("constant", "varying", "dynamic_to_static")],
                    [p.speed[0], v_vary, v_stop], 0.0)
    return jnp.where(p.motion == MOTION_CODE["disturbed"], v_push, jnp.array([vx, 0.0]))


def init_tick(p: Params, key: jax.Array, x0: jax.Array) -> Tick:
    speeds, t0, v, dt = sample_plan(p, key)
    n = len(p.ids["obj_body"])
    inf = jnp.float32(jnp.inf)
    rows = jnp.asarray(p.mx.eq_data)[np.array(p.ids["weld"])]
    m = Metrics(success=jnp.bool_(False), t_lift=inf,
                t_enter=jnp.where(jnp.abs(x0) <= scene.PICK_HALF_X, 0.0, inf), collision=jnp.bool_(False),
                t_collision=inf, picked=jnp.int32(-1), unstable=jnp.bool_(False), min_env_dist=inf)
    return Tick(attached=jnp.int32(-1), eq_data=rows, rel_prev=jnp.zeros((n, 3)), lift_since=inf,
                t_robot_start=inf, plan_speed=speeds, push_t0=t0, push_v=v, push_dt=dt, metrics=m)


def keep_where(live, new, old):
    """new where live, old elsewhere, leaf by leaf: live () (one episode) or (B,) (a batch, the leaves' leading
    axis); how a done episode keeps its state in both back ends."""
    def pick(a, b):
        c = jnp.asarray(live)
        return jnp.where(c.reshape(c.shape + (1,) * (jnp.ndim(a) - c.ndim)), a, b)

    return jax.tree_util.tree_map(pick, new, old)


def post_tick(p: Params, tick: Tick, ph: Physics, vacuum: jax.Array, unstable: jax.Array) -> Tick:
    """Suction rule and metrics after one control tick (both back ends).

    Suction: with vacuum on and nothing attached, object k attaches if the cup touches it (distance below
    seal_dist), the contact normal is within align_max_deg of the tool axis and the cup-object relative speed is
    below rel_speed_max; its weld takes the current relative pose. Vacuum off releases.
    """
    cfg, ids = p.cfg, p.ids
    dt_ctrl = p.dt * p.substeps
    ob, cup = jnp.asarray(ids["obj_body"]), ids["cup_body"]
    p_tool = ph.xpos[cup]
    R_cup = _quat_to_mat(ph.xquat[cup])
    rel = ph.xpos[ob] - p_tool  # (n, 3)
    speed = jnp.linalg.norm(rel - tick.rel_prev, axis=-1) / dt_ctrl
    cup_dist, cup_normal = cup_contact(p, ph.geom_xpos, ph.geom_xmat)
    aligned = cup_normal @ R_cup[:, 2] >= math.cos(math.radians(cfg.align_max_deg))
    ok = (cup_dist < cfg.seal_dist) & aligned & (speed < cfg.rel_speed_max)
    k = jnp.argmin(jnp.where(ok, cup_dist, jnp.inf)).astype(jnp.int32)
    attach = vacuum & (tick.attached < 0) & jnp.any(ok) & ~unstable
    relpos = R_cup.T @ (rel[k] + cup_normal[k] * jnp.maximum(-cup_dist[k], 0.0))  # hold without the dent
    relquat = _quat_mul(_quat_conj(ph.xquat[cup]), ph.xquat[ob[k]])
    row = tick.eq_data[k].at[0:3].set(0.0).at[3:6].set(relpos).at[6:10].set(relquat)
    eq_data = jnp.where(attach, tick.eq_data.at[k].set(row), tick.eq_data)
    attached = jnp.where(vacuum, jnp.where(attach, k, tick.attached), -1)

    m, t = tick.metrics, ph.time
    bin_x = p.bin_start[0] + ph.qpos[ids["bin_qpos"][0]]
    t_enter = jnp.where(jnp.isinf(m.t_enter) & (jnp.abs(bin_x) <= scene.PICK_HALF_X), t, m.t_enter)
    a = jnp.maximum(attached, 0)
    lifted = (attached >= 0) & (ph.xpos[ob][a, 2] - p.obj_radius[a] > p.rim_z + cfg.lift_clearance)
    lift_since = jnp.where(lifted, jnp.minimum(tick.lift_since, t), jnp.inf)
    new_success = lifted & (t - lift_since >= cfg.hold_time - 1e-6) & ~m.success & ~unstable
    d_env = robot_env_distance(p, ph.geom_xpos, ph.geom_xmat)
    hit = (d_env < -cfg.collision_tol) & ~m.collision & ~unstable
    qd = ph.qvel[np.array(ids["arm_dof"])]
    t_start = jnp.where(jnp.isinf(tick.t_robot_start) & (jnp.max(jnp.abs(qd)) > 0.05), t, tick.t_robot_start)
    m = Metrics(success=m.success | new_success, t_lift=jnp.where(new_success, lift_since, m.t_lift),
                t_enter=t_enter, collision=m.collision | hit, t_collision=jnp.where(hit, t, m.t_collision),
                picked=jnp.where(new_success, attached, m.picked), unstable=m.unstable | unstable,
                min_env_dist=jnp.minimum(m.min_env_dist, jnp.where(unstable, jnp.inf, d_env)))
    return tick.replace(attached=attached, eq_data=eq_data, rel_prev=rel, lift_since=lift_since,
                        t_robot_start=t_start, metrics=m)


def _quat_to_mat(q):
    w, x, y, z = q
    return jnp.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def arm_ctrl(p: Params, cmd: Command) -> jax.Array:
    """Servo inputs (7,): ctrl = kp q* + kv qd* (the actuators add -kp q - kv qd)."""
    return p.kp * jnp.clip(cmd.q, p.q_min, p.q_max) + p.kv * cmd.qd


# ----------------------------------------------------------------------------------------- MJX back end


@flax.struct.dataclass
class EnvState:
    data: object  # mjx.Data
    tick: Tick
    vacuum: jax.Array  # () bool, last command


def _physics_mjx(p: Params, d) -> Physics:
    a = p.ids["force_adr"]
    return Physics(time=d.time, qpos=d.qpos, qvel=d.qvel, geom_xpos=d.geom_xpos, geom_xmat=d.geom_xmat,
                   xpos=d.xpos, xquat=d.xquat, force=d.sensordata[a:a + 3])


def initial_qpos(p: Params, key: jax.Array):
    """qpos (nq,) of a new episode (a random settled layout shifted with the bin to its start x), the start x
    and the key for the motion plan. Shared by both back ends so that one key gives one episode."""
    k_layout, k_x, k_plan = jax.random.split(key, 3)
    ids = p.ids
    qpos = p.layouts[jax.random.randint(k_layout, (), 0, p.layouts.shape[0])]
    x0 = start_x(p, k_x)
    shift = x0 - p.bin_start[0]
    qpos = qpos.at[ids["bin_qpos"][0]].add(shift)
    qpos = qpos.at[np.array(ids["obj_qpos"])].add(shift)
    return qpos, x0, k_plan


def reset(p: Params, key: jax.Array, n_worlds: int = 1) -> EnvState:
    """A fresh episode: a random settled layout, the bin at its start, the arm at robot.Q_HOME.

    n_worlds: the number of episodes the caller vmaps this over. MJX's Warp implementation keeps one contact
    buffer for all of them, allocated here (WARP_NCON a world); the JAX implementation ignores it.
    """
    from mujoco import mjx

    ids = p.ids
    qpos, x0, k_plan = initial_qpos(p, key)
    if is_warp(p):
        d = mjx.make_data(p.host_model, impl="warp", naconmax=WARP_NCON * n_worlds, njmax=WARP_NJ)
    else:
        d = mjx.make_data(p.mx)
    d = d.replace(qpos=qpos, ctrl=d.ctrl.at[:7].set(p.kp * jnp.asarray(robot.Q_HOME)))
    d = mjx.forward(p.mx, d)
    tick = init_tick(p, k_plan, x0)
    ph = _physics_mjx(p, d)
    tick = tick.replace(rel_prev=ph.xpos[np.array(ids["obj_body"])] - ph.xpos[ids["cup_body"]])
    return EnvState(data=d, tick=tick, vacuum=jnp.bool_(False))


def step(p: Params, state: EnvState, cmd: Command) -> EnvState:
    """One control tick: servo targets and bin velocity, `substeps` physics steps, suction and metrics.

    An episode whose physics turns non-finite keeps its previous data (frozen) and is flagged unstable.
    """
    from mujoco import mjx

    ids, tick, d0 = p.ids, state.tick, state.data
    bin_xy = p.bin_start + d0.qpos[np.array(ids["bin_qpos"])]
    v_bin = bin_velocity(p, tick, d0.time, bin_xy)
    welds = np.array(ids["weld"])
    eq_active = jnp.zeros_like(d0.eq_active).at[welds].set(jnp.arange(len(welds)) == tick.attached)
    ctrl = jnp.concatenate([arm_ctrl(p, cmd), v_bin])
    d = d0.replace(ctrl=ctrl, eq_active=eq_active)
    mx = p.mx.replace(eq_data=jnp.asarray(p.mx.eq_data).at[welds].set(tick.eq_data))
    d = jax.lax.fori_loop(0, p.substeps, lambda _, d: mjx.step(mx, d), d)
    bad = ~(jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel)) & (jnp.max(jnp.abs(d.qvel)) < 1e3))
    bad = bad | ~jnp.all(jnp.isfinite(ctrl))  # Warp clamps a NaN control to its range: never run it (C: BADCTRL)
    if is_warp(p):  # a world that ran out of contact or constraint room dropped some: its physics is wrong
        bad = bad | jnp.any((d._impl.overflow & WARP_CAPACITY_OVERFLOW) != 0)
    bad = bad | tick.metrics.unstable
    d = d.where(bad, d0)  # (Warp: only the per-world fields; its contact buffer is shared by all worlds)
    tick = post_tick(p, tick, _physics_mjx(p, d), jnp.asarray(cmd.vacuum, bool), bad)
    return EnvState(data=d, tick=tick, vacuum=jnp.asarray(cmd.vacuum, bool))


def observe(p: Params, state: EnvState) -> dict:
    """Plain arrays for the controller: q, qd (7,), contact_force () along the tool axis (N, + = pressing),
    bin_pose (3,) x, y, yaw, bin_vel (3,), time (), vacuum (), attached () int."""
    d, ids = state.data, p.ids
    xy = p.bin_start + d.qpos[np.array(ids["bin_qpos"])]
    vxy = d.qvel[np.array(ids["bin_dof"])]
    return dict(q=d.qpos[np.array(ids["arm_qpos"])], qd=d.qvel[np.array(ids["arm_dof"])],
                contact_force=d.sensordata[ids["force_adr"] + 2], bin_pose=jnp.array([xy[0], xy[1], 0.0]),
                bin_vel=jnp.array([vxy[0], vxy[1], 0.0]), time=d.time, vacuum=state.vacuum,
                attached=state.tick.attached)


class MjxEnv:
    """MJX back end. reset/step/observe are pure (close over the params); jit and vmap them."""

    backend = "mjx"

    def __init__(self, sc: scene.Scene, cfg: EnvConfig = EnvConfig(), impl: str = "jax"):
        if impl not in ("jax", "warp"):
            raise ValueError(f"impl: allowed 'jax', 'warp'; got {impl!r}")
        self.scene = sc
        m = mjx_host_model(sc)
        self.params = make_params(sc, cfg, put_mjx_model(m, impl))
        if impl == "warp":
            self.params = self.params.replace(host_model=m)

    def reset(self, key):
        return reset(self.params, key)

    def step(self, state, cmd):
        return step(self.params, state, cmd)

    def observe(self, state):
        return observe(self.params, state)

    def reset_batch(self, keys):
        """keys (B, 2) -> batched EnvState (jitted, vmapped)."""
        if not hasattr(self, "_reset_b"):
            self._reset_b = jax.jit(jax.vmap(self.reset))
        return self._reset_b(keys)

    def step_batch(self, state, cmd):
        """Batched EnvState and Command (leading axis B) -> next EnvState (jitted, vmapped)."""
        if not hasattr(self, "_step_b"):
            self._step_b = jax.jit(jax.vmap(self.step))
        return self._step_b(state, cmd)

    def observe_batch(self, state):
        return jax.vmap(self.observe)(state)

    def metrics(self, state) -> Metrics:
        return state.tick.metrics

    def object_positions(self, state) -> jax.Array:
        """(B, n_obj, 3) world object centres (privileged; for tests and scripted controllers)."""
        return state.data.xpos[:, np.array(self.params.ids["obj_body"])]


def make_env(scenario: scene.Scenario, backend: str = "mjx", cfg: EnvConfig = EnvConfig(), **kw):
    """The environment of a scenario on "mjx" (batched JAX; GPU) or "cpu" (C MuJoCo, threads)."""
    if backend not in ("mjx", "cpu"):
        raise ValueError(f"backend must be 'mjx' or 'cpu', got {backend!r}")
    sc = scene.build_scene(scenario)
    if backend == "mjx":
        return MjxEnv(sc, cfg, **kw)
    from dbpf_jax.sim_cpu import CpuEnv

    return CpuEnv(sc, cfg, **kw)


def stack_params(params: list[Params]) -> tuple[Params, Params]:
    """Batch the params of several scenarios of equal structure (same object count and shapes).

    Returns (params_batch, in_axes): fields that differ get a leading batch axis and in_axes 0, equal ones are
    shared (None), as MuJoCo Playground's randomisation does. Use
    jax.vmap(step, in_axes=(in_axes, 0, 0))(params_batch, states, commands).
    """
    # the bounding radii used by MJX's broad phase are static; the largest one is valid for every scenario
    rb = [getattr(q.mx._impl, "geom_rbound_hfield", None) for q in params]
    if rb[0] is not None and all(np.shape(r) == np.shape(rb[0]) for r in rb):
        r_max = np.max(np.stack(rb), axis=0)
        params = [q.replace(mx=q.mx.replace(_impl=q.mx._impl.replace(geom_rbound_hfield=r_max))) for q in params]
    base = params[0]
    for q in params[1:]:
        if jax.tree_util.tree_structure(q) != jax.tree_util.tree_structure(base):
            raise ValueError("stack_params: scenarios differ in model structure (object count or shapes)")
    leaves = [jax.tree_util.tree_leaves(q) for q in params]
    out, axes = [], []
    for i, x in enumerate(leaves[0]):
        same = all(np.shape(lv[i]) == np.shape(x) and np.array_equal(np.asarray(lv[i]), np.asarray(x))
                   for lv in leaves[1:])
        out.append(x if same else jnp.stack([lv[i] for lv in leaves]))
        axes.append(None if same else 0)
    treedef = jax.tree_util.tree_structure(base)
    return jax.tree_util.tree_unflatten(treedef, out), jax.tree_util.tree_unflatten(treedef, axes)


# ----------------------------------------------------------------------------------------- scripted picker


def _ik_step(panda, q, p_d, R_d, damping: float = 0.05, gain: float = 1.0):
    """One damped-least-squares IK step toward the tool pose (p_d (3,), R_d (3, 3)) from q (7,)."""
    T = robot.tool_pose(panda, q)
    e_p = p_d - T[:3, 3]
    e_r = 0.5 * jnp.sum(jnp.cross(T[:3, :3].T, R_d.T), axis=0)
    e = gain * jnp.concatenate([e_p, e_r])
    J = robot.jacobian(panda, q)
    dq = J.T @ jnp.linalg.solve(J @ J.T + damping**2 * jnp.eye(6), e)
    return robot.clip_to_limits(panda, q + dq)


def scripted_pick(env, keys, n_ticks: int = 200, target: int = 0, hover: float = 0.12, speed: float = 0.1,
                  on_tick=None, commands_out: list | None = None):
    """A straight-line test controller: hover above object `target`, descend onto its top with the vacuum on,
    lift clear of the rim. Works on both back ends; returns the final state.

    Args:
        env: MjxEnv or CpuEnv. keys: (B, 2) episode keys. n_ticks: control ticks (50 Hz).
        hover: start height above the object's top (m). speed: Cartesian speed of the descent and lift (m/s).
        on_tick: optional callback(tick_index, state).
        commands_out: if a list, each tick's Command is appended (to replay the episode open loop).
    """
    panda = robot.load_panda(env.scene.scenario.tool)
    step_ik = jax.jit(jax.vmap(lambda q, p, R: _ik_step(panda, q, p, R), in_axes=(0, 0, None)))
    fk = jax.jit(jax.vmap(lambda q: robot.tool_pose(panda, q)))
    R_down = jnp.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # tool z points down
    state = env.reset_batch(keys)
    B = len(keys)
    half_z = float(env.scene.objects[target]["half"][2])
    rim = float(scene.BIN_Z + env.scene.scenario.bin_size[2])
    q_cmd = jnp.tile(jnp.asarray(robot.Q_HOME, jnp.float32), (B, 1))
    dt = env.params.dt * env.params.substeps
    max_step = 1.0 * dt
    z_off = np.full(B, hover)  # height of the cup above the object's top
    phase = np.zeros(B, int)  # 0 approach/hover, 1 descend, 2 lift
    for t in range(n_ticks):
        obs = env.observe_batch(state)
        p_obj = np.asarray(env.object_positions(state))[:, target]
        attached = np.asarray(obs["attached"]) >= 0
        T = np.asarray(fk(q_cmd))
        above = np.linalg.norm(T[:, :2, 3] - p_obj[:, :2], axis=1) < 0.01
        phase = np.where((phase == 0) & above & (t > 10), 1, phase)
        phase = np.where(attached, 2, phase)
        z_off = np.where(phase == 1, np.maximum(z_off - speed * dt, -0.01), z_off)
        p_d = p_obj + np.array([0, 0, half_z])[None] + z_off[:, None] * np.array([0, 0, 1.0])
        lift_z = np.minimum(T[:, 2, 3] + 2 * speed * dt, rim + 0.25)
        p_d[:, 2] = np.where(phase == 2, lift_z, p_d[:, 2])
        p_d[:, :2] = np.where((phase == 2)[:, None], T[:, :2, 3], p_d[:, :2])
        q_new = step_ik(q_cmd, jnp.asarray(p_d, jnp.float32), R_down)
        lim = max_step * min(1.0, 0.04 * (t + 1))  # speed ramps to 1 rad/s over 0.5 s: servos stay unsaturated
        q_new = q_cmd + jnp.clip(q_new - q_cmd, -lim, lim)
        cmd = Command(q=q_new, qd=(q_new - q_cmd) / dt, vacuum=jnp.asarray(phase >= 1))
        q_cmd = q_new
        if commands_out is not None:
            commands_out.append(cmd)
        state = env.step_batch(state, cmd)
        if on_tick is not None:
            on_tick(t, state)
    return state


def replay(p: Params, key: jax.Array, commands: Command, n_worlds: int = 1) -> tuple[EnvState, jax.Array]:
    """reset(key) then the commands (leading axis T) open loop; returns the final state and the arm q (T, 7)
    after every tick. One jittable program (tests, back-end comparisons)."""
    def body(st, cmd):
        st = step(p, st, cmd)
        return st, st.data.qpos[np.array(p.ids["arm_qpos"])]

    return jax.lax.scan(body, reset(p, key, n_worlds), commands)


def render_state(env, state, i: int = 0, camera: str = "env", renderer=None, width=None, height=None):
    """RGB image (H, W, 3) of episode i of a batched state of either back end (C MuJoCo renderer)."""
    import mujoco

    m = env.scene.model
    if env.backend == "cpu":
        d = state.datas[i]
    else:
        from mujoco import mjx

        d = mujoco.MjData(m)
        one = jax.tree_util.tree_map(lambda x: x[i], state.data)
        mjx.get_data_into(d, m, one)
        mujoco.mj_forward(m, d)
    return scene.render(m, d, camera, width, height, renderer=renderer)
