"""Dating the autopilot's samples in a companion tlog (tools.launch.sample_times): the reads
come in bursts, the samples do not."""

from __future__ import annotations

import numpy as np

from tools.launch import sample_times


def _bursty_reads(boot0_s: float, team_minus_boot_s: float, n: int, rng) -> tuple:
    """50 Hz samples; the reader pauses 150 ms in every 200 ms (a step waiting for its send
    time) and reads what queued at the end of the pause, else within 0-2 ms."""
    boot = boot0_s + 0.02 * np.arange(n)
    taken = boot + team_minus_boot_s  # team time of each sample (the truth)
    phase = np.mod(taken, 0.2)
    paused = phase < 0.15
    read = np.where(paused, taken - phase + 0.15, taken) + rng.uniform(0, 0.002, n)
    return read, boot, taken


def test_samples_are_dated_when_taken_not_when_read():
    rng = np.random.default_rng(1)
    read, boot, taken = _bursty_reads(12.0, 1000.0, 4000, rng)
    assert np.max(read - taken) > 0.1  # by the read, some are 0.1 s late
    got = sample_times(read, boot)
    assert np.max(np.abs(got - taken)) < 0.003
    assert np.all(got <= read) and np.all(np.diff(got) >= 0)


def test_an_autopilot_reboot_starts_a_new_clock():
    rng = np.random.default_rng(2)
    r1, b1, t1 = _bursty_reads(50.0, 1000.0, 500, rng)
    r2, b2, t2 = _bursty_reads(0.5, t1[-1] + 3.0 - 0.5, 500, rng)  # back 3 s later, boot 0.5 s
    got = sample_times(np.concatenate([r1, r2]), np.concatenate([b1, b2]))
    assert np.max(np.abs(got - np.concatenate([t1, t2]))) < 0.003


def test_an_autopilot_clock_that_runs_slow_or_fast_is_followed():
    rng = np.random.default_rng(3)
    for rate in (0.97, 1.03):  # the autopilot's clock 3 % slow / fast
        read, boot, taken = _bursty_reads(5.0, 1000.0, 4000, rng)
        boot = 5.0 + (boot - 5.0) * rate
        got = sample_times(read, boot)
        assert np.max(np.abs(got - taken)) < 0.003, rate


def test_no_samples():
    assert sample_times(np.zeros(0), np.zeros(0)).size == 0
