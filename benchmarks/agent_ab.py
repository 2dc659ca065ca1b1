"""Paired A/B of controller settings: the same cell, method and seeds under each variant of the DBPF config.

    python benchmarks/agent_ab.py --variant base --variant perception.n_focus=16 --trials 100 --backend mjx

A variant is `base` (the defaults) or comma-separated `path=value` overrides of loop.LoopConfig.agent
(agent.DBPFConfig), e.g. `perception.n_focus=16,select.w_consistency=0.3`. Every variant runs the same seeds
(the sweep config's trial seeds for the cell and method), so outcomes pair trial by trial; the JSON has each
trial's outcome, each variant's success rate with its Wilson 95 % interval, and the discordant pairs against the
first variant with an exact two-sided McNemar p-value. On MJX, setup_s (scene build and the chunk program's
compile) is reported apart from run_s; on the CPU the controller compiles on its first tick, inside run_s.

`--against DB` pairs every variant with the same trials (same sweep, cell, method, trial and seed) of a sweep's
results database, e.g. a GPU run of an older commit, into `vs_db`; with `--merge` it pairs files already run:

    python benchmarks/agent_ab.py --merge new.json --against benchmarks/results/gpu/old.sqlite --out paired.json

`--pool` pools the paired trials of several files (of several cells), variant REF against NEW in each (indices,
default 0:1): picks, discordant pairs and McNemar p, and over the trials both picked the mean total times and an
exact sign test of which picked sooner, per file and pooled, as a Markdown table:

    python benchmarks/agent_ab.py --pool a.json b.json:0:2 [--out pooled.json]
"""
import argparse
import ast
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

import _track

from dbpf_jax.results import mcnemar_p, wilson


def apply_overrides(cfg, spec: str):
    """cfg (a frozen dataclass) with `a.b=value,...` overrides; values are parsed as Python literals."""
    if spec == "base":
        return cfg
    for item in spec.split(","):
        path, _, raw = item.partition("=")
        if not raw:
            raise ValueError(f"--variant: allowed 'base' or 'path=value,...'; got {item!r}")
        names = path.strip().split(".")
        try:
            value = ast.literal_eval(raw.strip())
        except (ValueError, SyntaxError):
            value = raw.strip()

        def put(obj, names):
            if not dataclasses.is_dataclass(obj) or names[0] not in {f.name for f in dataclasses.fields(obj)}:
                raise ValueError(f"--variant: {path!r} names no field of {type(obj).__name__}")
            if len(names) == 1:
                return dataclasses.replace(obj, **{names[0]: value})
            return dataclasses.replace(obj, **{names[0]: put(getattr(obj, names[0]), names[1:])})

        cfg = put(cfg, names)
    return cfg


def versus(ref: list[bool], ok: list[bool]) -> dict:
    """Discordant pairs of `ok` against the reference variant's outcomes `ref` and their exact McNemar p."""
    b = sum(x and not y for x, y in zip(ref, ok))
    c = sum(y and not x for x, y in zip(ref, ok))
    return dict(first_only=b, this_only=c, mcnemar_p=mcnemar_p(b, c))


def db_outcomes(db: str, cfg, cell, method: str, first: int, trials: int) -> dict:
    """The outcomes of trials first .. first + trials - 1 of `cell` and `method` in the sweep database `db` (sweep
    cfg.name), with the back end and device that ran them. Every trial must be there with the seed this config
    gives it (else they are not the same trials): SystemExit naming --against."""
    from dbpf_jax.results import ResultStore

    if not Path(db).is_file():
        raise SystemExit(f"--against: allowed an existing sweep results database; got {db!r}")
    with ResultStore(db) as store:
        rows = {r["trial"]: r for r in store.rows(cfg.name) if r["cell"] == cell.key and r["method"] == method}
    want = range(first, first + trials)
    missing = [t for t in want if t not in rows]
    if missing:
        raise SystemExit(f"--against: {db} lacks trials {missing[:5]}{'...' if len(missing) > 5 else ''} of sweep "
                         f"{cfg.name!r}, cell {cell.label()}, method {method!r}; allowed a database holding all "
                         f"of trials {first}..{first + trials - 1}")
    bad = [t for t in want if rows[t]["seed"] != cfg.trial_seed(cell, method, t)]
    if bad:
        raise SystemExit(f"--against: trials {bad[:5]} of {db} ran other seeds than this config gives them; "
                         "allowed only a database of the same sweep config")
    return dict(db=str(db), sweep=cfg.name, outcomes=[bool(rows[t]["success"]) for t in want],
                backend=sorted({rows[t]["backend"] for t in want}), device=sorted({rows[t]["device"] for t in want}))


