"""dbpf sweep CONFIG.toml --db RESULTS.sqlite: a grid of scenarios x methods x trials, resumable."""

HELP = "run a sweep of scenarios x methods x trials into an SQLite database (resumes an interrupted sweep)"


def add_arguments(p):
    p.add_argument("config", help="sweep config (TOML path, or a built-in name: table1, table2, table3)")
    p.add_argument("--db", required=True, help="SQLite results database (created if missing)")
    p.add_argument("--backend", choices=("auto", "mjx", "cpu"), default="auto",
                   help="physics back end: MJX on a GPU, C MuJoCo on a CPU (auto picks by the JAX platform)")
    p.add_argument("--trials", type=int, default=None, help="override run.trials (e.g. a reduced CPU run)")
    p.add_argument("--methods", default=None,
                   help="comma-separated subset of the config's method.name to run now (the rest can follow later "
                        "into the same database)")
    p.add_argument("--objects", default=None,
                   help="comma-separated object counts: run only the config's cells with these (same seeds as the "
                        "whole grid; e.g. one column of Table II)")
    p.add_argument("--bins", default=None,
                   help="comma-separated bin names: run only the config's cells with these (same seeds as the whole "
                        "grid; e.g. one bin of Table III)")
    p.add_argument("--arrangements", default=None,
                   help="comma-separated arrangements (neat, cluttered): run only the config's cells with these (same "
                        "seeds as the whole grid; e.g. Table III's neat half)")
    p.add_argument("--batch", type=int, default=None, help="episodes a batch (default: fit the device memory)")
    p.add_argument("--quality", choices=("full", "fast"), default="full",
                   help="controller preset: the paper's settings, or a small one (low resolution, small K) for tests")
    p.add_argument("--mjx-impl", choices=("jax", "warp"), default="jax",
                   help="MJX back end: MJX's JAX implementation or MuJoCo Warp (needs warp-lang; CUDA GPU or CPU)")
    p.add_argument("--controller-group", type=int, default=None, metavar="G",
                   help="run the controller step G episodes at a time (its scratch memory, most of a batch's, "
                        "then scales with G, not the batch; LoopConfig.controller_group); default: the whole batch "
                        "on MJX, loop.CPU_CONTROLLER_GROUP (2) on the C MuJoCo back end")
    p.add_argument("--arrangements-apart", action="store_true",
                   help="MJX: batch each arrangement of a bin apart (a program each), where by default the neat and "
                        "cluttered cells of one model share a batch and a program (loop.program_key); the same "
                        "trials and seeds either way")
    add_deterministic_arguments(
        p, "recorded in the run's note. Experimental: on an H100 with Warp's graph capture it ran the physics 15x "
           "slower and broke half the episodes (benchmarks/README.md); MJX Warp then runs without graph capture. "
           "A CPU is deterministic already")
    p.add_argument("--max-trials", type=int, default=None,
                   help="run at most this many of the pending trials now, whole batches first (sizes a time-limited "
                        "call; the rest follow into the same database)")
    p.add_argument("--shard", default=None, metavar="I/N",
                   help="run only every N-th scene group of the grid, from the I-th (0-based): N processes on one "
                        "database split the grid without overlap")
    p.add_argument("--allow-changed-settings", action="store_true",
                   help="add to a database whose trials ran with other controller or environment settings (refused "
                        "by default: the trials of two settings would mix in one table)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_deterministic_arguments(p, purpose: str) -> None:
    """--deterministic [MODE] and --deterministic-max-records N (sim.make_deterministic), for `dbpf sweep` and the
    benchmarks that run MJX: `purpose` ends --deterministic's help. The modes are spelled here, not read from sim,
    so that parsing a command line does not import JAX."""
    p.add_argument("--deterministic", choices=("run_to_run", "gpu_to_gpu"), nargs="?", const="run_to_run",
                   default=None,
                   help="MJX on a GPU: run MJX Warp's atomics and XLA's programs in a fixed order, so a run repeats "
                        "bit for bit (sim.make_deterministic; slower, and Warp compiles its kernels again); " + purpose)
    p.add_argument("--deterministic-max-records", type=int, default=0, metavar="N",
                   help="with --deterministic: records a Warp thread may write per atomic site (Warp's "
                        "deterministic_max_records; default 0, Warp's static bound, which MJX Warp's physics "
                        "overflows with an error; 256 held on an H100 at 64 episodes)")


def apply_deterministic(args) -> None:
    """sim.make_deterministic with the arguments of add_deterministic_arguments, where --deterministic is given; call
    it before JAX's first computation (XLA reads its flags once). A bound without the mode, or below 0, is refused."""
    if args.deterministic_max_records < 0 or (args.deterministic_max_records and not args.deterministic):
        raise SystemExit("--deterministic-max-records: allowed an integer >= 0, and only with --deterministic; "
                         f"got {args.deterministic_max_records}")
    if args.deterministic:
        from dbpf_jax.sim import make_deterministic

        make_deterministic(args.deterministic, max_records=args.deterministic_max_records)


def deterministic_note(mode: str | None, max_records: int, backend: str) -> str | None:
    """What the run's note records of --deterministic (None without it): the mode, Warp's record bound where one was
    given, and on MJX Warp that it ran without graph capture (put_mjx_model drops it in the mode since 2026-12-24
    22:19; before, a note said "deterministic MODE" alone); other back ends have no Warp physics, only XLA's flag."""
    if not mode:
        return None
    bound = f"max records {max_records}, " if max_records else ""
    how = "no graph capture" if backend == "mjx-warp" else "no Warp physics: XLA's flag only"
    return f"{mode} ({bound}{how})"


def _only(cfg, field: str, arg, conv, flag: str | None = None):
    """The config with only its cells whose `field` is in the comma-separated `arg` (None: all of them)."""
    import dataclasses

    if arg is None:
        return cfg
    flag = flag or f"--{field}"
    have = sorted({getattr(c, field) for c in cfg.cells}, key=lambda v: (isinstance(v, str), v))
    try:
        want = {conv(x.strip()) for x in arg.split(",") if x.strip()}
    except ValueError:
        want = set()
    if not want or not want <= set(have):
        raise SystemExit(f"{flag}: allowed a comma-separated subset of {have}; got {arg!r}")
    return dataclasses.replace(cfg, cells=tuple(c for c in cfg.cells if getattr(c, field) in want))


def main(args) -> int:
    import dataclasses

    apply_deterministic(args)  # before JAX's first computation
    from dbpf_jax.loop import log_to_stderr

    log_to_stderr()  # the MJX batches' wall times

    from dbpf_jax.experiments import load_config

    cfg = load_config(args.config)
    if args.trials is not None:
        if args.trials < 1:
            raise SystemExit(f"--trials: allowed an integer >= 1; got {args.trials}")
        cfg = dataclasses.replace(cfg, trials=args.trials)
    if args.methods is not None:
        want = [m.strip() for m in args.methods.split(",") if m.strip()]
        bad = [m for m in want if m not in cfg.methods]
        if not want or bad:
            raise SystemExit(f"--methods: allowed a comma-separated subset of {list(cfg.methods)}; "
                             f"got {args.methods!r}")
        cfg = dataclasses.replace(cfg, methods=tuple(m for m in cfg.methods if m in want))
    cfg = _only(cfg, "objects", args.objects, int)
    cfg = _only(cfg, "bin", args.bins, str, flag="--bins")
    cfg = _only(cfg, "arrangement", args.arrangements, str, flag="--arrangements")
    shard = None
    if args.shard is not None:
        try:
            shard = tuple(int(x) for x in args.shard.split("/"))
            ok = len(shard) == 2 and 0 <= shard[0] < shard[1]
        except ValueError:
            ok = False
        if not ok:
            raise SystemExit(f"--shard: allowed I/N with 0 <= I < N (e.g. 0/3); got {args.shard!r}")
    if args.controller_group is not None and args.controller_group < 1:
        raise SystemExit(f"--controller-group: allowed an integer >= 1; got {args.controller_group}")
    if args.max_trials is not None and args.max_trials < 1:
        raise SystemExit(f"--max-trials: allowed an integer >= 1; got {args.max_trials}")
    from dbpf_jax.loop import make_batch_runner

    runner, backend, device, batch = make_batch_runner(cfg, backend=args.backend, batch=args.batch,
                                                       quality=args.quality, mjx_impl=args.mjx_impl,
                                                       controller_group=args.controller_group,
                                                       share_arrangements=not args.arrangements_apart)
    if backend == "mjx" and args.mjx_impl == "warp":
        backend = "mjx-warp"
    # how the episodes ran, for the run's note (not a setting)
    runner.deterministic = deterministic_note(args.deterministic, args.deterministic_max_records, backend)
    from dbpf_jax.sweep import SettingsChanged, run_sweep

    try:
        out = run_sweep(cfg, args.db, runner, batch=batch, backend=backend, device=device,
                        progress=not args.no_progress, max_trials=args.max_trials, shard=shard,
                        allow_changed_settings=args.allow_changed_settings)
    except SettingsChanged as e:
        raise SystemExit(str(e)) from None
    print(f"{cfg.name}: ran {out['ran']} trials ({out['skipped']} already done) in {out['wall_s']:.1f} s on "
          f"{device} ({backend}, batch {batch}); peak host memory {out['peak_host_mb']:.0f} MB"
          + (f", peak device memory {out['peak_device_mb']:.0f} MB" if out["peak_device_mb"] else ""))
    return 0
