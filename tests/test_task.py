"""Resight policy (Alg. 1) in closed-form cases, and the task model's mode sequence on scripted inputs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dbpf_jax.poses import suction_pose
from dbpf_jax.task import (Ablation, Mode, Perception, TaskConfig, TaskInputs, init_task, resight,
                           funnel, scaled_n_min, target_seen, task_step)

CFG = TaskConfig(n_min=100)
S_OPT = suction_pose(jnp.array([0.5, 0.0, 0.1]), jnp.array([0.0, 0.0, 1.0]))
R = jnp.array([0.02, 0.0, 0.0])


def perc(n=500, m=0.6, s=S_OPT, found=True, fresh=True, seen=False):
    return Perception(fresh=jnp.asarray(fresh), found=jnp.asarray(found), s_opt=s,
                      n_points=jnp.asarray(n, jnp.int32), m_tam=jnp.asarray(m), target_seen=jnp.asarray(seen))


def test_resight_tracks_a_good_view():
    track, s = resight(CFG, perc(), S_OPT, jnp.asarray(True), R)
    assert bool(track)
    np.testing.assert_allclose(s[:3, 3], S_OPT[:3, 3] + R, atol=1e-7)


def test_resight_surpasses_each_poor_observation():
    prev = S_OPT.at[:3, 3].add(jnp.array([0.01, 0.0, 0.0]))
    far = S_OPT.at[:3, 3].add(jnp.array([0.0, 0.2, 0.0]))
    cases = [perc(n=50), perc(m=0.1), perc(s=far)]  # occlusion, oblique view, FOV jump
    for p in cases:
        track, s = resight(CFG, p, prev, jnp.asarray(True), R)
        assert not bool(track)
        np.testing.assert_allclose(s[:3, 3], prev[:3, 3] + 1.3 * R + R, atol=1e-6)


def test_shift_needs_loss_tracks_a_change_of_choice_while_the_target_is_seen():
    """With `shift_needs_loss`, a jump of the chosen pose is a FOV limitation only when the tracked object is out of
    view: seen, the new choice is tracked; not seen, Surpass as before. The other two tests are unchanged.
    `shift_needs_loss=False` is the paper's test as written: any jump is a Surpass."""
    prev = S_OPT.at[:3, 3].add(jnp.array([0.01, 0.0, 0.0]))
    far = S_OPT.at[:3, 3].add(jnp.array([0.0, 0.2, 0.0]))
    loss = TaskConfig(n_min=100)  # the default
    as_written = TaskConfig(n_min=100, shift_needs_loss=False)
    track, s = resight(loss, perc(s=far, seen=True), prev, jnp.asarray(True), R)
    assert bool(track)
    np.testing.assert_allclose(s[:3, 3], far[:3, 3] + R, atol=1e-6)
    assert not bool(resight(loss, perc(s=far, seen=False), prev, jnp.asarray(True), R)[0])
    assert not bool(resight(as_written, perc(s=far, seen=True), prev, jnp.asarray(True), R)[0])  # any jump
    for p in (perc(n=50, seen=True), perc(m=0.1, seen=True)):  # occlusion and oblique view still Surpass
        assert not bool(resight(loss, p, prev, jnp.asarray(True), R)[0])


def test_target_seen_counts_usable_candidates_near_the_tracked_target():
    st = init_task().replace(s_prev=S_OPT, has_prev=jnp.asarray(True))
    t = S_OPT[:3, 3]
    pos = jnp.stack([t + jnp.array([0.0, 0.069, 0.0]), t + jnp.array([0.0, 0.071, 0.0]), t + 0.3])
    # threshold ||r|| + eps_shift = 0.02 + 0.05: only the first lies inside, and only if usable
    assert bool(target_seen(jnp.array([True, True, True]), pos, st, R, CFG))
    assert not bool(target_seen(jnp.array([False, True, True]), pos, st, R, CFG))
    assert not bool(target_seen(jnp.array([True, True, True]), pos, st.replace(has_prev=jnp.asarray(False)), R, CFG))


def test_scaled_n_min():
    assert scaled_n_min(640, 480) == 1024
    assert scaled_n_min(160, 120) == 64


def _inputs(t, T_tool, force=0.0, attached=False, bin_x=0.0, p=None):
    T_bin = jnp.eye(4).at[0, 3].set(bin_x)
    return TaskInputs(t=jnp.asarray(t), dt=jnp.asarray(0.02), T_tool=T_tool, force=jnp.asarray(force),
                      attached=jnp.asarray(attached), bin_seen=jnp.asarray(True), T_bin=T_bin,
                      r=jnp.zeros(3), v_bin=jnp.array([0.06, 0.0, 0.0]),
                      perception=p if p is not None else perc(fresh=False))


