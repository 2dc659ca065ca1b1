"""Franka Panda kinematics with a suction tool, in pure JAX.

The kinematic tree is read at load time from the Panda URDF shipped in the PyPI package
``example-robot-data``; the disabled self-collision pairs come from its SRDF. The collision-sphere model
is fitted at load time to the URDF collision meshes (every point of a mesh's surface, faces included, lies inside a
sphere of its link), plus spheres for the suction tool and the wrist camera, which replace the Franka hand.

Frames: ``world`` is the scene frame, ``base`` the robot's link0, ``flange`` the URDF ``panda_link8``,
``tool`` the suction-cup tip (z axis = approach direction, pointing out of the cup).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
ARM_LINKS = tuple(f"panda_link{i}" for i in range(0, 9))  # link0 .. link8 (flange)
TOOL_LINK = "panda_hand"  # the suction tool takes the hand's place in the SRDF's collision table

# Franka limits that the URDF does not carry (libfranka rate_limiting.h; ../shared/docs/FACTS.md).
QDD_MAX = (15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0)  # rad/s^2
QDDD_MAX = (7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0)  # rad/s^3

# A folded, well-conditioned configuration looking down (SRDF "default" state).
Q_HOME = (0.0, -0.785398, 0.0, -2.35619, 0.0, 1.5707, 0.785398)


def description_dir() -> Path:
    """Folder ``panda_description`` of the installed ``example-robot-data`` distribution (or the folder named by
    the environment variable DBPF_PANDA_DESCRIPTION, for machines where the package cannot be installed)."""
    import importlib.metadata
    import os

    if os.environ.get("DBPF_PANDA_DESCRIPTION"):
        return Path(os.environ["DBPF_PANDA_DESCRIPTION"])

    dist = importlib.metadata.distribution("example-robot-data")
    for f in dist.files or []:
        if str(f).endswith("panda_description/urdf/panda.urdf"):
            return Path(dist.locate_file(f)).parents[1]
    raise FileNotFoundError("panda_description not found in example-robot-data; reinstall example-robot-data")


@dataclasses.dataclass(frozen=True)
class ToolConfig:
    """The suction tool on the flange (replaces the Franka hand).

    Attributes:
        length: flange to cup tip along the flange z axis (m).
        radius: radius of the tool body (m).
        cup_radius: suction cup radius (m); SuctionNet's r = 0.01 m.
        yaw: rotation of the tool frame about the flange z axis (rad).
        camera_offset: wrist camera optical centre in the flange frame (m).
        camera_pitch: tilt of the camera's optical axis toward the tool axis (rad).
    """

    length: float = 0.12
    radius: float = 0.022
    cup_radius: float = 0.01
    yaw: float = -math.pi / 4
    camera_offset: tuple[float, float, float] = (0.0, -0.07, 0.02)
    camera_pitch: float = 0.35

    def __post_init__(self):
        if not 0.02 <= self.length <= 0.4:
            raise ValueError(f"ToolConfig.length must be in [0.02, 0.4] m, got {self.length}")
        if not 0.005 <= self.radius <= 0.08:
            raise ValueError(f"ToolConfig.radius must be in [0.005, 0.08] m, got {self.radius}")
        if not 0.003 <= self.cup_radius <= 0.05:
            raise ValueError(f"ToolConfig.cup_radius must be in [0.003, 0.05] m, got {self.cup_radius}")
        if len(self.camera_offset) != 3:
            raise ValueError("ToolConfig.camera_offset must have 3 entries (x, y, z in metres)")


@flax.struct.dataclass
class Panda:
    """Kinematic and collision model. Array fields are pytree leaves; names are static.

    Shapes: J = 7 revolute joints, S spheres, P self-collision sphere pairs.
    """

    T_parent_joint: jax.Array  # (8, 4, 4) joint origins, link_{i} -> joint i+1 frame; row 7 is the fixed flange joint
    axis: jax.Array  # (7, 3) joint axes in their joint frames
    T_flange_tool: jax.Array  # (4, 4)
    T_flange_camera: jax.Array  # (4, 4) optical frame: z forward, x right, y down
    T_world_base: jax.Array  # (4, 4)
    q_min: jax.Array  # (7,)
    q_max: jax.Array  # (7,)
    qd_max: jax.Array  # (7,)
    qdd_max: jax.Array  # (7,)
    qddd_max: jax.Array  # (7,)
    tau_max: jax.Array  # (7,)
    sphere_link: jax.Array  # (S,) int, index into link frames 0..9 (9 = tool body, expressed in flange frame)
    sphere_center: jax.Array  # (S, 3) in the frame of its link
    sphere_radius: jax.Array  # (S,)
    self_pairs: jax.Array  # (P, 2) int sphere index pairs checked for self-collision
    link_names: tuple = flax.struct.field(pytree_node=False, default=ARM_LINKS)
    tool: ToolConfig = flax.struct.field(pytree_node=False, default=ToolConfig())


# ----------------------------------------------------------------------------------------- loading


def _rpy_matrix(rpy) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _origin(elem) -> np.ndarray:
    T = np.eye(4)
    o = elem.find("origin") if elem is not None else None
    if o is not None:
        T[:3, :3] = _rpy_matrix([float(v) for v in o.get("rpy", "0 0 0").split()])
        T[:3, 3] = [float(v) for v in o.get("xyz", "0 0 0").split()]
    return T


def read_stl_triangles(path: Path) -> np.ndarray:
    """Triangles (T, 3, 3) of a binary STL file."""
    data = path.read_bytes()
    n = int(np.frombuffer(data[80:84], dtype="<u4")[0])
    rec = np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    return np.frombuffer(data[84:84 + 50 * n], dtype=rec)["v"].astype(np.float64)



def parse_urdf(path: Path) -> dict:
    """Arm chain link0 -> link8 of the Panda URDF: joint origins, axes, limits and collision meshes."""
    root = ET.parse(path).getroot()
    joints = {j.get("name"): j for j in root.findall("joint")}
    chain = [joints[n] for n in ARM_JOINTS] + [joints["panda_joint8"]]
    for parent, j in zip(ARM_LINKS[:-1], chain):
        if j.find("parent").get("link") != parent:
            raise ValueError(f"unexpected URDF chain at {j.get('name')}")
    out = {
        "T_parent_joint": np.stack([_origin(j) for j in chain]),
        "axis": np.array([[float(v) for v in j.find("axis").get("xyz").split()] for j in chain[:7]]),
        "q_min": np.array([float(j.find("limit").get("lower")) for j in chain[:7]]),
        "q_max": np.array([float(j.find("limit").get("upper")) for j in chain[:7]]),
        "qd_max": np.array([float(j.find("limit").get("velocity")) for j in chain[:7]]),
        "tau_max": np.array([float(j.find("limit").get("effort")) for j in chain[:7]]),
        "meshes": {},
    }
    for link in root.findall("link"):
        name = link.get("name")
        if name not in ARM_LINKS:
            continue
        for col in link.findall("collision"):
            mesh = col.find("geometry/mesh")
            if mesh is None:
                continue
            rel = mesh.get("filename").split("panda_description/")[-1]
            out["meshes"][name] = (rel, _origin(col))
    return out


def parse_srdf_disabled(path: Path) -> set[frozenset]:
    root = ET.parse(path).getroot()
    return {frozenset((d.get("link1"), d.get("link2"))) for d in root.findall("disable_collisions")}


def mesh_triangles(link: str) -> np.ndarray:
    """Collision-mesh triangles (T, 3, 3) of an arm link in that link's frame."""
    d = description_dir()
    info = parse_urdf(d / "urdf" / "panda.urdf")["meshes"][link]
    T = info[1]
    return read_stl_triangles(d / info[0]) @ T[:3, :3].T + T[:3, 3]


