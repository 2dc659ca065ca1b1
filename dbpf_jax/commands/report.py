"""dbpf report RESULTS.sqlite: the paper's tables as Markdown, and box plots like Fig. 4."""

HELP = "print the tables of a results database as Markdown and save box plots (Fig. 4)"


def add_arguments(p):
    p.add_argument("db", help="SQLite results database written by `dbpf sweep`")
    p.add_argument("--sweep", default=None, help="only this sweep (default: every sweep in the database)")
    p.add_argument("--plots", default=None, help="PNG path for the box plots (default: next to the database)")
    p.add_argument("--out", default=None, help="also write the Markdown to this file")


def main(args) -> int:
    from pathlib import Path

    from dbpf_jax.results import ResultStore, box_plots, failure_counts, table_markdown, task_markdown

    if not Path(args.db).exists():
        raise SystemExit(f"db: no such file {args.db!r}")
    with ResultStore(args.db) as store:
        sweeps = [args.sweep] if args.sweep else store.sweeps()
        parts = []
        all_rows = []
        for s in sweeps:
            rows = store.rows(s)
            all_rows += rows
            parts.append(table_markdown(rows, title=s))
            fc = failure_counts(rows)
            if fc:
                parts.append("Failures: " + ", ".join(f"{k} {v}" for k, v in fc.items()) + "\n")
            tm = task_markdown(rows)
            if tm:
                parts.append("Task model (Alg. 1's decisions on depth frames, retries after a timed-out Approach or "
                             "Pick):\n\n" + tm)
        for r in store.runs():
            if r["sweep"] in sweeps and r["wall_s"] is not None:
                parts.append(f"Run of {r['sweep']}: {r['trials_run']} trials in {r['wall_s']:.0f} s on "
                             f"{r['device']} ({r['backend']}, batch {r['batch']}"
                             + (f", peak memory {r['peak_memory_mb']:.0f} MB" if r["peak_memory_mb"] else "")
                             + ")" + ("" if r["finished_at"] else ", stopped before its end (wall time to its last "
                                      "stored batch)") + (f"; code: {r['code']}" if r.get("code") else "") + "\n")
    text = "\n".join(parts)
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    if all_rows:
        plot = args.plots or str(Path(args.db).with_suffix(".png"))
        box_plots(all_rows, plot)
        print(f"box plots: {plot}")
    return 0
