"""Results of sweeps: an SQLite database with one row per trial, written as trials finish, and the paper's tables.

Rows are keyed by (sweep, cell, method, trial), so a sweep that is interrupted and started again skips what is
done and loses nothing (each batch is committed in one transaction).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sqlite3
import subprocess
import time
from collections import defaultdict
from pathlib import Path

SCHEMA = """
CREATE TABLE IF NOT EXISTS trials (
    sweep TEXT NOT NULL,
    cell TEXT NOT NULL,
    method TEXT NOT NULL,
    trial INTEGER NOT NULL,
    seed INTEGER NOT NULL,
    bin TEXT NOT NULL,
    objects INTEGER NOT NULL,
    arrangement TEXT NOT NULL,
    motion TEXT NOT NULL,
    speed TEXT NOT NULL,
    success INTEGER NOT NULL,
    total_time REAL,
    collision INTEGER NOT NULL,
    failure TEXT NOT NULL,
    picked_object INTEGER,
    unstable INTEGER NOT NULL DEFAULT 0,
    n_track INTEGER,
    n_surpass INTEGER,
    n_retry INTEGER,
    min_env_dist REAL,
    backend TEXT NOT NULL,
    device TEXT NOT NULL,
    finished_at REAL NOT NULL,
    PRIMARY KEY (sweep, cell, method, trial)
);
CREATE TABLE IF NOT EXISTS runs (
    sweep TEXT NOT NULL,
    started_at REAL NOT NULL,
    finished_at REAL,
    wall_s REAL,
    trials_run INTEGER,
    backend TEXT,
    device TEXT,
    batch INTEGER,
    peak_memory_mb REAL,
    note TEXT,
    settings TEXT,
    code TEXT
);
"""

FIELDS = ("sweep", "cell", "method", "trial", "seed", "bin", "objects", "arrangement", "motion", "speed",
          "success", "total_time", "collision", "failure", "picked_object", "unstable", "n_track", "n_surpass",
          "n_retry", "min_env_dist", "backend", "device", "finished_at")
# columns added after the first databases were written: a database without them gains them (NULL) when opened
ADDED_COLUMNS = {"n_track": "INTEGER", "n_surpass": "INTEGER", "n_retry": "INTEGER", "min_env_dist": "REAL"}
RUN_FIELDS = ("sweep", "started_at", "finished_at", "wall_s", "trials_run", "backend", "device", "batch",
              "peak_memory_mb", "note", "settings", "code")  # settings, code: added later (_run_columns)
CODE_ROOTS = ("dbpf_jax", "scenes")  # what a trial's outcome depends on (benchmarks/ and tests/ do not)


def source_digest(root: str | Path, parts: tuple[str, ...] = CODE_ROOTS) -> str:
    """SHA-256 (first 12 hex digits) of the files under `root`/`parts` (their paths relative to `root` and their
    bytes, in sorted order; __pycache__ left out): the same on a device machine's copy of the working
    tree, which has no .git, as in the checkout it came from."""
    root = Path(root)
    h = hashlib.sha256()
    files = sorted(f for part in parts for f in (root / part).rglob("*")
                   if f.is_file() and "__pycache__" not in f.parts)
    for f in files:
        rel = f.relative_to(root).as_posix().encode()
        h.update(len(rel).to_bytes(4, "little") + rel)
        data = f.read_bytes()
        h.update(len(data).to_bytes(8, "little") + data)
    return h.hexdigest()[:12]


def code_version(root: str | Path | None = None) -> str:
    """Which code a run ran: 'src <digest>' (source_digest) and, in a git checkout, 'git <short commit>' with
    '+dirty' when dbpf_jax/ or scenes/ differ from it; DBPF_CODE_VERSION (if set) is added as given, for a
    device call to name the commit its copy came from."""
    root = Path(root) if root is not None else Path(__file__).resolve().parent.parent
    out = [f"src {source_digest(root)}"]
    try:
        git = ["git", "-C", str(root)]
        head = subprocess.run(git + ["rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10)
        if head.returncode == 0:
            dirty = subprocess.run(git + ["status", "--porcelain", "--", *CODE_ROOTS], capture_output=True,
                                   text=True, timeout=10).stdout.strip()
            out.append(f"git {head.stdout.strip()}" + ("+dirty" if dirty else ""))
    except (OSError, subprocess.TimeoutExpired):  # no git on this machine
        pass
    if os.environ.get("DBPF_CODE_VERSION"):
        out.append(f"given {os.environ['DBPF_CODE_VERSION']}")
    return ", ".join(out)


def settings_diff(before: dict, after: dict, prefix: str = "", absent_as: dict | None = None) -> list[str]:
    """The dotted paths whose values differ between two nested settings dicts, as 'path: before -> after'.

    absent_as: {dotted path: value} for fields added after settings were first recorded, each with the value that
    runs the program those settings ran; a field missing on one side reads as that value (so a new field at its
    neutral value is no difference, and at any other value is one).
    """
    absent_as = absent_as or {}
    out = []
    for k in sorted(set(before) | set(after)):
        path = f"{prefix}{k}"
        a = before.get(k, absent_as.get(path, "(absent)"))
        b = after.get(k, absent_as.get(path, "(absent)"))
        if isinstance(a, dict) and isinstance(b, dict):
            out += settings_diff(a, b, f"{path}.", absent_as)
        elif a != b:
            out.append(f"{path}: {_short(a)} -> {_short(b)}")
    return out


def _short(v, n: int = 60) -> str:
    r = repr(v)
    return r if len(r) <= n else r[:n - 3] + "..."



class ResultStore:
    """Append-only trial store. Use as a context manager or call close()."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.db = sqlite3.connect(str(self.path), timeout=30)
        self.db.executescript(SCHEMA)
        self.db.commit()

    def _columns(self, table: str = "trials") -> set[str]:
        return {r[1] for r in self.db.execute(f"PRAGMA table_info({table})")}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        self.db.close()

    def done(self, sweep: str) -> set[tuple[str, str, int]]:
        cur = self.db.execute("SELECT cell, method, trial FROM trials WHERE sweep = ?", (sweep,))
        return {(c, m, int(t)) for c, m, t in cur}

    def add(self, rows: list[dict], run_id: int | None = None) -> None:
        """Insert finished trials in one transaction (a re-run of a done trial is ignored); `run_id` (from
        `start_run`): count them to that run in the same transaction, so a run killed later keeps its count."""
        have = self._columns()  # a database from before ADDED_COLUMNS gains them here (reading leaves it as it is)
        with self.db:
            for name, kind in ADDED_COLUMNS.items():
                if name not in have:
                    self.db.execute(f"ALTER TABLE trials ADD COLUMN {name} {kind}")
        now = time.time()
        vals = []
        for r in rows:
            r = {**r, "finished_at": r.get("finished_at", now)}
            vals.append(tuple(r.get(f) for f in FIELDS))
        with self.db:
            self.db.executemany(
                f"INSERT OR IGNORE INTO trials ({', '.join(FIELDS)}) VALUES ({', '.join('?' * len(FIELDS))})", vals)
            if run_id is not None:
                self.db.execute("UPDATE runs SET trials_run = trials_run + ?, wall_s = ? - started_at WHERE rowid = ?",
                                (len(rows), now, run_id))

    def _run_columns(self) -> None:
        have = self._columns("runs")
        for name in ("settings", "code"):
            if name not in have:
                self.db.execute(f"ALTER TABLE runs ADD COLUMN {name} TEXT")  # a database from before it

    def start_run(self, sweep: str, backend: str, device: str, batch: int, note: str = "",
                  settings: dict | None = None, code: str | None = None) -> int:
        """The row of a run that starts now, with its settings (JSON), before any trial: a run killed before its
        end (TERM, a device call's time limit) keeps them, with the trials counted by `add(..., run_id)`, so a
        resumed sweep can still check its settings (`last_settings`). `code`: which code ran (`code_version`).
        Returns the row's id for `finish_run`."""
        with self.db:
            self._run_columns()
            cur = self.db.execute(
                "INSERT INTO runs (sweep, started_at, trials_run, backend, device, batch, note, settings, code) "
                "VALUES (?, ?, 0, ?, ?, ?, ?, ?, ?)",
                (sweep, time.time(), backend, device, batch, note,
                 None if settings is None else json.dumps(settings, sort_keys=True), code))
        return cur.lastrowid

    def finish_run(self, run_id: int, batch: int, peak_memory_mb: float | None) -> None:
        """The end of a run: its finish time and wall time, the batch it really used and its peak memory (a run
        without them was stopped before its end; its wall time is then to its last stored batch)."""
        end = time.time()
        with self.db:
            self.db.execute("UPDATE runs SET finished_at = ?, wall_s = ? - started_at, batch = ?, peak_memory_mb = ? "
                            "WHERE rowid = ?", (end, end, batch, peak_memory_mb, run_id))

    def log_run(self, sweep: str, started_at: float, trials_run: int, backend: str, device: str, batch: int,
                peak_memory_mb: float | None, note: str = "", settings: dict | None = None,
                code: str | None = None) -> None:
        """One whole row of `runs` at once (a run that did not go through `start_run`)."""
        end = time.time()
        with self.db:
            self._run_columns()
            self.db.execute(f"INSERT INTO runs ({', '.join(RUN_FIELDS)}) VALUES ({', '.join('?' * len(RUN_FIELDS))})",
                            (sweep, started_at, end, end - started_at, trials_run, backend, device, batch,
                             peak_memory_mb, note, None if settings is None else json.dumps(settings, sort_keys=True),
                             code))

    def last_settings(self, sweep: str) -> dict | None:
        """The settings of the latest run of `sweep` that added trials and recorded them (None: no such run, e.g.
        a database from before runs recorded settings)."""
        if "settings" not in self._columns("runs"):
            return None
        row = self.db.execute("SELECT settings FROM runs WHERE sweep = ? AND trials_run > 0 AND settings IS NOT NULL "
                              "ORDER BY started_at DESC LIMIT 1", (sweep,)).fetchone()
        return None if row is None else json.loads(row[0])

    def rows(self, sweep: str | None = None) -> list[dict]:
        have = self._columns()
        cols = [f if f in have else f"NULL AS {f}" for f in FIELDS]  # an older database: its missing columns None
        q = f"SELECT {', '.join(cols)} FROM trials" + (" WHERE sweep = ?" if sweep else "") + \
            " ORDER BY sweep, cell, method, trial"
        cur = self.db.execute(q, (sweep,) if sweep else ())
        return [dict(zip(FIELDS, r)) for r in cur]

    def runs(self) -> list[dict]:
        cur = self.db.execute("SELECT * FROM runs ORDER BY started_at")
        names = [d[0] for d in cur.description]
        return [dict(zip(names, r)) for r in cur]

    def sweeps(self) -> list[str]:
        return [r[0] for r in self.db.execute("SELECT DISTINCT sweep FROM trials ORDER BY sweep")]


