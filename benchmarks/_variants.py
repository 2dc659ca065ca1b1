"""Candidate forms of the controller's kernels, to time against the committed program on a GPU in one call.

A variant replaces one function of dbpf_jax by another that computes the same values in a different shape of
program (the GPU's fusion, not the arithmetic, is what changes; the floats are the same or, where the compiler
contracts multiply-adds differently, within the last bit or two), so a benchmark can compile and time it beside
the committed program without a second copy of the tree on the device:

    python benchmarks/controller_cost.py --variant self_chain --time 20 --out DIR
    python benchmarks/closed_loop.py --full --mjx-impl warp --variant self_chain --out DIR

`apply(name)` must run before the controller is traced (the callers look the functions up on their module at
trace time). The variant that wins on the GPU moves into dbpf_jax and leaves this file; one that loses is removed
with a line in benchmarks/README.md. tests/test_variants.py checks each variant's floats against the library's.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dbpf_jax import collision, costs
from dbpf_jax.robot import Panda


def self_distance_chain(panda: Panda, x: jax.Array, y: jax.Array, z: jax.Array) -> jax.Array:
    """collision.self_distance_xyz as one elementwise chain: a running minimum over the 384 sphere pairs one pair at
    a time, no reduction over a block of spheres.

    The committed form (each row of a link-pair block reduced over link B's spheres) compiles on the GPU to six
    fusions (controller_step_hlo_h200_gather.txt.gz: four multi-output reductions of 8 rows, input_reduce_fusion.13-16;
    a 20-row minimum, loop_minimum_fusion.1; the last 12 rows inside the horizon's cost reduce, loop_reduce_fusion.8),
    each reading the wrist links' 24 sphere centres again from the centres'
    arrays (3 x f32[500, 30, 500, 52] at 500 episodes, 1.56 GB a coordinate, the spheres minor), after another
    fusion has copied the 64 rows' centres out to arrays of their own. A chain of `minimum`s is a loop fusion XLA
    may take whole, reading each centre once. The minimum is exact, so the floats are the same (up to the sign of a
    zero distance).
    """
    r = np.asarray(panda.sphere_radius)
    out = None
    for sa, sb in collision.pair_blocks(panda):
        for a in range(sa.start, sa.stop):
            for b in range(sb.start, sb.stop):
                dx, dy, dz = x[a] - x[b], y[a] - y[b], z[a] - z[b]
                d = jnp.sqrt(dx * dx + dy * dy + dz * dz) - (r[a] + r[b])
                out = d if out is None else jnp.minimum(out, d)
    return out


def _self_chain() -> None:
    collision.self_distance_xyz = self_distance_chain


def _lincomb(terms):
    """A left-to-right sum of value * factor over (value, factor) terms, None if none is left: a factor None or a
    known 0 leaves its term out, a known 1 or -1 gives the value or its negation, any other factor (known or traced)
    multiplies (the same floats as the products, up to the sign of a zero)."""
    out = []
    for v, k in terms:
        known = isinstance(k, (float, np.floating))
        if k is None or (known and k == 0.0):
            continue
        out.append(v if known and k == 1.0 else -v if known and k == -1.0 else v * k)
    return sum(out[1:], out[0]) if out else None


def _rodrigues(u: np.ndarray, c: jax.Array, s: jax.Array):
    """R_j = c I + s [u]x + (1 - c) u u^T for a known axis u, as a 3 x 3 nested list with None for a known zero entry:
    the original's products u_a u_b v and u_k s, a zero one left out and a one taken as v or s itself."""
    v = 1.0 - c

    def scaled(k, x):  # k x for known k
        return None if k == 0.0 else x if k == 1.0 else k * x

    def off(a, b, k, sign):  # u_a u_b v + sign u_k s (a != b)
        first, second = scaled(u[a] * u[b], v), scaled(u[k], s)
        if second is None:
            return first
        if first is None:
            return second if sign > 0 else -second
        return first + second if sign > 0 else first - second

    def diag(a):  # c + u_a u_a v
        uv = scaled(u[a] * u[a], v)
        return c if uv is None else c + uv

    return [[diag(0), off(0, 1, 2, -1), off(0, 2, 1, 1)],
            [off(1, 0, 2, 1), diag(1), off(1, 2, 0, -1)],
            [off(2, 0, 1, -1), off(2, 1, 0, 1), diag(2)]]


def link_frames_unrolled(panda: Panda, qf: jax.Array, R0: jax.Array, p0: jax.Array):
    """costs.link_frames as an unrolled chain with the joints' fixed transforms and axes folded in while tracing.

    The committed scan runs on the GPU as a while loop whose every joint reads and copies its carry, slices the
    joint's transform out of a stacked constant (so none of its zeros is known to XLA) and writes its frame into
    the stacked outputs (input_concatenate_fusion.4, a copy and two dynamic-update-slices a joint; 5.2 ms of the
    H100's 54 ms controller step on 2026-12-23 12:12, and 1.2 ms more to transpose the stacked frames). Unrolled,
    the Panda's joint rotations (signed permutations but for 6e-17 terms) and axes (all z) drop their zero terms,
    and the whole chain is one fusion that writes the seven stacked frames once, behind an optimization barrier so
    that their consumers (sphere centres, tool frame, joint axes) read them rather than recompute the chain. The
    same products in the same order with the zero terms left out, but not the same floats: the compiler contracts
    a multiply and an add into one rounding (FMA) where the chain's shape lets it, so frames differ from the scan's
    in the last bit or two (1.2e-7 at most on the CPU; the controller's commands by 7e-8 at batch 16).
    """
    dtype = qf.dtype
    T = collision.concrete(panda.T_parent_joint)
    u_all = collision.concrete(panda.axis)
    if T is None or u_all is None:
        raise ValueError("panda: allowed a concrete model (T_parent_joint and axis known while tracing)")
    T, u_all = T.astype(dtype), u_all.astype(dtype)
    cq, sq = jnp.cos(qf), jnp.sin(qf)
    R = [[R0[a, b] for b in range(3)] for a in range(3)]
    p = [p0[a] for a in range(3)]
    Rs, ps = [], []
    for j in range(7):
        M, t = T[j, :3, :3], T[j, :3, 3]
        moved = [_lincomb([(R[a][k], t[k]) for k in range(3)]) for a in range(3)]
        p = [p[a] if moved[a] is None else moved[a] + p[a] for a in range(3)]
        RA = [[_lincomb([(R[a][k], M[k, b]) for k in range(3)]) for b in range(3)] for a in range(3)]
        Rj = _rodrigues(u_all[j], cq[j], sq[j])
        R = [[_lincomb([(RA[a][k], Rj[k][b]) for k in range(3)]) for b in range(3)] for a in range(3)]
        Rs.append(jnp.stack([jnp.stack(row) for row in R]))
        ps.append(jnp.stack(p))
    Rs, ps = jax.lax.optimization_barrier((jnp.stack(Rs), jnp.stack(ps)))
    return (Rs[6], ps[6]), (Rs, ps)


def _fk_unrolled() -> None:
    costs.link_frames = link_frames_unrolled


def env_terms_chain(static, bin_cuboids, bin_z, pose_h, x, y, z, r, t, w):
    """costs.env_terms one sphere at a time: the hinge sum and the two minimums over the 52 spheres as chains of
    (H, K) operations, no (S, H, K) array of distances.

    The committed form evaluates the bin's SDF with the spheres as an array axis: on the GPU one fusion
    (loop_add_slice_fusion.1, controller_step_hlo_h200_gather.txt.gz) that writes the distances to the bin and the
    three centre arrays, 6.24 GB at 500 episodes, for the reductions and the self-collision to read back. As
    chains ending in (H, K), with `self_chain` beside it, every per-sphere value can stay inside one kernel that
    reads only the link frames. The minimums are exact; the hinge sum adds the spheres left to right, which a GPU
    reduction does not, so the cost is within rounding of the committed one, not bit for bit. The braking margin
    (env_brake) needs each sphere's rate along the horizon and keeps the committed form.
    """
    if w.env_brake is not None:
        return _env_terms_committed(static, bin_cuboids, bin_z, pose_h, x, y, z, r, t, w)
    f = d_static = d_dynamic = None
    for s in range(x.shape[0]):
        ds = collision.scene_sdf_xyz(static, x[s], y[s], z[s]) - r[s]
        dd = collision.bin_sdf_xyz(bin_cuboids, pose_h, bin_z, x[s], y[s], z[s]) - r[s]
        term = w.phi_static * jax.nn.relu(w.eps_env - ds) + w.phi_dynamic * jax.nn.relu(w.eps_env - dd)
        f = term if f is None else f + term
        d_static = ds if d_static is None else jnp.minimum(d_static, ds)
        d_dynamic = dd if d_dynamic is None else jnp.minimum(d_dynamic, dd)
    return w.env * f, d_static, d_dynamic


_env_terms_committed = costs.env_terms


def _env_chain() -> None:
    costs.env_terms = env_terms_chain


def joint_axes_einsum(R: jax.Array, u: jax.Array) -> jax.Array:
    """costs.joint_axes as it was before d2d0a6a, a batched product (a GEMM kernel of its own on the GPU,
    gemm_fusion_dot.107): the committed form's own A/B on the GPU. The same floats on the CPU; on a GPU the
    product may run in TF32 (XLA's default float32 matmul precision there), the columns do not."""
    return jnp.einsum("jabn,jb->jan", R, u)


def _axes_einsum() -> None:
    costs.joint_axes = joint_axes_einsum


VARIANTS = {"base": lambda: None, "self_chain": _self_chain, "fk_unrolled": _fk_unrolled,
            "axes_einsum": _axes_einsum, "env_chain": _env_chain}


def apply(name: str) -> None:
    """Install variant `name`: one of VARIANTS ("base" is the committed program), or several joined by "+".

    One variant a process: "base" installs nothing, so it does not undo an earlier variant."""
    parts = name.split("+")
    if any(p not in VARIANTS for p in parts):
        raise ValueError(f"variant: allowed {sorted(VARIANTS)} or several joined by '+'; got {name!r}")
    for p in parts:
        VARIANTS[p]()
