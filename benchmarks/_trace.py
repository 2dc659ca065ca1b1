"""Where a jitted function's time goes on its device: a `jax.profiler` trace of a few calls, read back per XLA op.

`op_profile(f, *args, reps)` compiles f (a `jax.jit` function), traces `reps` blocked calls, and reads the trace's
events that carry an `hlo_op` of f's HLO module (the GPU's kernels, the CPU's thunks). It returns, per call:

- wall_ms: the median wall time of a blocked call (perf_counter, as benchmarks/_timing.timed);
- busy_ms: the device time some op of f ran (the union of the op intervals, so ops that overlap on streams or
  threads count once), and busy_share, busy_ms over the traced calls' mean wall time: well under 1 says the device
  waits between ops (launches, host work, synchronisation), near 1 that the ops themselves are the cost;
- ops: op executions a call;
- top: the ops by self time a call (an op's duration less the ops it contains on the same thread, so the CPU's
  while and conditional thunks do not count their bodies twice), each with its source line from the compiled
  HLO's metadata: the fused op's root's stack as JAX records it (its innermost 10 frames by default,
  `jax_traceback_in_locations_limit`), at its innermost frame in dbpf_jax/ where it has one, else at its innermost
  (for MJX's physics, a line of mujoco/mjx);
- by_source: self time a call grouped by source file.

On a GPU, XLA's command buffers (CUDA graphs, on by default) hide which HLO op a kernel belongs to
(openxla/xprof#3070): the kernels are then summarised by name with `attributed: false` (busy share and op counts
still hold); `XLA_FLAGS=--xla_gpu_enable_command_buffer=` gives the per-op, per-source attribution, with the
launches the graphs save added back. A trace with no op or device events gives ops = 0, never invented figures.
"""

from __future__ import annotations

import gzip
import json
import re
import tempfile
import time
from collections import defaultdict
from pathlib import Path

_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?metadata=\{([^}]*)\}")
_FIELD = re.compile(r'(\w+)=("(?:[^"\\]|\\.)*"|\d+)')
_TABLE_ROW = re.compile(r'^(\d+)\s+(?:"((?:[^"\\]|\\.)*)"|\{([^}]*)\})\s*$')
PROJECT = "/dbpf_jax/"  # the frames a source line is reported from, where the op's stack has one


def _stack_tables(hlo_text: str) -> dict[str, dict[int, object]]:
    """The module's FileNames, FunctionNames, FileLocations and StackFrames tables (id -> name or fields)."""
    tables, cur = {}, None
    for line in hlo_text.splitlines():
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            cur = tables.setdefault(line, {})
            continue
        m = _TABLE_ROW.match(line) if cur is not None else None
        if m is None:
            cur = None
            continue
        cur[int(m.group(1))] = m.group(2) if m.group(2) is not None else {
            k: int(v) for k, v in _FIELD.findall(m.group(3)) if v.isdigit()}
    return tables


def _frame_source(tables, frame_id: int) -> tuple[str, int] | None:
    """(file, line) of the innermost frame of the stack frame_id under PROJECT, else of the innermost frame."""
    frames, locs, files = (tables.get(k, {}) for k in ("StackFrames", "FileLocations", "FileNames"))
    first, seen = None, set()
    while frame_id in frames and frame_id not in seen:
        seen.add(frame_id)
        loc = locs.get(frames[frame_id].get("file_location_id"), {})
        src = (str(files.get(loc.get("file_name_id"), "?")), int(loc.get("line", 0)))
        if PROJECT in src[0]:
            return src
        first = first or src
        frame_id = frames[frame_id].get("parent_frame_id", 0)
    return first


def hlo_sources(hlo_text: str) -> tuple[str, dict[str, dict]]:
    """(module name, {instruction name: {"op_name", "source_file", "source_line"}}) of an HLO module's text: the
    source from the instruction's stack frame (its innermost frame in dbpf_jax/ where it has one) or, in older
    HLO text, its metadata's source_file and source_line."""
    m = re.search(r"^HloModule\s+([\w.\-]+)", hlo_text, re.M)
    if m is None:
        raise ValueError("hlo_text: allowed the text of an HLO module (it starts 'HloModule NAME'); got none")
    tables = _stack_tables(hlo_text)
    out = {}
    for line in hlo_text.splitlines():
        im = _INSTR.match(line)
        if im:
            meta = {k: (v[1:-1] if v.startswith('"') else int(v)) for k, v in _FIELD.findall(im.group(2))}
            src = _frame_source(tables, meta["stack_frame_id"]) if "stack_frame_id" in meta else None
            if src is not None:
                meta["source_file"], meta["source_line"] = src
            out[im.group(1)] = meta
    return m.group(1), out


def _union_us(intervals) -> float:
    total, end = 0.0, float("-inf")
    for a, b in sorted(intervals):
        if b > end:
            total += b - max(a, end)
            end = b
    return total


