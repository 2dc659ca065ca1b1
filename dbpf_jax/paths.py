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
