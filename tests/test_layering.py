"""The controller and everything it uses never import the simulator (DESIGN.md): checked in a fresh process."""

import subprocess
import sys


def test_controller_side_imports_no_simulator():
    code = ("import sys, dbpf_jax, dbpf_jax.agent, dbpf_jax.task, dbpf_jax.marker, dbpf_jax.realtime; "
            "bad = [m for m in ('dbpf_jax.scene', 'dbpf_jax.sim', 'dbpf_jax.sim_cpu', 'dbpf_jax.sensors', 'mujoco') "
            "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