def pair_with_db(out: dict, ref: dict) -> dict:
    """`out` (an A/B file's dict) with ref (db_outcomes) under "against" and each variant's `vs_db`: discordant
    pairs against the database's outcomes of the same trials (first_only: picked only in the database)."""
    out["against"] = ref
    for v in out["variants"]:
        v["vs_db"] = versus(ref["outcomes"], v["outcomes"])
    return out


def _cell_by_label(config: str, label: str):
    cfg = _track.sweep_config(config)
    for c in cfg.cells:
        if c.label() == label:
            return cfg, c
    raise SystemExit(f"--against: the A/B file's cell {label!r} is no cell of config {config!r}")


def merge(paths: list[str], out: str, against: str | None = None) -> Path:
    """One A/B file from the variants of several runs of the same cell, method and trials (each variant run in its
    own process, e.g. side by side on one GPU), vs_first recomputed against the first file's first variant."""
    runs = [json.loads(Path(f).read_text()) for f in paths]
    key = ("config", "cell", "method", "trials", "first", "backend", "device")
    for f, r in zip(paths[1:], runs[1:]):
        diff = [k for k in key if r.get(k) != runs[0].get(k)]
        if diff:
            raise SystemExit(f"--merge: {f} differs from {paths[0]} in {', '.join(diff)}; allowed only runs of the "
                             f"same {', '.join(key)}")
    merged = {k: runs[0][k] for k in key} | dict(variants=[v for r in runs for v in r["variants"]], merged_from=paths)
    ref = merged["variants"][0]["outcomes"]
    for v in merged["variants"][1:]:
        v["vs_first"] = versus(ref, v["outcomes"])
    if against:
        cfg, cell = _cell_by_label(merged["config"], merged["cell"])
        merged = pair_with_db(merged, db_outcomes(against, cfg, cell, merged["method"], merged["first"],
                                                  merged["trials"]))
    dest = Path(out)
    dest.write_text(json.dumps(merged, indent=1))
    return dest


def pool(specs: list[str]) -> dict:
    """Paired trials of several A/B files pooled: each spec is FILE or FILE:REF:NEW (variant indices, default 0:1;
    NEW is compared against REF trial by trial). Picks, discordant pairs and their exact McNemar p; the same for
    the trials that touched the bin (`collided`; pooled over the files that record it); over the trials both
    picked, the mean total time of each and how many NEW picked sooner, with an exact two-sided sign test."""
    parsed = []
    for spec in specs:
        path, *ix = spec.split(":")
        if len(ix) not in (0, 2) or not all(i.isdigit() for i in ix):
            raise SystemExit(f"--pool: {spec!r}: allowed FILE or FILE:REF:NEW with variant indices")
        parsed.append((path, *((int(x) for x in ix) if ix else (0, 1))))
    if len({Path(path).resolve() for path, _, _ in parsed}) < len(parsed):
        raise SystemExit("--pool: a file is named twice; allowed each file once (its trials would count twice)")
    rows, ref_ok, new_ok, tt, ref_hit, new_hit = [], [], [], [], [], []
    for path, i, j in parsed:
        r = json.loads(Path(path).read_text())
        if max(i, j) >= len(r["variants"]):
            raise SystemExit(f"--pool: {path} has {len(r['variants'])} variants; got indices {i}, {j}")
        a, b = r["variants"][i], r["variants"][j]
        if len(a["outcomes"]) != len(b["outcomes"]):
            raise SystemExit(f"--pool: {path}: variants {i} and {j} ran different numbers of trials")
        both = [(x, y) for x, y in zip(a.get("total_times") or [], b.get("total_times") or [])
                if x is not None and y is not None]
        touch = {}
        if "collided" in a and "collided" in b:
            touch = _touches(a["collided"], b["collided"])
            ref_hit += a["collided"]
            new_hit += b["collided"]
        rows.append(dict(file=path, cell=r["cell"], ref=a["variant"], new=b["variant"], trials=len(a["outcomes"]),
                         ref_picked=sum(a["outcomes"]), new_picked=sum(b["outcomes"]),
                         **versus(a["outcomes"], b["outcomes"]), **_tt(both), **touch))
        ref_ok += a["outcomes"]
        new_ok += b["outcomes"]
        tt += both
    total = dict(trials=len(ref_ok), ref_picked=sum(ref_ok), new_picked=sum(new_ok), **versus(ref_ok, new_ok),
                 **_tt(tt), **(_touches(ref_hit, new_hit) if ref_hit else {}))
    return dict(cells=rows, pooled=total)