# ----------------------------------------------------------------------------------------- tables


def summarize(rows: list[dict]) -> dict:
    """SR (%), TT mean and std over successful trials (s), CR (%) and n of a group of trials."""
    n = len(rows)
    succ = [r for r in rows if r["success"]]
    tt = [r["total_time"] for r in succ if r["total_time"] is not None]
    mean = sum(tt) / len(tt) if tt else math.nan
    std = math.sqrt(sum((t - mean) ** 2 for t in tt) / len(tt)) if tt else math.nan
    return {"n": n, "sr": 100.0 * len(succ) / n if n else math.nan, "tt_mean": mean, "tt_std": std,
            "cr": 100.0 * sum(r["collision"] for r in rows) / n if n else math.nan}


def _fmt(s: dict) -> list[str]:
    tt = "-" if math.isnan(s["tt_mean"]) else f"{s['tt_mean']:.1f} ± {s['tt_std']:.1f}"
    return [f"{s['sr']:.0f}%", tt, f"{s['cr']:.0f}%"]


SCENE_NAMES = {"dynamic_to_static": "Dynamic-to-static", "constant": "Fully dynamic",
               "disturbed": "Disturbed static", "varying": "Fully dynamic (varying)", "static": "Static"}
METHOD_NAMES = {"dbpf": "Ours-Full", "dbpf-no-vm": "Ours-no-VM", "dbpf-no-rs": "Ours-no-RS",
                "dbpf-no-do": "Ours-no-DO", "dbpf-no-tam": "Ours-no-TAM", "spa": "SPA", "pbvs": "PBVS",
                "lsppa": "LSPPA"}
