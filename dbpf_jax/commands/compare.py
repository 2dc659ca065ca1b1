"""dbpf compare BEFORE.sqlite AFTER.sqlite [MORE.sqlite ...]: runs of one sweep config, trial by trial (same seeds).

Two runs: each cell's discordant trials and the exact McNemar p. Three or more (repeats of one config, e.g. on
the GPU, where a run is not bit-reproducible): each run's trials picked a cell and Cochran's Q, whether the runs
share one success rate."""

HELP = ("compare results databases of the same sweep trial by trial: two runs, success before/after and McNemar "
        "p; three or more, each run's successes and Cochran's Q")


def add_arguments(p):
    p.add_argument("before", help="SQLite results database of the first run (`dbpf sweep`)")
    p.add_argument("after", help="SQLite results database of the second run, of the same sweep config")
    p.add_argument("more", nargs="*", help="further runs of the same sweep config: the repeats table (Cochran's Q)")
    p.add_argument("--sweep", default=None, help="only this sweep (default: every sweep in both databases)")
    p.add_argument("--out", default=None, help="also write the Markdown to this file")


def main(args) -> int:
    from pathlib import Path

    from dbpf_jax.results import ResultStore, paired_markdown, repeats_markdown

    paths = [("before", args.before), ("after", args.after)] + [
        (f"more[{i}]", m) for i, m in enumerate(args.more or [])]
    rows = []
    for field, path in paths:
        if not Path(path).exists():
            raise FileNotFoundError(f"{field}: no such file {path!r}")
        with ResultStore(path) as store:
            rows.append(store.rows(args.sweep))
    if len(rows) == 2:
        text = paired_markdown(*rows)
    else:
        text = repeats_markdown(rows, [Path(p).stem for _, p in paths])
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    return 0