def test_mode_sequence_wait_to_done():
    step = jax.jit(lambda s, u: task_step(CFG, Ablation.for_method("dbpf"), s, u))
    st = init_task()
    far = jnp.eye(4).at[:3, 3].set(jnp.array([0.3, 0.3, 0.6]))
    st, out = step(st, _inputs(0.0, far))
    assert int(st.mode) == Mode.OBSERVE
    st, out = step(st, _inputs(0.02, far, p=perc()))
    assert int(st.mode) == Mode.TRACK
    np.testing.assert_allclose(out.T_target[:3, 3], S_OPT[:3, 3] - 0.10 * S_OPT[:3, 2], atol=1e-6)
    st, out = step(st, _inputs(0.04, out.T_target))  # tool at the hover pose -> approach
    assert int(st.mode) == Mode.APPROACH
    np.testing.assert_allclose(out.v_ref, [0.06, 0.0, -0.05], atol=1e-6)  # v_bin + alpha_v N_z (Eq. 10)
    touch = S_OPT.at[2, 3].add(0.01)  # the object's surface is 1 cm above the perceived one
    st, out = step(st, _inputs(0.06, touch, force=3.0))
    assert int(st.mode) == Mode.PICK and bool(out.vacuum)
    # no seal yet: the cup is held lightly pressed where it touched (not where perception put the surface),
    # riding with the bin, and does not lift
    np.testing.assert_allclose(out.T_target[:3, 3], touch[:3, 3] + CFG.seal_press * S_OPT[:3, 2], atol=1e-6)
    st, out = step(st, _inputs(0.065, touch, bin_x=0.02))
    np.testing.assert_allclose(out.T_target[:3, 3], touch[:3, 3] + CFG.seal_press * S_OPT[:3, 2]
                               + jnp.array([0.02, 0.0, 0.0]), atol=1e-6)
    st, out = step(st, _inputs(0.07, S_OPT, attached=True))
    np.testing.assert_allclose(out.T_target[:3, 3], S_OPT[:3, 3] + jnp.array([0.0, 0.0, CFG.lift]), atol=1e-6)
    lifted = S_OPT.at[2, 3].add(0.25)
    st, out = step(st, _inputs(0.08, lifted, attached=True))
    assert int(st.mode) == Mode.DONE


def test_no_resight_always_tracks_and_waits_outside_region():
    st = init_task()
    far = jnp.eye(4)
    st, _ = task_step(CFG, Ablation.for_method("dbpf"), st, _inputs(0.0, far, bin_x=1.0))
    assert int(st.mode) == Mode.WAIT  # bin not yet in the picking region
    st, _ = task_step(CFG, Ablation.for_method("dbpf"), st, _inputs(0.0, far))
    st_rs, _ = task_step(CFG, Ablation.for_method("dbpf"), st, _inputs(0.02, far, p=perc(n=10)))
    st_nors, _ = task_step(CFG, Ablation.for_method("dbpf-no-rs"), st, _inputs(0.02, far, p=perc(n=10)))
    assert int(st_rs.mode) == Mode.SURPASS and int(st_nors.mode) == Mode.TRACK