SPEED_NAMES = {0.06: "Slow", 0.08: "Middle", 0.1: "Fast"}


def _cell(r):
    return json.loads(r["cell"])


def table_markdown(rows: list[dict], title: str = "") -> str:
    """Markdown table in the layout of the paper's table that matches the rows' sweep.

    Table I layout when one cell and several methods; Table III (columns bins, rows arrangement x speed) when
    the rows differ in bin, arrangement or speed; else Table II (columns object counts, rows scenes x methods).
    """
    if not rows:
        return f"### {title}\n\n(no trials)\n"
    cells = {r["cell"] for r in rows}
    groups = defaultdict(list)
    for r in rows:
        groups[(r["cell"], r["method"])].append(r)
    objs = sorted({r["objects"] for r in rows})
    bins = sorted({r["bin"] for r in rows}, key=lambda b: ["small", "middle", "large"].index(b)
                  if b in ("small", "middle", "large") else 9)
    out = [f"### {title}", ""] if title else []
    if len(cells) == 1:
        out += ["| Method | SR | TT (s) | CR | n |", "| --- | --- | --- | --- | --- |"]
        order = sorted({r["method"] for r in rows}, key=lambda m: list(METHOD_NAMES).index(m))
        for m in order:
            s = summarize(groups[(next(iter(cells)), m)])
            out.append("| " + " | ".join([METHOD_NAMES.get(m, m)] + _fmt(s) + [str(s["n"])]) + " |")
    elif len(bins) > 1 or len({(_cell(r)["arrangement"], json.dumps(_cell(r)["speed"])) for r in rows}) > 1:
        # Table III's layout, also for part of its grid (one bin done so far)
        head = "| Arrangement | Speed | " + " | ".join(f"{b} SR | {b} TT (s) | {b} CR" for b in bins) + " |"
        out += [head, "|" + " --- |" * (2 + 3 * len(bins))]
        keys = sorted({(_cell(r)["arrangement"], json.dumps(_cell(r)["speed"]), r["method"]) for r in rows})
        for arr, sp, m in keys:
            spv = json.loads(sp)
            spn = "Varying" if isinstance(spv, list) else SPEED_NAMES.get(round(spv, 2), f"{spv:.2f} m/s")
            vals = []
            for b in bins:
                sel = [r for r in rows if r["bin"] == b and _cell(r)["arrangement"] == arr
                       and json.dumps(_cell(r)["speed"]) == sp and r["method"] == m]
                vals += _fmt(summarize(sel)) if sel else ["-"] * 3
            name = arr.capitalize() + ("" if m == "dbpf" else f" ({METHOD_NAMES.get(m, m)})")
            out.append(f"| {name} | {spn} | " + " | ".join(vals) + " |")
    else:
        head = "| Scene | Method | " + " | ".join(f"{o} obj SR | {o} obj TT (s) | {o} obj CR" for o in objs) + " |"
        out += [head, "|" + " --- |" * (2 + 3 * len(objs))]
        motions = sorted({r["motion"] for r in rows}, key=lambda m: list(SCENE_NAMES).index(m))
        methods = sorted({r["method"] for r in rows}, key=lambda m: list(METHOD_NAMES).index(m))
        for mo in motions:
            for m in methods:
                vals = []
                for o in objs:
                    sel = [r for r in rows if r["motion"] == mo and r["method"] == m and r["objects"] == o]
                    vals += _fmt(summarize(sel)) if sel else ["-"] * 3
                out.append(f"| {SCENE_NAMES.get(mo, mo)} | {METHOD_NAMES.get(m, m)} | " + " | ".join(vals) + " |")
    n = len(rows)
    per_cell = sorted({len(v) for v in groups.values()})
    out += ["", f"{n} trials; {'/'.join(map(str, per_cell))} a cell. TT over successful trials."]
    return "\n".join(out) + "\n"


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a rate k / n (95 % at z = 1.96)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def mcnemar_p(b: int, c: int) -> float:
    """Exact two-sided McNemar test on b, c discordant pairs."""
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(b, c) + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def paired(before: list[dict], after: list[dict]) -> list[dict]:
    """Trials of two runs of the same sweep paired by (sweep, cell, method, trial), one summary per cell and method
    and a last one over all pairs (cell and method "all"): n pairs, successes and collisions before and after,
    the discordant counts (picked only before, only after) and the exact McNemar p of the success change.

    `discordant_indep` is how many discordant pairs there would be if a trial's two outcomes were independent
    draws at the two runs' success rates, n (p_b (1 - p_a) + p_a (1 - p_b)) (summed over the cells for "all").
    Observed discordance near it means the seed does not carry the outcome from one run to the other, so pairing
    buys no power over two unpaired samples.

    Trials present in one run only are left out. A pair whose seeds differ is not the same trial: ValueError."""
    b_by = {(r["sweep"], r["cell"], r["method"], r["trial"]): r for r in before}
    groups = defaultdict(list)
    for r in after:
        key = (r["sweep"], r["cell"], r["method"], r["trial"])
        if key in b_by:
            if b_by[key]["seed"] != r["seed"]:
                raise ValueError(f"trial {key}: seed {b_by[key]['seed']} before, {r['seed']} after; "
                                 "the runs are not of the same sweep config")
            groups[(r["cell"], r["method"])].append((b_by[key], r))

    def indep(pairs):
        n = len(pairs)
        pb, pa = sum(bool(x["success"]) for x, _ in pairs) / n, sum(bool(y["success"]) for _, y in pairs) / n
        return n * (pb * (1 - pa) + pa * (1 - pb))

    ind = {k: indep(v) for k, v in groups.items()}
    ind["all", "all"] = sum(ind.values())
    out = []
    for (cell, method), pairs in sorted(groups.items()) + [(("all", "all"), [p for v in groups.values() for p in v])]:
        if not pairs:
            continue
        only_b = sum(1 for x, y in pairs if x["success"] and not y["success"])
        only_a = sum(1 for x, y in pairs if y["success"] and not x["success"])
        out.append(dict(cell=cell, method=method, n=len(pairs),
                        sr_before=sum(x["success"] for x, _ in pairs), sr_after=sum(y["success"] for _, y in pairs),
                        cr_before=sum(x["collision"] for x, _ in pairs),
                        cr_after=sum(y["collision"] for _, y in pairs),
                        only_before=only_b, only_after=only_a, mcnemar_p=mcnemar_p(only_b, only_a),
                        discordant_indep=ind[cell, method]))
    return out


