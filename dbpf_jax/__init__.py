"""dbpf-jax: the Dynamic Bin-Picking Framework (DBPF) as pure, jitted JAX functions.

Public names are re-exported here; see README.md for the layout.
"""

from dbpf_jax.bins import BIN_SIZES, bin_cuboids, resolve_bin
from dbpf_jax.robot import Panda, ToolConfig, jacobian, link_poses, load_panda, sphere_positions, tool_pose

__all__ = [
    "BIN_SIZES",
    "Panda",
    "ToolConfig",
    "bin_cuboids",
    "jacobian",
    "link_poses",
    "load_panda",
    "resolve_bin",
    "sphere_positions",
    "tool_pose",
]
