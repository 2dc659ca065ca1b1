"""The bin-picking cell as a MuJoCo model, built from a validated `Scenario`.

Layout (world frame, metres; z up):
  * Robot: Panda link0 at the world origin (yaw 0) on a pedestal; the table under the pedestal.
  * Conveyor: a box along world +x, centred at y = CONVEYOR_Y, top face at z = 0. The bin starts upstream at
    x = BIN_START_X and travels along +x; the picking region is |x| <= PICK_HALF_X around the robot.
  * Bin: five cuboids from `bins.bin_cuboids` (bin frame = floor underside centre, x along the conveyor) on two
    slide joints (x, y) driven by velocity actuators (kv = 200), so objects ride along through contacts. The
    ArUco marker sits on the bin's -y wall at `bins.T_bin_marker`, facing the environment camera.
  * Objects: procedural boxes / capsules / spheres (scenes/objects.json). Slot i has shape SHAPES[i % 3], so
    scenarios with equal object counts have equal model structure and can be batched (sim.stack_models).
  * Suction tool (robot.ToolConfig) on the flange: a tool capsule, a camera housing capsule and the cup (a sphere
    whose lowest point is the tool frame) in a child body `cup` that carries the site `tool` and a force sensor.
    One inactive weld (cup <-> object) per object.
  * Arm: link frames, joint axes and limits from the URDF via robot.parse_urdf; one capsule per link fitted to
    the link's collision mesh (robot.mesh_vertices), drawn only; no meshes in the model. Actuation: one affine
    servo per joint, tau = kp (q* - q) + kv (qd* - qd), ctrl = kp q* + kv qd*, limited to the URDF effort, gravity
    compensated.

Contact masks (contype / conaffinity bits): bin 2, objects 4, tool 16. Contacts simulated: object-object,
object-bin, tool capsule and cup vs objects. Robot (the arm links' collision meshes, camera housing, tool, cup)
vs bin, table and conveyor is *detected*, not simulated: sim.robot_env_distance checks them against the cuboids of
cell_info every control tick and flags the episode as a collision (the trial runs on: it counts in the collision
ratio, and is labelled a collision failure if it does not pick; 80 robot-box contact pairs would cost more than all
the rest of the physics). The arm links are measured as their meshes, not as the capsules: a capsule covers its
link loosely (up to 4 cm beyond the forearm's mesh). Not simulated at all: arm links vs objects, objects vs
table/conveyor (an object leaving the bin falls out of the cell), bin vs conveyor (the bin rides on joints).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import xml.etree.ElementTree as ET

import numpy as np

from dbpf_jax import bins, robot
from dbpf_jax.paths import scenes_dir

ARRANGEMENTS = ("neat", "cluttered")
MOTIONS = ("static", "constant", "varying", "dynamic_to_static", "disturbed")
SHAPES = ("box", "capsule", "sphere")
MAX_OBJECTS = 16

CONVEYOR_Y = -0.5
CONVEYOR_HALF = (1.5, 0.25, 0.4)
BIN_START_X = -0.55
PICK_HALF_X = 0.30
BIN_Z = 0.002  # bin floor underside above the conveyor top
T_WORLD_BASE = np.eye(4)  # link0 at the origin; robot.load_panda() default
STATIC_BOXES = {  # name: (centre, half size), axis-aligned
    "pedestal": ((0.0, 0.0, -0.05), (0.11, 0.11, 0.05)),
    "table": ((0.0, 0.1, -0.475), (0.4, 0.3, 0.375)),
    "conveyor": ((0.0, CONVEYOR_Y, -CONVEYOR_HALF[2]), CONVEYOR_HALF),
}
BIN, OBJ, TOOL = 2, 4, 16  # contype bits


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Physics options. dt = 4 ms with 5 substeps gives the 50 Hz control tick; 4 ms keeps the stiffest servo
    (kp/armature) and box stacks stable with Newton while halving the cost of the usual 2 ms. C MuJoCo solves with
    `iterations` / `ls_iterations`; MJX's float32 solver needs more (`mjx_iterations` / `mjx_ls_iterations`,
    sim.mjx_model) to keep the 11-object pile stable."""

    dt: float = 0.004
    substeps: int = 5
    iterations: int = 4
    ls_iterations: int = 6
    mjx_iterations: int = 12
    mjx_ls_iterations: int = 12
    kp: tuple = (2000.0, 2000.0, 1500.0, 1500.0, 800.0, 600.0, 300.0)
    kv: tuple = (200.0, 200.0, 150.0, 150.0, 60.0, 50.0, 25.0)
    armature: float = 0.1

    def __post_init__(self):
        if not 0.0005 <= self.dt <= 0.01:
            raise ValueError(f"PhysicsConfig.dt must be in [0.0005, 0.01] s, got {self.dt}")
        if not 1 <= self.substeps <= 100:
            raise ValueError(f"PhysicsConfig.substeps must be in [1, 100], got {self.substeps}")
        for f in ("iterations", "ls_iterations", "mjx_iterations", "mjx_ls_iterations"):
            if not 1 <= getattr(self, f) <= 100:
                raise ValueError(f"PhysicsConfig.{f} must be in [1, 100], got {getattr(self, f)}")
        if len(self.kp) != 7 or len(self.kv) != 7:
            raise ValueError("PhysicsConfig.kp and .kv must have 7 entries (one per joint)")


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera with square pixels; fovy in degrees."""

    fovy: float
    width: int
    height: int

    def K(self) -> np.ndarray:
        f = 0.5 * self.height / math.tan(math.radians(self.fovy) / 2)
        return np.array([[f, 0, self.width / 2], [0, f, self.height / 2], [0, 0, 1.0]])


WRIST_CAMERA = CameraSpec(fovy=58.0, width=128, height=75)  # D435 depth: 87 x 58 deg
ENV_CAMERA = CameraSpec(fovy=42.0, width=640, height=360)  # D435 colour: 69 x 42 deg
ENV_CAMERA_POS = (0.0, -1.35, 0.65)
ENV_CAMERA_TARGET = (0.0, CONVEYOR_Y, 0.08)


@dataclasses.dataclass(frozen=True)
class Scenario:
    """One cell of the paper's experiments.

    Attributes:
        bin: "small" | "middle" | "large" or (length, width, height) in metres.
        n_objects: 1 .. MAX_OBJECTS objects in the bin.
        arrangement: "neat" (aligned, in shelves) or "cluttered" (random poses, dropped and settled).
        motion: "static" | "constant" | "varying" | "dynamic_to_static" | "disturbed".
        speed: conveyor speed (m/s); (min, max) for "varying".
        seed: object set and layouts.
        n_layouts: settled layouts that reset draws from.
        tool: the suction tool.
        physics: solver and servo settings.
    """

    bin: object = "middle"
    n_objects: int = 5
    arrangement: str = "neat"
    motion: str = "constant"
    speed: object = 0.06
    seed: int = 0
    n_layouts: int = 4
    tool: robot.ToolConfig = robot.ToolConfig()
    physics: PhysicsConfig = PhysicsConfig()

    def __post_init__(self):
        size = bins.resolve_bin(self.bin)
        if not isinstance(self.bin, str):
            object.__setattr__(self, "bin", size)
        if not (isinstance(self.n_objects, (int, np.integer)) and 1 <= self.n_objects <= MAX_OBJECTS):
            raise ValueError(f"Scenario.n_objects must be an integer in [1, {MAX_OBJECTS}], got {self.n_objects!r}")
        if self.arrangement not in ARRANGEMENTS:
            raise ValueError(f"Scenario.arrangement must be one of {ARRANGEMENTS}, got {self.arrangement!r}")
        if self.motion not in MOTIONS:
            raise ValueError(f"Scenario.motion must be one of {MOTIONS}, got {self.motion!r}")
        if self.motion == "varying":
            try:
                lo, hi = (float(v) for v in self.speed)
            except (TypeError, ValueError):
                raise ValueError(f"Scenario.speed must be (min, max) in m/s for motion 'varying', "
                                 f"got {self.speed!r}") from None
            if not 0.0 <= lo <= hi <= 0.5:
                raise ValueError(f"Scenario.speed (min, max) must satisfy 0 <= min <= max <= 0.5 m/s, got {self.speed}")
            object.__setattr__(self, "speed", (lo, hi))
        else:
            if not isinstance(self.speed, (int, float, np.floating)) or not 0.0 <= self.speed <= 0.5:
                raise ValueError(f"Scenario.speed must be a number in [0, 0.5] m/s for motion {self.motion!r}, "
                                 f"got {self.speed!r}")
            object.__setattr__(self, "speed", float(self.speed))
        if not 1 <= self.n_layouts <= 64:
            raise ValueError(f"Scenario.n_layouts must be in [1, 64], got {self.n_layouts}")

    @property
    def bin_size(self) -> tuple[float, float, float]:
        return bins.resolve_bin(self.bin)


# ----------------------------------------------------------------------------------------- geometry helpers


def _quat(R: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, dtype=np.float64).reshape(9))
    return q


def _f(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


def fit_capsule(vertices: np.ndarray, quantile: float = 0.98) -> tuple[np.ndarray, np.ndarray, float]:
    """Capsule (end point a (3,), end point b (3,), radius) along the principal axis of a vertex set (V, 3);
    the radius covers `quantile` of the vertices' distances to the axis."""
    c = vertices.mean(0)
    _, _, vt = np.linalg.svd(vertices - c, full_matrices=False)
    axis = vt[0]
    t = (vertices - c) @ axis
    rho = np.linalg.norm((vertices - c) - t[:, None] * axis, axis=1)
    r = float(np.quantile(rho, quantile))
    lo, hi = t.min() + r, t.max() - r
    if hi - lo < 2e-3:  # a ball-like link: a short capsule of the covering radius
        mid = 0.5 * (t.min() + t.max())
        lo, hi = mid - 1e-3, mid + 1e-3
    return c + lo * axis, c + hi * axis, r


