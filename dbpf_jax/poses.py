"""Suction poses and the pose distance of the paper (Eq. 8), shared by selection and the planner.

A suction pose is a tool pose T_world_tool (4, 4) whose z axis is the approach direction: it points into the
object, opposite to the outward surface normal. Rotation about that axis is free for a suction cup; the
canonical choice below keeps the tool's x axis as close as possible to a reference direction.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp


@flax.struct.dataclass
class Candidates:
    """A fixed-size set of suction candidates (N of them), as perception produces it.

    position: (N, 3) world points on the object surface.
    normal: (N, 3) unit outward surface normals (toward the camera); the tool approaches along -normal.
    score: (N,) suction score U(s) = seal * wrench in [0, 1].
    valid: (N,) bool; invalid rows are padding and must never be chosen.
    """

    position: jax.Array
    normal: jax.Array
    score: jax.Array
    valid: jax.Array


def suction_pose(position: jax.Array, normal: jax.Array, x_ref: jax.Array | None = None) -> jax.Array:
    """Tool pose (4, 4) that touches `position` (3,) with the cup, approaching along -`normal` (3,).

    The tool x axis is `x_ref` (3,) projected onto the plane normal to the approach axis (world +x if None or
    parallel to the axis).
    """
    z = -normal / jnp.maximum(jnp.linalg.norm(normal), 1e-9)
    if x_ref is None:
        x_ref = jnp.array([1.0, 0.0, 0.0])
    x = x_ref - jnp.dot(x_ref, z) * z
    alt = jnp.array([0.0, 1.0, 0.0]) - z[1] * z
    x = jnp.where(jnp.linalg.norm(x) < 1e-3, alt, x)
    x = x / jnp.maximum(jnp.linalg.norm(x), 1e-9)
    y = jnp.cross(z, x)
    T = jnp.eye(4)
    T = T.at[:3, 0].set(x).at[:3, 1].set(y).at[:3, 2].set(z).at[:3, 3].set(position)
    return T


def pose_distance(T_a: jax.Array, T_b: jax.Array, alpha_rot: float | jax.Array = 1.0,
                  alpha_pos: float | jax.Array = 1.0) -> jax.Array:
    """Eq. 8: pd(p_a, p_b) = ||alpha_1 (I - R_b^T R_a)||_2 + ||alpha_2 R_b^T (d_a - d_b)||_2.

    The matrix norm is the Frobenius norm. T_a, T_b: (..., 4, 4). Returns (...).
    """
    R_a, R_b = T_a[..., :3, :3], T_b[..., :3, :3]
    d_a, d_b = T_a[..., :3, 3], T_b[..., :3, 3]
    R = jnp.einsum("...ji,...jk->...ik", R_b, R_a)
    rot = jnp.linalg.norm((jnp.eye(3) - R).reshape(R.shape[:-2] + (9,)), axis=-1)
    pos = jnp.linalg.norm(jnp.einsum("...ji,...j->...i", R_b, d_a - d_b), axis=-1)
    return alpha_rot * rot + alpha_pos * pos