def test_surpass_leads_the_tracked_target_without_running_away():
    """Poor frames keep the tracked target (riding with the bin) and lead it by (sigma + 1) r at the hover
    distance; after max_surpass of them in a row the target is given up and a far s_opt is accepted."""
    cfg = TaskConfig(n_min=100, max_surpass=4)
    abl = Ablation.for_method("dbpf")
    r = jnp.array([0.01, 0.0, 0.0])
    far = jnp.eye(4).at[:3, 3].set(jnp.array([0.3, 0.3, 0.6]))

    def inputs(bin_x, p):
        T_bin = jnp.eye(4).at[0, 3].set(bin_x)
        return TaskInputs(t=jnp.asarray(0.0), dt=jnp.asarray(0.02), T_tool=far, force=jnp.asarray(0.0),
                          attached=jnp.asarray(False), bin_seen=jnp.asarray(True), T_bin=T_bin, r=r,
                          v_bin=jnp.array([0.1, 0.0, 0.0]), perception=p)

    st, _ = task_step(cfg, abl, init_task(), inputs(0.0, perc(fresh=False)))
    st, _ = task_step(cfg, abl, st, inputs(0.0, perc()))  # Track S_OPT at bin x = 0
    assert int(st.mode) == Mode.TRACK
    for j in range(1, 4):  # three occluded frames while the bin moves on by 1 cm a frame
        bx = 0.01 * j
        st, out = task_step(cfg, abl, st, inputs(bx, perc(n=10)))
        assert int(st.mode) == Mode.SURPASS and bool(st.has_prev)
        want = S_OPT[:3, 3] + jnp.array([bx, 0, 0]) + 2.3 * r - 0.10 * S_OPT[:3, 2]
        np.testing.assert_allclose(out.T_target[:3, 3], want, atol=1e-6)  # no compounding
    st, _ = task_step(cfg, abl, st, inputs(0.04, perc(n=10)))  # the 4th in a row: give the target up
    assert not bool(st.has_prev)
    moved = S_OPT.at[:3, 3].add(jnp.array([0.0, 0.2, 0.0]))  # 20 cm away: would fail the shift test
    st, out = task_step(cfg, abl, st, inputs(0.05, perc(s=moved)))
    assert int(st.mode) == Mode.TRACK
    np.testing.assert_allclose(out.T_target[:3, 3], moved[:3, 3] + r - 0.10 * moved[:3, 2], atol=1e-6)


@pytest.mark.parametrize("field, value", [("grasp_depth", -0.01), ("grasp_depth", 0.2), ("grasp_clearance", 0.5),
                                          ("grasp_backoff", (0.0,)), ("lookahead", 3.0), ("depth_every", 0),
                                          ("approach_funnel", 0.0), ("approach_funnel", 0.5),
                                          ("approach_lateral", -1.0), ("env_weight", -1.0), ("env_brake", 2.0)])
def test_dbpf_config_bad_values_name_the_field(field, value):
    from dbpf_jax.agent import DBPFConfig

    with pytest.raises(ValueError, match=f"DBPFConfig.{field} (entries )?must"):
        DBPFConfig(**{field: value})


def test_fast_preset_keeps_the_default_motion_settings_but_the_sizes():
    """DBPFConfig.fast() shrinks MPPI's samples and horizon only: the noise scale, temperature and task-space
    noise stay the default's (a preset built from a bare ControllerConfig dropped the task noise)."""
    import dataclasses

    from dbpf_jax.agent import DBPFConfig

    full, fast = DBPFConfig(), DBPFConfig.fast(particles=64, horizon=12)
    assert (fast.controller.mppi.num_samples, fast.controller.mppi.horizon) == (64, 12)
    sized = dict(num_samples=64, horizon=12, knots=min(8, 12))
    assert fast.controller == dataclasses.replace(full.controller, mppi=dataclasses.replace(full.controller.mppi,
                                                                                             **sized))
    assert fast.approach_lateral == full.approach_lateral
    assert DBPFConfig.controller_sized(64, 12) == fast.controller
    assert DBPFConfig.controller_sized(500, 30) == full.controller  # the default's own sizes give it back


@pytest.mark.parametrize("lateral, want_g", [(0.0, 1.0), (0.005, 0.75), (0.01, 0.5), (0.02, 0.0), (0.05, 0.0)])
def test_funnel_holds_the_depth_until_the_cup_is_back_near_the_axis(lateral, want_g):
    """A tilted press target; the tool 120 mm short of it along its axis and `lateral` beside it, width 20 mm:
    g = 1 - lateral / width clipped to [0, 1], the target on its line at depth (1 - g) * -120 mm, same rotation."""
    T = np.asarray(suction_pose(jnp.array([0.5, 0.1, 0.05]), jnp.array([0.3, -0.2, 1.0])), np.float64)
    n, side = T[:3, 2], T[:3, 0]
    p_tool = T[:3, 3] - 0.12 * n + lateral * side
    Tf, g = funnel(jnp.asarray(T, jnp.float32), jnp.asarray(p_tool, jnp.float32), jnp.float32(0.02))
    assert float(g) == pytest.approx(want_g, abs=1e-5)
    np.testing.assert_allclose(np.asarray(Tf[:3, 3]), T[:3, 3] - (1.0 - want_g) * 0.12 * n, atol=2e-6)
    np.testing.assert_allclose(np.asarray(Tf[:3, :3]), T[:3, :3], atol=0)
    np.testing.assert_allclose(np.asarray(Tf[3]), [0, 0, 0, 1], atol=0)
