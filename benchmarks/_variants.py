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

None is pending: the 2026-12-23 20:25 H100 call moved self_chain (collision.self_distance_xyz) and fk_unrolled
(costs.link_frames) into dbpf_jax and removed env_chain and axes_einsum (benchmarks/README.md, "The self distance
as one chain and the joint chain unrolled").
"""
from __future__ import annotations

VARIANTS = {"base": lambda: None}


def apply(name: str) -> None:
    """Install variant `name`: one of VARIANTS ("base" is the committed program), or several joined by "+".

    One variant a process: "base" installs nothing, so it does not undo an earlier variant."""
    parts = name.split("+")
    if any(p not in VARIANTS for p in parts):
        raise ValueError(f"variant: allowed {sorted(VARIANTS)} or several joined by '+'; got {name!r}")
    for p in parts:
        VARIANTS[p]()
