"""dbpf compare BEFORE.sqlite AFTER.sqlite: two runs of one sweep config, trial by trial (same seeds)."""

HELP = "compare two results databases of the same sweep trial by trial: success before/after and McNemar p"


def add_arguments(p):
    p.add_argument("before", help="SQLite results database of the first run (`dbpf sweep`)")
    p.add_argument("after", help="SQLite results database of the second run, of the same sweep config")
    p.add_argument("--sweep", default=None, help="only this sweep (default: every sweep in both databases)")
    p.add_argument("--out", default=None, help="also write the Markdown to this file")


def main(args) -> int:
    from pathlib import Path

    from dbpf_jax.results import ResultStore, paired_markdown

    rows = []
    for field in ("before", "after"):
        path = getattr(args, field)
        if not Path(path).exists():
            raise FileNotFoundError(f"{field}: no such file {path!r}")
        with ResultStore(path) as store:
            rows.append(store.rows(args.sweep))
    text = paired_markdown(*rows)
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    return 0
