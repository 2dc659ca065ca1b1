"""Host-side motion planning for the SPA and LSPPA baselines (Section IV-C): nothing here is jitted.

  * `StaticChecker`: validity of joint configurations against the *pre-defined static* scene (table, conveyor) with
    our sphere model (robot.sphere_positions, collision.sphere_distances) and sphere-pair self-collision; the bin
    is not in it, as in the paper's SPA and LSPPA. Batched: one jitted call checks a whole (N, 7) array.
  * `rrt_connect`: OMPL's RRT-Connect (PyPI `ompl`) over the 7 joints with that checker, path shortcut by OMPL's
    PathSimplifier (SPA's offline plan).
  * `Roadmap`: a PRM roadmap built once (static collision only) and queried many times (LSPPA): the start and goal
    join their k nearest milestones over collision-free edges, Dijkstra (scipy) finds the path, which is then
    shortcut. A query is first seeded with the previous solution (its interior waypoints between the new start and
    goal) and the straight edge, and falls back to the roadmap only when those collide.
  * `time_parameterise`: Ruckig, segment by segment through the waypoints, phase-synchronised (straight lines in
    joint space from rest to rest), within the velocity / acceleration / jerk bounds, sampled at the control rate.
    The first segment may start moving (q, qd, qdd of the trajectory being executed): that is LSPPA's blending
    from the old trajectory into the new one, continuous in position, velocity and acceleration.
  * `Planner.plan_batch`: what the jitted baseline step calls through `jax.pure_callback` (vmap_method
    "broadcast_all": one host call per control tick with the whole batch; only flagged episodes are planned).
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from dbpf_jax import collision, robot

_BUCKETS = (1, 8, 64, 512, 4096, 16384)  # padded batch sizes of the checker (few compilations)


class StaticChecker:
    """q (N, 7) -> clearance (N,) against the static cuboids and self-collision; valid when above the margins.

    Args:
        panda: robot model (base pose included).
        static: the static scene's cuboids in the world frame (collision.Cuboids), pedestal included: link0's
            spheres, which sit on it, are left out.
        margin: minimum sphere-to-static-box distance (m).
        self_margin: minimum sphere-pair distance of the self-collision pairs (m).
    """

    def __init__(self, panda: robot.Panda, static: collision.Cuboids, margin: float = 0.01,
                 self_margin: float = 0.0):
        self.panda, self.margin, self.self_margin = panda, margin, self_margin
        self.q_lo, self.q_hi = np.asarray(panda.q_min, float), np.asarray(panda.q_max, float)

        moving = np.asarray(panda.sphere_link) != 0  # link0 sits on the pedestal and never moves

        def one(q):
            x = robot.sphere_positions(panda, q)  # (S, 3)
            d_static = jnp.min(collision.sphere_distances(static, x[moving], panda.sphere_radius[moving]))
            return d_static, collision.self_distance(panda, x)

        self._fn = jax.jit(jax.vmap(one))
        self.n_checked = 0

    def distances(self, Q) -> tuple[np.ndarray, np.ndarray]:
        """(static, self) smallest distances (N,), (N,) of configurations Q (N, 7)."""
        Q = np.asarray(Q, np.float32).reshape(-1, 7)
        n = len(Q)
        self.n_checked += n
        out_s, out_c = [], []
        for a in range(0, n, _BUCKETS[-1]):
            chunk = Q[a:a + _BUCKETS[-1]]
            size = next(b for b in _BUCKETS if b >= len(chunk))
            pad = np.concatenate([chunk, np.repeat(chunk[-1:], size - len(chunk), 0)]) if len(chunk) else chunk
            s, c = self._fn(jnp.asarray(pad))
            out_s.append(np.asarray(s)[:len(chunk)])
            out_c.append(np.asarray(c)[:len(chunk)])
        return (np.concatenate(out_s), np.concatenate(out_c)) if out_s else (np.zeros(0), np.zeros(0))

    def valid(self, Q) -> np.ndarray:
        Q = np.asarray(Q, np.float32).reshape(-1, 7)
        s, c = self.distances(Q)
        in_limits = np.all((Q >= self.q_lo - 1e-6) & (Q <= self.q_hi + 1e-6), axis=1)
        return (s > self.margin) & (c > self.self_margin) & in_limits

    def edges_valid(self, A, B, step: float = 0.02) -> np.ndarray:
        """Straight joint-space edges A[e] -> B[e] (E, 7), checked every `step` rad (max norm): (E,) bool."""
        A, B = np.asarray(A, np.float64).reshape(-1, 7), np.asarray(B, np.float64).reshape(-1, 7)
        if len(A) == 0:
            return np.zeros(0, bool)
        n = np.maximum(np.ceil(np.max(np.abs(B - A), axis=1) / step).astype(int), 1)  # (E,)
        idx = np.repeat(np.arange(len(A)), n + 1)
        frac = np.concatenate([np.linspace(0.0, 1.0, k + 1) for k in n])
        Q = A[idx] + frac[:, None] * (B - A)[idx]
        ok = self.valid(Q)
        return np.logical_and.reduceat(ok, np.r_[0, np.cumsum(n + 1)[:-1]])

    def path_valid(self, path, step: float = 0.02) -> bool:
        path = np.asarray(path, float)
        return bool(np.all(self.edges_valid(path[:-1], path[1:], step))) if len(path) > 1 else \
            bool(self.valid(path)[0])


def shortcut(checker: StaticChecker, path: np.ndarray) -> np.ndarray:
    """Greedy shortcut: from each kept waypoint jump to the farthest later one with a free straight edge."""
    path = np.asarray(path, float)
    out, i = [path[0]], 0
    while i < len(path) - 1:
        later = np.arange(len(path) - 1, i, -1)
        ok = checker.edges_valid(np.repeat(path[i:i + 1], len(later), 0), path[later])
        j = int(later[np.argmax(ok)]) if ok.any() else i + 1
        out.append(path[j])
        i = j
    return np.array(out)


def rrt_connect(checker: StaticChecker, q_start, q_goal, time_limit: float = 2.0,
                step: float = 0.02) -> np.ndarray | None:
    """OMPL RRT-Connect from q_start to q_goal (7,) in the joint box; simplified path (n, 7) or None.

    Edges are checked by one batched call each (an OMPL MotionValidator), every `step` rad (max norm) along the
    edge. OMPL's random generator is seeded once per process (`seed_ompl`), so plans repeat for the same
    sequence of calls.
    """
    from ompl import base as ob
    from ompl import geometric as og

    space = ob.RealVectorStateSpace(7)
    bounds = ob.RealVectorBounds(7)
    for j in range(7):
        bounds.setLow(j, float(checker.q_lo[j]))
        bounds.setHigh(j, float(checker.q_hi[j]))
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)

    def is_valid(s) -> bool:
        return bool(checker.valid(np.array([s[j] for j in range(7)]))[0])

    class EdgeValidator(ob.MotionValidator):  # one batched check of a whole edge instead of state by state
        def checkMotion(self, s1, s2, *_):
            a, b = (np.array([s[j] for j in range(7)]) for s in (s1, s2))
            return bool(checker.edges_valid(a, b, step)[0])

    ss.setStateValidityChecker(is_valid)
    si = ss.getSpaceInformation()
    validator = EdgeValidator(si)
    si.setMotionValidator(validator)
    start, goal = space.allocState(), space.allocState()
    for j in range(7):
        start[j], goal[j] = float(q_start[j]), float(q_goal[j])
    ss.setStartAndGoalStates(start, goal)
    ss.setPlanner(og.RRTConnect(si))
    solved = ss.solve(time_limit)
    if not ss.haveExactSolutionPath() or not bool(solved):
        return None
    ss.simplifySolution(0.2)
    p = ss.getSolutionPath()
    path = np.array([[p.getState(i)[j] for j in range(7)] for i in range(p.getStateCount())])
    return path


_OMPL_SEEDED = False


def seed_ompl(seed: int = 0) -> None:
    """Seed OMPL's process-wide generator once (later calls are ignored by OMPL, so they are skipped here)."""
    global _OMPL_SEEDED
    if not _OMPL_SEEDED:
        from ompl import util as ou

        ou.setLogLevel(ou.LOG_ERROR)
        ou.RNG.setSeed(int(seed) + 1)
        _OMPL_SEEDED = True


