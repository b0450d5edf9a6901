"""SITL world in lockstep with real UDP sockets on 127.0.0.1 and real pymavlink encoding.

Each test drives the emulator through a pymavlink client exactly as a ground station or companion
would, and reads the result both from the wire and from the emulator's counters.
"""

from __future__ import annotations

import math
import os

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from companion.config import DEFAULT_CONFIG, load_scenario  # noqa: E402
from mavlink_bridge.geo import GeoOrigin  # noqa: E402
from mavlink_bridge.testing import free_port_range
from sitl.autopilot import APM_MODES, PX4_MODES, px4_mode  # noqa: E402
from sitl.vehicle import PhysicsParams  # noqa: E402
from sitl.world import DEFAULT_TAU_S, World  # noqa: E402

SCENARIO = load_scenario(DEFAULT_CONFIG)
OFFBOARD = px4_mode(6)
HOLD = px4_mode(4, 3)
ACC_ONLY = 3135
VEL_ONLY = 3527
NAN = float("nan")


class Client:
    """A pymavlink ground station on vehicle k's well-known port (the emulator sends there)."""

    def __init__(self, world: World, k: int = 0):
        self.world = world
        self.ep = world.endpoints[k]
        self.conn = mavutil.mavlink_connection(
            self.ep.pymavlink_url, source_system=245, source_component=190
        )
        self.conn.mav.robust_parsing = True
        world.step(0.05)
        self.drain()
        assert self.conn.clients, "no telemetry from the emulator"

    def drain(self) -> list:
        out = []
        while True:
            m = self.conn.recv_match(blocking=False)
            if m is None:
                return out
            out.append(m)

    def step(self, seconds: float) -> list:
        """Advance the world and collect what arrived, in order."""
        out = []
        for _ in range(max(1, int(round(seconds / 0.05)))):
            self.world.step(0.05)
            out += self.drain()
        return out

    def command(self, cmd: int, *params: float, as_int: bool = False, frame: int = 0) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        sysid = self.ep.sysid
        if as_int:
            self.conn.mav.command_int_send(
                sysid, 1, frame, cmd, 0, 0, p[0], p[1], p[2], p[3], int(p[4]), int(p[5]), p[6]
            )
        else:
            self.conn.mav.command_long_send(sysid, 1, cmd, 0, *p)
        acks = [m for m in self.step(0.05) if m.get_type() == "COMMAND_ACK" and m.command == cmd]
        assert len(acks) == 1, f"expected one ACK for command {cmd}, got {acks}"
        assert (acks[0].target_system, acks[0].target_component) == (245, 190)
        return acks[0].result

    def setpoint(
        self, mask=ACC_ONLY, frame=1, pos=(0, 0, 0), vel=(0, 0, 0), acc=(0, 0, 0), ts=None
    ):
        self.conn.mav.set_position_target_local_ned_send(
            0, self.ep.sysid if ts is None else ts, 1, frame, mask, *pos, *vel, *acc, 0, 0
        )

    def heartbeat(self, seconds: float = 1.2):
        hb = [m for m in self.step(seconds) if m.get_type() == "HEARTBEAT"]
        assert hb, "no HEARTBEAT"
        return hb[-1]


def _world(flavour: str, n: int = 1, **kw) -> World:
    """A world on the legacy plant (lag DEFAULT_TAU_S) whose physics the protocol tests below
    model, unless ``plant=`` is given (the identified stacks: tests/test_stack_fidelity.py)."""
    stride = 1 if flavour == "px4" else 10
    if "plant" not in kw and "physics" not in kw:
        kw["tau_s"] = DEFAULT_TAU_S
    return World(SCENARIO, flavour, base_port=free_port_range(n, stride), n_vehicles=n, **kw)


@pytest.fixture
def px4():
    w = _world("px4")
    yield w, Client(w)
    w.close()


@pytest.fixture
def apm():
    w = _world("ardupilot")
    yield w, Client(w)
    w.close()


