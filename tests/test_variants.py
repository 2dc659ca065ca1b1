"""benchmarks/_variants.py: each form computes the library's floats (to the last bits where FMA contraction
differs), and variants install by name."""
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dbpf_jax import collision, costs

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import _variants  # noqa: E402


def test_rows_scan_keeps_the_librarys_floats(panda):
    """The row-reduced self distance bit for bit against the chain, and the scanned joint chain within 3e-7 of the
    unrolled one, on random joint states (exact zero angles among them) whose self distances span 1 cm and more."""
    rng = np.random.default_rng(12)
    q = rng.uniform(np.asarray(panda.q_min), np.asarray(panda.q_max), size=(200, 7)).T.astype(np.float32)
    q[:, :3] = 0.0
    R0 = jnp.broadcast_to(jnp.eye(3)[:, :, None], (3, 3, 200))
    p0 = jnp.zeros((3, 200))
    ref = jax.jit(lambda q: costs.link_frames(panda, q, R0, p0))(q)
    got = jax.jit(lambda q: _variants.link_frames_scan(panda, q, R0, p0))(q)
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=3e-7)
    spheres = jax.jit(lambda q: costs.arm_state(panda, q, jnp.zeros_like(q)).spheres)(q)  # (3, S, 200)
    chain = np.asarray(jax.jit(lambda s: collision.self_distance_xyz(panda, *s))(spheres))
    rows = np.asarray(jax.jit(lambda s: _variants.self_distance_rows(panda, *s))(spheres))
    np.testing.assert_array_equal(rows, chain)
    assert np.ptp(chain) > 0.01


def test_apply_installs_by_name(monkeypatch):
    monkeypatch.setattr(collision, "self_distance_xyz", collision.self_distance_xyz)  # restored after the test
    monkeypatch.setattr(costs, "link_frames", costs.link_frames)
    before = (collision.self_distance_xyz, costs.link_frames)
    _variants.apply("base")
    _variants.apply("base+base")
    assert (collision.self_distance_xyz, costs.link_frames) == before
    _variants.apply("rows_scan")
    assert collision.self_distance_xyz is _variants.self_distance_rows
    assert costs.link_frames is _variants.link_frames_scan
    monkeypatch.setattr(collision, "self_distance_xyz", before[0])
    monkeypatch.setattr(costs, "link_frames", before[1])
    _variants.apply("scan")
    assert (collision.self_distance_xyz, costs.link_frames) == (before[0], _variants.link_frames_scan)
    _variants.apply("rows")
    assert collision.self_distance_xyz is _variants.self_distance_rows
    with pytest.raises(ValueError, match="variant: allowed \\['base', 'rows', 'rows_scan', 'scan'\\] or several joined by '\\+'; "
                                         "got 'base\\+nope'"):
        _variants.apply("base+nope")
