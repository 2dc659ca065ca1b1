"""benchmarks/approach_replay.py's measures in closed form, and its input checks."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import approach_replay  # noqa: E402


def test_transmission_is_the_velocity_ellipsoid_along_the_direction():
    """J = [diag(a, b, c) | 0]: the ellipsoid's semi-axes are a, b, c; along (x + y) / sqrt 2 its radius is
    1 / sqrt(1 / 2a^2 + 1 / 2b^2)."""
    a, b, c = 0.7, 0.4, 0.1
    J = np.zeros((3, 7))
    J[:, :3] = np.diag([a, b, c])
    assert approach_replay.transmission(J, np.array([1.0, 0.0, 0.0])) == pytest.approx(a)
    assert approach_replay.transmission(J, np.array([0.0, 0.0, -1.0])) == pytest.approx(c)
    n = np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)
    assert approach_replay.transmission(J, n) == pytest.approx(1.0 / np.sqrt(0.5 / a ** 2 + 0.5 / b ** 2))


def test_summary_counts_arrivals_and_takes_medians():
    rows = [dict(arrived_s=0.8, lateral_mm_max=10.0, lateral_mm_at_arrival=4.0),
            dict(arrived_s=1.2, lateral_mm_max=30.0, lateral_mm_at_arrival=8.0),
            dict(arrived_s=None, lateral_mm_max=60.0, lateral_mm_at_arrival=None)]
    assert approach_replay.summary(rows) == dict(arrived=2, of=3, arrived_s_median=1.0, lateral_mm_max_median=30.0,
                                                 lateral_mm_at_arrival_median=6.0)


def test_bad_inputs_name_the_argument(tmp_path):
    with pytest.raises(SystemExit, match="--record"):
        approach_replay.main(["--record", str(tmp_path / "none.npz"), "--cell", "6", "--out", str(tmp_path)])
    np.savez(tmp_path / "r.npz", mode=np.zeros((3, 1)))
    with pytest.raises(SystemExit, match="lacks"):
        approach_replay.main(["--record", str(tmp_path / "r.npz"), "--cell", "6", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="--extra"):
        approach_replay.main(["--record", str(tmp_path / "r.npz"), "--cell", "6", "--extra", "0", "--out",
                              str(tmp_path)])