def look_at(pos, target) -> np.ndarray:
    """T_world_camera (4, 4) of an optical frame (z forward, x right, y down) at pos looking at target."""
    pos, target = np.asarray(pos, float), np.asarray(target, float)
    z = target - pos
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = pos
    return T


OPTICAL_TO_MUJOCO = np.diag([1.0, -1.0, -1.0])  # MuJoCo cameras look along -z with y up


def marker_png() -> bytes:
    """The bin's ArUco marker (bins.MARKER_DICT, MARKER_ID) as PNG bytes, drawn by OpenCV."""
    import cv2

    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, bins.MARKER_DICT))
    img = cv2.aruco.generateImageMarker(dictionary, bins.MARKER_ID, 240)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_GRAY2RGB))
    assert ok
    return buf.tobytes()


# ----------------------------------------------------------------------------------------- objects


@functools.lru_cache(maxsize=1)
def object_catalog() -> dict:
    return json.loads((scenes_dir() / "objects.json").read_text())


def draw_objects(scenario: Scenario) -> list[dict]:
    """Object i: shape SHAPES[i % 3], an item of that shape from the catalog, sizes jittered (seeded).

    Returns dicts with shape, name, half (3,) bounding half extents of the object lying flat, mj_size (3,) MuJoCo
    geom size, mass.
    """
    cat = object_catalog()
    rng = np.random.default_rng([scenario.seed, 17])
    lo, hi = bins.bin_interior(scenario.bin_size)
    inner = hi - lo
    out = []
    for i in range(scenario.n_objects):
        shape = SHAPES[i % 3]
        item = cat[shape][rng.integers(len(cat[shape]))]
        s = 1.0 + cat["jitter"] * rng.uniform(-1, 1, 3)
        if shape == "box":
            full = np.sort(np.array(item["size"]) * s)[::-1]  # lying on its largest face: x >= y >= z
            half = full / 2
            vol0 = np.prod(item["size"])
            vol = np.prod(full)
        elif shape == "capsule":
            r, L = item["radius"] * s[0], max(item["length"] * s[1], 2.2 * item["radius"] * s[0])
            half = np.array([L / 2, r, r])  # lying along x
            vol0 = math.pi * item["radius"] ** 2 * (item["length"] - 2 * item["radius"] / 3)
            vol = math.pi * r**2 * (L - 2 * r / 3)
        else:
            r = item["radius"] * s[0]
            half = np.array([r, r, r])
            vol0, vol = item["radius"] ** 3, r**3
        # never larger than the bin allows: 45 % of the interior length/width, 60 % of the depth
        scale = min(1.0, *(np.array([0.45 * inner[0], 0.45 * inner[1], 0.6 * inner[2]]) / (2 * half)))
        half = half * scale
        vol = vol * scale**3
        if shape == "box":
            mj = half
        elif shape == "capsule":
            mj = np.array([half[1], half[0] - half[1], 0.0])
        else:
            mj = np.array([half[0], 0.0, 0.0])
        out.append(dict(shape=shape, name=item["name"], half=half, mj_size=mj,
                        mass=float(item["mass"] * vol / vol0)))
    return out


