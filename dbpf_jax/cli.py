"""The ``dbpf`` command. Each subcommand lives in dbpf_jax/commands/<name>.py and defines
``HELP`` (one line), ``add_arguments(parser)`` and ``main(args) -> int``."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from dbpf_jax import commands


def _subcommands():
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if not info.name.startswith("_"):
            yield info.name.replace("_", "-"), f"dbpf_jax.commands.{info.name}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="dbpf", description="Dynamic bin-picking with JAX (DBPF).")
    sub = parser.add_subparsers(dest="command", required=True)
    mods = {}
    for name, modname in _subcommands():
        mod = importlib.import_module(modname)
        p = sub.add_parser(name, help=getattr(mod, "HELP", ""), description=getattr(mod, "HELP", ""))
        mod.add_arguments(p)
        mods[name] = mod
    args = parser.parse_args(argv)
    from dbpf_jax.paths import enable_compilation_cache

    enable_compilation_cache()  # a second run of a command, or a program compiled twice in one run, loads it
    try:
        return int(mods[args.command].main(args) or 0)
    except (ValueError, FileNotFoundError) as e:  # bad input (a config field, a path): one line, not a traceback
        parser.exit(2, f"dbpf {args.command}: error: {e}\n")


if __name__ == "__main__":  # python -m dbpf_jax.cli (the GPU script runs it so)
    sys.exit(main())
