"""Sweep configurations: the TOML format, validation, and the grid of cells x methods x trials.

A config has three tables::

    [scenario]                      # any field may be a list: the sweep is the product
    bin = "middle"                  # "small" | "middle" | "large" | [length, width, height] (m)
    objects = 11                    # 1 .. 16
    arrangement = "cluttered"       # "neat" | "cluttered"
    motion = "constant"             # "static" | "constant" | "varying" | "dynamic_to_static" | "disturbed"
    speed = 0.08                    # m/s, or [min, max] for "varying"

    [method]
    name = ["dbpf", "dbpf-no-vm"]   # one name or a list

    [run]
    trials = 100
    seed = 0

A list of two numbers for ``speed`` is a range when the only motion is "varying"; otherwise a list of speeds
may mix numbers and [min, max] ranges, and the product pairs ranges with "varying" and numbers with the other
motions (Table III does this). Built-in configs of the paper's tables are in dbpf_jax/configs/.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import tomllib
from pathlib import Path

from dbpf_jax.bins import BIN_SIZES, resolve_bin

ARRANGEMENTS = ("neat", "cluttered")
MOTIONS = ("static", "constant", "varying", "dynamic_to_static", "disturbed")
METHODS = ("dbpf", "dbpf-no-vm", "dbpf-no-rs", "dbpf-no-do", "dbpf-no-tam", "spa", "pbvs", "lsppa")
BASELINES = ("spa", "pbvs", "lsppa")
MAX_OBJECTS = 16
SCENARIO_FIELDS = ("bin", "objects", "arrangement", "motion", "speed")


def configs_dir() -> Path:
    return Path(__file__).resolve().parent / "configs"


def builtin_configs() -> dict[str, Path]:
    return {p.stem: p for p in sorted(configs_dir().glob("*.toml"))}


@dataclasses.dataclass(frozen=True)
class Cell:
    """One scenario of a sweep (hashable; its key names it in the results database)."""

    bin: str | tuple[float, float, float]
    objects: int
    arrangement: str
    motion: str
    speed: float | tuple[float, float]

    @property
    def key(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @property
    def bin_size(self) -> tuple[float, float, float]:
        return resolve_bin(self.bin)

    def label(self) -> str:
        b = self.bin if isinstance(self.bin, str) else "x".join(f"{v:.2f}" for v in self.bin)
        s = f"{self.speed[0]:.2f}-{self.speed[1]:.2f}" if isinstance(self.speed, tuple) else f"{self.speed:.2f}"
        return f"{b}/{self.objects}obj/{self.arrangement}/{self.motion}@{s}"


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    cells: tuple[Cell, ...]
    methods: tuple[str, ...]
    trials: int
    seed: int
    name: str = "sweep"

    def trial_seed(self, cell: Cell, method: str, trial: int) -> int:
        """Seed of one trial: the same for every method (paired comparison) and independent of the grid."""
        h = hashlib.sha256(f"{self.seed}|{cell.key}|{trial}".encode()).digest()
        return int.from_bytes(h[:4], "little") & 0x7FFFFFFF

    @property
    def n_trials(self) -> int:
        return len(self.cells) * len(self.methods) * self.trials


def _err(field: str, allowed: str, got) -> ValueError:
    return ValueError(f"{field}: allowed {allowed}; got {got!r}")


def _bin(v):
    if isinstance(v, str):
        if v not in BIN_SIZES:
            raise _err("scenario.bin", f"one of {sorted(BIN_SIZES)} or [length, width, height] in metres", v)
        return v
    try:
        return tuple(float(x) for x in resolve_bin(v))
    except ValueError as e:
        raise ValueError(f"scenario.bin: {e}") from None


def _as_list(v, is_atom):
    return [v] if is_atom(v) else list(v)


def _speed_values(v, motion_values):
    """Speed entries: a number, a [min, max] range, or a list of those."""
    def is_range(x):
        return isinstance(x, (list, tuple)) and len(x) == 2 and all(isinstance(y, (int, float)) for y in x)

    if isinstance(v, (int, float)):
        vals = [float(v)]
    elif is_range(v) and motion_values == ["varying"]:
        vals = [tuple(float(y) for y in v)]
    elif isinstance(v, (list, tuple)):
        vals = [tuple(float(y) for y in x) if is_range(x) else x for x in v]
    else:
        raise _err("scenario.speed", "a number in m/s, [min, max], or a list of those", v)
    out = []
    for x in vals:
        if isinstance(x, tuple):
            if not (0.0 <= x[0] <= x[1] <= 0.5):
                raise _err("scenario.speed", "[min, max] with 0 <= min <= max <= 0.5 m/s", list(x))
            out.append(x)
        elif isinstance(x, (int, float)) and 0.0 <= float(x) <= 0.5:
            out.append(float(x))
        else:
            raise _err("scenario.speed", "numbers in [0, 0.5] m/s or [min, max] ranges", x)
    return out


def parse_config(data: dict, name: str = "sweep") -> SweepConfig:
    """Validate a config dictionary (as read from TOML) and expand it into cells."""
    for table in data:
        if table not in ("scenario", "method", "run"):
            raise _err("config", "tables [scenario], [method], [run]", table)
    sc = dict(data.get("scenario", {}))
    for k in sc:
        if k not in SCENARIO_FIELDS:
            raise _err(f"scenario.{k}", f"fields {list(SCENARIO_FIELDS)}", k)
    bins = [_bin(b) for b in _as_list(sc.get("bin", "middle"),
                                      lambda v: isinstance(v, str) or (isinstance(v, (list, tuple)) and len(v) == 3
                                                                       and all(isinstance(x, (int, float)) for x in v)))]
    objects = _as_list(sc.get("objects", 1), lambda v: isinstance(v, int))
    for o in objects:
        if not isinstance(o, int) or isinstance(o, bool) or not 1 <= o <= MAX_OBJECTS:
            raise _err("scenario.objects", f"integers 1 .. {MAX_OBJECTS}", o)
    arrangements = _as_list(sc.get("arrangement", "neat"), lambda v: isinstance(v, str))
    for a in arrangements:
        if a not in ARRANGEMENTS:
            raise _err("scenario.arrangement", f"one of {list(ARRANGEMENTS)}", a)
    motions = _as_list(sc.get("motion", "constant"), lambda v: isinstance(v, str))
    for m in motions:
        if m not in MOTIONS:
            raise _err("scenario.motion", f"one of {list(MOTIONS)}", m)
    speeds = _speed_values(sc.get("speed", 0.06), motions)

    meth = dict(data.get("method", {}))
    for k in meth:
        if k != "name":
            raise _err(f"method.{k}", "the field 'name'", k)
    methods = _as_list(meth.get("name", "dbpf"), lambda v: isinstance(v, str))
    for m in methods:
        if m not in METHODS:
            raise _err("method.name", f"one of {list(METHODS)}", m)

    run = dict(data.get("run", {}))
    for k in run:
        if k not in ("trials", "seed"):
            raise _err(f"run.{k}", "fields 'trials', 'seed'", k)
    trials, seed = run.get("trials", 100), run.get("seed", 0)
    if not isinstance(trials, int) or isinstance(trials, bool) or not 1 <= trials <= 100_000:
        raise _err("run.trials", "an integer 1 .. 100000", trials)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise _err("run.seed", "a non-negative integer", seed)

    # In the product, [min, max] ranges pair with "varying" only and numbers with the other motions.
    for m in motions:
        want_range = m == "varying"
        if not any(isinstance(s, tuple) == want_range for s in speeds):
            raise _err("scenario.speed", "a [min, max] range for 'varying'" if want_range
                       else f"a number (m/s) for {m!r}", sc.get("speed", 0.06))
    cells = []
    for b, o, a, m, s in itertools.product(bins, objects, arrangements, motions, speeds):
        if isinstance(s, tuple) != (m == "varying"):
            continue
        if m == "static":
            s = 0.0
        cells.append(Cell(bin=b, objects=o, arrangement=a, motion=m, speed=s))
    cells = tuple(dict.fromkeys(cells))  # static cells collapse over speeds
    return SweepConfig(cells=cells, methods=tuple(dict.fromkeys(methods)), trials=trials, seed=seed, name=name)


def load_config(path: str | Path) -> SweepConfig:
    """Read a sweep config: a TOML file path, or the name of a built-in config (e.g. "table1")."""
    p = Path(path)
    if not p.exists() and str(path) in builtin_configs():
        p = builtin_configs()[str(path)]
    if not p.exists():
        raise FileNotFoundError(f"config {path!r} not found; built-in configs: {sorted(builtin_configs())}")
    with open(p, "rb") as f:
        try:
            data = tomllib.load(f)
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"{p}: not valid TOML: {e}") from None
    return parse_config(data, name=p.stem)


def with_trials(cfg: SweepConfig, trials: int) -> SweepConfig:
    return dataclasses.replace(cfg, trials=trials)