def _quat_z(a: float) -> np.ndarray:
    return np.array([math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)])


def _capsule_x_quat() -> np.ndarray:  # capsule axis (geom z) along the object's x
    return np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0])


NEAT_GAP = 0.01  # neat: least gap between two objects' footprints, and between a footprint and a wall (m)


def _shelves(footprints: np.ndarray, inner: np.ndarray, rows_along: int, across: bool):
    """Shelf packing of (n, 2) footprints (long, short) into the (2,) interior, or None where they do not fit.

    Shelves run along axis `rows_along` (0: x, 1: y) and stack along the other; an object lies with its long side
    across its shelf (`across`) or along it. First fit by decreasing depth (FFDH, the classic shelf packer).
    Returns (shelves: list of lists of object indices, ext: (n, 2) footprint extents in the bin's x, y).
    """
    n = len(footprints)
    ext = np.zeros((n, 2))
    for i, (a, b) in enumerate(footprints):
        along, depth = (b, a) if across else (a, b)
        ext[i, rows_along], ext[i, 1 - rows_along] = along, depth
    width, room = inner[rows_along], inner[1 - rows_along]
    shelves, used = [], []
    for i in sorted(range(n), key=lambda i: -ext[i, 1 - rows_along]):
        w = NEAT_GAP + ext[i, rows_along]
        k = next((k for k, u in enumerate(used) if u + w <= width - NEAT_GAP + 1e-12), None)
        if k is None:
            if w > width - NEAT_GAP + 1e-12:
                return None
            shelves.append([])
            used.append(0.0)
            k = len(shelves) - 1
        shelves[k].append(i)
        used[k] += w
    if NEAT_GAP * (len(shelves) + 1) + sum(ext[sh, 1 - rows_along].max() for sh in shelves) > room + 1e-12:
        return None
    return shelves, ext


def neat_packing(objects: list[dict], inner: np.ndarray):
    """How `objects` (their sizes as they are) lie neatly in the (2,) interior: aligned with the bin (yaw 0 or
    90 deg), flat on the floor, in shelves with at least NEAT_GAP between footprints and walls.

    Of the four shelf packings (shelves along x or y, long sides across or along them) the first that fits is
    taken; None where none fits.
    """
    fp = np.array([[2 * o["half"][0], 2 * o["half"][1]] for o in objects])
    for rows_along in (0, 1):
        for across in (True, False):
            out = _shelves(fp, inner, rows_along, across)
            if out is not None:
                return rows_along, *out
    return None


