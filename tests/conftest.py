"""Shared test set-up: JAX's persistent compilation cache outside the repository, CPU by default."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

from dbpf_jax.paths import enable_compilation_cache  # noqa: E402

enable_compilation_cache(0.5)


@pytest.fixture(scope="session")
def panda():
    from dbpf_jax.robot import load_panda

    return load_panda()


@pytest.fixture(scope="session")
def pin_model(panda):
    """Pinocchio model of the same URDF (fingers locked) with the suction tool frame: the kinematics oracle.
    Returns (model, data, tool frame id)."""
    import numpy as np
    import pinocchio as pin

    from dbpf_jax import robot

    d = robot.description_dir()
    full = pin.buildModelFromUrdf(str(d / "urdf" / "panda.urdf"))
    lock = [full.getJointId(n) for n in ("panda_finger_joint1", "panda_finger_joint2")]
    model = pin.buildReducedModel(full, lock, pin.neutral(full))
    flange = model.getFrameId("panda_link8")
    T = np.asarray(panda.T_flange_tool, dtype=np.float64)
    tool = model.addFrame(pin.Frame("tool", model.frames[flange].parentJoint, flange,
                                    model.frames[flange].placement * pin.SE3(T[:3, :3], T[:3, 3]),
                                    pin.FrameType.OP_FRAME))
    return model, model.createData(), tool
