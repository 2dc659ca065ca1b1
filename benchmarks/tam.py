"""Exact TAM (batched IK, Eq. 1-3) vs TAMN for 1,024 candidate poses: one episode and a batch of episodes.

    python benchmarks/tam.py --out out/bench            # CPU scale: 1 and 4 episodes
    python benchmarks/tam.py --full --out out/bench     # GPU scale: 1 and 256 episodes

Compile time is reported apart from run time; every timing blocks on the outputs. Also times the whole
selection (Eq. 4) with each scorer.

--latency N: one episode's 1,024-pose call, N timed calls each of TAMN as shipped (``make_tamn_scorer``'s folded
first layer), TAMN in its plain form (``fold_input=False``: transform, encode, the network), exact TAM (N / 20) and a
call with no work on the same input (``T[..., 0, 0]``: what a dispatch and its wait cost), in alternating rounds
(--rounds), with p50, p99, min and the dispatch's p50; each with the instructions of its compiled entry computation
(roughly its kernel launches on a GPU). And each scorer chained 16 times (exact TAM twice) in one program: a call's
cost inside a program, as in the controller's tick, without the dispatch and the wait. And the whole selection
(Eq. 4) with each scorer. On a GPU also TAMN compiled with XLA's options for cuBLASLt matmuls in place of Triton's
(bias and GELU then in the matmul's epilogue).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path


def timed(f, *args, repeats: int):
    """(compile_s, median run s) of f(*args) (benchmarks/_timing.py)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _timing import timed as _timed

    return _timed(f, *args, reps=repeats)[:2]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("out/bench"), help="folder for tam.json")
    ap.add_argument("--full", action="store_true", help="GPU scale (256 episodes)")
    ap.add_argument("--candidates", type=int, default=1024)
    ap.add_argument("--weights", type=Path, default=None, help="folder with tamn.msgpack (default: shipped)")
    ap.add_argument("--latency", type=int, default=0, metavar="N",
                    help="also time one episode's call N times a round for each form (0: not)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds of --latency")
    args = ap.parse_args(argv)
    if args.latency < 0 or args.rounds < 1:
        ap.error(f"--latency must be >= 0 and --rounds >= 1, got {args.latency} and {args.rounds}")

    import jax

    from dbpf_jax import tam, tamn
    from dbpf_jax.robot import load_panda

    panda = load_panda()
    model = tamn.load_tamn(args.weights)
    exact, net = tam.make_exact_scorer(panda), tamn.make_tamn_scorer(model)
    n = args.candidates
    batches = (1, 256) if args.full else (1, 4)
    device = jax.devices()[0].device_kind
    rows = []
    for E in batches:
        T = tamn.sample_poses(jax.random.PRNGKey(E), E * n, model.workspace).reshape(E, n, 4, 4)
        for name, scorer in (("TAMN", net), ("exact TAM", exact)):
            f = jax.jit(jax.vmap(scorer))
            rep = 1 if name == "exact TAM" and not args.full else 3 if name == "exact TAM" else 20
            c, r = timed(f, T, repeats=rep)
            rows.append({"what": "scores", "scorer": name, "episodes": E, "candidates": n, "compile_s": c,
                         "run_s": r, "poses_per_s": E * n / r})
            print(rows[-1], flush=True)
        # the whole selection (Eq. 4) per episode, with each scorer
        for name, scorer in (("TAMN", net), ("exact TAM", exact)):
            if name == "exact TAM" and E > 1 and not args.full:
                continue  # the exact scores above already take most of a minute here
            c, r = timed(jax.jit(jax.vmap(selection(scorer))), T, repeats=1 if name == "exact TAM" else 20)
            rows.append({"what": "select (Eq. 4)", "scorer": name, "episodes": E, "candidates": n,
                         "compile_s": c, "run_s": r})
            print(rows[-1], flush=True)
    latency = one_episode_latency(panda, model, n, args.latency, args.rounds) if args.latency else None
    speedup = {}
    for what in ("scores", "select (Eq. 4)"):
        for E in batches:
            a = [r for r in rows if r["what"] == what and r["scorer"] == "exact TAM" and r["episodes"] == E]
            b = [r for r in rows if r["what"] == what and r["scorer"] == "TAMN" and r["episodes"] == E]
            if a and b:
                speedup[f"{what}, {E} episodes"] = a[0]["run_s"] / b[0]["run_s"]
    result = {"device": device, "backend": jax.default_backend(), "rows": rows, "speedup_tamn_over_exact": speedup,
              "tam_config": tam.TamConfig().__dict__, "tamn": {"width": model.width, "depth": model.depth},
              "latency": latency}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "tam.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(speedup, indent=1))
    return 0


def entry_instructions(compiled) -> list[str]:
    """Instructions of a compiled program's entry computation that do work (not parameters, constants, bitcasts
    or tuples), each cut at its operands: on a GPU each is about one kernel launch or library call."""
    text = compiled.as_text()
    entry = text[text.index("ENTRY"):].split("\n}", 1)[0].splitlines()[1:]
    idle = (" parameter(", " constant(", " bitcast(", " tuple(", " get-tuple-element(")
    tags = re.compile(r'(kind=k\w+|custom_call_target="[^"]+"|"kind":"\w+")')
    return [" ".join([line.strip().split("(", 1)[0], *tags.findall(line)]) for line in entry
            if " = " in line and not any(k in line for k in idle)]