def _neat_scale(objects: list[dict], inner: np.ndarray) -> float:
    """The largest uniform scale <= 1 at which `objects` pack neatly (bisection, to 0.1 %)."""
    def fits(k):
        return neat_packing([{**o, "half": o["half"] * k} for o in objects], inner) is not None
    if fits(1.0):
        return 1.0
    lo, hi = 0.0, 1.0
    while hi - lo > 1e-3:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if fits(mid) else (lo, mid)
    if lo <= 0.0:
        raise ValueError(f"{len(objects)} objects do not lie neatly in a {inner} m interior at any scale")
    return lo


def neat_keeps_sizes(scenario: Scenario) -> bool:
    """Whether `scenario`'s objects lie neatly in its bin at their drawn sizes (objects_fixed shrinks them where
    they do not): then the neat and the cluttered arrangement build the same model and differ only in their
    settled layouts."""
    lo, hi = bins.bin_interior(scenario.bin_size)
    return _neat_scale(draw_objects(scenario), (hi - lo)[:2]) >= 1.0


def initial_object_poses(scenario: Scenario, objects: list[dict], layout: int) -> np.ndarray:
    """Object poses (n, 7) = (x, y, z, qw, qx, qy, qz) in the bin frame before settling.

    neat (the paper: "organized with minimal rotations and negligible overlap"): the objects of the cluttered
    arrangement, their sizes kept, aligned with the bin and flat on the floor in shelves (`neat_packing`); only
    where they cannot all lie so are they shrunk, by the least uniform factor (`objects_fixed`). A layout draws
    the order of the shelves and of the objects within each, and where the spare room goes. cluttered: random xy,
    random yaw and tilt, stacked in height so that no two start overlapping, then dropped.
    """
    rng = np.random.default_rng([scenario.seed, layout, 29])
    lo, hi = bins.bin_interior(scenario.bin_size)
    n = len(objects)
    poses = np.zeros((n, 7))
    if scenario.arrangement == "neat":
        inner = (hi - lo)[:2]
        packed = neat_packing(objects, inner)
        if packed is None:
            raise ValueError(f"neat: the objects do not fit the {scenario.bin} bin at their sizes; build them with "
                             "objects_fixed, which shrinks them to fit")
        ax, shelves, ext = packed  # shelves run along bin axis ax and stack along the other
        shelves = [shelves[k] for k in rng.permutation(len(shelves))]
        depths = np.array([ext[sh, 1 - ax].max() for sh in shelves])
        for sh, start, depth in zip(shelves, _spread(rng, lo[1 - ax], inner[1 - ax], depths), depths):
            sh = [sh[k] for k in rng.permutation(len(sh))]
            for i, a in zip(sh, _spread(rng, lo[ax], inner[ax], ext[sh, ax])):
                o = objects[i]
                c = np.zeros(2)
                c[ax] = a + ext[i, ax] / 2
                c[1 - ax] = start + rng.uniform(0.0, depth - ext[i, 1 - ax]) + ext[i, 1 - ax] / 2
                turned = ext[i, 0] < ext[i, 1] - 1e-12  # long side along the bin's y: a quarter turn
                q = _quat_z(math.pi / 2) if turned else np.array([1.0, 0, 0, 0])
                if o["shape"] == "capsule":
                    q = _quat_mul_np(q, _capsule_x_quat())
                poses[i] = [c[0], c[1], lo[2] + o["half"][2] + 0.001, *q]
    else:
        z = lo[2]
        for i in rng.permutation(n):
            o = objects[i]
            rad = float(np.linalg.norm(o["half"]))
            m = np.minimum(o["half"][:2].max(), (hi - lo)[:2] / 2 - 1e-3)
            xy = rng.uniform(lo[:2] + m, hi[:2] - m)
            yaw = rng.uniform(-math.pi, math.pi)
            tilt = rng.normal(0.0, 0.4, 2)
            import mujoco

            q = np.zeros(4)
            mujoco.mju_euler2Quat(q, np.array([tilt[0], tilt[1], yaw]), "xyz")
            if o["shape"] == "capsule":
                mujoco.mju_mulQuat(q, q.copy(), _capsule_x_quat())
            poses[i] = [xy[0], xy[1], z + rad + 0.002, *q]
            z += 2 * rad + 0.004
    return poses


def _spread(rng, lo: float, room: float, sizes: np.ndarray) -> np.ndarray:
    """Starts of consecutive intervals of `sizes` in [lo, lo + room], NEAT_GAP apart and from the ends, the spare
    room shared out at random (Dirichlet) among the len(sizes) + 1 gaps."""
    spare = room - sizes.sum() - NEAT_GAP * (len(sizes) + 1)
    gaps = NEAT_GAP + spare * rng.dirichlet(np.ones(len(sizes) + 1))
    return lo + np.cumsum(gaps[:-1]) + np.concatenate([[0.0], np.cumsum(sizes)[:-1]])


def _quat_mul_np(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    import mujoco

    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(a, float), np.asarray(b, float))
    return out


def objects_fixed(scenario: Scenario) -> list[dict]:
    """Object set with sizes final for all layouts: neat keeps the cluttered sizes where the objects lie neatly
    in the bin, else shrinks them all by the least factor that lets them (the packing does not depend on the
    layout, so neither do the sizes, which are model fields)."""
    objects = draw_objects(scenario)
    if scenario.arrangement == "neat":
        lo, hi = bins.bin_interior(scenario.bin_size)
        k = _neat_scale(objects, (hi - lo)[:2])
        if k < 1.0:
            for o in objects:
                o["half"] = o["half"] * k
                o["mj_size"] = o["mj_size"] * k
                o["mass"] *= k**3
    return objects