def mesh_vertices(link: str) -> np.ndarray:
    """Collision-mesh vertices (V, 3) of an arm link in that link's frame."""
    return np.unique(mesh_triangles(link).reshape(-1, 3), axis=0)


@functools.lru_cache(maxsize=None)
def mesh_surface_points(link: str, spacing: float) -> np.ndarray:
    """Points (P, 3) on an arm link's collision mesh, in the link's frame: on each triangle its edges at steps of
    at most `spacing` (m) and a square lattice of that spacing in its plane, so that every point of the surface is
    within about `spacing` / sqrt(2) of a sample."""
    pts = []
    for a, b, c in mesh_triangles(link):
        for p, q in ((a, b), (b, c), (c, a)):
            n = max(1, int(math.ceil(np.linalg.norm(q - p) / spacing)))
            pts.append(p + np.linspace(0.0, 1.0, n + 1)[:, None] * (q - p))
        e1 = (b - a) / np.linalg.norm(b - a)
        e2 = (c - a) - ((c - a) @ e1) * e1
        if np.linalg.norm(e2) < 1e-12:
            continue
        e2 /= np.linalg.norm(e2)
        uv = np.array([[0.0, 0.0], [(b - a) @ e1, 0.0], [(c - a) @ e1, (c - a) @ e2]])
        lo, hi = uv.min(0), uv.max(0)
        gu, gv = np.meshgrid(np.arange(lo[0], hi[0], spacing), np.arange(lo[1], hi[1], spacing), indexing="ij")
        g = np.stack([gu.ravel(), gv.ravel()], 1)
        # inside test by barycentric coordinates of g in the 2D triangle uv
        M = np.array([uv[1] - uv[0], uv[2] - uv[0]]).T
        w = np.linalg.solve(M, (g - uv[0]).T).T
        inside = (w[:, 0] >= 0) & (w[:, 1] >= 0) & (w.sum(1) <= 1)
        pts.append(a + g[inside, :1] * e1 + g[inside, 1:] * e2)
    out = np.unique(np.round(np.concatenate(pts), 9), axis=0)
    out.setflags(write=False)  # cached: shared by every caller
    return out