def _self_times(events) -> dict[int, float]:
    """Self time of each event (index -> us): its duration less that of the events nested in it on its thread.

    Nested means inside: an event that starts within another but ends after it is not nested in it, and closes it.
    A GPU stream's kernels run one after another, yet their trace intervals can overlap by a little (the tracer's
    timestamps); counted as nested, a kernel's whole duration came off the one before it, whose self time went
    below zero (the H200's controller trace of 2026-12-23: 21.5 ms busy a call, its ops' self times summing to
    8.8 ms)."""
    by_thread = defaultdict(list)
    for i, e in enumerate(events):
        by_thread[(e["pid"], e["tid"])].append(i)
    self_us = {i: float(e["dur"]) for i, e in enumerate(events)}
    for idx in by_thread.values():
        idx.sort(key=lambda i: (events[i]["ts"], -events[i]["dur"]))
        stack = []  # open events: (end, index), each inside the one below it
        for i in idx:
            ts, end = events[i]["ts"], events[i]["ts"] + events[i]["dur"]
            while stack and (stack[-1][0] <= ts or stack[-1][0] < end):
                stack.pop()
            if stack:  # nested in the innermost open event
                self_us[stack[-1][1]] -= events[i]["dur"]
            stack.append((end, i))
    return self_us


def read_trace(trace_dir: str | Path) -> list[dict]:
    """The complete ('X') events of the one `*.trace.json.gz` that jax.profiler.trace wrote under trace_dir, each
    with `process`, the name of its trace process ("/device:GPU:0 ...", "/host:CPU")."""
    files = sorted(Path(trace_dir).rglob("*.trace.json.gz"))
    if not files:
        raise FileNotFoundError(f"trace_dir: no *.trace.json.gz under {trace_dir}")
    with gzip.open(files[-1], "rt") as fh:
        events = json.load(fh)["traceEvents"]
    names = {e["pid"]: str(e["args"].get("name", "")) for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    return [dict(e, process=names.get(e.get("pid"), "")) for e in events if e.get("ph") == "X" and "dur" in e]


def summarise(events: list[dict], module: str, sources: dict[str, dict], calls: int, wall_ms: float,
              top: int = 25) -> dict:
    """The per-call figures of the module's op events (see the module docstring). Where no event names an op of the
    module but a device's process has events (a GPU's kernels run inside a CUDA graph, which the tracer does not
    attribute to HLO ops), those are summarised by kernel name instead, with `attributed: false`."""
    ops = [e for e in events if (e.get("args") or {}).get("hlo_op")
           and (e["args"].get("hlo_module") in (None, module))]
    attributed = bool(ops)
    if not ops:
        ops = [dict(e, args=dict(e.get("args") or {}, hlo_op=e["name"])) for e in events
               if str(e.get("process", "")).startswith("/device:")]
    if not ops:
        return dict(attributed=False, calls=calls, wall_ms=wall_ms, ops=0)
    busy_ms = _union_us([(e["ts"], e["ts"] + e["dur"]) for e in ops]) / 1e3 / calls
    self_us = _self_times(ops)
    per_op = defaultdict(lambda: [0.0, 0])
    for i, e in enumerate(ops):
        acc = per_op[e["args"]["hlo_op"]]
        acc[0] += self_us[i]
        acc[1] += 1
    total_self = sum(v[0] for v in per_op.values()) or 1.0
    by_file = defaultdict(float)
    rows = []
    for name, (us, n) in per_op.items():
        src = sources.get(name, {})
        file = Path(str(src.get("source_file", "?"))).name
        by_file[file] += us
        rows.append(dict(op=name, ms=us / 1e3 / calls, share=us / total_self, per_call=n / calls,
                         source=f"{file}:{src.get('source_line', '?')}", op_name=str(src.get("op_name", ""))[-120:]))
    rows.sort(key=lambda r: -r["ms"])
    files = sorted(((f, us) for f, us in by_file.items()), key=lambda x: -x[1])
    return dict(attributed=attributed, calls=calls, wall_ms=wall_ms, busy_ms=busy_ms, busy_share=busy_ms / wall_ms,
                ops=len(ops) / calls, distinct_ops=len(per_op), top=rows[:top],
                by_source=[dict(file=f, ms=us / 1e3 / calls, share=us / total_self) for f, us in files])


def op_profile(f, *args, reps: int = 5, top: int = 25) -> dict:
    """Trace `reps` blocked calls of the jitted f(*args) (after one untraced call) and summarise them per op."""
    import jax

    if reps < 1:
        raise ValueError(f"reps: allowed an integer >= 1; got {reps}")
    compiled = f.lower(*args).compile()  # called below, so the trace's ops are this program's instructions
    module, sources = hlo_sources(compiled.as_text())

    def walls_ms():  # (median, mean) of `reps` blocked calls
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            ts.append(time.perf_counter() - t0)
        return 1e3 * sorted(ts)[len(ts) // 2], 1e3 * sum(ts) / len(ts)

    jax.block_until_ready(compiled(*args))
    wall_ms = walls_ms()[0]  # untraced: the profiler's own overhead is not in wall_ms
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            traced_med, traced_mean = walls_ms()
        events = read_trace(d)
    res = summarise(events, module, sources, reps, wall_ms, top)
    if res["ops"]:  # busy a call (a mean) against the traced calls' own mean wall time
        res["busy_share"] = res["busy_ms"] / traced_mean
    return dict(module=module, traced_wall_ms=traced_med, **res)