# ----------------------------------------------------------------------------------------- MJCF


def _urdf_inertials() -> dict:
    """Link name -> (pos (3,), mass, full inertia (6,) in the link frame) from the Panda URDF."""
    root = ET.parse(robot.description_dir() / "urdf" / "panda.urdf").getroot()
    out = {}
    for link in root.findall("link"):
        inr = link.find("inertial")
        if inr is None or link.get("name") not in robot.ARM_LINKS:
            continue
        T = robot._origin(inr)
        a = inr.find("inertia").attrib
        I = np.array([[a["ixx"], a["ixy"], a["ixz"]], [a["ixy"], a["iyy"], a["iyz"]],
                      [a["ixz"], a["iyz"], a["izz"]]], dtype=float)
        I = T[:3, :3] @ I @ T[:3, :3].T
        out[link.get("name")] = (T[:3, 3], float(inr.find("mass").get("value")),
                                 np.array([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]))
    return out


def _geom_box(name, pos, half, rgba, contype, conaff, quat=None, mat="grey") -> str:
    q = f' quat="{_f(quat)}"' if quat is not None else ""
    return (f'<geom name="{name}" type="box" pos="{_f(pos)}" size="{_f(half)}"{q} material="{mat}" '
            f'rgba="{_f(rgba)}" contype="{contype}" conaffinity="{conaff}"/>')


def _arm_xml(scenario: Scenario) -> str:
    urdf = robot.parse_urdf(robot.description_dir() / "urdf" / "panda.urdf")
    inert = _urdf_inertials()
    tool, ph = scenario.tool, scenario.physics
    body = []
    cap0 = fit_capsule(robot.mesh_vertices("panda_link0"))
    body.append(f'<body name="panda_link0" pos="{_f(T_WORLD_BASE[:3, 3])}" quat="{_f(_quat(T_WORLD_BASE[:3, :3]))}">'
                f'<geom name="panda_link0_c" type="capsule" fromto="{_f(cap0[0])} {_f(cap0[1])}" size="{cap0[2]:.6g}" '
                f'material="white" contype="0" conaffinity="0"/>')
    for i in range(7):
        name = robot.ARM_LINKS[i + 1]
        T = urdf["T_parent_joint"][i]
        p, m, I = inert[name]
        a, b, r = fit_capsule(robot.mesh_vertices(name))
        lo, hi = urdf["q_min"][i], urdf["q_max"][i]
        body.append(
            f'<body name="{name}" pos="{_f(T[:3, 3])}" quat="{_f(_quat(T[:3, :3]))}" gravcomp="1">'
            f'<inertial pos="{_f(p)}" mass="{m:.6g}" fullinertia="{_f(I)}"/>'
            f'<joint name="{robot.ARM_JOINTS[i]}" axis="{_f(urdf["axis"][i])}" range="{lo:.6g} {hi:.6g}" '
            f'armature="{ph.armature}" damping="0.0" actuatorgravcomp="true"/>'
            f'<geom name="{name}_c" type="capsule" fromto="{_f(a)} {_f(b)}" size="{r:.6g}" material="white" '
            f'contype="0" conaffinity="0"/>')
    T8 = urdf["T_parent_joint"][7]
    cam = robot.camera_in_flange(tool)
    R_cam = cam[:3, :3] @ OPTICAL_TO_MUJOCO
    cup_r = tool.cup_radius
    co = np.array(tool.camera_offset)
    yaw = _quat_z(tool.yaw)
    body.append(
        f'<body name="flange" pos="{_f(T8[:3, 3])}" quat="{_f(_quat(T8[:3, :3]))}" gravcomp="1">'
        f'<camera name="wrist" pos="{_f(cam[:3, 3])}" quat="{_f(_quat(R_cam))}" fovy="{WRIST_CAMERA.fovy}" '
        f'resolution="{WRIST_CAMERA.width} {WRIST_CAMERA.height}"/>'
        f'<geom name="camera_c" type="capsule" fromto="{_f(co + [-0.03, 0, -0.01])} {_f(co + [0.03, 0, -0.01])}" '
        f'size="0.02" mass="0.1" material="dark" contype="0" conaffinity="0"/>'
        f'<body name="tool" quat="{_f(yaw)}" gravcomp="1">'
        f'<geom name="tool_c" type="capsule" fromto="0 0 {tool.radius:.6g} 0 0 {tool.length - 2 * cup_r - 0.004:.6g}" '
        f'size="{tool.radius:.6g}" mass="0.25" material="grey" contype="{TOOL}" conaffinity="0"/>'
        f'<body name="cup" pos="0 0 {tool.length:.6g}" gravcomp="1">'
        f'<geom name="cup" type="sphere" pos="0 0 {-cup_r:.6g}" size="{cup_r:.6g}" mass="0.02" material="cup" '
        f'contype="{TOOL}" conaffinity="0" friction="1.2 0.02 0.001"/>'
        f'<site name="tool" size="0.004" rgba="1 0 0 1"/>'
        '</body></body></body>')
    return "".join(body) + "</body>" * 8


