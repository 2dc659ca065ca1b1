"""Host-side real-time adapter: 50 Hz joint targets -> jerk-limited 1 kHz joint commands (Ruckig).

The paper executes the first point of each MPPI solution at 50 Hz and interpolates below that with online
time-optimal, jerk-limited trajectories (Berscheid and Kroeger's Ruckig). `JointInterpolator` keeps one Ruckig
instance over the 7 joints: every controller tick sets a new target (position and velocity), every 1 ms
`step()` returns the next position command, always within the Franka position, velocity, acceleration and jerk
limits (scaled by `scale`, a safety margin). Plain NumPy; nothing here is jitted.
"""

from __future__ import annotations

import numpy as np
from ruckig import InputParameter, OutputParameter, Result, Ruckig

from dbpf_jax.robot import Panda


class JointInterpolator:
    """Jerk-limited interpolation of 7-joint targets at a fixed period.

    Args:
        panda: limits q_min, q_max, qd_max, qdd_max, qddd_max.
        q0: (7,) current joint positions (the robot at rest).
        dt: interpolation period (s), 0.001 for the Franka's 1 kHz interface.
        scale: fraction of the velocity, acceleration and jerk limits used (0, 1].
    """

    def __init__(self, panda: Panda, q0, dt: float = 0.001, scale: float = 0.9):
        if not 0 < scale <= 1:
            raise ValueError(f"JointInterpolator scale must be in (0, 1], got {scale}")
        if not 0 < dt <= 0.02:
            raise ValueError(f"JointInterpolator dt must be in (0, 0.02] s, got {dt}")
        self.q_min, self.q_max = np.asarray(panda.q_min, float), np.asarray(panda.q_max, float)
        self.v_max = scale * np.asarray(panda.qd_max, float)
        self.a_max = scale * np.asarray(panda.qdd_max, float)
        self.j_max = scale * np.asarray(panda.qddd_max, float)
        q0 = np.asarray(q0, float)
        if q0.shape != (7,) or not np.all(np.isfinite(q0)):
            raise ValueError(f"JointInterpolator q0 must be 7 finite joint positions, got {q0}")
        self.dt = dt
        self.otg = Ruckig(7, dt)
        self.inp = InputParameter(7)
        self.out = OutputParameter(7)
        self.inp.current_position = list(np.clip(q0, self.q_min, self.q_max))
        self.inp.current_velocity = [0.0] * 7
        self.inp.current_acceleration = [0.0] * 7
        self.inp.target_position = list(self.inp.current_position)
        self.inp.target_velocity = [0.0] * 7
        self.inp.target_acceleration = [0.0] * 7
        self.inp.max_velocity = list(self.v_max)
        self.inp.max_acceleration = list(self.a_max)
        self.inp.max_jerk = list(self.j_max)
        self.inp.min_position = list(self.q_min)
        self.inp.max_position = list(self.q_max)
        self.errors = 0  # Ruckig calls that failed (the command then holds with zero velocity)

    def set_target(self, q, qd) -> None:
        """New target state (7,) (7,) from the controller; clipped into the limits, NaN rejected."""
        q, qd = np.asarray(q, float), np.asarray(qd, float)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd))):
            q, qd = np.asarray(self.inp.current_position), np.zeros(7)  # hold where we are
        self.inp.target_position = list(np.clip(q, self.q_min, self.q_max))
        self.inp.target_velocity = list(np.clip(qd, -self.v_max, self.v_max))
        self.inp.target_acceleration = [0.0] * 7

    def step(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance one period: (q, qd, qdd) commands (7,) each."""
        res = self.otg.update(self.inp, self.out)
        if res not in (Result.Working, Result.Finished):
            self.errors += 1
            # hold: brake with the acceleration limit (stays jerk-feasible only approximately; counted)
            v = np.asarray(self.inp.current_velocity)
            v_new = v - np.clip(v, -self.a_max * self.dt, self.a_max * self.dt)
            q_new = np.clip(np.asarray(self.inp.current_position) + v_new * self.dt, self.q_min, self.q_max)
            self.inp.current_position, self.inp.current_velocity = list(q_new), list(v_new)
            self.inp.current_acceleration = list((v_new - v) / self.dt)
            return q_new, v_new, (v_new - v) / self.dt
        self.out.pass_to_input(self.inp)
        return (np.array(self.out.new_position), np.array(self.out.new_velocity),
                np.array(self.out.new_acceleration))