# Spheres per link, chosen so that the arm has ~40 and the whole model 50-60 spheres. More do not make them much
# tighter: a sphere that covers a cross-section of a link (up to 11 x 18 cm) bulges past its flat sides anyway
# (median 18-29 mm beyond the mesh at this count, 14-30 mm at twice it; benchmarks/README.md, the contact check).
SPHERE_FIT_SPACING = 0.005  # m, sample spacing on the mesh surface that the spheres are fitted to and cover
SPHERES_PER_LINK = {"panda_link0": 4, "panda_link1": 6, "panda_link2": 6, "panda_link3": 6,
                    "panda_link4": 6, "panda_link5": 7, "panda_link6": 5, "panda_link7": 4}


def fit_spheres(surface: np.ndarray, triangles: np.ndarray, k: int, iters: int = 30,
                n_volume: int = 20_000) -> tuple[np.ndarray, np.ndarray]:
    """Cover a convex body by k spheres: centres by k-means over points of its volume (so they sit inside it, not
    on its skin), radii just large enough that every surface point lies in a sphere.

    Args:
        surface: (P, 3) points on the body's surface (e.g. mesh_surface_points), all of which end up covered.
        triangles: (T, 3, 3) the body's convex hull (its faces), for the volume samples.
    Returns:
        centres (k', 3), radii (k',), k' <= k (empty clusters dropped).
    """
    centroid = surface.mean(0)
    n = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    n *= np.where(np.einsum("ti,ti->t", n, triangles[:, 0] - centroid) < 0, -1.0, 1.0)[:, None]  # outward
    off = np.einsum("ti,ti->t", n, triangles[:, 0])
    rng = np.random.default_rng(0)  # fixed: the model is the same on every load
    lo, hi = surface.min(0), surface.max(0)
    vol = rng.uniform(lo, hi, (10 * n_volume, 3))
    vol = vol[np.all(vol @ n.T <= off, axis=1)][:n_volume]
    _, _, vt = np.linalg.svd(vol - vol.mean(0), full_matrices=False)
    order = np.argsort((vol - vol.mean(0)) @ vt[0])
    centres = np.stack([vol[idx].mean(0) for idx in np.array_split(order, k)])  # seeded along the principal axis
    for _ in range(iters):
        lab = np.linalg.norm(vol[:, None] - centres[None], axis=-1).argmin(1)
        centres = np.stack([vol[lab == i].mean(0) if np.any(lab == i) else centres[i] for i in range(k)])
    d = np.linalg.norm(surface[:, None] - centres[None], axis=-1)  # (P, k)
    owner = d.argmin(1)
    radii = np.array([d[owner == i, i].max() if np.any(owner == i) else 0.0 for i in range(k)])
    for _ in range(10):  # hand each point to the sphere it needs the least of (most inside, else least outside)
        owner = (d - radii[None]).argmin(1)
        radii = np.array([d[owner == i, i].max() if np.any(owner == i) else 0.0 for i in range(k)])
    keep = radii > 0
    return centres[keep], radii[keep]


