"""benchmarks/_variants.py: variants install by name, and a bad name is refused with the names allowed."""
import sys
from pathlib import Path

import pytest

from dbpf_jax import collision, costs

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import _variants  # noqa: E402


def test_apply_installs_by_name():
    before = (collision.self_distance_xyz, costs.link_frames, costs.env_terms, costs.joint_axes)
    _variants.apply("base")
    _variants.apply("base+base")
    assert (collision.self_distance_xyz, costs.link_frames, costs.env_terms, costs.joint_axes) == before
    with pytest.raises(ValueError, match="variant: allowed \\['base'\\] or several joined by '\\+'; got 'base\\+nope'"):
        _variants.apply("base+nope")
