"""The baselines of Table II (Section IV-C): Sense-Plan-Act, position-based visual servoing, LSPPA.

`make_baseline(name, cfg, params, scorer, planner) -> (init, step)` has agent.make_dbpf's signature, so the closed
loops (loop.run_cpu, loop_mjx.run_mjx) run a baseline by swapping the controller (`loop.Episodes.controller`).
Host-side planning (OMPL RRT-Connect, a PRM roadmap, Ruckig) is in `planning`, called through jax.pure_callback.
"""

from dbpf_jax.baselines.controller import (BASELINES, PLANNED, BaselineConfig, BaselineState, Plan, ablation,
                                           make_baseline, make_planner, servo_velocity)

__all__ = ["BASELINES", "PLANNED", "BaselineConfig", "BaselineState", "Plan", "ablation", "make_baseline",
           "make_planner", "servo_velocity"]
