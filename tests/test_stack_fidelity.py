"""The emulator, by default, responds like the real stacks (issue 12, "Emulator fidelity").

Every logged setpoint of the real ArduCopter 4.5.6 and PX4 1.15.4 SIH flights
(tests/data/stack_responses, a copy of ../shared/stack_responses) is replayed at its logged time
into a lockstep emulator over MAVLink (real pymavlink client, real UDP on 127.0.0.1), and the
emulator's LOCAL_POSITION_NED velocity is compared with the real one (tools/stack_fidelity.py).
The legacy plant (the emulator before the identified presets) is the control: it must miss the
same bars, or the bars would not test anything.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.plant import PRESETS
from tools.fit_stacks import arducopter_cases, px4_case, replay, rms_h
from tools.stack_fidelity import fly_case

ARDU = {c.name: c for c in arducopter_cases()}
ARDU_BAR_M_S = 0.05  # issue 12: within 0.05 m/s RMS of every real ArduCopter response
PX4_NORTH_BAR_M_S = 0.03  # the commanded axis (the fit's residual is 0.017 m/s)


@pytest.mark.parametrize("name", sorted(ARDU))
def test_ardupilot_flavour_replays_every_real_arducopter_response(name):
    case = ARDU[name]
    v = fly_case(case)  # default plant of the ardupilot flavour
    assert rms_h(v, case) < ARDU_BAR_M_S


def test_the_legacy_emulator_misses_the_arducopter_bar():
    # the stop cases are what the lag-only plant got wrong (no reference, no jerk limit)
    bad = [
        n
        for n in ("STOP_timeout", "STOP_vel0", "N1.0")
        if rms_h(fly_case(ARDU[n], "legacy"), ARDU[n]) > ARDU_BAR_M_S
    ]
    assert bad == ["STOP_timeout", "STOP_vel0", "N1.0"]


def test_stop_cases_keep_speed_hold_then_brake_like_the_real_copter():
    # STOP_timeout: the last acceleration stays for GUID_TIMEOUT (3 s), then a brake
    case = ARDU["STOP_timeout"]
    v = fly_case(case)[:, 0]
    t = case.t
    peak = t[np.argmax(v)]
    assert peak == pytest.approx(t[np.argmax(case.v[:, 0])], abs=0.15)
    assert v.max() == pytest.approx(case.v[:, 0].max(), abs=0.1)
    # STOP_afx0: afx = 0 holds the speed (no drag loss), the stream's end then brakes 3 s later
    case = ARDU["STOP_afx0"]
    v = fly_case(case)[:, 0]
    hold = (case.t > 6.0) & (case.t < 14.5)
    assert np.ptp(v[hold]) < 0.15 and v[hold].min() > 3.8
    assert abs(v[-1]) < 0.05


def test_px4_flavour_replays_the_sih_step_on_its_commanded_axis():
    case = px4_case()
    v = fly_case(case)
    north = float(np.sqrt(np.mean((v[:, 0] - case.v[:, 0]) ** 2)))
    assert north < PX4_NORTH_BAR_M_S
    legacy = fly_case(case, "legacy")
    assert float(np.sqrt(np.mean((legacy[:, 0] - case.v[:, 0]) ** 2))) > 3 * PX4_NORTH_BAR_M_S


def test_the_emulator_flies_the_same_physics_as_the_plant_replay():
    # the SITL and the in-process sim share companion/plant.py: the MAVLink replay and the plain
    # plant replay agree up to the emulator's tick-aligned timeout and float32 telemetry
    for case in (ARDU["N1.0"], px4_case()):
        plant = PRESETS["arducopter-4.5" if case.stack == "arducopter" else "px4-sih-accel"]
        a = fly_case(case)[:, :2]
        b = replay(plant, case)
        assert np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))) < 0.005