def _cell_namer(rows: list[dict]):
    """A function naming a summary row of `paired` or `repeats` by what varies across the rows' cells (bin,
    objects, arrangement, motion, speed) and, where there are several, its method; the row over all "**all**"."""
    cells = [json.loads(r["cell"]) for r in rows if r["cell"] != "all"]
    varying = [k for k in ("bin", "objects", "arrangement", "motion", "speed")
               if len({json.dumps(c.get(k)) for c in cells}) > 1]
    methods = {r["method"] for r in rows if r["method"] != "all"}

    def value(c, k):
        if k == "speed":
            return "varying" if isinstance(c[k], list) else SPEED_NAMES.get(round(c[k], 2), f"{c[k]} m/s")
        return SCENE_NAMES.get(c[k], c[k]) if k == "motion" else str(c[k])

    def name(r):
        if r["cell"] == "all":
            return "**all**"
        c = json.loads(r["cell"])
        parts = [value(c, k) for k in varying]
        if len(methods) > 1:
            parts.append(METHOD_NAMES.get(r["method"], r["method"]))
        return ", ".join(parts) or METHOD_NAMES.get(r["method"], r["method"])

    return name


def paired_markdown(before: list[dict], after: list[dict]) -> str:
    """`paired` as a Markdown table, a cell named by what varies across the sweep (bin, objects, arrangement,
    motion, speed) and its method."""
    rows = paired(before, after)
    if not rows:
        return "(no trial is in both runs)\n"
    name = _cell_namer(rows)
    out = ["| cell | n | picked before | picked after | only before | only after | McNemar p | "
           "discordant (if independent) | collided before | collided after |", "|" + " --- |" * 10]
    for r in rows:
        out.append(f"| {name(r)} | {r['n']} | {r['sr_before']} | {r['sr_after']} | {r['only_before']} | "
                   f"{r['only_after']} | {r['mcnemar_p']:.2g} | {r['only_before'] + r['only_after']} "
                   f"({r['discordant_indep']:.1f}) | {r['cr_before']} | {r['cr_after']} |")
    note = ("\nDiscordant: trials picked in one run only. In brackets: their expected number if a trial's two "
            "outcomes were independent at the two success rates; near it, the seed does not carry the outcome "
            "and pairing gains no power over two unpaired samples.\n")
    return "\n".join(out) + "\n" + note


