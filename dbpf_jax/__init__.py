"""dbpf-jax: the Dynamic Bin-Picking Framework (DBPF) as pure, jitted JAX functions.

The controller side is re-exported here; it never imports the simulator. The simulated cell lives in
``dbpf_jax.scene`` and ``dbpf_jax.sim`` (import them explicitly: they pull in MuJoCo/MJX).
"""

from dbpf_jax.agent import DBPFConfig, make_dbpf
from dbpf_jax.bins import BIN_SIZES, bin_cuboids, resolve_bin
from dbpf_jax.controller import ControllerConfig, PackedStep, make_controller
from dbpf_jax.costs import CostWeights
from dbpf_jax.perception import perceive
from dbpf_jax.poses import Candidates, pose_distance, suction_pose
from dbpf_jax.predict import KalmanConfig
from dbpf_jax.robot import Panda, ToolConfig, jacobian, link_poses, load_panda, sphere_positions, tool_pose
from dbpf_jax.select import SelectConfig, select_pose
from dbpf_jax.tam import make_exact_scorer
from dbpf_jax.tamn import load_tamn, make_tamn_scorer
from dbpf_jax.task import Ablation, TaskConfig

__all__ = [
    "Ablation", "BIN_SIZES", "Candidates", "ControllerConfig", "CostWeights", "DBPFConfig", "KalmanConfig",
    "PackedStep", "Panda", "SelectConfig", "TaskConfig", "ToolConfig", "bin_cuboids", "jacobian", "link_poses", "load_panda",
    "load_tamn", "make_controller", "make_dbpf", "make_exact_scorer", "make_tamn_scorer", "perceive",
    "pose_distance", "resolve_bin", "select_pose", "sphere_positions", "suction_pose", "tool_pose",
]
