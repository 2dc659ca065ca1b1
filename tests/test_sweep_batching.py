"""Sweep batching: cells that differ only in motion share one scene and program; batches shrink to fit memory."""

import jax
import jax.numpy as jnp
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
        records.append(record)
        return int(a + b * batch)

    records = []

    monkeypatch.setattr(loop_mjx, "chunk_memory", fake_memory)
    monkeypatch.setattr(loop_mjx, "device_memory_limit", lambda devices=None: int(L))
    B, need = loop_mjx.fit_batch(None, 1024, devices=devices)
    best = max(k for k in range(n_dev, 1025, n_dev) if a + b * k <= loop_mjx.MEMORY_FRACTION * L)
    assert B % n_dev == 0 and a + b * B <= loop_mjx.MEMORY_FRACTION * L
    assert B == best and len(calls) <= 3  # settles in a few compiles, close to the best
    assert loop_mjx.fit_batch(None, 100, devices=devices)[0] == 100  # fits: unchanged
    assert not any(records)
    assert loop_mjx.fit_batch(None, 100, record=True, devices=devices)[0] == 100
    assert records[-1] is True  # the program with the trace is fitted, the one run_mjx(record=True) runs
    monkeypatch.setattr(loop_mjx, "device_memory_limit", lambda devices=None: None)
    assert loop_mjx.fit_batch(None, 4096, devices=devices) == (4096, None)  # CPU: no limit reported


def _grouped_case():
    """An elementwise per-episode function with an unmapped flag and pytree arguments and outputs, on 11 episodes."""
    def f(a, b, flag):
        y = jnp.sin(a["x"]) * b + jnp.cos(a["m"][:, 0])
        return jax.lax.cond(flag, lambda: y, lambda: -y), {"s": jnp.tanh(a["m"]) * 2.0}

    k = jax.random.PRNGKey(0)
    a = {"x": jax.random.normal(k, (11, 3)), "m": jax.random.normal(jax.random.fold_in(k, 1), (11, 3, 4))}
    b = jax.random.normal(jax.random.fold_in(k, 2), (11, 3))
    return f, (a, b)


@pytest.mark.parametrize("group", [None, 1, 2, 3, 4, 5, 11, 20])
def test_grouped_vmap_gives_vmaps_floats_for_any_group(group):
    """loop.grouped_vmap against jax.vmap (both jitted), for groups that divide 11 episodes, that do not (the
    padding dropped) and that hold the batch whole, under both branches of the unmapped flag: each episode's
    outputs in its place, within an ulp. Not bit for bit: XLA's CPU code evaluates sin and cos in vector lanes
    and in a scalar tail loop, so a float may move by an ulp with the batch's width (as between two batch sizes
    under plain vmap); an episode out of place would move by O(1)."""
    f, (a, b) = _grouped_case()
    for flag in (True, False):
        ref = jax.jit(jax.vmap(f, in_axes=(0, 0, None)))(a, b, flag)
        out = jax.jit(loop.grouped_vmap(f, group, in_axes=(0, 0, None)))(a, b, flag)
        assert jax.tree_util.tree_structure(out) == jax.tree_util.tree_structure(ref)
        for u, v in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(ref)):
            assert u.shape == v.shape
            np.testing.assert_allclose(np.asarray(u), np.asarray(v), rtol=3e-7, atol=2e-7)


