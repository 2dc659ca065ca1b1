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

No candidate is pending. The last, `spd_unrolled` (the controller's three small SPD solves by an unrolled Cholesky
instead of cuSOLVER's LU), won on one H100 on 2026-12-25 (one episode's MPPI step at K = 500 p50 1.30 / 1.28 ms
against 1.02 / 1.04 ms, alternating processes) and is dbpf_jax.linalg's form since.

Since 2026-12-23 23:15 the library picks its form by platform (collision.self_distance_xyz: the rows on the CPU, the chain elsewhere; costs.link_frames: the scan on the CPU, the unrolled chain elsewhere), and
the variants force one form on every platform: `rows_scan` is the program before the 2026-12-23 20:25 move (the GPU
A/B of the closed loop, `LOOP_VARIANTS="base rows_scan" gpu_runs.sh warp loopvar`, and of one episode's MPPI step,
`MPPI_VARIANTS="base rows_scan" gpu_runs.sh mppi`), `rows` and `scan` its halves; `chain+unrolled` is the GPU's
program on the CPU. Since 559cd01 (2026-12-24) the contact check's link reductions too (sim._links_to_boxes: one
reduction a link on the CPU, a scan over chunks of the points elsewhere): `links_fused` is the GPU's program before,
`links_chunks` the GPU's form on the CPU.
"""
from __future__ import annotations

from dbpf_jax import collision, costs, sim


def _install(module, name: str, form):
    """A variant that puts `form` in place of module.name."""
    return lambda: setattr(module, name, form)


VARIANTS = {
    "base": lambda: None,
    "rows": _install(collision, "self_distance_xyz", collision.self_distance_rows),
    "scan": _install(costs, "link_frames", costs.link_frames_scan),
    "chain": _install(collision, "self_distance_xyz", collision.self_distance_chain),
    "unrolled": _install(costs, "link_frames", costs.link_frames_unrolled),
}
VARIANTS["rows_scan"] = lambda: (VARIANTS["rows"](), VARIANTS["scan"]())
# the contact check's link-to-box reductions in one form (benchmarks/compile_probe.py): the CPU's, the GPU's
VARIANTS["links_fused"] = _install(sim, "_links_to_boxes", sim._links_to_boxes_fused)
VARIANTS["links_chunks"] = _install(sim, "_links_to_boxes", sim._links_to_boxes_chunks)


def apply(name: str) -> None:
    """Install variant `name`: one of VARIANTS ("base" is the committed program), or several joined by "+".

    One variant a process: "base" installs nothing, so it does not undo an earlier variant."""
    parts = name.split("+")
    if any(p not in VARIANTS for p in parts):
        raise ValueError(f"variant: allowed {sorted(VARIANTS)} or several joined by '+'; got {name!r}")
    for p in parts:
        VARIANTS[p]()
