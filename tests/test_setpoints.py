"""What a step sends (companion/setpoints.py): mid-row velocity targets and the drag feed-forward,
the same in the companion's command plan and in the in-process sim."""

import dataclasses

import numpy as np
import pytest

from companion.config import DEFAULT_CONFIG, IDENTIFIED_BELIEFS, load_scenario
from companion.scheme import Mode, VehicleScheme
from companion.setpoints import drag_feedforward, step_setpoints
from companion.team import run_team, summarize


@pytest.fixture(scope="module")
def paper_step():
    s = load_scenario(DEFAULT_CONFIG)
    sch = VehicleScheme(s, 0)
    x = np.concatenate([s.vehicles[0].position_m[:2], s.vehicles[0].velocity_m_s[:2]])
    res = sch.step(0.0, x, [])
    assert res.mode is Mode.NOMINAL and res.plan is not None and res.plan.feasible
    return s, x, res


def test_nominal_plan_rows_carry_mid_row_velocities(paper_step):
    s, x, res = paper_step
    ts = s.model.period_s
    acc, vel, ff = step_setpoints(res, x, ts)
    U = res.plan.inputs_self
    V = res.plan.states_self[:, 2:4]
    assert acc.shape == vel.shape == U.shape
    np.testing.assert_array_equal(acc[0], res.u)
    # the double integrator: v_j + u_j Ts / 2, the plan's velocity midway through row j
    np.testing.assert_allclose(vel, V[:-1] + 0.5 * ts * U, atol=1e-9)
    np.testing.assert_allclose(vel[0], x[2:] + 0.5 * ts * res.u, atol=1e-9)
    assert not ff.any()


def test_one_row_commands_and_a_nan_state(paper_step):
    s, x, res = paper_step
    em = dataclasses.replace(res, mode=Mode.EMERGENCY, plan=None)
    acc, vel, ff = step_setpoints(em, x, s.model.period_s, 0.2, 0.5)
    assert acc.shape == (1, 2)
    np.testing.assert_allclose(vel[0], x[2:] + 0.5 * s.model.period_s * res.u)
    np.testing.assert_allclose(ff, drag_feedforward(vel, 0.2, 0.5))
    _, vel, ff = step_setpoints(em, np.full(4, np.nan), s.model.period_s, 0.2, 0.5)
    assert np.isnan(vel).all() and not ff.any()  # no velocity, no feed-forward on a guess


def test_drag_feedforward_is_the_plants_drag_law():
    v = np.array([[0.6, -0.8, 0.3]])
    ff = drag_feedforward(v, 0.1, 0.5)
    # quadratic on the horizontal speed (1.0 m/s here), linear on every axis
    np.testing.assert_allclose(ff, [[0.06 + 0.3, -0.08 - 0.4, 0.03]])
    assert not drag_feedforward(v, 0.0, 0.0).any()


def test_sim_sends_the_feedforward_and_reaches_formation_on_px4():
    """launch_three on the PX4 SIH plant with velocity + feed-forward setpoints: with the
    preset's drag law fed forward the team joins; without it (same belief) PX4's velocity loop
    trails the plan by drag v / kv and the tube keeps re-anchoring. Before the stop lead
    (docs/ROBUST.md) that team never formed in 30 s; with it, it forms, but late (25.0 s
    against 12.4 s, twice the re-anchors). The preset's estimate error is left out here: it is
    a disturbance of its own (test_plant), not the drag law."""
    s = load_scenario("configs/launch_three_px4.toml")
    assert s.plant.nav_velocity_error_m_s > 0  # the preset has it; this test flies without
    quiet = dataclasses.replace(
        s.plant,
        nav_velocity_error_m_s=0.0,
        nav_velocity_error_east_m_s=0.0,
        nav_position_error_m=0.0,
    )
    s = dataclasses.replace(s, plant=quiet)
    ident = IDENTIFIED_BELIEFS["px4-sih-velff"]
    assert s.belief.drag_ff_per_s == ident["drag_ff_per_s"]
    assert s.belief.drag_ff_quad_per_m == ident["drag_ff_quad_per_m"]
    with_ff = summarize(run_team(s, duration_s=30.0))
    bel = dataclasses.replace(s.belief, drag_ff_per_s=0.0, drag_ff_quad_per_m=0.0)
    without = summarize(run_team(dataclasses.replace(s, belief=bel), duration_s=30.0))
    assert with_ff["collisions"] == 0 and without["collisions"] == 0
    assert with_ff["time_to_formation_s"] is not None
    assert with_ff["emergency_events"] == 0
    late = without["time_to_formation_s"]
    assert (
        without["emergency_events"] > 0
        or late is None
        or late > 1.5 * with_ff["time_to_formation_s"]
    )
