"""The identified beliefs of companion.config.IDENTIFIED_BELIEFS are what the fit gives."""

import numpy as np
import pytest

from companion.config import IDENTIFIED_BELIEFS
from companion.identify import identify_belief
from companion.plant import PRESETS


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


def test_ideal_plant_needs_no_fit():
    fit = identify_belief(PRESETS["ideal"], 0.2, 0.6)
    assert fit.inner.ideal and fit.model_error_m_s2 == 0.0