@functools.lru_cache(maxsize=None)
def _link_spheres(name: str) -> tuple[np.ndarray, np.ndarray]:
    """The spheres of an arm link (its frame), fitted to its collision mesh's whole surface, faces included. Spheres
    fitted to the vertices alone left the hull's faces up to 87 mm outside them."""
    return fit_spheres(mesh_surface_points(name, SPHERE_FIT_SPACING), mesh_triangles(name), SPHERES_PER_LINK[name])


def _tool_spheres(tool: ToolConfig) -> tuple[np.ndarray, np.ndarray]:
    """Spheres of the suction tool body (along the flange z axis) and the camera housing, in the flange frame.
    The last tool sphere ends 5 mm short of the cup tip, so the cup face itself can touch the object."""
    n = max(2, int(math.ceil(tool.length / tool.radius)))
    z = np.linspace(tool.radius * 0.8, tool.length - 0.005 - tool.radius, n)
    tool_c = np.stack([np.zeros(n), np.zeros(n), z], 1)
    tool_r = np.full(n, tool.radius)
    cam = np.array(tool.camera_offset)
    cam_c = np.stack([cam + np.array([-0.03, 0.0, -0.01]), cam + np.array([0.03, 0.0, -0.01])])
    cam_r = np.full(2, 0.025)
    return np.concatenate([tool_c, cam_c]), np.concatenate([tool_r, cam_r])