def _px4_airborne(w, c, alt=3.0):
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, *[NAN] * 6, w.origins[0].alt_m + alt) == 0
    c.step(6.0)
    p, v = w.state(c.ep.sysid)
    # the stack's altitude hold settles off its target by its hold error (PX4 SIH: 0.2-0.9 m)
    band = w.fleet.plant_params.bounds()["alt_hold_error_m"] + 0.1
    assert abs(p[2] + alt) < band and np.linalg.norm(v) < 0.1


def _apm_airborne(w, c, alt=4.0):
    assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, APM_MODES["guided"], 0) == 0
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt) == 0
    c.step(7.0)
    p, v = w.state(c.ep.sysid)
    assert abs(p[2] + alt) < 0.1 and np.linalg.norm(v) < 0.1


# ----------------------------------------------------------------------------- identity, streams


def test_heartbeat_identity_and_default_streams_px4(px4):
    w, c = px4
    msgs = c.step(2.0)
    hb = [m for m in msgs if m.get_type() == "HEARTBEAT"]
    assert len(hb) == 2
    h = hb[-1]
    assert (h.get_srcSystem(), h.get_srcComponent()) == (1, 1)
    assert h.autopilot == mav.MAV_AUTOPILOT_PX4 and h.type == mav.MAV_TYPE_QUADROTOR
    assert h.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not h.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert h.system_status == mav.MAV_STATE_STANDBY
    counts = {}
    for m in msgs:
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    # PX4 onboard-link defaults (MAVLINK_NOTES section 1) over 2 s
    assert counts["ATTITUDE"] == pytest.approx(200, abs=3)
    assert counts["GLOBAL_POSITION_INT"] == pytest.approx(100, abs=3)
    assert counts["LOCAL_POSITION_NED"] == pytest.approx(60, abs=3)
    assert counts["SYS_STATUS"] == pytest.approx(10, abs=1)
    assert counts["EXTENDED_SYS_STATE"] == pytest.approx(10, abs=1)
    s = [m for m in msgs if m.get_type() == "SYS_STATUS"][-1]
    for f in ("present", "enabled", "health"):
        assert getattr(s, f"onboard_control_sensors_{f}") & 0x10000000
    e = [m for m in msgs if m.get_type() == "EXTENDED_SYS_STATE"][-1]
    assert e.landed_state == mav.MAV_LANDED_STATE_ON_GROUND


def test_message_interval_request_message_and_capabilities(px4):
    w, c = px4
    assert c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 30, -1) == 0  # ATTITUDE off
    assert c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 1e6 / 5) == 0  # LOCAL_POSITION 5 Hz
    msgs = c.step(2.0)
    assert not [m for m in msgs if m.get_type() == "ATTITUDE"]
    assert len([m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]) == pytest.approx(
        10, abs=1
    )
    assert c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 0) == 0  # back to default 30 Hz
    msgs = c.step(1.0)
    assert len([m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]) == pytest.approx(
        30, abs=2
    )
    for msgid, name in (
        (148, "AUTOPILOT_VERSION"),
        (242, "HOME_POSITION"),
        (49, "GPS_GLOBAL_ORIGIN"),
    ):
        c.conn.mav.command_long_send(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, msgid, 0, 0, 0, 0, 0, 0)
        got = [m for m in c.step(0.05) if m.get_type() in ("COMMAND_ACK", name)]
        assert [m.get_type() for m in got] == ["COMMAND_ACK", name]
        assert got[0].result == mav.MAV_RESULT_ACCEPTED
    c.conn.mav.command_long_send(
        1, 1, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0, 1, 0, 0, 0, 0, 0, 0
    )
    v = [m for m in c.step(0.05) if m.get_type() == "AUTOPILOT_VERSION"]
    caps = v[0].capabilities
    for bit in (
        mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
        mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
        mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
        mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
    ):
        assert caps & bit
    assert c.command(mav.MAV_CMD_REQUEST_MESSAGE, 9999) == mav.MAV_RESULT_DENIED
    c.conn.mav.command_long_send(1, 1, mav.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0, 0, 0, 0)
    home = [m for m in c.step(0.05) if m.get_type() == "HOME_POSITION"]
    assert home and home[0].latitude == round(w.origins[0].lat_deg * 1e7)