def cochran_q(x) -> tuple[float, float]:
    """Cochran's Q test that k related binary samples share one success rate: x (n trials, k runs) of 0/1, the
    same trial in a row. Q = (k - 1) (k sum_j C_j^2 - N^2) / (k N - sum_i R_i^2) (C_j: run j's successes, R_i:
    trial i's, N: all), chi-square with k - 1 degrees of freedom under the null. Returns (Q, p); where no trial's
    outcome differs between runs Q is 0 and p 1. For k = 2 it is McNemar's uncorrected chi-square."""
    import numpy as np
    from scipy.stats import chi2

    x = np.asarray(x, dtype=np.int64)
    if x.ndim != 2 or x.shape[1] < 2:
        raise ValueError(f"x: a (trials, runs) array with at least 2 runs, not shape {x.shape}")
    k = x.shape[1]
    c, r = x.sum(axis=0), x.sum(axis=1)
    n_all = int(r.sum())
    den = k * n_all - int((r * r).sum())
    if den == 0:
        return 0.0, 1.0
    q = (k - 1) * (k * int((c * c).sum()) - n_all * n_all) / den
    return float(q), float(chi2.sf(q, k - 1))


def repeats(runs: list[list[dict]]) -> list[dict]:
    """Several runs of one sweep config, trial by trial (the same seeds): for each cell and method and over all
    trials (cell and method "all"), n (trials in every run), each run's successes, Cochran's Q and its p (do the
    runs share one success rate?) and `by_picked`, how many trials were picked in 0, 1, ..., k of the k runs.
    Trials missing from any run are left out; a trial whose seed differs between runs: ValueError."""
    if len(runs) < 2:
        raise ValueError(f"runs: at least 2 runs to compare, got {len(runs)}")
    import numpy as np

    keyed = [{(r["sweep"], r["cell"], r["method"], r["trial"]): r for r in rows} for rows in runs]
    common = sorted(set.intersection(*(set(d) for d in keyed)))
    groups = defaultdict(list)
    for key in common:
        seeds = {d[key]["seed"] for d in keyed}
        if len(seeds) > 1:
            raise ValueError(f"trial {key}: seeds {sorted(seeds)} in the runs; they are not of the same sweep config")
        groups[key[1], key[2]].append([bool(d[key]["success"]) for d in keyed])
    out = []
    for (cell, method), xs in sorted(groups.items()) + [(("all", "all"), [x for v in groups.values() for x in v])]:
        if not xs:
            continue
        x = np.array(xs, dtype=np.int64)
        q, p = cochran_q(x)
        out.append(dict(cell=cell, method=method, n=len(x), picked=x.sum(axis=0).tolist(), q=q, p=p,
                        by_picked=np.bincount(x.sum(axis=1), minlength=x.shape[1] + 1).tolist()))
    return out