def _actuators_xml(scenario: Scenario) -> str:
    urdf = robot.parse_urdf(robot.description_dir() / "urdf" / "panda.urdf")
    ph = scenario.physics
    out = []
    for i, j in enumerate(robot.ARM_JOINTS):
        tau = urdf["tau_max"][i]
        out.append(f'<general name="servo{i + 1}" joint="{j}" gainprm="1" biastype="affine" '
                   f'biasprm="0 {-ph.kp[i]:.6g} {-ph.kv[i]:.6g}" forcelimited="true" forcerange="{-tau} {tau}"/>')
    out.append('<velocity name="bin_vx" joint="bin_x" kv="200"/><velocity name="bin_vy" joint="bin_y" kv="200"/>')
    return "".join(out)


def model_xml(scenario: Scenario, objects: list[dict]) -> str:
    """MJCF text of the cell (assets: 'marker.png', see marker_png)."""
    ph = scenario.physics
    l, w, h = scenario.bin_size
    c, half = bins.bin_cuboids(scenario.bin_size)
    Tm = bins.T_bin_marker(scenario.bin_size)
    statics = "".join(_geom_box(n, p, s, (0.55, 0.55, 0.6, 1) if n != "conveyor" else (0.15, 0.15, 0.17, 1),
                                0, 0) for n, (p, s) in STATIC_BOXES.items())
    walls = "".join(_geom_box(f"bin_{k}", c[k], half[k], (0.2, 0.45, 0.8, 1), BIN, 0, mat="bin")
                    for k in range(5))
    # the marker: a thin visual plate on the -y wall, texture facing out (plate z = marker z)
    marker = (f'<geom name="marker" type="box" pos="{_f(Tm[:3, 3] + Tm[:3, 2] * 0.0005)}" '
              f'quat="{_f(_quat(Tm[:3, :3]))}" size="{bins.MARKER_SIZE / 2} {bins.MARKER_SIZE / 2} 0.0005" '
              f'material="marker" contype="0" conaffinity="0"/>'
              f'<geom name="marker_border" type="box" pos="{_f(Tm[:3, 3] + Tm[:3, 2] * 0.0002)}" '
              f'quat="{_f(_quat(Tm[:3, :3]))}" size="{bins.MARKER_SIZE * 0.65} {bins.MARKER_SIZE * 0.65} 0.0002" '
              f'material="paper" contype="0" conaffinity="0"/>')
    objs, welds = [], []
    colours = [(0.85, 0.3, 0.2), (0.95, 0.75, 0.2), (0.3, 0.7, 0.35), (0.6, 0.35, 0.75), (0.9, 0.55, 0.15),
               (0.25, 0.6, 0.85)]
    for i, o in enumerate(objects):
        rgba = (*colours[i % len(colours)], 1.0)
        size = o["mj_size"][:{"box": 3, "capsule": 2, "sphere": 1}[o["shape"]]]
        objs.append(f'<body name="obj{i}" pos="0 0 {-1 - i:.1f}"><freejoint name="obj{i}"/>'
                    f'<geom name="obj{i}" type="{o["shape"]}" size="{_f(size)}" mass="{o["mass"]:.6g}" '
                    f'material="obj" rgba="{_f(rgba)}" contype="{OBJ}" conaffinity="{OBJ | BIN | TOOL}" '
                    f'friction="0.8 0.01 0.001"/></body>')
        welds.append(f'<weld name="suction{i}" body1="cup" body2="obj{i}" active="false" solref="0.02 1"/>')
    Tc = look_at(ENV_CAMERA_POS, ENV_CAMERA_TARGET)
    return f"""<mujoco model="dbpf_cell">
<compiler angle="radian" autolimits="true"/>
<option timestep="{ph.dt}" iterations="{ph.iterations}" ls_iterations="{ph.ls_iterations}" solver="Newton"
        integrator="implicitfast" cone="pyramidal"><flag eulerdamp="disable"/></option>
<size memory="4M"/>
<default><geom solref="0.008 1" solimp="0.95 0.99 0.001"/></default>
<visual><global offwidth="1280" offheight="960"/><quality shadowsize="2048"/></visual>
<asset>
  <texture name="marker" type="2d" file="marker.png"/>
  <texture name="sky" type="skybox" builtin="gradient" rgb1="0.8 0.85 0.9" rgb2="0.4 0.45 0.5" width="64" height="64"/>
  <texture name="floor" type="2d" builtin="checker" rgb1="0.32 0.33 0.35" rgb2="0.28 0.29 0.31" width="64" height="64"/>
  <material name="marker" texture="marker" rgba="1 1 1 1"/>
  <material name="paper" rgba="1 1 1 1"/>
  <material name="floor" texture="floor" texrepeat="8 8"/>
  <material name="grey" rgba="0.6 0.6 0.62 1"/>
  <material name="white" rgba="0.92 0.92 0.92 1"/>
  <material name="dark" rgba="0.15 0.15 0.15 1"/>
  <material name="cup" rgba="0.1 0.1 0.1 1"/>
  <material name="bin" rgba="0.2 0.45 0.8 1"/>
  <material name="obj" rgba="1 1 1 1"/>
</asset>
<worldbody>
  <light pos="0.3 -0.6 2.5" dir="0 0.2 -1" diffuse="0.7 0.7 0.7" castshadow="true"/>
  <light pos="-1 1 2" dir="0.4 -0.4 -1" diffuse="0.3 0.3 0.3" castshadow="false"/>
  <geom name="floor" type="plane" pos="0 0 -0.85" size="4 4 0.1" material="floor" contype="0" conaffinity="0"/>
  {statics}
  <camera name="env" pos="{_f(Tc[:3, 3])}" quat="{_f(_quat(Tc[:3, :3] @ OPTICAL_TO_MUJOCO))}" fovy="{ENV_CAMERA.fovy}"
          resolution="{ENV_CAMERA.width} {ENV_CAMERA.height}"/>
  <camera name="overview" pos="1.4 -1.6 1.2" xyaxes="0.75 0.66 0 -0.3 0.34 0.89" fovy="50"/>
  {_arm_xml(scenario)}
  <body name="bin" pos="{BIN_START_X} {CONVEYOR_Y} {BIN_Z}">
    <joint name="bin_x" type="slide" axis="1 0 0" damping="0"/><joint name="bin_y" type="slide" axis="0 1 0" damping="0"/>
    <inertial pos="0 0 {h / 3:.4g}" mass="1.0" diaginertia="0.02 0.02 0.03"/>
    {walls}{marker}
  </body>
  {"".join(objs)}
</worldbody>
<equality>{"".join(welds)}</equality>
<actuator>{_actuators_xml(scenario)}</actuator>
<sensor><force name="cup_force" site="tool"/></sensor>
</mujoco>"""