def _touches(ref: list[bool], new: list[bool]) -> dict:
    """Trials that touched the bin under each variant, the discordant pairs and their exact McNemar p."""
    v = versus(ref, new)
    return dict(touch_trials=len(ref), ref_touched=sum(ref), new_touched=sum(new), touch_ref_only=v["first_only"],
                touch_new_only=v["this_only"], touch_p=v["mcnemar_p"])


def _tt(both: list[tuple[float, float]]) -> dict:
    """Total times of the trials both variants picked: means, how many the second was sooner in, sign test p."""
    if not both:
        return dict(both_picked=0)
    sooner = sum(y < x for x, y in both)
    later = sum(y > x for x, y in both)
    return dict(both_picked=len(both), tt_ref=float(np.mean([x for x, _ in both])),
                tt_new=float(np.mean([y for _, y in both])), sooner=sooner, later=later,
                sign_p=mcnemar_p(sooner, later))  # the exact two-sided binomial test on the non-tied pairs


def _pool_markdown(res: dict) -> str:
    lines = ["| cell | ref picked | new picked (ref only / new only) | McNemar p | TT ref -> new (s), both picked "
             "| sooner | sign p | touched ref -> new (ref only / new only), McNemar p |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in res["cells"] + [dict(res["pooled"], cell="**pooled**")]:
        tt = (f"{r['tt_ref']:.2f} -> {r['tt_new']:.2f} ({r['both_picked']})" if r.get("both_picked") else "-")
        so = f"{r['sooner']} of {r['both_picked']}" if r.get("both_picked") else "-"
        sp = f"{r['sign_p']:.2g}" if r.get("both_picked") else "-"
        hit = (f"{r['ref_touched']} -> {r['new_touched']} ({r['touch_ref_only']} / {r['touch_new_only']}), "
               f"{r['touch_p']:.2g}" if "touch_trials" in r else "-")
        lines.append(f"| {r['cell']} | {r['ref_picked']} / {r['trials']} | {r['new_picked']} ({r['first_only']} / "
                     f"{r['this_only']}) | {r['mcnemar_p']:.2g} | {tt} | {so} | {sp} | {hit} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="table1", help="sweep config (built-in name or TOML path)")
    ap.add_argument("--cell", type=int, default=0, help="index of the cell in the config")
    ap.add_argument("--method", default="dbpf")
    ap.add_argument("--trials", type=int, default=16)
    ap.add_argument("--first", type=int, default=0,
                    help="index of the cell's first trial (its seeds: first .. first + trials - 1)")
    ap.add_argument("--variant", action="append", help="'base' or 'path=value,...' (repeat)")
    ap.add_argument("--backend", choices=("cpu", "mjx"), default="cpu")
    ap.add_argument("--quality", choices=("full", "fast"), default="full")
    ap.add_argument("--mjx-impl", choices=("jax", "warp"), default="jax", help="MJX implementation (--backend mjx)")
    ap.add_argument("--out", default="benchmarks/results", help="folder for the JSON (with --merge: the file)")
    ap.add_argument("--merge", nargs="+", metavar="JSON",
                    help="run nothing: join these A/B files of the same cell and trials into --out")
    ap.add_argument("--against", metavar="DB",
                    help="pair every variant with the same trials of this sweep results database (vs_db)")
    ap.add_argument("--pool", nargs="+", metavar="FILE[:REF:NEW]",
                    help="run nothing: pool the paired trials of these A/B files (variant REF against NEW, default "
                         "0:1) and print the table; with --out FILE.json also write it there")
    a = ap.parse_args()
    if a.pool:
        res = pool(a.pool)
        print(_pool_markdown(res))
        if a.out.endswith(".json"):
            _track.write_json(Path(a.out).parent, Path(a.out).name, res)
        return
    if a.merge:
        dest = merge(a.merge, a.out, a.against)
        print("wrote", dest)
        if a.against:
            for v in json.loads(dest.read_text())["variants"]:
                print(v["variant"], "vs", a.against, v["vs_db"])
        return
    if not a.variant:
        raise SystemExit("--variant: allowed 'base' or 'path=value,...', at least one (or --merge)")

    import jax

    from dbpf_jax import loop, loop_mjx
    from dbpf_jax.paths import enable_compilation_cache

    enable_compilation_cache()

    cfg, cell = _track.sweep_cell(a.config, a.cell)
    if a.first < 0 or a.trials < 1:
        raise SystemExit(f"--first, --trials: allowed first >= 0 and trials >= 1; got {a.first}, {a.trials}")
    seeds = [cfg.trial_seed(cell, a.method, i) for i in range(a.first, a.first + a.trials)]
    ref = db_outcomes(a.against, cfg, cell, a.method, a.first, a.trials) if a.against else None  # before the runs
    base = dataclasses.replace(loop.LoopConfig.quality(a.quality), mjx_impl=a.mjx_impl,  # the sweeps' groups
                               controller_group=loop.default_controller_group(a.backend))
    variants = [(v, dataclasses.replace(base, agent=apply_overrides(base.agent, v))) for v in a.variant]
    backend = a.backend if a.backend == "cpu" else f"mjx-{a.mjx_impl}"
    out = dict(config=a.config, cell=cell.label(), method=a.method, trials=a.trials, first=a.first, backend=backend,
               device=str(jax.devices()[0].device_kind), variants=[])
    dest = Path(a.out)
    dest.mkdir(parents=True, exist_ok=True)
    path = dest / f"agent_ab_{a.config}_{a.backend}.json"
    for name, lc in variants:
        t0 = time.perf_counter()
        ep = loop.Episodes(cell, a.backend, lc)
        if a.backend == "mjx":
            loop_mjx.fit_batch(ep, len(seeds))  # compiles the chunk program (persistent cache: the run reuses it)
            t1 = time.perf_counter()
            res, _ = loop_mjx.run_mjx(ep, a.method, seeds)
        else:  # the CPU controller compiles on its first tick, inside run_s
            t1 = time.perf_counter()
            res, _ = loop.run_cpu(ep, a.method, seeds)
        t2 = time.perf_counter()
        ok = [bool(r.success) for r in res]
        k = sum(ok)
        row = dict(variant=name, success=k, rate=k / len(res), wilson95=wilson(k, len(res)),
                   collisions=sum(bool(r.collision) for r in res),
                   total_time_mean=float(np.mean([r.total_time for r in res if r.success])) if k else None,
                   failures={f: sum(r.failure == f for r in res) for f in sorted({r.failure for r in res}) if f},
                   setup_s=round(t1 - t0, 1), run_s=round(t2 - t1, 1), outcomes=ok,
                   collided=[bool(r.collision) for r in res],
                   total_times=[float(r.total_time) if r.success else None for r in res],
                   # the task model's decisions a trial (Alg. 1 on each depth frame; retries after a timeout)
                   surpass_mean=float(np.mean([r.n_surpass for r in res])),
                   retry_mean=float(np.mean([r.n_retry for r in res])),
                   n_surpass=[r.n_surpass for r in res], n_retry=[r.n_retry for r in res])
        if out["variants"]:
            row["vs_first"] = versus(out["variants"][0]["outcomes"], ok)
        out["variants"].append(row)
        if ref:
            out = pair_with_db(out, ref)
        per_trial = ("outcomes", "collided", "total_times", "n_surpass", "n_retry")
        print(json.dumps({k: v for k, v in row.items() if k not in per_trial}), flush=True)
        path.write_text(json.dumps(out, indent=1))  # after each variant: a call cut by its time limit keeps them
    print("wrote", path)


if __name__ == "__main__":
    main()
