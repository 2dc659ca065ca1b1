"""benchmarks/contact_trace.py's summary of a record: a hand-built record with a closed-form touch and approach."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import contact_trace  # noqa: E402

from dbpf_jax import task  # noqa: E402


def _record():
    """One trial, 10 ticks of 0.1 s: Track (ticks 0-1), Approach (2-5), Pick (6-9). The target's approach axis is
    world -z, its press pose 30 mm under a surface point at (0, 0, 0.1); the cup comes down on the line x = 20 mm,
    y = 0 and touches object 1 (a capsule) at tick 6 with a contact normal 30 deg off the tool axis."""
    n = 10
    mode = np.array([task.Mode.TRACK] * 2 + [task.Mode.APPROACH] * 4 + [task.Mode.PICK] * 4, int)[:, None]
    tgt_z = np.tile([0.0, 0.0, -1.0], (n, 1, 1))
    tgt_pos = np.tile([0.0, 0.0, 0.1 - 0.03], (n, 1, 1))  # press pose: 30 mm past the surface along -z
    heights = np.array([0.3, 0.3, 0.2, 0.16, 0.13, 0.11, 0.1, 0.1, 0.1, 0.1])
    cup_pos = np.stack([np.array([[0.02, 0.0, h]]) for h in heights])
    cup_dist = np.full((n, 1, 2), 0.2)
    cup_dist[6:, 0, 1] = -0.0005
    cup_cos = np.full((n, 1, 2), 1.0)
    cup_cos[:, 0, 1] = np.cos(np.radians(30.0))
    return dict(t=np.arange(n) * 0.1, mode=mode, cup_dist=cup_dist, cup_cos=cup_cos, cup_pos=cup_pos,
                cup_z=tgt_z.copy(), tgt_pos=tgt_pos, tgt_z=tgt_z, trials=np.array([7]), success=np.array([False]),
                failure=np.array(["no_seal_or_lift"]), types=np.array([["box", "capsule"]]))


def test_touch_and_approach_errors_in_closed_form():
    (row,) = contact_trace.summarise(_record(), press=0.03)
    assert row["trial"] == 7 and not row["success"] and row["failure"] == "no_seal_or_lift"
    (touch,) = row["touches"]
    # the last Approach tick (5): the cup 20 mm beside the line, 10 mm short of the surface point along the axis
    assert touch == dict(t=0.6, object=1, geom="capsule", normal_vs_tool_deg=30.0, tool_vs_target_deg=0.0,
                         lateral_miss_mm=20.0, axial_mm=10.0)
    (ap,) = row["approaches"]
    assert ap["t"] == 0.2 and ap["duration"] == pytest.approx(0.3) and ap["touched"]
    assert ap["lateral_axial_mm"] == {"0.0": [20.0, 100.0], "0.2": [20.0, 30.0]}  # ticks 2 and 4
    tot = contact_trace.totals([row], align_max_deg=25.0)
    assert tot["tilted_touches"] == 1 and tot["tilted_by_geom"] == {"capsule": 1} and tot["approach_timeouts"] == 0
    assert contact_trace.totals([row], align_max_deg=35.0)["tilted_touches"] == 0


@pytest.mark.parametrize("v, want", [((0.1, 0.0), -20.0), ((-0.1, 0.0), 20.0), ((0.0, 0.1), 0.0),
                                     ((0.002, 0.0), None)])
def test_miss_split_along_the_bins_motion(v, want):
    """The cup lies 20 mm on +x of the target's approach line: a bin moving along +x has the cup 20 mm ahead
    (-20: the target behind it), along -x 20 mm behind, along y none of the miss is along the motion; under
    5 mm/s there is no direction to split along."""
    z = _record()
    t = z["t"]
    z["bin_pos"] = np.stack([np.array([[v[0] * s, v[1] * s, 0.05]]) for s in t])
    (touch,) = contact_trace.summarise(z, press=0.03)[0]["touches"]
    assert touch["lateral_miss_mm"] == 20.0
    if want is None:
        assert touch["miss_along_motion_mm"] is None
    else:
        assert touch["miss_along_motion_mm"] == pytest.approx(want, abs=1e-6)
    tot = contact_trace.totals([contact_trace.summarise(z, press=0.03)[0]], align_max_deg=25.0)
    assert ("miss_along_motion_mm_median" in tot) == (want is not None)


def test_old_records_have_no_motion_split():
    (touch,) = contact_trace.summarise(_record(), press=0.03)[0]["touches"]
    assert "miss_along_motion_mm" not in touch


def test_approach_reports_the_plans_bin_distance():
    """d_dynamic over the Approach ticks 2-5 (10, -5, 20, 30 mm): min -5, median 15; none outside them counts."""
    z = _record()
    z["d_dynamic"] = np.array([[-0.5], [-0.5], [0.01], [-0.005], [0.02], [0.03], [-0.5], [-0.5], [-0.5], [-0.5]])
    (ap,) = contact_trace.summarise(z, press=0.03)[0]["approaches"]
    assert ap["d_dynamic_mm_min"] == -5.0 and ap["d_dynamic_mm_median"] == 15.0
    assert ap["plan_in_bin_frac"] == 0.25 and ap["lateral_mm_median"] == 20.0
    cost = np.zeros((10, 1, 5))
    cost[:, 0, 0] = np.arange(10.0)  # pose: 2, 3, 4, 5 in Approach
    cost[3, 0, 2] = 7.0  # bounds active at one of the four
    z["cost"] = cost
    (ap,) = contact_trace.summarise(z, press=0.03)[0]["approaches"]
    assert ap["plan_cost_median"] == {"pose": 3.5, "vel": 0.0, "bounds": 0.0, "env": 0.0, "self": 0.0}
    assert ap["plan_bounds_frac"] == 0.25
    tot = contact_trace.totals(contact_trace.summarise(z, press=0.03), align_max_deg=25.0)
    assert tot["approach_lateral_mm_median"] == 20.0
    assert tot["plan_in_bin_frac_mean"] == 0.25 and tot["plan_bounds_frac_mean"] == 0.25
    assert "d_dynamic_mm_min" not in contact_trace.summarise(_record(), press=0.03)[0]["approaches"][0]


def test_plan_and_servo_split():
    """The command of each tick is the next tick's measured tool plus 3 mm along x: the servo's gap is 3 mm and
    the commanded tool lies 23 mm beside the line, against the measured 20 mm."""
    z = _record()
    nxt = np.concatenate([z["cup_pos"][1:], z["cup_pos"][-1:]])
    z["cmd_pos"] = nxt + np.array([0.003, 0.0, 0.0])
    (ap,) = contact_trace.summarise(z, press=0.03)[0]["approaches"]
    assert ap["servo_gap_mm_median"] == 3.0 and ap["plan_lateral_mm_median"] == 23.0 and ap["lateral_mm_median"] == 20.0
    tot = contact_trace.totals(contact_trace.summarise(z, press=0.03), align_max_deg=25.0)
    assert tot["servo_gap_mm_median"] == 3.0 and tot["plan_lateral_mm_median"] == 23.0