def repeats_markdown(runs: list[list[dict]], names: list[str] | None = None) -> str:
    """`repeats` as a Markdown table: a row a cell, a column a run (its trials picked), Cochran's Q and p."""
    rows = repeats(runs)
    if not rows:
        return "(no trial is in every run)\n"
    names = names or [f"run {j + 1}" for j in range(len(runs))]
    name = _cell_namer(rows)
    out = ["| cell | n | " + " | ".join(f"picked, {m}" for m in names) + " | Cochran's Q | p |",
           "|" + " --- |" * (len(names) + 4)]
    for r in rows:
        picked = " | ".join(map(str, r["picked"]))
        out.append(f"| {name(r)} | {r['n']} | {picked} | {r['q']:.2f} | {r['p']:.2g} |")
    k = len(runs)
    spread = ", ".join(f"{m} in {j}" for j, m in enumerate(rows[-1]["by_picked"]))
    note = (f"\nCochran's Q: whether the {k} runs share one success rate (chi-square, {k - 1} degrees of freedom); "
            f"a small p says the runs differ by more than trial-level chance. Trials by the number of runs that "
            f"picked them (of {k}): {spread}.\n")
    return "\n".join(out) + "\n" + note


def task_markdown(rows: list[dict]) -> str:
    """What the task model did, per method: mean Track and Surpass decisions and retries a trial, picked and
    failed trials apart, and the median closest approach to the environment. Empty when no row has the counters
    (a database written before they were recorded)."""
    rows = [r for r in rows if r.get("n_surpass") is not None]
    if not rows:
        return ""

    def mean(xs):
        return f"{sum(xs) / len(xs):.1f}" if xs else "-"

    out = ["| Method | trials | Track a trial (picked / failed) | Surpass a trial (picked / failed) | "
           "retries a trial (picked / failed) | closest approach, median (mm) |", "|" + " --- |" * 6]
    for m in sorted({r["method"] for r in rows}, key=lambda m: list(METHOD_NAMES).index(m)):
        sel = [r for r in rows if r["method"] == m]
        cols = []
        for k in ("n_track", "n_surpass", "n_retry"):
            cols.append(" / ".join(mean([r[k] for r in sel if bool(r["success"]) == ok]) for ok in (True, False)))
        d = sorted(r["min_env_dist"] for r in sel if r["min_env_dist"] is not None)
        cols.append(f"{1000 * d[len(d) // 2]:.0f}" if d else "-")
        out.append(f"| {METHOD_NAMES.get(m, m)} | {len(sel)} | " + " | ".join(cols) + " |")
    return "\n".join(out) + "\n"