def _rot_z(a: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    return T


def camera_in_flange(tool: ToolConfig) -> np.ndarray:
    """Wrist camera optical frame in the flange frame: looks along the tool axis, tilted toward the cup."""
    T = np.eye(4)
    T[:3, 3] = tool.camera_offset
    c, s = math.cos(tool.camera_pitch), math.sin(tool.camera_pitch)
    T[:3, :3] = np.array([[1, 0, 0], [0, c, s], [0, -s, c]])  # R_x(-pitch): optical z -> (0, sin, cos)
    return T


@functools.lru_cache(maxsize=8)
def _load_cached(tool: ToolConfig, base_xyz: tuple, base_yaw: float) -> Panda:
    d = description_dir()
    urdf = parse_urdf(d / "urdf" / "panda.urdf")
    disabled = parse_srdf_disabled(d / "srdf" / "panda.srdf")

    links, centres, radii = [], [], []
    for li, name in enumerate(ARM_LINKS[:-1]):
        c, r = _link_spheres(name)
        links += [li] * len(r)
        centres.append(c)
        radii.append(r)
    tc, tr = _tool_spheres(tool)
    links += [8] * len(tr)  # flange frame
    centres.append(tc)
    radii.append(tr)
    sphere_link = np.array(links)
    names = list(ARM_LINKS[:-1]) + [TOOL_LINK]

    pairs = []
    for i in range(len(sphere_link)):
        for j in range(i + 1, len(sphere_link)):
            a, b = int(sphere_link[i]), int(sphere_link[j])
            if a == b or abs(a - b) == 1:
                continue
            if frozenset((names[a], names[b])) in disabled:
                continue
            pairs.append((i, j))

    T_tool = _rot_z(tool.yaw)
    T_tool[2, 3] = tool.length
    T_base = _rot_z(base_yaw)
    T_base[:3, 3] = base_xyz
    f = lambda x: jnp.asarray(x, dtype=jnp.float32)  # noqa: E731
    return Panda(
        T_parent_joint=f(urdf["T_parent_joint"]), axis=f(urdf["axis"]), T_flange_tool=f(T_tool),
        T_flange_camera=f(camera_in_flange(tool)), T_world_base=f(T_base),
        q_min=f(urdf["q_min"]), q_max=f(urdf["q_max"]), qd_max=f(urdf["qd_max"]),
        qdd_max=f(QDD_MAX), qddd_max=f(QDDD_MAX), tau_max=f(urdf["tau_max"]),
        sphere_link=jnp.asarray(sphere_link, jnp.int32), sphere_center=f(np.concatenate(centres)),
        sphere_radius=f(np.concatenate(radii)), self_pairs=jnp.asarray(np.array(pairs), jnp.int32),
        tool=tool,
    )


def load_panda(tool: ToolConfig = ToolConfig(), base_xyz=(0.0, 0.0, 0.0), base_yaw: float = 0.0) -> Panda:
    """Build the Panda model from example-robot-data (cached per tool and base pose).

    Args:
        tool: the suction tool.
        base_xyz: position of link0 in the world (m).
        base_yaw: rotation of link0 about the world z axis (rad).
    """
    return _load_cached(tool, tuple(float(v) for v in base_xyz), float(base_yaw))


# ----------------------------------------------------------------------------------------- kinematics


def _axis_rotation(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """Rodrigues: rotation (3, 3) by `angle` about unit `axis` (3,)."""
    x, y, z = axis
    c, s = jnp.cos(angle), jnp.sin(angle)
    C = 1.0 - c
    return jnp.array([
        [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
        [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
        [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
    ])


def link_poses(panda: Panda, q: jax.Array) -> jax.Array:
    """World poses of link0 .. link8 (flange).

    Args:
        q: (7,) joint positions.
    Returns:
        (9, 4, 4) homogeneous transforms T_world_link.
    """
    T = panda.T_world_base
    out = [T]
    for i in range(7):  # unrolled: 7 small matmuls
        R = _axis_rotation(panda.axis[i], q[i])
        Tj = panda.T_parent_joint[i]
        T = T @ Tj @ jnp.eye(4).at[:3, :3].set(R)
        out.append(T)
    out.append(T @ panda.T_parent_joint[7])
    return jnp.stack(out)


def tool_pose(panda: Panda, q: jax.Array) -> jax.Array:
    """T_world_tool (4, 4) of the cup tip for q (7,)."""
    return link_poses(panda, q)[8] @ panda.T_flange_tool


def camera_pose(panda: Panda, q: jax.Array) -> jax.Array:
    """T_world_camera (4, 4) of the wrist camera optical frame for q (7,)."""
    return link_poses(panda, q)[8] @ panda.T_flange_camera


def jacobian(panda: Panda, q: jax.Array, T_links: jax.Array | None = None) -> jax.Array:
    """Geometric Jacobian (6, 7) of the tool point: rows 0-2 linear velocity, 3-5 angular velocity, both in
    world axes (Pinocchio's LOCAL_WORLD_ALIGNED)."""
    if T_links is None:
        T_links = link_poses(panda, q)
    p_tool = (T_links[8] @ panda.T_flange_tool)[:3, 3]
    # joint i+1 rotates link i+1 about its own z after its origin: world axis = R_world_link{i+1} @ axis_i
    R = T_links[1:8, :3, :3]  # (7, 3, 3)
    z = jnp.einsum("jab,jb->ja", R, panda.axis)  # (7, 3)
    o = T_links[1:8, :3, 3]  # (7, 3)
    Jv = jnp.cross(z, p_tool[None] - o)  # (7, 3)
    return jnp.concatenate([Jv.T, z.T], axis=0)


def sphere_positions(panda: Panda, q: jax.Array, T_links: jax.Array | None = None) -> jax.Array:
    """World centres (S, 3) of the collision spheres for q (7,)."""
    if T_links is None:
        T_links = link_poses(panda, q)
    T = T_links[panda.sphere_link]  # (S, 4, 4)
    return jnp.einsum("sab,sb->sa", T[:, :3, :3], panda.sphere_center) + T[:, :3, 3]


def self_collision_distance(panda: Panda, q: jax.Array, T_links: jax.Array | None = None) -> jax.Array:
    """Smallest signed distance (scalar, m) between the sphere pairs the SRDF does not disable (Eq. 15's
    d_links, exact instead of STORM's learned network)."""
    x = sphere_positions(panda, q, T_links)
    i, j = panda.self_pairs[:, 0], panda.self_pairs[:, 1]
    d = jnp.linalg.norm(x[i] - x[j], axis=-1) - panda.sphere_radius[i] - panda.sphere_radius[j]
    return jnp.min(d)


def clip_to_limits(panda: Panda, q: jax.Array) -> jax.Array:
    return jnp.clip(q, panda.q_min, panda.q_max)