class Roadmap:
    """PRM roadmap over the static scene, built once (Kavraki et al. 1996), queried by `query`.

    Milestones are drawn (fixed seed) around the working postures: Q_HOME plus uniform offsets over `spread` of
    each joint's half range, clipped to the limits; each joins its k nearest neighbours over free straight edges.
    """

    def __init__(self, checker: StaticChecker, n_nodes: int = 300, k: int = 8, seed: int = 0, spread: float = 0.6):
        from scipy.sparse import csr_matrix

        rng = np.random.default_rng(seed)
        home = np.asarray(robot.Q_HOME, float)
        half = (checker.q_hi - checker.q_lo) / 2
        t0 = time.perf_counter()
        nodes = []
        while sum(len(n) for n in nodes) < n_nodes:
            Q = np.clip(home + rng.uniform(-1, 1, (2 * n_nodes, 7)) * spread * half, checker.q_lo, checker.q_hi)
            nodes.append(Q[checker.valid(Q)])
        self.nodes = np.concatenate(nodes)[:n_nodes]  # (N, 7)
        D = np.linalg.norm(self.nodes[:, None] - self.nodes[None], axis=-1)
        nn = np.argsort(D, axis=1)[:, 1:k + 1]
        i = np.repeat(np.arange(len(self.nodes)), k)
        j = nn.ravel()
        keep = i < j
        i, j = np.concatenate([i[keep], j[~keep]]), np.concatenate([j[keep], i[~keep]])
        pairs = np.unique(np.stack([np.minimum(i, j), np.maximum(i, j)], 1), axis=0)
        ok = checker.edges_valid(self.nodes[pairs[:, 0]], self.nodes[pairs[:, 1]])
        e = pairs[ok]
        w = D[e[:, 0], e[:, 1]]
        n = len(self.nodes)
        self.graph = csr_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
        self.n_edges, self.k = len(e), k
        self.build_s = time.perf_counter() - t0
        self.checker = checker

    def _attach(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Milestones (indices, distances) that q reaches over a free edge, among its 2k nearest."""
        d = np.linalg.norm(self.nodes - q, axis=1)
        near = np.argsort(d)[:2 * self.k]
        ok = self.checker.edges_valid(np.repeat(q[None], len(near), 0), self.nodes[near])
        return near[ok], d[near[ok]]

    def query(self, q_start, q_goal, seed_path=None) -> np.ndarray | None:
        """A free path (n, 7) from q_start to q_goal, or None.

        Args:
            seed_path: (m, 7) waypoints of the previous solution; its interior points are tried first.
        """
        from scipy.sparse.csgraph import dijkstra

        q_start, q_goal = np.asarray(q_start, float), np.asarray(q_goal, float)
        tries = [np.stack([q_start, q_goal])]
        if seed_path is not None and len(seed_path) > 2:
            tries.append(np.concatenate([q_start[None], np.asarray(seed_path, float)[1:-1], q_goal[None]]))
        for p in tries:
            if self.checker.path_valid(p):
                return shortcut(self.checker, p)
        if not (self.checker.valid(q_start)[0] and self.checker.valid(q_goal)[0]):
            return None
        (si, sd), (gi, gd) = self._attach(q_start), self._attach(q_goal)
        if len(si) == 0 or len(gi) == 0:
            return None
        dist, pred = dijkstra(self.graph, directed=False, indices=si, return_predecessors=True)
        total = dist[:, gi] + sd[:, None] + gd[None, :]  # (len(si), len(gi))
        a, b = np.unravel_index(np.argmin(total), total.shape)
        if not np.isfinite(total[a, b]):
            return None
        chain, v = [], gi[b]
        while v != si[a]:
            chain.append(v)
            v = pred[a, v]
        chain.append(si[a])
        p = np.concatenate([q_start[None], self.nodes[chain[::-1]], q_goal[None]])
        return shortcut(self.checker, p)


def time_parameterise(path, v_max, a_max, j_max, dt: float, n_max: int, qd0=None, qdd0=None,
                      q_lo=None, q_hi=None) -> tuple[np.ndarray, np.ndarray, bool]:
    """Jerk-limited time parameterisation of a joint path by Ruckig, sampled every dt.

    Args:
        path: (n, 7) waypoints, path[0] the current position.
        v_max, a_max, j_max: (7,) bounds. dt: sample period (s). n_max: most samples returned.
        qd0, qdd0: (7,) velocity and acceleration at path[0] (blending); zero if None.
    Returns:
        q (m, 7), qd (m, 7) the states at dt, 2 dt, ... (m <= n_max), and whether the whole path fits in n_max.
    """
    from ruckig import InputParameter, OutputParameter, Result, Ruckig, Synchronization

    path = np.asarray(path, float)
    otg, inp, out = Ruckig(7, dt), InputParameter(7), OutputParameter(7)
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = list(v_max), list(a_max), list(j_max)
    if q_lo is not None:
        inp.min_position, inp.max_position = list(q_lo), list(q_hi)
    inp.synchronization = Synchronization.Phase  # straight segments where possible (from rest), else Time
    inp.current_position = list(path[0])
    inp.current_velocity = list(np.zeros(7) if qd0 is None else np.clip(qd0, -np.asarray(v_max), v_max))
    inp.current_acceleration = list(np.zeros(7) if qdd0 is None else np.clip(qdd0, -np.asarray(a_max), a_max))
    qs, qds = [], []
    for wp in path[1:]:
        inp.target_position, inp.target_velocity, inp.target_acceleration = list(wp), [0.0] * 7, [0.0] * 7
        while len(qs) < n_max:
            res = otg.update(inp, out)
            if res not in (Result.Working, Result.Finished):
                return np.array(qs).reshape(-1, 7), np.array(qds).reshape(-1, 7), False
            qs.append(np.array(out.new_position))
            qds.append(np.array(out.new_velocity))
            out.pass_to_input(inp)
            if res == Result.Finished:
                break
        if len(qs) >= n_max:
            return np.array(qs), np.array(qds), False
    if not qs:
        qs, qds = [path[-1]], [np.zeros(7)]
    return np.array(qs), np.array(qds), True


@dataclasses.dataclass
class Planner:
    """The planner a baseline's jitted step calls back into.

    kind: "rrt" (SPA: OMPL RRT-Connect per call) or "prm" (LSPPA: queries of `roadmap`, seeded).
    n_traj: samples of a trajectory at the control period dt; n_wp: most waypoints kept of a path.
    v_max, a_max, j_max: (7,) the time parameterisation's bounds.
    """

    kind: str
    checker: StaticChecker
    dt: float
    n_traj: int
    n_wp: int
    v_max: np.ndarray
    a_max: np.ndarray
    j_max: np.ndarray
    roadmap: Roadmap | None = None
    rrt_time: float = 2.0
    times: list = dataclasses.field(default_factory=list)  # seconds of each plan (host side, for the report)
    failures: int = 0

    def plan_one(self, q0, qd0, qdd0, q_goal, wp_prev):
        """One plan: (ok, q (n_traj, 7), qd (n_traj, 7), n, waypoints (n_wp, 7), n_wp)."""
        t0 = time.perf_counter()
        q0 = np.clip(np.asarray(q0, float), self.checker.q_lo, self.checker.q_hi)
        if self.kind == "rrt":
            seed_ompl(0)
            path = rrt_connect(self.checker, q0, q_goal, self.rrt_time)
        else:
            path = self.roadmap.query(q0, q_goal, wp_prev)
        Q = np.zeros((self.n_traj, 7), np.float32)
        QD = np.zeros((self.n_traj, 7), np.float32)
        W = np.zeros((self.n_wp, 7), np.float32)
        ok, n, n_wp = False, 0, 0
        if path is not None:
            path = path[: self.n_wp] if len(path) <= self.n_wp else np.concatenate([path[: self.n_wp - 1], path[-1:]])
            q, qd, _ = time_parameterise(path, self.v_max, self.a_max, self.j_max, self.dt, self.n_traj,
                                         qd0, qdd0, self.checker.q_lo, self.checker.q_hi)
            n, n_wp, ok = len(q), len(path), len(q) > 0
            Q[:n], QD[:n] = q, qd
            Q[n:] = q[-1] if n else q0
            W[:n_wp] = path
        else:
            self.failures += 1
        self.times.append(time.perf_counter() - t0)
        return ok, Q, QD, n, W, n_wp

    def plan_batch(self, need, q0, qd0, qdd0, q_goal, wp_prev, n_wp_prev):
        """Batched host entry (pure_callback, vmap_method "broadcast_all"): only rows with need are planned.

        Shapes: need (B,), q0 / qd0 / qdd0 / q_goal (B, 7), wp_prev (B, n_wp, 7), n_wp_prev (B,); the unbatched
        call has no leading B. Returns ok (B,) bool, q, qd (B, n_traj, 7) f32, n (B,) i32, wp (B, n_wp, 7) f32,
        n_wp (B,) i32.
        """
        need = np.asarray(need)
        single = need.ndim == 0
        args = [np.asarray(a) for a in (need, q0, qd0, qdd0, q_goal, wp_prev, n_wp_prev)]
        if single:
            args = [a[None] for a in args]
        need, q0, qd0, qdd0, q_goal, wp_prev, n_wp_prev = args
        B = max(a.shape[0] for a in args)
        need, q0, qd0, qdd0, q_goal, wp_prev, n_wp_prev = (np.broadcast_to(a, (B,) + a.shape[1:]) for a in args)
        ok = np.zeros(B, bool)
        Q = np.zeros((B, self.n_traj, 7), np.float32)
        QD = np.zeros((B, self.n_traj, 7), np.float32)
        n = np.zeros(B, np.int32)
        W = np.zeros((B, self.n_wp, 7), np.float32)
        n_wp = np.zeros(B, np.int32)
        for b in np.flatnonzero(need):
            prev = wp_prev[b][: int(n_wp_prev[b])] if n_wp_prev[b] > 1 else None
            ok[b], Q[b], QD[b], n[b], W[b], n_wp[b] = self.plan_one(q0[b], qd0[b], qdd0[b], q_goal[b], prev)
        out = (ok, Q, QD, n, W, n_wp)
        return tuple(o[0] for o in out) if single else out
