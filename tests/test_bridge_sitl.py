"""Autopilot adapters against the SITL emulator (sitl.World) over UDP on 127.0.0.1.

The emulator runs in a thread of this process at 2x real time on its own sockets; the adapter
talks to it only through MAVLink, with the world's simulated time as its injected clock.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from companion.config import DEFAULT_CONFIG, load_scenario
from mavlink_bridge.autopilot import ArduPilotAdapter, Px4Adapter, make_adapter
from mavlink_bridge.connection import open_connection
from mavlink_bridge.testing import free_udp_port

pytestmark = pytest.mark.sitl

SPEEDUP = 2.0
ALT_M = 3.0


@pytest.fixture(params=["px4", "ardupilot"])
def flown(request):
    from sitl.world import World

    flavour = request.param
    scenario = load_scenario(DEFAULT_CONFIG)
    # the legacy lag plant: these checks are about the bridge, not the stacks' altitude hold
    # error that the emulator's default (identified) plants have
    world = World(scenario, flavour, base_port=free_udp_port(), n_vehicles=1, tau_s=0.1)
    ep = world.endpoints[0]
    link = open_connection(ep.pymavlink_url, source_system=ep.sysid)
    stop = threading.Event()
    th = threading.Thread(target=world.run, kwargs={"speedup": SPEEDUP, "stop": stop}, daemon=True)
    th.start()
    adapter = make_adapter(flavour, link, world.team_origin, clock=lambda: world.time_s)
    yield world, adapter
    stop.set()
    th.join(5.0)
    link.close()
    world.close()


def _stream(adapter, duration_s: float, accel=(0.0, 0.0, 0.0), z_hold=None, zero=False):
    """Stream setpoints at 20 Hz of real time for ``duration_s`` of simulated time."""
    t_end = adapter.clock() + duration_s
    while adapter.clock() < t_end:
        tb = int(adapter.clock() * 1000)
        if zero:
            adapter.send_velocity_zero(tb)
        else:
            adapter.send_accel_setpoint(accel, tb, z_hold_ned_m=z_hold)
        adapter.pump(0.05)


def _wait(adapter, pred, sim_s: float) -> bool:
    t_end = adapter.clock() + sim_s
    while adapter.clock() < t_end:
        adapter.pump(0.05)
        if pred():
            return True
    return pred()


def test_arm_mode_stream_and_state(flown):
    world, adapter = flown
    assert adapter.wait_heartbeat(5.0) == (world.endpoints[0].sysid, 1)
    res = adapter.request_streams({"LOCAL_POSITION_NED": 50.0, "HEARTBEAT": 2.0})
    assert all(not isinstance(r, Exception) for r in res.values()), res
    assert adapter.request_origin(2.0)
    assert _wait(adapter, lambda: adapter.counters().state_ok > 0, 2.0)

    if isinstance(adapter, ArduPilotAdapter):
        adapter.set_offboard_mode()  # GUIDED first: Copter takes off only in GUIDED
    adapter.arm()
    assert _wait(adapter, adapter.armed, 3.0)
    adapter.takeoff(ALT_M)
    assert _wait(adapter, lambda: adapter.state().local_pos_ned_m[2] < -(ALT_M - 0.3), 10.0)

    if isinstance(adapter, Px4Adapter):
        _stream(adapter, 0.5, zero=True)  # PX4: the stream must flow before OFFBOARD
        adapter.set_offboard_mode()
    _stream(adapter, 1.5, zero=True)
    assert adapter.in_control_mode()

    # adapter state == the emulator's truth, converted into the team frame independently
    p_true, v_true = world.state(adapter.target_system)
    st = adapter.state()
    origin = world.origins[0]
    expected = world.team_origin.offset_of(origin) + p_true
    np.testing.assert_allclose(st.pos_ned_m, expected, atol=0.2)
    z_hold = float(st.pos_ned_m[2])

    v0 = adapter.state().vel_ned_m_s[0]
    _stream(adapter, 2.0, accel=(1.0, 0.0, 0.0), z_hold=z_hold)
    st = adapter.state()
    dv = st.vel_ned_m_s[0] - v0
    assert 1.3 < dv < 2.3  # ~2 s at 1 m/s^2 through the inner-loop lag
    assert abs(st.pos_ned_m[2] - z_hold) < 0.5  # the z hold kept the altitude
    assert adapter.in_control_mode()
    assert adapter.counters().setpoints_sent > 40

    _stream(adapter, 3.0, zero=True)  # brake
    assert abs(adapter.state().vel_ned_m_s[0]) < 0.5
    adapter.hold()
    assert _wait(adapter, lambda: not adapter.in_control_mode(), 3.0)