# ----------------------------------------------------------------------------------------- the scene


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A compiled cell: the C MuJoCo model, settled layouts and the ids that sim needs.

    Attributes:
        scenario: what it was built from.
        model: mujoco.MjModel (the bin at its start pose, joints at zero displacement).
        objects: per-object dicts (shape, name, half, mj_size, mass).
        layouts: (L, nq) settled qpos of the whole model (arm at robot.Q_HOME); reset draws one.
        ids: name -> int or int array of MuJoCo ids (see _ids).
    """

    scenario: Scenario
    model: object
    objects: tuple
    layouts: np.ndarray
    ids: dict

    @property
    def info(self) -> dict:
        return cell_info(self.scenario)


def _ids(m) -> dict:
    import mujoco

    g = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
    b = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
    n_obj = sum(1 for i in range(m.nbody) if m.body(i).name.startswith("obj"))
    arm_j = [m.joint(j).id for j in robot.ARM_JOINTS]
    return dict(
        n_objects=n_obj,
        arm_qpos=np.array([m.jnt_qposadr[j] for j in arm_j]), arm_dof=np.array([m.jnt_dofadr[j] for j in arm_j]),
        bin_qpos=np.array([m.jnt_qposadr[m.joint(n).id] for n in ("bin_x", "bin_y")]),
        bin_dof=np.array([m.jnt_dofadr[m.joint(n).id] for n in ("bin_x", "bin_y")]),
        obj_qpos=np.array([m.jnt_qposadr[m.joint(f"obj{i}").id] for i in range(n_obj)]),
        obj_dof=np.array([m.jnt_dofadr[m.joint(f"obj{i}").id] for i in range(n_obj)]),
        obj_body=np.array([b(f"obj{i}") for i in range(n_obj)]),
        obj_geom=np.array([g(f"obj{i}") for i in range(n_obj)]),
        obj_type=np.array([int(m.geom_type[g(f"obj{i}")]) for i in range(n_obj)]),
        cup_geom=g("cup"), cup_body=b("cup"), bin_body=b("bin"), tool_site=m.site("tool").id,
        robot_geoms=np.array([g(f"{n}_c") for n in robot.ARM_LINKS[1:8]] + [g("camera_c"), g("tool_c"), g("cup")]),
        env_geoms=np.array([g(f"bin_{k}") for k in range(5)] + [g(n) for n in STATIC_BOXES]),
        bin_geoms=np.array([g(f"bin_{k}") for k in range(5)]),
        weld=np.array([m.equality(f"suction{i}").id for i in range(n_obj)]),
        force_adr=int(m.sensor_adr[m.sensor("cup_force").id]),
    )


def compile_model(scenario: Scenario, objects: list[dict]):
    import mujoco

    return mujoco.MjModel.from_xml_string(model_xml(scenario, objects), assets={"marker.png": marker_png()})


def max_penetration(m, d) -> float:
    """Deepest contact penetration (m, >= 0) among the active contacts of a C MuJoCo MjData."""
    if d.ncon == 0:
        return 0.0
    return float(max(0.0, -d.contact.dist[: d.ncon].min()))


def _settle(m, scenario, objects, layout, ids, seconds=1.5):
    import mujoco

    d = mujoco.MjData(m)
    lo, hi = bins.bin_interior(scenario.bin_size)
    p_bin = np.array([BIN_START_X, CONVEYOR_Y, BIN_Z])
    for attempt in range(12):
        poses = initial_object_poses(scenario, objects, layout + 1000 * attempt)
        mujoco.mj_resetData(m, d)
        d.qpos[ids["arm_qpos"]] = robot.Q_HOME
        for i, a in enumerate(ids["obj_qpos"]):
            d.qpos[a:a + 3] = poses[i, :3] + p_bin
            d.qpos[a + 3:a + 7] = poses[i, 3:]
        d.ctrl[:7] = np.array(scenario.physics.kp) * robot.Q_HOME
        for _ in range(int(seconds / m.opt.timestep)):
            mujoco.mj_step(m, d)
        rel = np.array([d.qpos[a:a + 3] - p_bin for a in ids["obj_qpos"]])
        inside = np.all((rel[:, :2] > lo[:2]) & (rel[:, :2] < hi[:2])) and np.all(rel[:, 2] > 0)
        if inside and np.all(np.isfinite(d.qpos)):
            d.qvel[:] = 0
            return d.qpos.copy()
    raise RuntimeError(f"could not settle {scenario} layout {layout}: objects keep leaving the bin")


@functools.lru_cache(maxsize=32)
def build_scene(scenario: Scenario) -> Scene:
    """Compile the model and settle `scenario.n_layouts` layouts in C MuJoCo (cached per scenario)."""
    objects = objects_fixed(scenario)
    m = compile_model(scenario, objects)
    ids = _ids(m)
    layouts = np.stack([_settle(m, scenario, objects, k, ids) for k in range(scenario.n_layouts)])
    return Scene(scenario=scenario, model=m, objects=tuple(objects), layouts=layouts, ids=ids)


def cell_info(scenario: Scenario) -> dict:
    """What the controller may know about the cell, as plain numpy (it never imports scene or sim).

    Keys: static_centres (N, 3), static_half (N, 3), static_rot (N, 3, 3) world-frame obstacle cuboids (pedestal,
    table, conveyor); static_names; bin_size (3,) outer l, w, h; bin_start (3,) x, y, yaw of the bin frame;
    bin_z; conveyor_dir (3,); pick_lo / pick_hi (3,) corners of the picking region (bin-frame origin inside it);
    T_world_base (4, 4); K_wrist (3, 3), wrist_size (w, h), T_flange_camera (4, 4) optical frame;
    K_env (3, 3), env_size (w, h), T_world_envcam (4, 4) optical frame; dt_control.
    """
    names = list(STATIC_BOXES)
    l, w, h = scenario.bin_size
    return dict(
        static_names=names,
        static_centres=np.array([STATIC_BOXES[n][0] for n in names], float),
        static_half=np.array([STATIC_BOXES[n][1] for n in names], float),
        static_rot=np.tile(np.eye(3), (len(names), 1, 1)),
        bin_size=np.array([l, w, h]), bin_start=np.array([BIN_START_X, CONVEYOR_Y, 0.0]), bin_z=BIN_Z,
        conveyor_dir=np.array([1.0, 0.0, 0.0]),
        pick_lo=np.array([-PICK_HALF_X, CONVEYOR_Y - CONVEYOR_HALF[1], 0.0]),
        pick_hi=np.array([PICK_HALF_X, CONVEYOR_Y + CONVEYOR_HALF[1], 0.5]),
        T_world_base=T_WORLD_BASE.copy(),
        K_wrist=WRIST_CAMERA.K(), wrist_size=(WRIST_CAMERA.width, WRIST_CAMERA.height),
        T_flange_camera=robot.camera_in_flange(scenario.tool),
        K_env=ENV_CAMERA.K(), env_size=(ENV_CAMERA.width, ENV_CAMERA.height),
        T_world_envcam=look_at(ENV_CAMERA_POS, ENV_CAMERA_TARGET),
        dt_control=scenario.physics.dt * scenario.physics.substeps,
    )


def render(model, data, camera: str = "env", width: int | None = None, height: int | None = None,
           renderer=None) -> np.ndarray:
    """RGB image (H, W, 3) uint8 of a C MuJoCo MjData from a named camera (defaults to its resolution)."""
    import mujoco

    cam = model.camera(camera)
    W, H = (int(v) for v in model.cam_resolution[cam.id]) if width is None else (width, height)
    r = renderer or mujoco.Renderer(model, height=H, width=W)
    r.update_scene(data, camera=camera)
    img = r.render()
    if renderer is None:
        r.close()
    return img


def add_scenario_arguments(p) -> None:
    """The Scenario fields as command-line options (shared by `dbpf render` and `dbpf demo`)."""
    d = Scenario()
    p.add_argument("--bin", default=d.bin, help="small | middle | large | L,W,H in metres (default %(default)s)")
    p.add_argument("--objects", type=int, default=d.n_objects, help="number of objects (default %(default)s)")
    p.add_argument("--arrangement", default=d.arrangement, choices=ARRANGEMENTS)
    p.add_argument("--motion", default=d.motion, choices=MOTIONS)
    p.add_argument("--speed", default=str(d.speed), help="m/s, or MIN,MAX for --motion varying")
    p.add_argument("--seed", type=int, default=d.seed)


def scenario_from_args(args, **overrides) -> Scenario:
    def floats(s):
        return tuple(float(v) for v in s.split(",")) if "," in s else float(s)

    try:
        b = args.bin if args.bin in bins.BIN_SIZES or "," not in args.bin else floats(args.bin)
        speed = floats(args.speed)
    except ValueError:
        raise SystemExit(f"--bin must be small|middle|large or L,W,H and --speed a number or MIN,MAX (m/s), "
                         f"got --bin {args.bin!r} --speed {args.speed!r}") from None
    kw = dict(bin=b, n_objects=args.objects, arrangement=args.arrangement, motion=args.motion, speed=speed,
              seed=args.seed)
    kw.update(overrides)
    try:
        return Scenario(**kw)
    except ValueError as e:
        raise SystemExit(str(e)) from None
