"""dbpf_jax.linalg's unrolled Cholesky solves against NumPy's float64 solve and jnp.linalg's LU (the form before),
and what they changed in the controller's GPU program (cross-platform lowering, no GPU needed)."""
import re
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dbpf_jax import linalg


def _spd(rng, n, damping=1e-3):
    M = rng.normal(size=(n, n))
    return (M @ M.T + damping * np.eye(n)).astype(np.float32)


@pytest.mark.parametrize("n", [2, 3, 6])
def test_solve_and_inv_match_numpy(n):
    rng = np.random.default_rng(n)
    A, B, b = _spd(rng, n), rng.normal(size=(n, 4)).astype(np.float32), rng.normal(size=n).astype(np.float32)
    ref = np.linalg.solve(A.astype(np.float64), B.astype(np.float64))
    scale = np.abs(ref).max() * np.linalg.cond(A.astype(np.float64))
    for got in (jax.jit(linalg.solve)(A, B), linalg.solve(jnp.asarray(A), jnp.asarray(B))):
        err = np.abs(np.asarray(got, np.float64) - ref).max()
        assert err <= 1e-6 * scale, (err, scale)
        # as close as jnp.linalg's LU is
        assert err <= 4 * np.abs(np.asarray(jnp.linalg.solve(A, B), np.float64) - ref).max() + 1e-7 * scale
    np.testing.assert_allclose(linalg.solve(A, b), np.linalg.solve(A.astype(np.float64), b), rtol=0,
                               atol=1e-6 * np.abs(np.linalg.solve(A, b)).max() * np.linalg.cond(A))
    np.testing.assert_allclose(np.asarray(linalg.inv(A)) @ A, np.eye(n), atol=1e-5 * np.linalg.cond(A))
    batch = np.stack([_spd(rng, n) for _ in range(5)])  # vmapped, as in a batch of episodes
    got = jax.vmap(linalg.inv)(batch)
    cond = max(np.linalg.cond(a) for a in batch)
    np.testing.assert_allclose(np.einsum("bij,bjk->bik", np.asarray(got), batch),
                               np.broadcast_to(np.eye(n), batch.shape), atol=1e-5 * cond)


def test_solve_gives_nan_for_bad_input_and_names_bad_shapes():
    A = np.eye(3, dtype=np.float32)
    A[1, 1] = -1.0  # not positive definite
    assert np.isnan(np.asarray(linalg.solve(A, np.ones(3, np.float32)))).any()
    assert np.isnan(np.asarray(linalg.inv(np.full((2, 2), np.nan, np.float32)))).all()
    with pytest.raises(ValueError, match=r"linalg.solve: A must be \(n, n\) and B \(n,\) or \(n, m\); got"):
        linalg.solve(np.eye(3, dtype=np.float32), np.ones(2, np.float32))


def test_controller_gpu_program_has_no_solver_call(monkeypatch):
    """The controller step lowered for CUDA (jax.export, on this CPU): with jnp.linalg's LU in dbpf_jax.linalg's
    place it calls cuSOLVER's getrf and XLA's triangular solves; the committed program has no custom call and no
    triangular solve left, and its commands agree with the LU form's to float32 rounding."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import mppi as mppi_bench

    from dbpf_jax import controller as C
    from dbpf_jax import robot

    panda = robot.load_panda()
    q = np.asarray(robot.Q_HOME, np.float32)
    obs = C.make_observation(q, np.zeros(7, np.float32), mppi_bench.target_pose(panda, q, 0.0), v_bin=(0.0, 0.1, 0.0),
                             bin_pose=(0.5, 0.05, 0.0), weights=mppi_bench.weights())

    def lowered_and_command():
        init, step = mppi_bench.make(panda, 32, 8)  # small K and H: the solves do not depend on them
        s = init(q, jax.random.PRNGKey(0))
        txt = jax.export.export(jax.jit(step), platforms=["cuda"])(s, obs).mlir_module()
        return txt, jax.jit(step)(s, obs)[1]

    txt, cmd = lowered_and_command()
    assert not re.search(r"custom_call @", txt) and "triangular_solve" not in txt
    monkeypatch.setattr(linalg, "solve", jnp.linalg.solve)  # the LU form, restored after the test
    monkeypatch.setattr(linalg, "inv", jnp.linalg.inv)
    lu_txt, lu_cmd = lowered_and_command()
    assert re.search(r"custom_call @cusolver_getrf", lu_txt) and "triangular_solve" in lu_txt
    np.testing.assert_allclose(np.asarray(cmd.qd), np.asarray(lu_cmd.qd), rtol=0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(cmd.q), np.asarray(lu_cmd.q), rtol=0, atol=1e-6)
