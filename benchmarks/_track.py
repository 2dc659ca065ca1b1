"""The Track targets of a C MuJoCo closed loop at its depth frames (shared by normal_error.py, seal_resolution.py)."""
import numpy as np


def add_args(ap):
    """The episode arguments: --config, --cell, --method, --trials."""
    ap.add_argument("--config", default="table1")
    ap.add_argument("--cell", type=int, default=0)
    ap.add_argument("--method", default="dbpf")
    ap.add_argument("--trials", default="0,1,2,3", help="comma-separated trial indices of the cell")


def sweep_config(config: str):
    """The sweep config of a built-in config name or a TOML path."""
    from dbpf_jax import experiments

    return experiments.load_config(experiments.builtin_configs().get(config, config))


def sweep_cell(config: str, index: int):
    """(sweep config, its cell `index`) for a built-in config name or a TOML path; a bad index exits naming --cell."""
    cfg = sweep_config(config)
    if not 0 <= index < len(cfg.cells):
        raise SystemExit(f"--cell: allowed 0..{len(cfg.cells) - 1}; got {index}")
    return cfg, cfg.cells[index]


def cell_trials(a):
    """(sweep config, cell, trial indices) for the parsed args."""
    cfg, cell = sweep_cell(a.config, a.cell)
    return cfg, cell, [int(x) for x in a.trials.split(",")]


def loop_config(variant: str = "base"):
    """The full preset's loop.LoopConfig with agent_ab.py's controller overrides (`variant`, 'base': none)."""
    import dataclasses

    from agent_ab import apply_overrides

    from dbpf_jax import loop

    lc = loop.LoopConfig.quality("full")
    return dataclasses.replace(lc, agent=apply_overrides(lc.agent, variant))


def variant_tag(variant: str) -> str:
    """A file-name suffix for a variant: '' for 'base', else '_' and its non-alphanumerics as '_'."""
    return "" if variant == "base" else "_" + "".join(ch if ch.isalnum() else "_" for ch in variant)


def write_json(folder, name: str, result: dict):
    """Write `result` as folder/name (indent 1, the folder made if need be), say where; return the path."""
    import json
    from pathlib import Path

    dest = Path(folder)
    dest.mkdir(parents=True, exist_ok=True)
    path = dest / name
    path.write_text(json.dumps(result, indent=1))
    print("wrote", path)
    return path


def episodes(a, variant: str = "base"):
    """(sweep config, cell, trial indices, loop.Episodes on C MuJoCo at the full preset with `variant`)."""
    from dbpf_jax import loop

    cfg, cell, trials = cell_trials(a)
    return cfg, cell, trials, loop.Episodes(cell, "cpu", loop_config(variant))


def run(a, cfg, cell, ep, trials, on_tick):
    """Run the trials' episodes in one batch with on_tick; returns their results."""
    from dbpf_jax import loop

    return loop.run_cpu(ep, a.method, [cfg.trial_seed(cell, a.method, i) for i in trials], on_tick=on_tick)[0]


def track_targets(ep, k, state, cmd):
    """For `loop.run_cpu(on_tick=...)`: at a depth-frame tick k, yield (i, data, z, p) for every episode i in Track.

    z is the target's approach axis (into the surface); p its position with the Kalman look-ahead taken back off
    (the Track target leads the bin by v_bin * lookahead, about 8 mm at 8 cm/s; the bin's true velocity is used).
    """
    from dbpf_jax import task

    if k % ep.cfg.agent.depth_every:
        return
    bin_dof = np.asarray(ep.env.ids["bin_dof"])  # the bin's x, y slides
    modes, T = np.asarray(cmd.mode), np.asarray(cmd.T_target, np.float64)
    for i, d in enumerate(state.datas):
        if modes[i] == task.Mode.TRACK:
            yield i, d, T[i, :3, 2], T[i, :3, 3] - np.append(d.qvel[bin_dof] * ep.cfg.agent.lookahead, 0.0)
