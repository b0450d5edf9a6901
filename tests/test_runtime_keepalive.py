"""The setpoint keep-alive (companion/keepalive.py): what is "in force" (pure), and the sender
thread with its own deadline (a real thread on the real clock, a recording send)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from companion.clock import ScaledClock
from companion.keepalive import (
    ACCEL,
    CommandPlan,
    KeeperParams,
    SetpointKeeper,
    integrate_plans,
    keeper_gap_s,
)


def _plan(t_s: float, rows: int, ts: float = 0.2) -> CommandPlan:
    acc = np.array([[0.1 * (j + 1), -0.1 * (j + 1)] for j in range(rows)])
    return CommandPlan(t_s, ts, ACCEL, acc, np.zeros((rows, 2)))


def test_rows_in_force_then_a_brake_past_the_horizon():
    p = _plan(10.0, 3)
    assert [p.row_at(t) for t in (9.0, 10.0, 10.19, 10.2, 10.59, 10.6, 99.0)] == [
        0, 0, 0, 1, 2, 3, 3,
    ]  # fmt: skip
    assert p.end_s == pytest.approx(10.6)
    np.testing.assert_allclose(p.accel_at(10.3), [0.2, -0.2])
    np.testing.assert_allclose(p.accel_at(11.0), [0.0, 0.0])  # not safe any more: no input
    assert CommandPlan.brake(5.0, 0.2, 2).rows == 0


def test_prediction_follows_the_rows_the_keeper_sends():
    prev, cur = _plan(9.8, 1), _plan(10.0, 3)
    p0, v0 = np.zeros(2), np.array([1.0, 0.0])
    # from 9.9 (under prev) to 10.5 (cur rows 0, 1, 2), integrated by hand
    p, v = p0.copy(), v0.copy()
    for u, h in (
        (prev.accel[0], 0.1),
        (cur.accel[0], 0.2),
        (cur.accel[1], 0.2),
        (cur.accel[2], 0.1),
    ):
        p, v = p + v * h + 0.5 * u * h * h, v + u * h
    got = integrate_plans(p0, v0, 9.9, 10.5, cur, prev)
    np.testing.assert_allclose(got[0], p, atol=1e-12)
    np.testing.assert_allclose(got[1], v, atol=1e-12)
    # an on-time step (t_to = the next state time) sees row 0 only: as with one command
    one = integrate_plans(p0, v0, 9.9, 10.2, cur, prev)
    np.testing.assert_allclose(one[1], v0 + prev.accel[0] * 0.1 + cur.accel[0] * 0.2)


def test_prediction_flies_the_commands_with_the_belief_dead_time():
    """With the stack's dead time d the vehicle flies at tau what was sent at tau - d: the
    prediction must use the older rows for d after each switch (companion/keepalive.py)."""
    prev, cur = _plan(9.8, 1), _plan(10.0, 3)
    p0, v0 = np.zeros(2), np.array([1.0, 0.0])
    d = 0.12
    # from 9.9 to 10.5: prev's row until 10.12, cur's row 0 until 10.32, row 1 until 10.5
    p, v = p0.copy(), v0.copy()
    for u, h in ((prev.accel[0], 0.22), (cur.accel[0], 0.2), (cur.accel[1], 0.18)):
        p, v = p + v * h + 0.5 * u * h * h, v + u * h
    got = integrate_plans(p0, v0, 9.9, 10.5, cur, prev, delay_s=d)
    np.testing.assert_allclose(got[0], p, atol=1e-12)
    np.testing.assert_allclose(got[1], v, atol=1e-12)
    # and it is what a plant with that dead time does with those setpoints
    from companion.plant import Plant, PlantParams

    plant = Plant(PlantParams(delay_s=d), p0[None, :], v0[None, :], 0.002)
    for k in range(450):  # 9.6 .. 10.5 in 2 ms steps: the first 0.3 s only fill the delay line
        t = 9.6 + 0.002 * k
        plant.step((cur.accel_at(t) if t >= cur.t_s else prev.accel_at(t))[None, :])
        if t < 9.9 - 1e-9:
            plant.p[:], plant.v[:] = p0, v0
    np.testing.assert_allclose(plant.v[0], got[1], atol=2e-3)
    undelayed = integrate_plans(p0, v0, 9.9, 10.5, cur, prev)
    assert np.abs(plant.v[0] - undelayed[1]).max() > 10 * np.abs(plant.v[0] - got[1]).max()


def test_gap_is_a_quarter_of_the_stack_timeout_at_most():
    assert keeper_gap_s(0.2, 1.0) == pytest.approx(0.25)
    assert keeper_gap_s(0.2, 3.0) == pytest.approx(0.25)
    assert keeper_gap_s(1.0, 1.0) == pytest.approx(0.25)  # a slow period: the stack decides


class _Recorder:
    def __init__(self):
        self.sent: list[tuple[float, int]] = []

    def __call__(self, plan, row):
        self.sent.append((time.monotonic(), row))


def test_the_keeper_fills_in_while_the_loop_is_silent():
    rec = _Recorder()
    clock = ScaledClock(1.0)
    k = SetpointKeeper(rec, clock.now, clock.wall_s, KeeperParams(max_gap_s=0.1, row_grace_s=0.01))
    k.start()
    try:
        t0 = time.monotonic()
        k.send_plan(_plan(clock.now(), 3, ts=0.1))  # the loop's one setpoint, then silence
        # the main thread holds the GIL in pure Python meanwhile (a model build)
        end = time.monotonic() + 0.8
        x = 0
        while time.monotonic() < end:
            x += 1
    finally:
        k.stop()
    times = np.array([t for t, _ in rec.sent]) - t0
    rows = [r for _, r in rec.sent]
    # the plan's rows in order (on an idle machine each one: 0, 1, 2), then brakes, re-sent
    assert rows[0] == 0 and rows == sorted(rows) and rows[-1] == 3 and rows.count(3) >= 2
    assert np.max(np.diff(times)) < 0.5, np.diff(times)  # half of PX4's COM_OF_LOSS_T
    assert k.sends == len(rec.sent) - 1 and k.brakes >= 1


def test_the_keeper_sends_only_after_its_deadline_or_after_disable_never():
    """The loop sends a fresh plan every 50 ms: a keeper send may only come once the loop has
    been silent for max_gap_s or a row of its last plan began (period + grace) - checked send by
    send, so that a loaded machine (a late sleep) cannot make the test wrong either way."""
    sends: list[tuple[float, bool]] = []  # (clock time, sent by the keeper thread)

    def send(plan, row):
        sends.append((clock.now(), threading.current_thread().name == "setpoint-keeper"))

    clock = ScaledClock(1.0)
    kp = KeeperParams(max_gap_s=0.15, row_grace_s=0.02)
    k = SetpointKeeper(send, clock.now, clock.wall_s, kp)
    k.start()
    try:
        for _ in range(16):
            k.send_plan(_plan(clock.now(), 5, ts=0.1))
            time.sleep(0.05)
        k.disable()
        n = len(sends)
        time.sleep(0.4)
        assert len(sends) == n  # disabled: silent
    finally:
        k.stop()
    last_loop = None
    for t, by_keeper in sends:
        if not by_keeper:
            last_loop = t
            continue
        assert last_loop is not None
        assert t - last_loop >= min(kp.max_gap_s, 0.1 + kp.row_grace_s) - 1e-3, (t, last_loop)
    assert sum(1 for _, kb in sends if not kb) == 16


def test_allowed_is_checked_before_every_keeper_send():
    rec = _Recorder()
    clock = ScaledClock(1.0)
    ok = threading.Event()
    ok.set()
    k = SetpointKeeper(
        rec, clock.now, clock.wall_s, KeeperParams(max_gap_s=0.05), allowed=ok.is_set
    )
    k.start()
    try:
        k.send_plan(CommandPlan.brake(clock.now(), 0.1, 2))
        time.sleep(0.2)
        assert k.sends >= 2
        ok.clear()  # e.g. the autopilot showed another mode
        n = len(rec.sent)
        time.sleep(0.3)
        assert len(rec.sent) == n
    finally:
        k.stop()
