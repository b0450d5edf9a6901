"""tools/fit_flight.py: the belief fitted from companion tlogs (real pymavlink encoding) of a
flight whose truth is known: a plant with dead time and lag, an autopilot boot clock 3 % slow,
and reads that stamp each sample up to 80 ms late (dated by tools.launch.sample_times)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import DEFAULT_CONFIG, load_scenario
from companion.plant import Plant, PlantParams
from companion.step import STEP_FIELDS, STEP_NAME
from mavlink_bridge.connection import mavlink
from mavlink_bridge.tlog import TlogWriter
from tools.fit_flight import fit_flight, main

DELAY, TAU, TS = 0.12, 0.05, 0.2
SCENARIO = load_scenario(DEFAULT_CONFIG)  # the paper preset: Ts = 0.2 s, planar


def _fly(path, vid: int, seed: int, noise_m_s2: float = 0.0, periods: int = 400) -> None:
    """Vehicle ``vid``'s tlog as a companion writes it: its fstep records (sysid vid) at each
    command, the autopilot's (compid 1) origin and LOCAL_POSITION_NED at 50 Hz."""
    rng = np.random.default_rng(seed)
    comp = mavlink.MAVLink(None, srcSystem=vid, srcComponent=191)
    ap = mavlink.MAVLink(None, srcSystem=vid, srcComponent=1)
    sub = 10
    plant = Plant(
        PlantParams(delay_s=DELAY, tau_s=TAU), np.zeros((1, 2)), np.zeros((1, 2)), TS / sub
    )
    t_wall0, rate = 1.8e9, 0.97  # team clock = wall clock; the autopilot's runs 3 % slow
    w = TlogWriter(path)
    o = SCENARIO.team_frame
    origin = ap.gps_global_origin_encode(
        int(round(o.lat_deg * 1e7)), int(round(o.lon_deg * 1e7)), int(round(o.alt_m * 1e3)), 0
    )
    origin.pack(ap)
    w.write_msg(origin, t_wall0 - 1.0)
    goal = np.zeros(2)
    for k in range(periods):
        t = k * TS
        if k % 15 == 0:
            goal = plant.p[0] + rng.uniform(-8, 8, 2)
        u = np.clip(0.5 * (goal - plant.p[0]) - 1.2 * plant.v[0], -0.6, 0.6)
        d = [math.nan] * 58
        for key in ("t_s", "mode", "reason", "solve_ms", "n_neighbours", "n_stale", "late_ms"):
            d[STEP_FIELDS[key]] = 0.0
        d[STEP_FIELDS["state_age_s"]] = 0.0
        d[STEP_FIELDS["u"]], d[STEP_FIELDS["u"] + 1] = u
        d[STEP_FIELDS["step"]] = k
        m = comp.debug_float_array_encode(int((t_wall0 + t) * 1e6), STEP_NAME, k & 0xFFFF, d)
        m.pack(comp)
        w.write_msg(m, t_wall0 + t)
        for j in range(sub):
            a = u + (rng.normal(0, noise_m_s2, 2) if noise_m_s2 else 0.0)
            plant.step(a[None, :])
            if j % 2 == 1:  # 50 Hz samples, read 0-80 ms after they were taken
                ts = t + (j + 1) * TS / sub
                p, v = plant.p[0], plant.v[0]
                lp = ap.local_position_ned_encode(
                    int(ts * rate * 1e3), p[0], p[1], -10.0, v[0], v[1], 0.0
                )
                lp.pack(ap)
                w.write_msg(lp, t_wall0 + ts + rng.uniform(0.0, 0.08))
    w.close()


def test_fit_recovers_the_delay_and_lag_of_the_flight(tmp_path):
    for i in (1, 2):
        _fly(tmp_path / f"vehicle_{i}.tlog", i, seed=i)
    fit = fit_flight([tmp_path], SCENARIO)
    assert fit.vehicles == 2
    assert fit.inner.delay_s + fit.inner.tau_s == pytest.approx(DELAY + TAU, abs=0.03)
    assert fit.inner.delay_s == pytest.approx(DELAY, abs=0.04)
    assert fit.inner.drag_per_s < 0.05
    assert fit.rms_m_s2 < 0.03
    # the double integrator explains the same flight far worse
    from companion.robust import InnerLoop

    di = fit_flight([tmp_path], SCENARIO, config_inner=InnerLoop()).config_rms_m_s2
    assert di > 3 * fit.rms_m_s2


def test_acceleration_noise_shows_as_model_error(tmp_path):
    _fly(tmp_path / "vehicle_1.tlog", 1, seed=3, noise_m_s2=0.3)
    fit = fit_flight([tmp_path], SCENARIO)
    # white noise per 20 ms sub-step averages to 0.3 / sqrt(10) over a period
    assert fit.rms_m_s2 == pytest.approx(0.3 / math.sqrt(10), rel=0.3)
    assert abs(fit.autocorr_lag1) < 0.2


def test_cli_errors_are_clear(tmp_path, capsys):
    assert main([str(tmp_path)]) == 2
    assert "no vehicle_*.tlog" in capsys.readouterr().err
    assert main([str(tmp_path), "--config", str(tmp_path / "missing.toml")]) == 2
    (tmp_path / "vehicle_1.tlog").write_bytes(b"\x00garbage" * 50)
    assert main([str(tmp_path)]) == 2
