"""The live-view forward (mavlink_bridge/forward.py) on real sockets: what a companion's link
receives from its autopilot reaches the ground station byte for byte, its own frames do not,
the tlog keeps recording both, and a send that cannot go is dropped and counted, not raised."""

from __future__ import annotations

import socket

import pytest

from mavlink_bridge.connection import mavlink, open_connection
from mavlink_bridge.forward import (
    GcsForward,
    GcsUrlError,
    forward_link,
    frame_source,
    frame_target,
    parse_gcs_url,
)
from mavlink_bridge.testing import free_udp_port, link_pair
from mavlink_bridge.tlog import TlogWriter, read_tlog


def _gcs() -> tuple[socket.socket, int]:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    return s, s.getsockname()[1]


def test_received_frames_reach_the_gcs_unchanged_and_own_frames_do_not(tmp_path):
    companion, autopilot = link_pair(3, 3, compid_a=191, compid_b=1)
    gcs, port = _gcs()
    tlog = TlogWriter(tmp_path / "v3.tlog")
    companion.set_tlog(tlog)
    fwd = forward_link(companion, tlog, f"udpout:127.0.0.1:{port}")
    sent = []
    for k in range(20):
        msg = autopilot.mav.local_position_ned_encode(k * 20, float(k), 2.0, -10.0, 1.0, 0, 0)
        autopilot.send(msg)
        sent.append(bytes(msg.get_msgbuf()))
        got = companion.recv(["LOCAL_POSITION_NED"], 2.0)
        assert got is not None and got.time_boot_ms == k * 20
        # the companion's own traffic on the same link: recorded, not forwarded
        companion.mav.heartbeat_send(18, 8, 0, 0, 0)
    companion.recv(None, 0.2)
    frames = [gcs.recv(300) for _ in range(20)]
    assert frames == sent
    gcs.settimeout(0.3)
    with pytest.raises(TimeoutError):
        gcs.recv(300)
    assert fwd.counters() == {"sent": 20, "dropped": 0}
    tlog.close()
    recs = list(read_tlog(tmp_path / "v3.tlog"))
    assert sum(r.msg.get_type() == "LOCAL_POSITION_NED" for r in recs) == 20
    assert sum(r.msg.get_type() == "HEARTBEAT" for r in recs) == 20
    for link in (companion, autopilot, gcs):
        link.close()


def test_pymavlink_ground_station_decodes_the_forwarded_stream():
    companion, autopilot = link_pair(2, 2, compid_a=191, compid_b=1)
    port = free_udp_port()
    gcs = open_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    forward_link(companion, None, f"udpout:127.0.0.1:{port}")
    autopilot.mav.heartbeat_send(2, 12, 0x81, 0, 4)
    companion.recv(["HEARTBEAT"], 2.0)
    hb = gcs.recv(["HEARTBEAT"], 2.0)
    assert hb is not None and (hb.get_srcSystem(), hb.get_srcComponent()) == (2, 1)
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
    for link in (companion, autopilot, gcs):
        link.close()


def test_a_send_that_cannot_go_is_dropped_and_counted():
    fwd = GcsForward("udpout:255.255.255.255:14550")  # broadcast without SO_BROADCAST: EACCES
    assert fwd.sock.getblocking() is False
    fwd.send(b"\xfd" + bytes(20))
    assert fwd.counters() == {"sent": 0, "dropped": 1}
    fwd.close()


def test_gcs_urls_and_frame_headers():
    assert parse_gcs_url("udpout:127.0.0.1:14550") == ("udpout", "127.0.0.1", 14550)
    assert parse_gcs_url("udpbcast:10.0.0.255:14550")[0] == "udpbcast"
    for bad in ("udpin:127.0.0.1:14550", "udpout:127.0.0.1", "tcp:1.2.3.4:5760", "udpout::0"):
        with pytest.raises(GcsUrlError, match="expected udpout:HOST:PORT|port must be"):
            parse_gcs_url(bad)
    assert frame_source(bytes([0xFD, 9, 0, 0, 0, 7, 1, 0, 0, 0])) == (7, 1)
    assert frame_source(bytes([0xFE, 9, 0, 4, 191, 0])) == (4, 191)
    assert frame_source(b"\x00garbage") is None


def test_frames_addressed_to_the_vehicles_own_system_stay_on_board():
    """A router would not send the ground station the acks meant for the companion."""
    companion, autopilot = link_pair(3, 3, compid_a=191, compid_b=1)
    gcs, port = _gcs()
    forward_link(companion, None, f"udpout:127.0.0.1:{port}")
    ack_for_us = autopilot.mav.command_ack_encode(511, 0, 0, 0, 3, 191)
    ack_for_gcs = autopilot.mav.command_ack_encode(511, 0, 0, 0, 255, 190)
    broadcast = autopilot.mav.command_long_encode(0, 0, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    for m in (ack_for_us, ack_for_gcs, broadcast):
        autopilot.send(m)
        assert companion.recv([m.get_type()], 2.0) is not None
    got = [gcs.recv(300) for _ in range(2)]
    assert got == [bytes(ack_for_gcs.get_msgbuf()), bytes(broadcast.get_msgbuf())]
    assert frame_target(bytes(ack_for_us.get_msgbuf())) == 3
    # MAVLink 2 trims the payload's trailing zeros: target 0 is then past its end
    mav = autopilot.mav
    assert frame_target(bytes(mav.command_ack_encode(511, 0).pack(mav))) == 0
    assert frame_target(bytes(mav.heartbeat_encode(2, 12, 0, 0, 0).pack(mav))) is None
    for link in (companion, autopilot, gcs):
        link.close()
