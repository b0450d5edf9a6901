"""The identified beliefs of companion.config.IDENTIFIED_BELIEFS are what the fit gives."""

import numpy as np
import pytest

from companion.config import IDENTIFIED_BELIEFS
from companion.identify import identify_belief, identify_preset
from companion.plant import PRESETS, Plant
from companion.setpoints import drag_feedforward


@pytest.mark.slow
@pytest.mark.parametrize("name", ["arducopter-4.5", "px4-sih-accel"])
def test_identified_beliefs_are_reproduced_by_the_fit(name):
    fit = identify_belief(PRESETS[name], 0.2, 0.6096)
    ref = IDENTIFIED_BELIEFS[name]
    assert fit.inner.delay_s == pytest.approx(ref["delay_s"], abs=0.01)
    assert fit.inner.tau_s == pytest.approx(ref["tau_s"], abs=0.01)
    assert fit.inner.drag_per_s == pytest.approx(ref["drag_per_s"], abs=0.02)
    assert fit.rms_m_s2 == pytest.approx(ref["model_error_m_s2"], rel=0.1)
    # the fit explains the flight better than the preset's own step-test figures do
    from companion.identify import _residuals, flight_record

    p = PRESETS[name]
    cmd, P, V = flight_record(p, 0.2, 0.6096)
    raw = _residuals(np.array([p.delay_s, p.tau_s, p.drag_per_s]), 0.2, cmd, P, V)[50:]
    assert fit.rms_m_s2 < float(np.sqrt(np.mean(raw**2)))


@pytest.mark.slow
def test_velocity_ff_belief_is_reproduced_and_flown_with_the_drag_feedforward():
    fit = identify_preset("px4-sih-velff")
    ref = IDENTIFIED_BELIEFS["px4-sih-velff"]
    # the drag law fed forward is the preset's own (fitted to PX4's responses)
    assert fit.drag_ff_per_s == ref["drag_ff_per_s"] == PRESETS["px4-sih-velff"].drag_per_s
    assert fit.drag_ff_quad_per_m == ref["drag_ff_quad_per_m"]
    assert ref["drag_ff_quad_per_m"] == PRESETS["px4-sih-velff"].drag_quad_per_m
    assert fit.inner.delay_s == pytest.approx(ref["delay_s"], abs=0.01)
    assert fit.inner.tau_s == pytest.approx(ref["tau_s"], abs=0.01)
    assert fit.inner.drag_per_s == pytest.approx(ref["drag_per_s"], abs=0.02)
    assert fit.rms_m_s2 == pytest.approx(ref["model_error_m_s2"], rel=0.1)
    # with the feed-forward the stack's velocity loop has (almost) no drag left to fight, and
    # what is left explains the flight better than the acceleration mode's belief does
    assert fit.inner.drag_per_s < 0.1 * IDENTIFIED_BELIEFS["px4-sih-accel"]["drag_per_s"]
    assert fit.rms_m_s2 < IDENTIFIED_BELIEFS["px4-sih-accel"]["model_error_m_s2"]


def _cruise(name: str, drag_ff: tuple[float, float]) -> tuple[float, float]:
    """Final speed and position error of a plan that accelerates at 0.5 m/s^2 to the
    formation's 0.9144 m/s and cruises, 30 s, sent as companion.setpoints sends it."""
    params = PRESETS[name]
    plant = Plant(params, np.zeros((1, 2)), np.zeros((1, 2)), 0.02)
    v = 0.0
    for _ in range(150):
        u = min(0.5, (0.9144 - v) / 0.2)
        v_mid = v + 0.5 * u * 0.2
        vel = np.array([[v_mid, 0.0]]) if params.setpoint_mode == "velocity_ff" else None
        for _ in range(10):
            ff = drag_feedforward(np.array([[v_mid, 0.0]]), *drag_ff)
            plant.step(np.array([[u, 0.0]]) + ff, vel)
        v += u * 0.2
    planned = 0.9144 * 30.0 - 0.9144**2 / (2 * 0.5)
    return float(plant.v[0, 0]), float(plant.p[0, 0] - planned)


def test_drag_feedforward_holds_the_formation_speed_on_px4():
    ref = IDENTIFIED_BELIEFS["px4-sih-velff"]
    v_ff, err_ff = _cruise("px4-sih-velff", (ref["drag_ff_per_s"], ref["drag_ff_quad_per_m"]))
    v_no, err_no = _cruise("px4-sih-velff", (0.0, 0.0))
    # PX4's velocity loop alone (P gain 1.84 /s, small I) trails the target by drag v / kv
    assert v_no < 0.86 and err_no < -4.0
    assert v_ff == pytest.approx(0.9144, abs=0.03) and abs(err_ff) < 1.2


def test_ideal_plant_needs_no_fit():
    fit = identify_belief(PRESETS["ideal"], 0.2, 0.6)
    assert fit.inner.ideal and fit.model_error_m_s2 == 0.0
