"""Locations of data shipped with the package: scenes/ (MJCF assets) and dbpf_jax/data/ (trained weights).

scenes/ sits at the top of the repository and is installed as the package ``dbpf_jax.scenes`` (see
pyproject.toml), so the same lookup works from a checkout, an editable install and a wheel.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path


def scenes_dir() -> Path:
    try:
        p = Path(str(importlib.resources.files("dbpf_jax.scenes")))
        if p.is_dir():
            return p
    except ModuleNotFoundError:
        pass
    p = Path(__file__).resolve().parents[1] / "scenes"
    if p.is_dir():
        return p
    raise FileNotFoundError("scenes/ not found: reinstall dbpf-jax")


def data_dir() -> Path:
    return Path(__file__).resolve().parent / "data"


def enable_compilation_cache(min_compile_secs: float = 1.0) -> Path:
    """JAX's persistent compilation cache outside the repository: DBPF_JAX_CACHE, default ~/.cache/dbpf_jax/jax.
    Programs compiled for longer than `min_compile_secs` are kept; a later run (or process) loads them."""
    import os

    import jax

    path = Path(os.environ.get("DBPF_JAX_CACHE", Path.home() / ".cache" / "dbpf_jax" / "jax"))
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_secs)
    return path
