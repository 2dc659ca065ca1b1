"""The controller's small symmetric positive-definite solves, by a Cholesky factorisation unrolled while tracing.

Three solves run in every controller step: the damped pseudo-inverse's (J J^T + damping I)^-1 (6 x 6,
controller.task_noise_map), the Kalman gain's S^-1 (3 x 3, predict._fuse, S = H P H^T + R) and the gate's
S_xy^-1 (2 x 2, predict's normalised innovation, + sigma_pos^2 I): each matrix is a positive semi-definite one plus
a positive diagonal, so positive definite. For n <= 6 the factorisation, forward and back substitution are a few
dozen scalar multiply-adds and n square roots, elementwise ops XLA fuses with their neighbours: no custom call.

jnp.linalg's LU (the form before 2026-12-25) is on a GPU a cuSOLVER getrf call with its triangular solves and pivot
permutation outside XLA's fused kernels and command buffers: at one episode on an H100 they were 42 of the step's
235 kernel executions, with the command buffers between them launched apart. On one H100 (2026-12-25, alternating
processes, two each) this form cut one episode's MPPI step at K = 500 from p50 1.30 / 1.28 ms to 1.02 / 1.04 ms
and the traced step from 235 to 185 kernels (benchmarks/README.md, "The controller's solves unrolled"). The
values agree with LU to float32 rounding, not bit for bit (another order of operations). For a matrix that is not
positive definite they give NaN (a negative pivot, NaN input) or inf (a zero pivot), as LU gives NaN or inf for a
singular or NaN one.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def cholesky(A: jax.Array) -> list[list[jax.Array | None]]:
    """Lower Cholesky factor of a symmetric positive-definite A (n, n), as n x n scalars (None above the diagonal),
    L L^T = A, from A's lower triangle."""
    n = A.shape[-1]
    L: list[list[jax.Array | None]] = [[None] * n for _ in range(n)]
    for j in range(n):
        d = jnp.sqrt(A[j, j] - sum((L[j][k] * L[j][k] for k in range(j)), jnp.zeros((), A.dtype)))
        L[j][j] = d
        for i in range(j + 1, n):
            L[i][j] = (A[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), jnp.zeros((), A.dtype))) / d
    return L


def solve(A: jax.Array, B: jax.Array) -> jax.Array:
    """A^-1 B for a symmetric positive-definite A (n, n) and B (n,) or (n, m): Cholesky, then forward and back
    substitution, unrolled. Only A's lower triangle is read (a non-symmetric A is taken as the symmetric matrix of
    its lower triangle), and gradients reach only that triangle; the controller's matrices are symmetric and nothing
    differentiates through them."""
    if A.ndim != 2 or A.shape[0] != A.shape[1] or B.ndim not in (1, 2) or B.shape[0] != A.shape[0]:
        raise ValueError(f"linalg.solve: A must be (n, n) and B (n,) or (n, m); got {A.shape}, {B.shape}")
    n = A.shape[0]
    L = cholesky(A)
    rows = [B[i] for i in range(n)]
    y: list[jax.Array] = []
    for i in range(n):  # L y = B
        y.append((rows[i] - sum((L[i][k] * y[k] for k in range(i)), jnp.zeros_like(rows[i]))) / L[i][i])
    x: list[jax.Array | None] = [None] * n
    for i in reversed(range(n)):  # L^T x = y
        x[i] = (y[i] - sum((L[k][i] * x[k] for k in range(i + 1, n)), jnp.zeros_like(y[i]))) / L[i][i]
    return jnp.stack(x)


def inv(A: jax.Array) -> jax.Array:
    """A^-1 of a symmetric positive-definite A (n, n) (solve of the identity)."""
    return solve(A, jnp.eye(A.shape[-1], dtype=A.dtype))
