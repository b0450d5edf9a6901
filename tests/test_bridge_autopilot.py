"""Autopilot adapters against a tiny pymavlink autopilot double on 127.0.0.1.

The double (a thread with its own pymavlink socket) only answers COMMAND_ACKs in scripted ways
and sends HEARTBEAT / LOCAL_POSITION_NED / GPS_GLOBAL_ORIGIN: it tests the adapter's command
logic (retries, deadline, rejection), its setpoint encoding and its state conversion. Flying
against the SITL emulator is in tests/test_bridge_sitl.py.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from mavlink_bridge.autopilot import (
    MASK_ACCEL,
    MASK_VEL,
    MASK_VEL_ACCEL,
    ArduPilotAdapter,
    CommandRejected,
    CommandTimeout,
    HeartbeatTimeout,
    Px4Adapter,
    SetpointStreamNotFlowing,
    StateUnavailable,
)
from mavlink_bridge.connection import mavlink, open_connection
from mavlink_bridge.geo import GeoOrigin
from mavlink_bridge.testing import free_udp_port

TEAM = GeoOrigin(47.397742, 8.545594, 488.0)
AP_ORIGIN = GeoOrigin(47.398200, 8.546100, 490.0)  # this autopilot's own EKF origin
AP_SYSID = 7


class AutopilotDouble:
    """Scripted COMMAND_ACK responder. ``script[cmd]`` = list of responses per received copy:
    an int MAV_RESULT, None (stay silent), or "progress" (IN_PROGRESS now, ACCEPTED 0.2 s later).
    """

    def __init__(self, port: int, *, autopilot: int = mavlink.MAV_AUTOPILOT_PX4, custom_mode=0):
        self.conn = open_connection(
            f"udpout:127.0.0.1:{port}", source_system=AP_SYSID, source_component=1
        )
        self.autopilot = autopilot
        self.custom_mode = custom_mode
        self.base_mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        self.script: dict[int, list] = {}
        self.commands: list = []
        self.setpoints: list = []
        self.lpn = (1.0, 2.0, -3.0, 0.5, -0.25, 0.0)
        self.send_origin = False
        self.heartbeats = True
        self._later: list = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _ack(self, cmd: int, result: int, m) -> None:
        self.conn.mav.command_ack_send(cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())

    def _run(self) -> None:
        next_tx = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_tx:
                next_tx = now + 0.05
                if self.heartbeats:
                    self.conn.mav.heartbeat_send(
                        2, self.autopilot, self.base_mode, self.custom_mode, 4
                    )
                self.conn.mav.local_position_ned_send(int(now * 1000) & 0xFFFFFFFF, *self.lpn)
                if self.send_origin:
                    self.conn.mav.gps_global_origin_send(
                        int(round(AP_ORIGIN.lat_deg * 1e7)),
                        int(round(AP_ORIGIN.lon_deg * 1e7)),
                        int(round(AP_ORIGIN.alt_m * 1e3)),
                        0,
                    )
            for item in list(self._later):
                if now >= item[0]:
                    self._later.remove(item)
                    self._ack(*item[1:])
            m = self.conn.recv(timeout_s=0.005)
            if m is None:
                continue
            t = m.get_type()
            if t == "COMMAND_LONG":
                self.commands.append(
                    (
                        m.command,
                        m.confirmation,
                        [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7],
                        m.target_system,
                        m.target_component,
                    )
                )
                resp = self.script.get(m.command, [mavlink.MAV_RESULT_ACCEPTED])
                r = resp.pop(0) if len(resp) > 1 else resp[0]
                if r == "progress":
                    self._ack(m.command, mavlink.MAV_RESULT_IN_PROGRESS, m)
                    self._later.append((now + 0.2, m.command, mavlink.MAV_RESULT_ACCEPTED, m))
                elif r is not None:
                    self._ack(m.command, r, m)
            elif t == "SET_POSITION_TARGET_LOCAL_NED":
                self.setpoints.append(m)

    def close(self) -> None:
        self._stop.set()
        self._t.join(2.0)
        self.conn.close()


@pytest.fixture
def pair():
    port = free_udp_port()
    link = open_connection(f"udpin:127.0.0.1:{port}", source_system=AP_SYSID)
    ap = AutopilotDouble(port)
    adapter = Px4Adapter(link, TEAM)
    yield adapter, ap
    ap.close()
    link.close()


def test_wait_heartbeat_learns_target_and_ignores_non_autopilots():
    port = free_udp_port()
    link = open_connection(f"udpin:127.0.0.1:{port}", source_system=AP_SYSID)
    other = open_connection(f"udpout:127.0.0.1:{port}", source_system=9, source_component=191)
    invalid = open_connection(f"udpout:127.0.0.1:{port}", source_system=8, source_component=1)
    with link, other, invalid:
        adapter = Px4Adapter(link, TEAM)
        other.mav.heartbeat_send(18, 8, 0, 0, 4)  # a companion
        invalid.mav.heartbeat_send(18, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4)
        t0 = time.monotonic()
        with pytest.raises(HeartbeatTimeout):
            adapter.wait_heartbeat(0.3)
        assert time.monotonic() - t0 < 0.6
        ap = AutopilotDouble(port)
        try:
            assert adapter.wait_heartbeat(2.0) == (AP_SYSID, 1)
        finally:
            ap.close()


def test_command_accepted_first_time(pair):
    adapter, ap = pair
    adapter.wait_heartbeat(2.0)
    r = adapter.arm()
    assert (r.command, r.result, r.attempts) == (400, 0, 1)
    cmd, conf, params, ts, tc = ap.commands[-1]
    assert (cmd, conf, params[0], ts, tc) == (400, 0, 1.0, AP_SYSID, 1)
    assert all(math.isnan(p) for p in params[1:])  # PX4 convention: unused params NaN


def test_command_retries_with_confirmation(pair):
    adapter, ap = pair
    adapter.wait_heartbeat(2.0)
    ap.script[400] = [None, None, mavlink.MAV_RESULT_ACCEPTED]
    r = adapter.command(400, [1], timeout_s=2.0, retries=3)
    assert r.attempts == 3
    assert [c[1] for c in ap.commands if c[0] == 400] == [0, 1, 2]


def test_command_rejected_is_named(pair):
    adapter, ap = pair
    adapter.wait_heartbeat(2.0)
    ap.script[22] = [mavlink.MAV_RESULT_DENIED]
    with pytest.raises(CommandRejected) as ei:
        adapter.takeoff(10.0)
    assert ei.value.result == mavlink.MAV_RESULT_DENIED and ei.value.command == 22
    assert len([c for c in ap.commands if c[0] == 22]) == 1  # a rejection is not retried


def test_command_timeout_after_all_retries_within_deadline(pair):
    adapter, ap = pair
    adapter.wait_heartbeat(2.0)
    ap.script[400] = [None]
    t0 = time.monotonic()
    with pytest.raises(CommandTimeout) as ei:
        adapter.command(400, [1], timeout_s=0.8, retries=3)
    dt = time.monotonic() - t0
    assert 0.7 <= dt < 1.1
    assert ei.value.attempts == 4
    time.sleep(0.05)
    assert len([c for c in ap.commands if c[0] == 400]) == 4


def test_in_progress_then_accepted_is_not_resent(pair):
    adapter, ap = pair
    adapter.wait_heartbeat(2.0)
    ap.script[22] = ["progress"]
    r = adapter.command(22, [], timeout_s=1.0, retries=3)
    assert r.attempts == 1 and r.elapsed_s >= 0.15
    assert len([c for c in ap.commands if c[0] == 22]) == 1


def test_injected_clock_bounds_the_deadline(pair):
    adapter, ap = pair
    adapter.wait_heartbeat(2.0)
    ap.script[400] = [None]
    r0 = time.monotonic()

    def fast_clock() -> float:  # simulated time running 20x real time
        return 20.0 * (time.monotonic() - r0)

    adapter.clock = fast_clock
    t0 = time.monotonic()
    with pytest.raises(CommandTimeout):
        adapter.command(400, [1], timeout_s=10.0, retries=1)
    assert time.monotonic() - t0 < 0.9  # 10 s of injected time = 0.5 s real


def test_px4_offboard_needs_the_stream_first(pair):
    adapter, ap = pair
    adapter.wait_heartbeat(2.0)
    with pytest.raises(SetpointStreamNotFlowing):
        adapter.set_offboard_mode()
    assert not [c for c in ap.commands if c[0] == 176]
    for k in range(5):
        adapter.send_velocity_zero(k * 50)
        time.sleep(0.05)
    adapter.set_offboard_mode()
    cmd, _, params, _, _ = [c for c in ap.commands if c[0] == 176][-1]
    assert params[:3] == [1.0, 6.0, 0.0]
    adapter.hold()
    cmd, _, params, _, _ = [c for c in ap.commands if c[0] == 176][-1]
    assert params[:3] == [1.0, 4.0, 3.0]


def test_setpoint_encoding(pair):
    adapter, ap = pair
    adapter.wait_heartbeat(2.0)
    adapter.send_accel_setpoint([0.5, -0.25, 0.1], 1000)
    adapter.send_velocity_accel_setpoint([1.0, 2.0, 0.0], [0.5, 0.0, 0.0], 1100)
    adapter.send_velocity_zero(1200)
    deadline = time.monotonic() + 1.0
    while len(ap.setpoints) < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    a, v, z = ap.setpoints[:3]
    for m in (a, v, z):
        assert (m.coordinate_frame, m.target_system, m.target_component) == (1, AP_SYSID, 1)
    assert (a.type_mask, a.time_boot_ms) == (MASK_ACCEL, 1000) and MASK_ACCEL == 3135
    assert (a.afx, a.afy, a.afz) == pytest.approx((0.5, -0.25, 0.1))
    assert v.type_mask == MASK_VEL_ACCEL and (v.vx, v.vy, v.afx) == pytest.approx((1, 2, 0.5))
    assert z.type_mask == MASK_VEL == 3527 and (z.vx, z.vy, z.vz) == (0, 0, 0)
    # bit arithmetic from the MAVLink enum, independent of the constants above
    e = mavlink
    ign_pos = (
        e.POSITION_TARGET_TYPEMASK_X_IGNORE
        | e.POSITION_TARGET_TYPEMASK_Y_IGNORE
        | e.POSITION_TARGET_TYPEMASK_Z_IGNORE
    )
    ign_vel = (
        e.POSITION_TARGET_TYPEMASK_VX_IGNORE
        | e.POSITION_TARGET_TYPEMASK_VY_IGNORE
        | e.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    )
    ign_acc = (
        e.POSITION_TARGET_TYPEMASK_AX_IGNORE
        | e.POSITION_TARGET_TYPEMASK_AY_IGNORE
        | e.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    )
    ign_yaw = e.POSITION_TARGET_TYPEMASK_YAW_IGNORE | e.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    assert MASK_ACCEL == ign_pos | ign_vel | ign_yaw
    assert MASK_VEL_ACCEL == ign_pos | ign_yaw
    assert MASK_VEL == ign_pos | ign_acc | ign_yaw
    with pytest.raises(ValueError):
        adapter.send_accel_setpoint([np.nan, 0, 0], 0)


def test_state_in_team_frame_and_bad_state_ignored(pair):
    adapter, ap = pair
    adapter.wait_heartbeat(2.0)
    adapter.pump(0.2)
    with pytest.raises(StateUnavailable):
        adapter.state()
    ap.send_origin = True
    time.sleep(0.15)
    adapter.pump(0.1)
    st = adapter.state()
    np.testing.assert_allclose(st.local_pos_ned_m, [1.0, 2.0, -3.0], atol=1e-6)
    np.testing.assert_allclose(st.vel_ned_m_s, [0.5, -0.25, 0.0], atol=1e-6)
    # the autopilot's origin is ~51 m north, ~38 m east and 2 m above the team origin
    expected = TEAM.offset_of(AP_ORIGIN) + np.array([1.0, 2.0, -3.0])
    np.testing.assert_allclose(st.pos_ned_m, expected, atol=0.01)
    # the double sends every few ms; on a loaded machine its thread may not run for a while:
    # wait for the bad samples themselves (bounded), not for a fixed time
    for bad, want in (
        ((math.nan, 0.0, 0.0, 0.0, 0.0, 0.0), 1),
        ((1e7, 0.0, 0.0, 0.0, 0.0, 0.0), 2),
    ):
        ap.lpn = bad
        end = time.monotonic() + 10.0
        while adapter.counters().state_invalid < want and time.monotonic() < end:
            adapter.pump(0.05)
    assert adapter.counters().state_invalid >= 2
    np.testing.assert_allclose(adapter.state().local_pos_ned_m, [1.0, 2.0, -3.0], atol=1e-6)


def test_z_hold_corrects_altitude(pair):
    adapter, ap = pair
    ap.send_origin = True
    adapter.wait_heartbeat(2.0)
    time.sleep(0.15)
    adapter.pump(0.1)
    z = adapter.state().pos_ned_m[2]
    adapter.send_accel_setpoint([0.0, 0.0, 0.0], 10, z_hold_ned_m=z - 1.0)  # target 1 m higher
    adapter.send_velocity_accel_setpoint([0, 0, 0], [0, 0, 0], 20, z_hold_ned_m=z + 1.0)
    deadline = time.monotonic() + 1.0
    while len(ap.setpoints) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    a, v = ap.setpoints[:2]
    assert a.afz < 0  # NED: climb = negative down acceleration
    assert v.vz > 0 and v.afz == 0


def test_control_mode_from_live_heartbeat(pair):
    adapter, ap = pair
    adapter.heartbeat_timeout_s = 0.3
    adapter.wait_heartbeat(2.0)
    adapter.pump(0.1)
    assert not adapter.in_control_mode() and not adapter.armed()
    ap.custom_mode = 6 << 16  # 393216 OFFBOARD
    ap.base_mode |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    time.sleep(0.12)
    adapter.pump(0.1)
    assert adapter.in_control_mode() and adapter.armed() and adapter.custom_mode == 393216
    ap.heartbeats = False
    time.sleep(0.4)
    adapter.pump(0.05)
    assert not adapter.in_control_mode()  # a silent autopilot is not being controlled


def test_ardupilot_modes_and_takeoff():
    port = free_udp_port()
    link = open_connection(f"udpin:127.0.0.1:{port}", source_system=AP_SYSID)
    ap = AutopilotDouble(port, autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, custom_mode=4)
    try:
        adapter = ArduPilotAdapter(link, TEAM)
        adapter.wait_heartbeat(2.0)
        adapter.pump(0.1)
        assert adapter.in_control_mode()  # GUIDED = 4
        adapter.set_offboard_mode()  # no stream needed on ArduPilot
        adapter.takeoff(10.0)
        adapter.hold()
        adapter.request_streams({"LOCAL_POSITION_NED": 30.0})
        modes = [c[2][:3] for c in ap.commands if c[0] == 176]
        assert modes == [[1.0, 4.0, 0.0], [1.0, 17.0, 0.0]]
        (to,) = [c[2] for c in ap.commands if c[0] == 22]
        assert to == [0, 0, 0, 0, 0, 0, 10.0]  # relative altitude in param7, unused 0
        (iv,) = [c[2] for c in ap.commands if c[0] == 511]
        assert iv[:2] == [32.0, pytest.approx(1e6 / 30.0)]
    finally:
        ap.close()
        link.close()
