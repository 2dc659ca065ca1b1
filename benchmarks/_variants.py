"""Candidate forms of the controller's kernels, to time against the committed program on a GPU in one call.

A variant replaces one function of dbpf_jax by another that computes the same values in a different shape of
program (the GPU's fusion, not the arithmetic, is what changes; the floats are the same or, where the compiler
contracts multiply-adds differently, within the last bit or two), so a benchmark can compile and time it beside
the committed program without a second copy of the tree on the device:

    python benchmarks/controller_cost.py --variant NAME --time 20 --out DIR
    python benchmarks/closed_loop.py --full --mjx-impl warp --variant NAME --out DIR

`apply(name)` must run before the controller is traced (the callers look the functions up on their module at
trace time). The variant that wins on the GPU moves into dbpf_jax and leaves this file; one that loses is removed
with a line in benchmarks/README.md; a test beside each checks its floats against the library's.

No candidate is pending: the 2026-12-23 20:25 H100 call moved self_chain (collision.self_distance_xyz) and
fk_unrolled (costs.link_frames) into dbpf_jax and removed env_chain and axes_einsum (benchmarks/README.md, "The self
distance as one chain and the joint chain unrolled"). `rows_scan` is the program before that move, so that the
closed loop's A/B of it (`LOOP_VARIANTS="base rows_scan" gpu_runs.sh warp loopvar`) runs from this tree; `rows`
and `scan` are its two halves.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dbpf_jax import collision, costs
from dbpf_jax.robot import Panda


def self_distance_rows(panda: Panda, x: jax.Array, y: jax.Array, z: jax.Array) -> jax.Array:
    """collision.self_distance_xyz as it was before the chain: each row of a link-pair block (sphere a of link A
    against link B's spheres) reduced with a `min`, then a running minimum over the rows. The same floats."""
    r = np.asarray(panda.sphere_radius)
    out = None
    for sa, sb in collision.pair_blocks(panda):
        for a in range(sa.start, sa.stop):
            dx, dy, dz = x[a][None] - x[sb], y[a][None] - y[sb], z[a][None] - z[sb]  # (m_b, ...)
            rr = (r[a] + r[sb]).reshape((-1,) + (1,) * (x.ndim - 1))
            d = jnp.min(jnp.sqrt(dx * dx + dy * dy + dz * dz) - rr, axis=0)
            out = d if out is None else jnp.minimum(out, d)
    return out


def link_frames_scan(panda: Panda, qf: jax.Array, R0: jax.Array, p0: jax.Array):
    """costs.link_frames as it was before the unrolled chain: a `lax.scan` over the joints, the link frame as its
    carry, each joint's transform and axis sliced from the stacked model (within the last bit or two of the
    unrolled chain's frames on the CPU, where FMA contraction differs; bit for bit in the GPU's commands)."""
    dtype = qf.dtype

    def joint(carry, xs):
        R, p = carry
        Tj, u, c, s = xs  # (4, 4), (3,), (N,), (N,)
        p = costs._apply(R, Tj[:3, 3]) + p
        RA = costs._rotate(R, Tj[:3, :3])
        v = 1.0 - c
        Rj = [[c + u[0] * u[0] * v, u[0] * u[1] * v - u[2] * s, u[0] * u[2] * v + u[1] * s],
              [u[1] * u[0] * v + u[2] * s, c + u[1] * u[1] * v, u[1] * u[2] * v - u[0] * s],
              [u[2] * u[0] * v - u[1] * s, u[2] * u[1] * v + u[0] * s, c + u[2] * u[2] * v]]
        R = jnp.stack([sum(RA[:, k, :] * Rj[k][b] for k in range(3)) for b in range(3)], axis=1)
        return (R, p), (R, p)

    xs = (panda.T_parent_joint[:7].astype(dtype), panda.axis.astype(dtype), jnp.cos(qf), jnp.sin(qf))
    return jax.lax.scan(joint, (R0, p0), xs)


def _rows() -> None:
    collision.self_distance_xyz = self_distance_rows


def _scan() -> None:
    costs.link_frames = link_frames_scan


# rows and scan apart, so that each half of the move is timed alone where the whole of it is not a win (one episode)
VARIANTS = {"base": lambda: None, "rows": _rows, "scan": _scan, "rows_scan": lambda: (_rows(), _scan())}


def apply(name: str) -> None:
    """Install variant `name`: one of VARIANTS ("base" is the committed program), or several joined by "+".

    One variant a process: "base" installs nothing, so it does not undo an earlier variant."""
    parts = name.split("+")
    if any(p not in VARIANTS for p in parts):
        raise ValueError(f"variant: allowed {sorted(VARIANTS)} or several joined by '+'; got {name!r}")
    for p in parts:
        VARIANTS[p]()
