"""The sweep driver: cells x methods x trials, batched, resumable, with a progress bar.

Trials already in the database are skipped; each finished batch is written in one transaction, so an
interrupted sweep (Ctrl-C, a lost machine) resumes where it stopped and loses at most the batch in flight.
"""

from __future__ import annotations

import dataclasses
import json
import os
import resource
import time
from collections.abc import Callable, Sequence

from dbpf_jax.experiments import Cell, SweepConfig
from dbpf_jax.results import ResultStore, code_version, settings_diff


@dataclasses.dataclass(frozen=True)
class TrialResult:
    success: bool
    total_time: float | None
    collision: bool
    failure: str  # "" on success, else e.g. "timeout", "collision", "unstable", "seal"
    picked_object: int | None
    unstable: bool = False
    # what the task model did (None where a runner does not report it): depth frames decided Track and Surpass,
    # and Approach or Pick attempts that timed out (back to Observe)
    n_track: int | None = None
    n_surpass: int | None = None
    n_retry: int | None = None
    min_env_dist: float | None = None  # smallest robot-environment distance over the episode (m; < 0: contact)


class SettingsChanged(ValueError):
    """A sweep resumed with other settings than the run that last added trials to it."""


# run_batch(cells, methods, seeds) -> one TrialResult per episode (three lists of equal length). A runner may
# carry `group(cell, method) -> key`: trials with equal keys may share a batch (default: one cell and method).
BatchRunner = Callable[[Sequence[Cell], Sequence[str], Sequence[int]], list[TrialResult]]


def one_cell_and_method(cell: Cell, method: str):
    return cell.key, method


def peak_host_memory_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def peak_device_memory_mb() -> float | None:
    try:
        import jax

        stats = [d.memory_stats() for d in jax.local_devices()]
        peaks = [s.get("peak_bytes_in_use") for s in stats if s]
        return sum(peaks) / 2**20 if peaks else None
    except Exception:  # noqa: BLE001  (CPU devices have no memory stats)
        return None


def pending(cfg: SweepConfig, done: set) -> list[tuple[Cell, str, int]]:
    return [(c, m, t) for c in cfg.cells for m in cfg.methods for t in range(cfg.trials)
            if (c.key, m, t) not in done]


def run_sweep(cfg: SweepConfig, db: str, run_batch: BatchRunner, batch: int, backend: str, device: str,
              progress: bool = True, max_trials: int | None = None, shard: tuple[int, int] | None = None,
              allow_changed_settings: bool = False) -> dict:
    """Run every trial of `cfg` not yet in `db`, `batch` episodes at a time; a batch holds trials of one group
    (`run_batch.group`, default one (cell, method)).

    shard (i, n): run only the groups whose index in the whole grid's group order is i mod n, so n processes
    started on one database split the grid without overlap (on one GPU, one process's compile then overlaps
    another's episodes). max_trials: at most this many pending trials now (whole batches first).

    A runner may carry `settings` (a JSON-able dict: the controller and environment settings its episodes use);
    they are recorded in the run's row before its first trial (so a run killed mid-way keeps them), and a sweep
    resumed with other settings than the last run that added trials is refused (SettingsChanged, a ValueError
    naming the fields that differ), since its trials would silently mix two controllers. A runner's
    `settings_absent` ({dotted path: value}) names fields added since, at the value that runs the earlier program:
    settings recorded without such a field read as that value.
    allow_changed_settings: add to it anyway (the run records its own settings).

    Returns:
        {"ran": trials run now, "skipped": already done, "wall_s": seconds, "peak_host_mb", "peak_device_mb"}
    """
    from tqdm import tqdm

    if shard is not None and not (len(shard) == 2 and 0 <= shard[0] < shard[1]):
        raise ValueError(f"shard: allowed (i, n) with 0 <= i < n; got {shard!r}")
    t0 = time.time()
    group = getattr(run_batch, "group", one_cell_and_method)
    settings = getattr(run_batch, "settings", None)
    with ResultStore(db) as store:
        before = store.last_settings(cfg.name)
        if settings is not None and before is not None and not allow_changed_settings:
            diff = settings_diff(before, settings, absent_as=getattr(run_batch, "settings_absent", None))
            if diff:
                raise SettingsChanged(f"settings: this sweep's trials in {db} ran with other settings than this run's "
                                 f"({'; '.join(diff[:8])}{'; ...' if len(diff) > 8 else ''}); allowed: the same "
                                 "settings, a new database, or --allow-changed-settings to mix them knowingly")
        done = store.done(cfg.name)
        todo = pending(cfg, done)
        if shard is not None:
            order = list(dict.fromkeys(group(c, m) for c, m, _ in pending(cfg, set())))  # the whole grid's
            mine = {g for j, g in enumerate(order) if j % shard[1] == shard[0]}
            todo = [(c, m, t) for c, m, t in todo if group(c, m) in mine]
        if max_trials is not None:
            todo = todo[:max_trials]
        bar = tqdm(total=cfg.n_trials, initial=cfg.n_trials - len(pending(cfg, done)), unit="trial",
                   desc=cfg.name, disable=not progress, dynamic_ncols=True)
        groups: dict[object, list[tuple[Cell, str, int]]] = {}
        for c, m, t in todo:
            groups.setdefault(group(c, m), []).append((c, m, t))
        ran = 0
        cg = getattr(run_batch, "controller_group", None)  # how the episodes ran, beside the batch (not a setting)
        note = f"pid {os.getpid()}" + ("" if cg is None else f", controller_group {cg}")
        if getattr(run_batch, "arrangements_apart", False):  # how they were batched (loop.make_batch_runner)
            note += ", arrangements apart"
        if getattr(run_batch, "deterministic", None):  # sim.make_deterministic's mode (dbpf sweep --deterministic)
            note += f", deterministic {run_batch.deterministic}"
        run_id = store.start_run(cfg.name, backend, device, batch, note=note, settings=settings, code=code_version())
        try:
            for items in groups.values():
                for i in range(0, len(items), batch):
                    chunk = items[i:i + batch]
                    seeds = [cfg.trial_seed(c, m, t) for c, m, t in chunk]
                    results = run_batch([c for c, _, _ in chunk], [m for _, m, _ in chunk], seeds)
                    rows = []
                    for (c, m, t), s, r in zip(chunk, seeds, results):
                        rows.append(dict(sweep=cfg.name, cell=c.key, method=m, trial=t, seed=s,
                                         bin=c.bin if isinstance(c.bin, str) else json.dumps(list(c.bin)),
                                         objects=c.objects, arrangement=c.arrangement, motion=c.motion,
                                         speed=json.dumps(c.speed), success=int(r.success),
                                         total_time=r.total_time, collision=int(r.collision), failure=r.failure,
                                         picked_object=r.picked_object, unstable=int(r.unstable),
                                         n_track=r.n_track, n_surpass=r.n_surpass, n_retry=r.n_retry,
                                         min_env_dist=r.min_env_dist,
                                         backend=backend, device=device))
                    store.add(rows, run_id)
                    ran += len(rows)
                    bar.update(len(rows))
        finally:
            bar.close()
            peak_dev = peak_device_memory_mb()
            # the batch the runner really used (it may shrink a batch to fit the device memory)
            used = getattr(run_batch, "batch_used", None) or batch
            store.finish_run(run_id, used, peak_dev or peak_host_memory_mb())
    return {"ran": ran, "skipped": len(done), "wall_s": time.time() - t0, "peak_host_mb": peak_host_memory_mb(),
            "peak_device_mb": peak_device_memory_mb()}