def test_local_origin_is_the_takeoff_point_and_geodetic_positions_are_in_the_team_frame():
    w = _world("px4", n=3)
    try:
        team = GeoOrigin(
            SCENARIO.team_frame.lat_deg, SCENARIO.team_frame.lon_deg, SCENARIO.team_frame.alt_m
        )
        for k in range(3):
            c = Client(w, k)
            msgs = c.step(0.2)
            lp = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"][-1]
            gp = [m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"][-1]
            assert (lp.x, lp.y, lp.z) == (0.0, 0.0, 0.0)
            ned = team.to_ned(gp.lat / 1e7, gp.lon / 1e7, gp.alt / 1000.0)
            want = SCENARIO.vehicles[k].position_m
            np.testing.assert_allclose(ned[:2], want[:2], atol=0.02)  # degE7 = 1.1 cm
            assert abs(ned[2]) < 0.002 and gp.relative_alt == 0
            assert gp.get_srcSystem() == SCENARIO.vehicles[k].id
            c.conn.close()
    finally:
        w.close()


def test_parameter_protocol_and_empty_mission(apm):
    w, c = apm
    c.conn.mav.param_request_list_send(1, 1)
    pv = [m for m in c.step(0.1) if m.get_type() == "PARAM_VALUE"]
    names = {m.param_id: m for m in pv}
    assert "GUID_TIMEOUT" in names and names["GUID_TIMEOUT"].param_value == 3.0
    assert names["SYSID_THISMAV"].param_value == 1
    assert len(pv) == pv[0].param_count
    c.conn.mav.param_set_send(1, 1, b"GUID_TIMEOUT", 1.5, mav.MAV_PARAM_TYPE_REAL32)
    pv = [m for m in c.step(0.05) if m.get_type() == "PARAM_VALUE"]
    assert pv[0].param_id == "GUID_TIMEOUT" and pv[0].param_value == 1.5
    assert w.autopilots[0].param("GUID_TIMEOUT") == 1.5
    c.conn.mav.param_request_read_send(1, 1, b"DISARM_DELAY", -1)
    pv = [m for m in c.step(0.05) if m.get_type() == "PARAM_VALUE"]
    assert pv[0].param_id == "DISARM_DELAY"
    c.conn.mav.mission_request_list_send(1, 1)
    mc = [m for m in c.step(0.05) if m.get_type() == "MISSION_COUNT"]
    assert mc[0].count == 0 and mc[0].target_system == 245


def test_request_data_stream_groups_ardupilot(apm):
    w, c = apm
    c.conn.mav.request_data_stream_send(1, 1, mav.MAV_DATA_STREAM_ALL, 0, 0)  # all off
    msgs = c.step(1.0)
    assert not [
        m for m in msgs if m.get_type() in ("ATTITUDE", "GLOBAL_POSITION_INT", "SYS_STATUS")
    ]
    assert [m for m in msgs if m.get_type() == "HEARTBEAT"]
    c.conn.mav.request_data_stream_send(1, 1, mav.MAV_DATA_STREAM_POSITION, 20, 1)
    msgs = c.step(1.0)
    assert len([m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"]) == pytest.approx(
        20, abs=1
    )
    assert len([m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]) == pytest.approx(
        20, abs=1
    )
    assert not [m for m in msgs if m.get_type() == "ATTITUDE"]


# ----------------------------------------------------------------------------- PX4 offboard


def test_px4_offboard_needs_a_stream_and_is_left_on_stream_loss(px4):
    w, c = px4
    assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_TEMPORARILY_REJECTED
    _px4_airborne(w, c)
    assert c.heartbeat().custom_mode == HOLD
    for _ in range(10):  # 20 Hz stream of velocity-zero setpoints for 0.5 s
        c.setpoint(mask=VEL_ONLY)
        c.step(0.05)
    assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED
    hb = []
    for _ in range(24):  # keep streaming for 1.2 s: the heartbeat shows OFFBOARD
        c.setpoint(mask=VEL_ONLY)
        hb += [m for m in c.step(0.05) if m.get_type() == "HEARTBEAT"]
    assert hb and hb[-1].custom_mode == OFFBOARD and hb[-1].system_status == mav.MAV_STATE_ACTIVE
    ap = w.autopilots[0]
    c.step(0.9)  # the stream stops: within COM_OF_LOSS_T = 1.0 s it is still OFFBOARD
    assert ap.mode == "offboard" and ap.counters.failsafes == 0
    c.step(0.2)
    # PX4 1.15 (COM_OBL_RC_ACT 0, no RC): Position mode, then its flight task fails: it lands
    assert ap.mode == "posctl" and ap.counters.failsafes == 1
    hb = c.heartbeat(1.0)  # 1 Hz
    assert hb.custom_mode == PX4_MODES["posctl"]
    assert hb.system_status == mav.MAV_STATE_CRITICAL
    z_start = w.state(1)[0][2]
    c.step(1.5)
    assert ap.control == "land" and w.state(1)[0][2] > z_start + 0.5  # descending
    c.step(-z_start / 0.7 + 4.0)  # MPC_LAND_SPEED 0.7 m/s, then COM_DISARM_LAND 2 s
    assert w.fleet.landed[0] and not ap.armed
    assert w.autopilots[0].counters.failsafes == 1


def test_px4_offboard_acceleration_setpoints_move_the_vehicle_and_are_echoed(px4):
    w, c = px4
    _px4_airborne(w, c)
    c.setpoint(acc=(0, 0, 0))
    c.step(0.05)
    assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0
    p0, v0 = w.state(1)
    echoes = []
    for _ in range(20):  # 1 s of afx = 1 at 20 Hz
        c.setpoint(acc=(1.0, 0, 0))
        echoes += [m for m in c.step(0.05) if m.get_type() == "POSITION_TARGET_LOCAL_NED"]
    p1, v1 = w.state(1)
    assert v1[0] - v0[0] == pytest.approx(1.0 - 0.1 * (1 - math.exp(-10)), abs=0.06)  # lag 0.1 s
    assert echoes and echoes[-1].type_mask == ACC_ONLY and echoes[-1].afx == 1.0
    assert w.autopilots[0].counters.setpoints_ok >= 21


def test_px4_setpoint_addressed_elsewhere_is_not_used(px4):
    w, c = px4
    for _ in range(10):
        c.setpoint(mask=VEL_ONLY, ts=7)  # another system
        c.step(0.05)
    assert w.autopilots[0].counters.rx_not_for_us == 10
    assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_TEMPORARILY_REJECTED


# ----------------------------------------------------------------------------- ArduPilot guided


def test_ardupilot_arming_checks_and_takeoff_rules(apm):
    w, c = apm
    assert (
        c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == mav.MAV_RESULT_FAILED
    )  # disarmed
    assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, APM_MODES["brake"], 0) == 0
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_FAILED  # not armable
    assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, 99, 0) == mav.MAV_RESULT_FAILED  # no such mode
    c.conn.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, APM_MODES["guided"])
    ack = [m for m in c.step(0.05) if m.get_type() == "COMMAND_ACK"]
    assert ack[0].command == mav.MAVLINK_MSG_ID_SET_MODE and ack[0].result == 0
    hb = c.heartbeat()
    assert hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.custom_mode == 4
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert c.heartbeat().base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    # COMMAND_INT take-off needs GLOBAL_RELATIVE_ALT
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5, as_int=True, frame=0) == 2
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5, as_int=True, frame=3) == 0
    c.step(1.0)
    # setting the current mode again (MAVProxy's "repeat add N mode guided") changes nothing
    assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, APM_MODES["guided"], 0) == 0
    c.step(6.0)
    assert w.state(1)[0][2] == pytest.approx(-5.0, abs=0.1)
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_FAILED  # in the air
    assert c.command(mav.MAV_CMD_NAV_LAND) == 0
    c.step(10.0)
    assert w.fleet.landed[0] and not w.autopilots[0].armed  # landed and disarmed itself