def failure_counts(rows: list[dict]) -> dict[str, int]:
    c = defaultdict(int)
    for r in rows:
        if not r["success"]:
            c[r["failure"]] += 1
    return dict(sorted(c.items(), key=lambda kv: -kv[1]))


def box_plots(rows: list[dict], path: str | Path) -> None:
    """Fig. 4 style: success rate per (scene, method) and box plots of total time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = defaultdict(list)
    for r in rows:
        tag = {"constant": "FD", "disturbed": "DS", "dynamic_to_static": "D2S", "varying": "FDv",
               "static": "S"}.get(r["motion"], r["motion"])
        groups[f"{METHOD_NAMES.get(r['method'], r['method'])}_{tag}"].append(r)
    names = sorted(groups)
    # success rate per cell of each group (the spread over cells gives the box)
    sr = []
    for n in names:
        by_cell = defaultdict(list)
        for r in groups[n]:
            by_cell[r["cell"]].append(r["success"])
        sr.append([100.0 * sum(v) / len(v) for v in by_cell.values()])
    tt = [[r["total_time"] for r in groups[n] if r["success"] and r["total_time"] is not None] or [math.nan]
          for n in names]
    fig, ax = plt.subplots(1, 2, figsize=(max(8, 1.2 * len(names)), 4))
    ax[0].boxplot(sr, tick_labels=names)
    ax[0].set_ylabel("success rate per cell (%)")
    ax[1].boxplot(tt, tick_labels=names)
    ax[1].set_ylabel("total time of successful picks (s)")
    for a in ax:
        a.tick_params(axis="x", rotation=45)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