def chained(f, k: int):
    """k calls of scorer f in one program, each call's poses depending on the last call's scores (1e-12 times a
    score added to every entry, below float32's resolution for all but the zeros, so the scores are unchanged but
    XLA can neither merge the calls' matmuls nor run them at once): (its time - one call's) / (k - 1) is a call's
    cost inside a program, with the link's one elementwise add counted against the scorer."""
    def g(T):
        y = f(T)
        for _ in range(k - 1):
            y = f(T + 1e-12 * y[..., :1, None])
        return y

    return g


def selection(scorer):
    """The whole selection (Eq. 4) of one episode as a function of its candidate poses T (n, 4, 4), as main()'s
    rows time it: candidates at the poses' positions along their approach axes, the first pose the tool's."""
    import jax.numpy as jnp

    from dbpf_jax.poses import Candidates
    from dbpf_jax.select import SelectConfig, select_pose

    prm = SelectConfig().params()

    def g(T):
        n = T.shape[0]
        c = Candidates(position=T[:, :3, 3], normal=-T[:, :3, 2], score=jnp.full((n,), 0.5), valid=jnp.ones((n,), bool))
        return select_pose(prm, scorer, c, T[0], T[0], True, jnp.array([0.08, 0, 0]), 0.05).index

    return g


def one_episode_latency(panda, model, n: int, calls: int, rounds: int) -> dict:
    """One episode's call of each form, `calls` times a round, the forms in turn for `rounds` rounds, one compile
    each; every call blocked on its output, its dispatch (the call's return, before the block) timed as well.
    Also each scorer chained in one program (``chained``), for a call's cost inside a program such as the
    controller's tick, where the dispatch and the wait are paid once for the whole program."""
    import time

    import jax
    import numpy as np

    from dbpf_jax import tam, tamn

    T = tamn.sample_poses(jax.random.PRNGKey(1), n, model.workspace)
    scorers = {"TAMN": tamn.make_tamn_scorer(model), "TAMN (plain)": tamn.make_tamn_scorer(model, fold_input=False),
               "exact TAM": tam.make_exact_scorer(panda)}
    chain = {"TAMN": 16, "TAMN (plain)": 16, "exact TAM": 2}
    selections = {f"select: {k}": selection(f) for k, f in scorers.items()}  # the whole selection, Eq. 4
    options = {}  # a scorer's XLA options, for its forms' programs only (not the process's)
    if jax.default_backend() == "gpu":  # the matmuls as cuBLASLt calls with bias and GELU in their epilogues
        scorers["TAMN (cuBLASLt)"], chain["TAMN (cuBLASLt)"] = scorers["TAMN"], 16
        options["TAMN (cuBLASLt)"] = {"xla_gpu_enable_cublaslt": True, "xla_gpu_enable_triton_gemm": False}
    forms = dict(scorers, **{f"{k} x{chain[k]}": chained(f, chain[k]) for k, f in scorers.items()}, **selections)
    forms["no work"] = lambda T: T[..., 0, 0]
    jitted, out = {}, {}
    for name, f in forms.items():
        t0 = time.perf_counter()
        compiled = jax.jit(f).lower(T).compile(compiler_options=options.get(name.split(" x")[0]))
        jax.block_until_ready(compiled(T))
        jitted[name] = compiled
        ops = entry_instructions(compiled)
        out[name] = {"compile_s": time.perf_counter() - t0, "instructions": len(ops), "ms": [], "dispatch_ms": [],
                     "entry": ops if len(ops) <= 40 else ops[:40] + ["..."]}
    for _ in range(rounds):
        for name, f in jitted.items():
            k = max(calls // 20, 3) if "exact TAM" in name else calls  # ~10 ms a call on a GPU
            for _ in range(k):
                t0 = time.perf_counter()
                y = f(T)
                t1 = time.perf_counter()
                jax.block_until_ready(y)
                out[name]["ms"].append((time.perf_counter() - t0) * 1e3)
                out[name]["dispatch_ms"].append((t1 - t0) * 1e3)
    for name, r in out.items():
        ms = np.asarray(r["ms"])
        r.update(p50_ms=float(np.median(ms)), p99_ms=float(np.percentile(ms, 99)), min_ms=float(ms.min()),
                 dispatch_p50_ms=float(np.median(r["dispatch_ms"])), calls=len(ms))
        print(name, {k: v for k, v in r.items() if k not in ("ms", "dispatch_ms", "entry")}, flush=True)
    in_program = {k: (out[f"{k} x{chain[k]}"]["p50_ms"] - out[k]["p50_ms"]) / (chain[k] - 1) for k in chain}
    ex, ex_in = out["exact TAM"]["p50_ms"], in_program["exact TAM"]
    nets = [k for k in chain if k.startswith("TAMN")]
    speed = {k: ex / out[k]["p50_ms"] for k in nets}
    speed_in = {k: ex_in / in_program[k] for k in nets}
    print("a call's cost inside a program (ms):", in_program, flush=True)
    print("exact TAM / TAMN, a call's p50:", speed, "inside a program:", speed_in, flush=True)
    return {"candidates": n, "rounds": rounds, "forms": out, "chain": chain, "in_program_ms": in_program,
            "speedup_p50": speed, "speedup_in_program": speed_in}


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.exit(main())