@pytest.mark.parametrize("group", [None, 1, 2, 3, 4, 11, 20])
def test_grouped_vmap_live_runs_only_the_groups_of_live_elements(group):
    """grouped_vmap(live=True) on 11 episodes: with all live, grouped_vmap's outputs (the same groups, place for
    place; within an ulp, as XLA's CPU code for the gather and for the reshape differ); under masks from none live
    to all, every live episode gets vmap's outputs (within an ulp) wherever it is gathered to, and the groups left
    without one are skipped: at most ceil((L + P) / G) groups run (P: the padding copies of the last episode,
    ranked with it), every other episode's outputs zeros."""
    f, (a, b) = _grouped_case()
    ref = jax.jit(jax.vmap(f, in_axes=(0, 0, None)))(a, b, True)
    run = jax.jit(loop.grouped_vmap(f, group, in_axes=(0, 0, None), live=True))
    plain = jax.jit(loop.grouped_vmap(f, group, in_axes=(0, 0, None)))(a, b, True)
    B = 11
    S = 1 if group is None else -(-B // group)
    G = -(-B // S)
    all_live = run(np.ones(B, bool), a, b, True)
    for u, v in zip(jax.tree_util.tree_leaves(all_live), jax.tree_util.tree_leaves(plain)):
        np.testing.assert_allclose(np.asarray(u), np.asarray(v), rtol=3e-7, atol=2e-7)
    for seed, share in enumerate([0.0, 0.1, 0.5, 0.8]):
        live = np.random.default_rng(seed).random(B) < share
        out = run(live, a, b, True)
        L, P = int(live.sum()), (S * G - B) * bool(live[-1])
        max_run = G * -(-(L + P) // G) - P  # real episodes in the groups that may run
        rows = [np.concatenate([np.asarray(u).reshape(B, -1) for u in jax.tree_util.tree_leaves(out)], 1)]
        ref_rows = np.concatenate([np.asarray(v).reshape(B, -1) for v in jax.tree_util.tree_leaves(ref)], 1)
        rows = rows[0]
        np.testing.assert_allclose(rows[live], ref_rows[live], rtol=3e-7, atol=2e-7)
        zero = np.all(rows == 0, axis=1)
        computed = ~zero & ~live
        np.testing.assert_allclose(rows[computed], ref_rows[computed], rtol=3e-7, atol=2e-7)
        assert L + computed.sum() <= max_run and zero.sum() >= B - max_run, (group, live, zero)
    with pytest.raises(ValueError, match=r"live: allowed a bool mask of the batch's shape \(11,\)"):
        run(np.ones(10, bool), a, b, True)


def test_grouped_vmap_holds_one_groups_intermediates():
    """XLA's planned scratch memory (the CPU's buffer assignment) of a function with a large intermediate falls
    with the group: the groups run one after the other, each group's intermediates freed before the next."""
    def f(x):
        big = jnp.outer(x, x)[None] * jnp.arange(1, 9.0)[:, None, None]  # (8, 256, 256) an episode
        return jnp.sum(jnp.sin(big), axis=(1, 2))

    x = jax.ShapeDtypeStruct((16, 256), jnp.float32)

    def temp(group):
        return jax.jit(loop.grouped_vmap(f, group)).lower(x).compile().memory_analysis().temp_size_in_bytes

    per_episode = 8 * 256 * 256 * 4
    whole, by4 = temp(None), temp(4)
    assert whole >= 8 * per_episode  # the batch's intermediates held at once (XLA fuses part of them away)
    assert by4 <= whole / 3 and by4 < 5 * per_episode  # about one group of 4 episodes


def test_grouped_vmap_and_loop_config_refuse_a_bad_group():
    f, (a, b) = _grouped_case()
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match="group: allowed None or an integer >= 1"):
            loop.grouped_vmap(f, bad)
        with pytest.raises(ValueError, match="LoopConfig.controller_group: allowed None or an integer >= 1"):
            loop.LoopConfig(controller_group=bad)
    with pytest.raises(ValueError, match="in_axes: allowed 0 or None per argument"):
        loop.grouped_vmap(f, 2, in_axes=(0, 1, None))(a, b, True)


def test_trace_once_runs_the_python_once_and_gives_the_same_outputs():
    """loop.trace_once inside a jit, with an enclosing tracer closed over: f's Python runs once; the replayed jaxpr
    gives f's outputs (NumPy reference), and its output shapes make the other branch's zeros."""
    calls = []

    def outer(x, y, flag):
        def f(a):
            calls.append(1)
            return {"s": jnp.sin(a) * y, "m": jnp.max(a, axis=-1)}  # y: the enclosing jit's tracer

        g, shapes = loop.trace_once(f, x)
        zeros = lambda: jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)  # noqa: E731
        return jax.lax.cond(flag, lambda: g(x), zeros)

    x = np.linspace(-1.0, 2.0, 12, dtype=np.float32).reshape(3, 4)
    y = np.float32(1.5)
    run = jax.jit(outer)
    out = run(x, y, True)
    assert len(calls) == 1  # traced once: the cond's branch replays the jaxpr
    np.testing.assert_allclose(np.asarray(out["s"]), np.sin(x) * y, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(out["m"]), x.max(axis=-1))
    off = run(x, y, False)
    assert np.all(np.asarray(off["s"]) == 0) and np.all(np.asarray(off["m"]) == 0) and off["m"].shape == (3,)


def test_program_key_joins_the_arrangements_of_one_model():
    """Table III's neat and cluttered cells of a bin share a program key (their objects lie neatly at full size);
    where neat shrinks the objects (11 in the small bin) the arrangements keep their own."""
    from dbpf_jax import experiments, scene

    for b in ("small", "middle", "large"):
        keys = {loop.program_key(Cell(b, 5, a, m, s)) for a in ("neat", "cluttered")
                for m, s in (("constant", 0.06), ("varying", (0.06, 0.1)))}
        assert len(keys) == 1, keys
    table3 = experiments.load_config(experiments.builtin_configs()["table3"])
    assert len({loop.program_key(c) for c in table3.cells}) == 3
    # the sweep's MJX groups: the three programs, or, with the arrangements apart, a scene each (six)
    for share, n in ((True, 3), (False, 6)):
        run = loop.make_batch_runner(table3, backend="mjx", share_arrangements=share)[0]
        assert len({run.group(c, "dbpf") for c in table3.cells}) == n and run.arrangements_apart == (not share)
    shrunk = scene.Scenario(bin="small", n_objects=11, arrangement="neat")
    assert not scene.neat_keeps_sizes(shrunk)
    assert loop.program_key(Cell("small", 11, "neat", "constant", 0.06)) != \
        loop.program_key(Cell("small", 11, "cluttered", "constant", 0.06))
