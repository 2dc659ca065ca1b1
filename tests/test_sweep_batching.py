"""Sweep batching: cells that differ only in motion share one scene and program; batches shrink to fit memory."""

import jax
import numpy as np
import pytest

from dbpf_jax import loop, loop_mjx
from dbpf_jax.experiments import Cell


def test_model_key_groups_cells_by_scene():
    a = Cell("middle", 5, "cluttered", "constant", 0.06)
    assert loop.model_key(a) == loop.model_key(Cell("middle", 5, "cluttered", "varying", (0.06, 0.1)))
    assert loop.model_key(a) != loop.model_key(Cell("small", 5, "cluttered", "constant", 0.06))
    assert loop.model_key(a) != loop.model_key(Cell("middle", 5, "neat", "constant", 0.06))
    motion, speed = loop.motion_arrays(Cell("middle", 5, "cluttered", "varying", (0.06, 0.1)))
    np.testing.assert_allclose(np.asarray(speed), [0.06, 0.1])


def test_use_cell_gives_the_episodes_of_a_fresh_build():
    """Switching the motion of a built CPU Episodes reproduces a fresh build of that cell, tick for tick."""
    a = Cell("small", 1, "cluttered", "constant", 0.08)
    b = Cell("small", 1, "cluttered", "disturbed", 0.08)
    lc = loop.LoopConfig.quality("fast")
    shared = loop.Episodes(a, "cpu", lc)
    shared.env.reset_batch(jax.numpy.stack([jax.random.PRNGKey(0)]))  # traced with cell a's motion first
    shared.use_cell(b)
    fresh = loop.Episodes(b, "cpu", lc)
    keys = jax.numpy.stack([jax.random.PRNGKey(3), jax.random.PRNGKey(4)])
    xs = []
    for ep in (shared, fresh):
        st = ep.env.reset_batch(keys)
        obs = ep.env.observe_batch(st)
        from dbpf_jax import sim

        cmd = sim.Command(q=jax.numpy.asarray(obs["q"], jax.numpy.float32), qd=jax.numpy.zeros((2, 7)),
                          vacuum=jax.numpy.zeros(2, bool))
        for _ in range(150):  # 3 s: pushes of the disturbed profile happen within 0.5 .. 2.5 s
            st = ep.env.step_batch(st, cmd)
        xs.append(np.asarray(ep.env.observe_batch(st)["bin_pose"]))
    np.testing.assert_array_equal(xs[0], xs[1])
    with pytest.raises(ValueError, match="cell"):
        shared.use_cell(Cell("middle", 1, "cluttered", "constant", 0.08))


def test_fit_batch_shrinks_to_the_memory_limit(monkeypatch):
    """Closed form: planned bytes a + b B per device, limit L -> the largest device multiple with a + b B <= f L."""
    a, b, L, n_dev = 300e6, 2.5e6, 2e9, 2
    devices = [object()] * n_dev
    calls = []

    def fake_memory(ep, batch, record=False, devices=None):
        calls.append(batch)
        return int(a + b * batch)

    monkeypatch.setattr(loop_mjx, "chunk_memory", fake_memory)
    monkeypatch.setattr(loop_mjx, "device_memory_limit", lambda devices=None: int(L))
    B, need = loop_mjx.fit_batch(None, 1024, devices=devices)
    best = max(k for k in range(n_dev, 1025, n_dev) if a + b * k <= loop_mjx.MEMORY_FRACTION * L)
    assert B % n_dev == 0 and a + b * B <= loop_mjx.MEMORY_FRACTION * L
    assert B == best and len(calls) <= 3  # settles in a few compiles, close to the best
    assert loop_mjx.fit_batch(None, 100, devices=devices)[0] == 100  # fits: unchanged
    monkeypatch.setattr(loop_mjx, "device_memory_limit", lambda devices=None: None)
    assert loop_mjx.fit_batch(None, 4096, devices=devices) == (4096, None)  # CPU: no limit reported
