"""Shared test set-up: JAX's persistent compilation cache outside the repository, CPU by default."""

import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import pytest  # noqa: E402

_cache = Path(os.environ.get("DBPF_JAX_CACHE", Path.home() / ".cache" / "dbpf_jax" / "jax"))
_cache.mkdir(parents=True, exist_ok=True)
jax.config.update("jax_compilation_cache_dir", str(_cache))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


@pytest.fixture(scope="session")
def panda():
    from dbpf_jax.robot import load_panda

    return load_panda()
