"""The autopilot boot clock (companion/clock.py BootClock), fed values only: an autopilot clock
5 % slow or fast, reads in bursts, TIMESYNC round trips, and jumps (reboot, leap, pause)."""

from __future__ import annotations

import numpy as np
import pytest

from companion.clock import BootClock


def _stream(rate: float, n: int, rng, *, t0: float = 1000.0, boot0: float = 12.0):
    """50 Hz samples of an autopilot clock running at ``rate`` x team time.

    Returns (boot_s, measured team time, read team time): latency 1-3 ms, and the reader pauses
    150 ms in every 200 ms (a step waiting for its send time) and reads what queued at the end
    of the pause."""
    boot = boot0 + 0.02 * np.arange(n)
    taken = t0 + (boot - boot0) / rate
    arrive = taken + 0.001 + rng.exponential(0.001, n)
    phase = np.mod(arrive, 0.2)
    read = np.where(phase < 0.15, arrive - phase + 0.15, arrive) + rng.uniform(0, 2e-3, n)
    return boot, taken, read


def _online_errors(clk: BootClock, boot, taken, read) -> np.ndarray:
    err = np.empty(boot.size)
    for k in range(boot.size):
        clk.add_sample(boot[k], read[k])
        err[k] = clk.to_team(boot[k]) - taken[k]
    return err


@pytest.mark.parametrize("rate", [0.95, 1.0, 1.05])
def test_follows_an_autopilot_clock_5_percent_slow_or_fast(rate):
    rng = np.random.default_rng(4)
    boot, taken, read = _stream(rate, 3000, rng)  # 60 s
    clk = BootClock()
    err = _online_errors(clk, boot, taken, read)
    assert np.max(read - taken) > 0.14  # dated by the read, samples would be 0.15 s late
    late = err[250:]  # after 5 s
    assert np.max(np.abs(late)) < 0.006, (rate, np.abs(late).max())
    assert clk.rate == pytest.approx(1.0 / rate - 1.0, abs=0.003)
    assert clk.resets == 0


def test_timesync_round_trips_remove_the_latency_bias():
    rng = np.random.default_rng(5)
    rate = 0.95
    boot, taken, read = _stream(rate, 1500, rng)
    clk = BootClock()
    err = np.empty(boot.size)
    for k in range(boot.size):
        clk.add_sample(boot[k], read[k])
        if k % 10 == 0:  # 5 Hz TIMESYNC: out 0.5-8 ms, back 0.5-8 ms (asymmetric at random)
            sent = taken[k] - rng.uniform(5e-4, 8e-3)
            rx = taken[k] + rng.uniform(5e-4, 8e-3)
            if k % 50 == 0:
                rx += 0.2  # a reply that queued: its loose bound must not pull the fit
            clk.add_timesync(boot[k], sent, rx)
        err[k] = clk.to_team(boot[k]) - taken[k]
    assert clk.using_timesync
    assert np.max(np.abs(err[250:])) < 0.004, np.abs(err[250:]).max()


def test_a_reboot_starts_a_new_clock():
    rng = np.random.default_rng(6)
    b1, t1, r1 = _stream(0.95, 1000, rng)
    # back 3 s later with time_boot at 0.5 s, now at the right speed
    b2, t2, r2 = _stream(1.0, 1000, rng, t0=t1[-1] + 3.0, boot0=0.5)
    clk = BootClock()
    _online_errors(clk, b1, t1, r1)
    err = _online_errors(clk, b2, t2, r2)
    assert clk.resets == 1
    assert np.max(np.abs(err[100:])) < 0.006  # within 2 s of the reboot


def test_a_leap_of_time_boot_forward_starts_a_new_clock():
    rng = np.random.default_rng(7)
    b, t, r = _stream(1.0, 2000, rng)
    b[1000:] += 10.0  # the autopilot's clock leapt 10 s ahead
    clk = BootClock()
    err = _online_errors(clk, b, t, r)
    assert clk.resets == 1
    assert np.max(np.abs(err[1100:])) < 0.006


def test_a_paused_autopilot_clock_is_followed_within_a_second():
    """A lockstep simulator that stalls: its clock stops 0.3 s, then runs on (offset +0.3 s)."""
    rng = np.random.default_rng(8)
    b, t, r = _stream(1.0, 2000, rng)
    t[1000:] += 0.3
    r[1000:] += 0.3
    clk = BootClock()
    err = _online_errors(clk, b, t, r)
    assert np.max(np.abs(err[:1000][250:])) < 0.006
    assert np.max(np.abs(err[1075:])) < 0.006  # 1.5 s after the stall
    assert np.max(err[1000:]) < 0.006  # meanwhile samples look older than they are, not newer


def test_no_evidence_and_bad_values():
    clk = BootClock()
    assert clk.to_team(5.0) is None and clk.rate == 0.0
    clk.add_sample(float("nan"), 3.0)
    clk.add_timesync(1.0, 2.0, 1.0)  # negative round trip
    clk.add_timesync(1.0, 2.0, 9.0)  # 7 s round trip
    assert clk.to_team(5.0) is None
    clk.add_sample(1.0, 101.0)
    assert clk.to_team(2.0) == pytest.approx(102.0)
