"""benchmarks/_variants.py: variants install the library's forms by name (the forms' floats are checked against
each other in tests/test_collision.py)."""
import sys
from pathlib import Path

import pytest

from dbpf_jax import collision, costs, sim

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import _variants  # noqa: E402


def test_apply_installs_by_name(monkeypatch):
    monkeypatch.setattr(collision, "self_distance_xyz", collision.self_distance_xyz)  # restored after the test
    monkeypatch.setattr(costs, "link_frames", costs.link_frames)
    before = (collision.self_distance_xyz, costs.link_frames)
    _variants.apply("base")
    _variants.apply("base+base")
    assert (collision.self_distance_xyz, costs.link_frames) == before
    _variants.apply("scan")
    assert (collision.self_distance_xyz, costs.link_frames) == (before[0], costs.link_frames_scan)
    _variants.apply("rows")
    assert (collision.self_distance_xyz, costs.link_frames) == (collision.self_distance_rows, costs.link_frames_scan)
    _variants.apply("chain+unrolled")
    assert (collision.self_distance_xyz, costs.link_frames) == (collision.self_distance_chain,
                                                                costs.link_frames_unrolled)
    _variants.apply("rows_scan")
    assert (collision.self_distance_xyz, costs.link_frames) == (collision.self_distance_rows, costs.link_frames_scan)
    monkeypatch.setattr(sim, "_links_to_boxes", sim._links_to_boxes)
    links = sim._links_to_boxes
    _variants.apply("links_chunks")
    assert sim._links_to_boxes is not links
    _variants.apply("links_fused")
    assert sim._links_to_boxes is not links
    with pytest.raises(ValueError, match="variant: allowed \\['base', 'chain', 'links_chunks', 'links_fused', 'rows', "
                                         "'rows_scan', 'scan', 'unrolled'\\] or several joined by "
                                         "'\\+'; got 'base\\+nope'"):
        _variants.apply("base+nope")
