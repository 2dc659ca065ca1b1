"""Shared timing of the benchmark scripts: compile apart from run, blocking on the outputs."""

import time


def timed(f, *args, reps: int):
    """(compile_s, median_s, min_s) of f(*args): the first call (compile + run), then `reps` timed calls, each
    blocked on its outputs with jax.block_until_ready."""
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    compile_s = time.perf_counter() - t0
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t0)
    ts.sort()
    return compile_s, ts[len(ts) // 2], ts[0]
