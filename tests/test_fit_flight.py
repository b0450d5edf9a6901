"""tools/fit_flight.py: the belief fitted from companion tlogs (real pymavlink encoding) of a
flight whose truth is known: a plant with dead time and lag, an autopilot boot clock 3 % slow,
and reads that stamp each sample up to 80 ms late."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.plant import Plant, PlantParams
from companion.step import STEP_FIELDS, STEP_NAME
from mavlink_bridge.connection import mavlink
from mavlink_bridge.tlog import TlogWriter
from tools.fit_flight import boot_to_stamp, fit_flight, main

DELAY, TAU, TS = 0.12, 0.05, 0.2


def _fly(path, seed: int, noise_m_s2: float = 0.0, periods: int = 400) -> None:
    """One vehicle's tlog: fstep records at each command, LOCAL_POSITION_NED at 50 Hz."""
    rng = np.random.default_rng(seed)
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    sub = 10
    plant = Plant(
        PlantParams(delay_s=DELAY, tau_s=TAU), np.zeros((1, 2)), np.zeros((1, 2)), TS / sub
    )
    t_wall0, rate = 1.8e9, 0.97  # the autopilot's clock runs 3 % slow
    w = TlogWriter(path)
    goal = np.zeros(2)
    for k in range(periods):
        t = k * TS
        if k % 15 == 0:
            goal = plant.p[0] + rng.uniform(-8, 8, 2)
        u = np.clip(0.5 * (goal - plant.p[0]) - 1.2 * plant.v[0], -0.6, 0.6)
        d = [math.nan] * 58
        d[STEP_FIELDS["u"]], d[STEP_FIELDS["u"] + 1] = u
        d[STEP_FIELDS["step"]] = k
        m = enc.debug_float_array_encode(int(t * 1e6), STEP_NAME, k & 0xFFFF, d)
        m.pack(enc)
        w.write_msg(m, t_wall0 + t)
        for j in range(sub):
            a = u + (rng.normal(0, noise_m_s2, 2) if noise_m_s2 else 0.0)
            plant.step(a[None, :])
            if j % 2 == 1:  # 50 Hz samples, read 0-80 ms after they were taken
                ts = t + (j + 1) * TS / sub
                p, v = plant.p[0], plant.v[0]
                lp = enc.local_position_ned_encode(
                    int(ts * rate * 1e3), p[0], p[1], -10.0, v[0], v[1], 0.0
                )
                lp.pack(enc)
                w.write_msg(lp, t_wall0 + ts + rng.uniform(0.0, 0.08))
    w.close()


def test_boot_clock_map_follows_rate_and_takes_the_least_delayed_reads():
    rng = np.random.default_rng(1)
    boot = np.arange(0.0, 60.0, 0.02)
    true = 100.0 + boot / 0.97
    stamp = true + rng.uniform(0.0, 0.08, boot.size)
    f = boot_to_stamp(boot, stamp)
    assert np.abs(f(boot) - true).max() < 0.01  # against 0-80 ms of read latency


def test_fit_recovers_the_delay_and_lag_of_the_flight(tmp_path):
    for i in (1, 2):
        _fly(tmp_path / f"vehicle_{i}.tlog", seed=i)
    fit = fit_flight([tmp_path])
    assert fit.vehicles == 2
    assert fit.inner.delay_s + fit.inner.tau_s == pytest.approx(DELAY + TAU, abs=0.03)
    assert fit.inner.delay_s == pytest.approx(DELAY, abs=0.04)
    assert fit.inner.drag_per_s < 0.05
    assert fit.rms_m_s2 < 0.03
    # the double integrator explains the same flight far worse
    from companion.robust import InnerLoop

    di = fit_flight([tmp_path], config_inner=InnerLoop()).config_rms_m_s2
    assert di > 3 * fit.rms_m_s2


def test_acceleration_noise_shows_as_model_error(tmp_path):
    _fly(tmp_path / "vehicle_1.tlog", seed=3, noise_m_s2=0.3)
    fit = fit_flight([tmp_path])
    # white noise per 20 ms sub-step averages to 0.3 / sqrt(10) over a period
    assert fit.rms_m_s2 == pytest.approx(0.3 / math.sqrt(10), rel=0.3)
    assert abs(fit.autocorr_lag1) < 0.2


def test_cli_errors_are_clear(tmp_path, capsys):
    assert main([str(tmp_path)]) == 2
    assert "no vehicle_*.tlog" in capsys.readouterr().err
    assert main([str(tmp_path), "--config", str(tmp_path / "missing.toml")]) == 2
    (tmp_path / "vehicle_1.tlog").write_bytes(b"\x00garbage" * 50)
    assert main([str(tmp_path)]) == 2
