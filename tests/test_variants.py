"""benchmarks/_variants.py: each candidate form computes the committed function's floats, and installs by name."""
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dbpf_jax import collision, costs

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import _variants  # noqa: E402


def test_self_chain_keeps_the_self_distance_floats(panda):
    """The self distance as one chain of minimums against collision.self_distance_xyz (row blocks reduced), bit for
    bit on the arm's sphere centres at random joint states, and against the all-pairs gather form (within 2e-6)."""
    rng = np.random.default_rng(11)
    lo, hi = np.asarray(panda.q_min), np.asarray(panda.q_max)
    q = rng.uniform(lo, hi, size=(64, 7)).astype(np.float32)
    spheres = jax.jit(lambda q: costs.arm_state(panda, q, jnp.zeros_like(q)).spheres)(jnp.asarray(q.T))  # (3, S, 64)
    rows = np.asarray(jax.jit(lambda s: collision.self_distance_xyz(panda, *s))(spheres))
    chain = np.asarray(jax.jit(lambda s: _variants.self_distance_chain(panda, *s))(spheres))
    np.testing.assert_array_equal(chain, rows)
    pairs = np.asarray(jax.jit(lambda s: collision.self_distance(panda, jnp.moveaxis(s, 0, -1).swapaxes(0, 1)))(
        spheres))
    np.testing.assert_allclose(chain, pairs, atol=2e-6)
    assert np.ptp(chain) > 0.01  # states near and far from a self collision


def test_apply_installs_by_name(monkeypatch):
    monkeypatch.setattr(collision, "self_distance_xyz", collision.self_distance_xyz)  # restored after the test
    monkeypatch.setattr(costs, "link_frames", costs.link_frames)
    _variants.apply("base")
    assert collision.self_distance_xyz is not _variants.self_distance_chain
    _variants.apply("self_chain")
    assert collision.self_distance_xyz is _variants.self_distance_chain
    assert costs.link_frames is not _variants.link_frames_unrolled
    _variants.apply("self_chain+fk_unrolled")
    assert costs.link_frames is _variants.link_frames_unrolled
    monkeypatch.setattr(costs, "joint_axes", costs.joint_axes)
    _variants.apply("axes_einsum")
    assert costs.joint_axes is _variants.joint_axes_einsum
    monkeypatch.setattr(costs, "env_terms", costs.env_terms)
    _variants.apply("env_chain")
    assert costs.env_terms is _variants.env_terms_chain
    with pytest.raises(ValueError, match="variant: allowed .*'self_chain'.*got 'base\\+nope'"):
        _variants.apply("base+nope")


def test_fk_unrolled_matches_the_scan(panda, monkeypatch):
    """The unrolled, folded joint chain against costs.link_frames' scan on random joint states, to the last bit or
    two (FMA contraction differs with the program's shape): the frames, and the whole arm state through them; a
    traced model is refused by name."""
    rng = np.random.default_rng(12)
    q = rng.uniform(np.asarray(panda.q_min), np.asarray(panda.q_max), size=(200, 7)).T.astype(np.float32)
    q[:, :3] = 0.0  # exact zeros of the joint angles too
    qd = rng.normal(size=(7, 200)).astype(np.float32)
    R0 = jnp.broadcast_to(jnp.eye(3)[:, :, None], (3, 3, 200))
    p0 = jnp.zeros((3, 200))
    ref = jax.jit(lambda q: costs.link_frames(panda, q, R0, p0))(q)
    got = jax.jit(lambda q: _variants.link_frames_unrolled(panda, q, R0, p0))(q)
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=3e-7)
    arm_ref = jax.jit(lambda q, qd: costs.arm_state(panda, q, qd))(q, qd)
    monkeypatch.setattr(costs, "link_frames", costs.link_frames)  # restored after the test
    _variants.apply("fk_unrolled")
    assert costs.link_frames is _variants.link_frames_unrolled
    arm = jax.jit(lambda q, qd: costs.arm_state(panda, q, qd))(q, qd)
    for a, b in zip(jax.tree_util.tree_leaves(arm), jax.tree_util.tree_leaves(arm_ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="panda: allowed a concrete model"):
        jax.jit(lambda T: _variants.link_frames_unrolled(panda.replace(T_parent_joint=T), q, R0, p0))(
            panda.T_parent_joint)


def test_env_chain_matches_the_committed_env_terms(panda):
    """Eq. 14's terms one sphere at a time against costs.env_terms on the arm's spheres beside a moving bin: the
    minimums bit for bit, the hinge sum within rounding; with a braking margin the committed form itself."""
    rng = np.random.default_rng(13)
    q = rng.uniform(np.asarray(panda.q_min), np.asarray(panda.q_max), size=(40, 7)).astype(np.float32)
    x, y, z = costs.arm_state(panda, jnp.asarray(q.T)[:, None, :].repeat(6, 1), jnp.zeros((7, 6, 40))).spheres
    static = collision.make_cuboids(np.array([[0.5, 0.0, -0.02], [0.4, -0.5, 0.1]]),
                                    np.array([[0.6, 0.8, 0.02], [0.2, 0.3, 0.1]]))
    local = collision.bin_local("middle")
    t = jnp.linspace(0.02, 0.6, 6)
    pose_h = jnp.stack([0.45 + 0.08 * t, -0.1 + 0.0 * t, 0.1 + 0.0 * t], -1)[:, None, :]  # (H, 1, 3)
    r = panda.sphere_radius[:, None, None]
    for brake in (None, 0.1):
        w = costs.CostWeights.default(env_brake=brake)
        ref = [np.asarray(a) for a in costs.env_terms(static, local, 0.0, pose_h, x, y, z, r, t, w)]
        got = [np.asarray(a) for a in _variants.env_terms_chain(static, local, 0.0, pose_h, x, y, z, r, t, w)]
        np.testing.assert_array_equal(got[1], ref[1])
        np.testing.assert_array_equal(got[2], ref[2])
        np.testing.assert_allclose(got[0], ref[0], rtol=1e-6, atol=1e-3)
        assert np.count_nonzero(ref[0]) > 10  # spheres inside the margin, so the hinge sum is tested
        if brake is not None:
            np.testing.assert_array_equal(got[0], ref[0])