def test_ardupilot_ignores_setpoints_outside_guided_and_times_out_after_guid_timeout(apm):
    w, c = apm
    c.setpoint(acc=(1, 0, 0))
    c.step(0.05)
    assert w.autopilots[0].counters.setpoints_ignored == 1  # not GUIDED, not flying
    _apm_airborne(w, c)
    for _ in range(10):  # 1 s of afx = 1 m/s^2 at 10 Hz, then silence
        c.setpoint(acc=(1.0, 0, 0))
        c.step(0.1)
    v_last = w.state(1)[1][0]
    c.step(2.8)
    v_hold = w.state(1)[1][0]
    assert v_hold - v_last == pytest.approx(2.8, abs=0.1)  # last target kept for GUID_TIMEOUT
    c.step(0.4)
    assert w.autopilots[0].control == "timeout"  # velocity zero within GUIDED's sub-mode
    c.step(6.0)
    assert np.linalg.norm(w.state(1)[1]) < 0.05  # braked to a hover
    assert c.heartbeat().custom_mode == APM_MODES["guided"]  # still GUIDED
    assert w.autopilots[0].counters.failsafes == 1


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_garbled_truncated_and_unknown_input_is_counted_and_the_vehicle_keeps_answering(flavour):
    w = _world(flavour)
    try:
        c = Client(w)
        ap = w.autopilots[0]
        good = mav.MAVLink(None, 245, 190)
        frame = bytes(good.command_long_encode(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0).pack(good))
        rng = np.random.default_rng(5)
        bad = [
            rng.integers(0, 256, 64, dtype=np.uint8).tobytes(),  # noise
            frame[: len(frame) // 2],  # truncated
            frame[:-1] + bytes([frame[-1] ^ 0xFF]),  # bad CRC
            b"\xfd" + bytes(300),  # a header claiming zero-length garbage
            b"",
        ]
        for b in bad:
            before = ap.counters.rx_bad
            c.conn.write(b)
            c.step(0.05)
            assert ap.counters.rx_bad >= before + (1 if b else 0), b
        assert ap.counters.rx_ok == 0
        assert c.command(mav.MAV_CMD_DO_FLIGHTTERMINATION, 1) == mav.MAV_RESULT_UNSUPPORTED
        assert c.command(31999, 1) == mav.MAV_RESULT_UNSUPPORTED
        assert (
            c.command(mav.MAV_CMD_DO_FLIGHTTERMINATION, 1, as_int=True)
            == mav.MAV_RESULT_UNSUPPORTED
        )
        assert ap.counters.commands_unknown == 3
        assert c.command(mav.MAV_CMD_REQUEST_MESSAGE, 242) == mav.MAV_RESULT_ACCEPTED
        assert c.heartbeat().get_srcSystem() == 1
    finally:
        w.close()


def test_px4_bad_setpoints_are_rejected_and_the_previous_one_stays(px4):
    w, c = px4
    _px4_airborne(w, c)
    for _ in range(4):
        c.setpoint(mask=VEL_ONLY, vel=(1.0, 0, 0))
        c.step(0.05)
    assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0
    ap = w.autopilots[0]
    bad = [
        dict(acc=(math.inf, 0, 0)),
        dict(acc=(1e6, 0, 0)),
        dict(mask=VEL_ONLY, vel=(0, -math.inf, 0)),
        dict(mask=ACC_ONLY | 512, acc=(1, 0, 0)),  # FORCE_SET
        dict(frame=mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, acc=(1, 0, 0)),  # frame 3 unsupported
        dict(mask=0xFFF),  # everything ignored
    ]
    for kw in bad:
        before = ap.counters.setpoints_rejected
        c.setpoint(**kw)
        c.setpoint(mask=VEL_ONLY, vel=(1.0, 0, 0))  # keep the stream alive
        c.step(0.05)
        assert ap.counters.setpoints_rejected == before + 1, kw
    assert set(ap.counters.reject_reasons) >= {"coordinate frame 3 unsupported"}
    for _ in range(20):
        c.setpoint(mask=VEL_ONLY, vel=(1.0, 0, 0))
        c.step(0.05)
    p, v = w.state(1)
    assert np.all(np.isfinite(p)) and v[0] == pytest.approx(
        1.0, abs=0.02
    )  # still flying the last good one
    assert w.autopilots[0].mode == "offboard"
    assert c.command(mav.MAV_CMD_REQUEST_MESSAGE, 148) == 0


def test_ardupilot_bad_setpoints_stop_and_hold(apm):
    w, c = apm
    _apm_airborne(w, c)
    ap = w.autopilots[0]
    cases = [
        dict(frame=mav.MAV_FRAME_GLOBAL_INT, mask=VEL_ONLY, vel=(2, 0, 0)),
        dict(mask=ACC_ONLY, acc=(NAN, 0, 0)),
        dict(mask=ACC_ONLY, acc=(0, 99.0, 0)),
        dict(mask=ACC_ONLY | 512, acc=(1, 0, 0)),
        dict(mask=0x0C38, pos=(1, 1, -4), acc=(1, 0, 0)),  # pos + acc without vel: invalid
    ]
    for kw in cases:
        c.setpoint(mask=VEL_ONLY, vel=(2.0, 0, 0))
        c.step(0.5)
        assert ap.control == "setpoint"
        before = ap.counters.setpoints_rejected
        c.setpoint(**kw)
        c.step(0.05)
        assert ap.counters.setpoints_rejected == before + 1, kw
        assert ap.control in ("brake", "hold"), kw  # mode_guided.init(true): stop and hold
    c.step(3.0)
    assert np.linalg.norm(w.state(1)[1]) < 0.05
    assert c.heartbeat().custom_mode == APM_MODES["guided"]


# ----------------------------------------------------------------------------- faults


def test_fault_injection_drop_delay_freeze_kill():
    w = _world("px4", n=2)
    try:
        c0, c1 = Client(w, 0), Client(w, 1)
        w.set_packet_faults(1, drop_prob=1.0)
        c0.drain()
        assert not c0.step(0.5)
        w.set_packet_faults(1, drop_prob=0.5)
        n_half = len(c0.step(1.0))
        w.set_packet_faults(1)
        n_full = len(c0.step(1.0))
        assert 0.35 * n_full < n_half < 0.65 * n_full
        w.set_packet_faults(1, delay_s=0.3)
        c0.conn.mav.command_long_send(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
        assert not [m for m in c0.step(0.2) if m.get_type() == "COMMAND_ACK"]
        assert [m for m in c0.step(0.2) if m.get_type() == "COMMAND_ACK"]
        w.set_packet_faults(1)
        c0.step(0.4)
        w.freeze(1)
        assert not c0.step(0.5)
        w.freeze(1, False)
        assert c0.step(0.2)
        w.kill(1)
        c0.step(0.3)
        assert not c0.drain() and not c0.step(0.3)
        assert c1.step(0.3)  # the other vehicle is unaffected
        assert w.status()["vehicles"][0]["killed"]
    finally:
        w.close()


# ----------------------------------------------------------------------------- determinism


def _scripted_flight(seed: int) -> np.ndarray:
    phys = PhysicsParams(tau_s=0.12, wind_gust_m_s2=0.3, position_noise_m=0.05, seed=seed)
    w = _world("px4", physics=phys)
    try:
        c = Client(w)
        _px4_airborne(w, c, alt=2.0)
        c.setpoint(acc=(0, 0, 0))
        c.step(0.05)
        assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0
        track, reported = [], []
        for k in range(40):
            c.setpoint(acc=(math.sin(0.3 * k), math.cos(0.2 * k), 0.0))
            msgs = c.step(0.05)
            track.append(w.fleet.p[0].copy())
            reported += [
                (m.time_boot_ms, m.x, m.y) for m in msgs if m.get_type() == "LOCAL_POSITION_NED"
            ]
        return np.concatenate([np.ravel(track), np.ravel(reported)])
    finally:
        w.close()


def test_lockstep_world_is_deterministic():
    a, b = _scripted_flight(4), _scripted_flight(4)
    np.testing.assert_array_equal(a, b)
    c = _scripted_flight(5)
    assert a.shape != c.shape or not np.array_equal(a, c)  # the seed matters (wind, noise)


# ----------------------------------------------------------------------------- TCP (ArduPilot-like)


def test_tcp_link_ardupilot_like_frames_split_across_segments_and_two_clients():
    base = free_port_range(1, 10)
    w = World(SCENARIO, "ardupilot", link="tcp", base_port=base, n_vehicles=2)
    try:
        ep = w.endpoints[1]
        assert ep.port == base + 10 and ep.pymavlink_url == f"tcp:127.0.0.1:{base + 10}"
        conns = [
            mavutil.mavlink_connection(ep.pymavlink_url, source_system=245 + i) for i in range(2)
        ]
        w.step(1.1)
        for c in conns:
            hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=2.0)
            assert hb is not None and hb.get_srcSystem() == 2 and hb.autopilot == 3
        enc = mav.MAVLink(None, 245, 190)
        frame = bytes(enc.command_long_encode(2, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0).pack(enc))
        conns[0].write(frame[:7])  # one frame in two TCP segments
        w.step(0.02)
        conns[0].write(frame[7:])
        w.step(0.05)
        ack = conns[0].recv_match(type="COMMAND_ACK", blocking=True, timeout=2.0)
        assert ack is not None and ack.command == 176 and ack.result == 0
        assert w.autopilot(2).mode == "guided"
        conns[1].close()  # a client going away does not disturb the other
        w.step(1.1)
        assert conns[0].recv_match(type="HEARTBEAT", blocking=True, timeout=2.0).custom_mode == 4
        assert w.autopilot(2).counters.rx_bad == 0
        conns[0].close()
    finally:
        w.close()


def test_airborne_start_cruises_at_the_config_state_until_a_client_takes_over():
    w = _world("ardupilot", n=2, airborne=True)
    try:
        c = Client(w, 1)
        vc = SCENARIO.vehicles[1]
        p, v = w.state(vc.id)
        assert p[2] == pytest.approx(vc.position_m[2]) and p[2] < -5.0
        np.testing.assert_allclose(v, vc.velocity_m_s)
        msgs = c.step(1.0)
        gp = [m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"][-1]
        assert gp.relative_alt == pytest.approx(-vc.position_m[2] * 1000, abs=2)
        assert gp.vx == pytest.approx(vc.velocity_m_s[0] * 100, abs=1)
        hb = [m for m in msgs if m.get_type() == "HEARTBEAT"][-1]
        assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED and hb.custom_mode == 4
        c.setpoint(mask=VEL_ONLY, vel=(0.0, 1.0, 0.0))
        c.step(3.0)
        np.testing.assert_allclose(w.state(vc.id)[1], [0.0, 1.0, 0.0], atol=1e-3)
    finally:
        w.close()


def test_sitl_command_plant_flag_is_checked(capsys):
    from tools.sitl_cmd import main

    assert main(["--plant", "nope"]) == 2
    assert "unknown plant 'nope'" in capsys.readouterr().err
    assert main(["--plant", "ideal", "--tau", "0.1"]) == 2
    assert "need --plant legacy" in capsys.readouterr().err


def test_default_world_flies_the_identified_stack_and_ideal_is_one_argument_away():
    w = _world("px4", plant=None)
    try:
        assert w.fleet.plant_params.preset == "px4-sih-accel"
    finally:
        w.close()
    w = _world("ardupilot", plant="ideal")
    try:
        assert w.fleet.plant_params.is_ideal
    finally:
        w.close()
