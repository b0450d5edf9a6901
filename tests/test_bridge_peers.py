"""Peer exchange over real UDP sockets on 127.0.0.1: UTM_GLOBAL_POSITION + companion HEARTBEAT."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from mavlink_bridge.connection import Link, mavlink, open_connection
from mavlink_bridge.geo import GeoOrigin
from mavlink_bridge.peers import (
    PeerTable,
    PeerUpdate,
    decode_utm_global_position,
    encode_companion_heartbeat,
    encode_utm_global_position,
)
from mavlink_bridge.signing import SigningConfig
from mavlink_bridge.testing import free_udp_port, link_pair

ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0)
T0_US = 1_797_000_000_000_000  # team time base, UTC [us]
# quantisation of the wire format: 1e-7 deg (~1.1 cm), 1 mm, 1 cm/s
POS_ATOL = 0.015
VEL_ATOL = 0.0051


def _send_state(link: Link, *, t_us: int, pos, vel, emergency=False, nxt=None, period_s=0.1):
    msg = encode_utm_global_position(
        link.mav,
        time_utc_us=t_us,
        sysid=link.source_system,
        origin=ORIGIN,
        pos_ned_m=pos,
        vel_ned_m_s=vel,
        emergency=emergency,
        next_pos_ned_m=pos if nxt is None else nxt,
        period_s=period_s,
    )
    link.send(msg)


def _feed(table: PeerTable, link: Link, now_s: float, timeout_s: float = 0.3) -> list[PeerUpdate]:
    out = []
    while (m := link.recv(timeout_s=timeout_s)) is not None:
        out.append(table.update(m, now_s))
        timeout_s = 0.05
    return out


def test_round_trip_nominal_and_emergency():
    rx, tx = link_pair(1, 2)
    with rx, tx:
        pos, vel, nxt = [120.3, -45.25, -30.0], [3.21, -1.5, 0.07], [120.62, -45.4, -30.0]
        _send_state(tx, t_us=T0_US, pos=pos, vel=vel, nxt=nxt)
        m = rx.recv(["UTM_GLOBAL_POSITION"], 1.0)
        assert m is not None and m.get_msgId() == 340
        assert m.flight_state == mavlink.UTM_FLIGHT_STATE_AIRBORNE
        st = decode_utm_global_position(m, ORIGIN, received_at_s=T0_US * 1e-6 + 0.01)
        assert st.sysid == 2 and st.time_s == pytest.approx(T0_US * 1e-6, abs=1e-6)
        np.testing.assert_allclose(st.pos_ned_m, pos, atol=POS_ATOL)
        np.testing.assert_allclose(st.vel_ned_m_s, vel, atol=VEL_ATOL)
        np.testing.assert_allclose(st.next_pos_ned_m, nxt, atol=POS_ATOL)
        assert not st.emergency and st.r_e_pos_ned_m is None
        assert m.relative_alt == 30_000  # height above the team origin [mm]

        r_e = [118.0, -44.0, -30.0]
        _send_state(tx, t_us=T0_US + 100_000, pos=pos, vel=vel, emergency=True, nxt=r_e)
        m = rx.recv(["UTM_GLOBAL_POSITION"], 1.0)
        assert m.flight_state == mavlink.UTM_FLIGHT_STATE_EMERGENCY
        st = decode_utm_global_position(m, ORIGIN, received_at_s=0.0)
        assert st.emergency
        np.testing.assert_allclose(st.r_e_pos_ned_m, r_e, atol=POS_ATOL)


def test_companion_heartbeat_fields():
    rx, tx = link_pair(1, 2)
    with rx, tx:
        tx.send(encode_companion_heartbeat(tx.mav, emergency=False))
        tx.send(encode_companion_heartbeat(tx.mav, emergency=True))
        a = rx.recv(["HEARTBEAT"], 1.0)
        b = rx.recv(["HEARTBEAT"], 1.0)
        assert (a.type, a.autopilot, a.get_srcComponent()) == (18, 8, 191)
        assert (a.system_status, b.system_status) == (
            mavlink.MAV_STATE_ACTIVE,
            mavlink.MAV_STATE_EMERGENCY,
        )


def test_encoder_rejects_nan_and_overflow():
    mav = mavlink.MAVLink(None, srcSystem=2, srcComponent=191)
    kw = dict(time_utc_us=T0_US, sysid=2, origin=ORIGIN, emergency=False, period_s=0.1)
    with pytest.raises(ValueError):
        encode_utm_global_position(
            mav, pos_ned_m=[np.nan, 0, 0], vel_ned_m_s=[0, 0, 0], next_pos_ned_m=[0, 0, 0], **kw
        )
    with pytest.raises(ValueError):
        encode_utm_global_position(
            mav, pos_ned_m=[0, 0, 0], vel_ned_m_s=[400, 0, 0], next_pos_ned_m=[0, 0, 0], **kw
        )


def test_table_filters_and_counts():
    t0 = T0_US * 1e-6
    rx, a = link_pair(1, 2)
    port = rx.conn.port.getsockname()[1]
    own = open_connection(f"udpout:127.0.0.1:{port}", source_system=1)  # our own echo
    ap = open_connection(f"udpout:127.0.0.1:{port}", source_system=3, source_component=1)
    table = PeerTable(peer_timeout_s=0.5, own_sysid=1, origin=ORIGIN)
    with rx, a, own, ap:
        st = dict(pos=[10.0, 5.0, -20.0], vel=[1.0, 0.0, 0.0])
        _send_state(a, t_us=T0_US, **st)
        _send_state(a, t_us=T0_US, **st)  # duplicate
        _send_state(a, t_us=T0_US - 50_000, **st)  # late (out of order)
        _send_state(a, t_us=T0_US + 5_000_000, **st)  # 5 s in the future
        _send_state(a, t_us=T0_US + 100_000, pos=[90_000.0, 0.0, -20.0], vel=[0, 0, 0])  # absurd
        _send_state(own, t_us=T0_US + 10, **st)
        _send_state(ap, t_us=T0_US + 10, **st)  # not a companion component
        results = _feed(table, rx, now_s=t0 + 0.05)
        assert results == [
            PeerUpdate.ACCEPTED,
            PeerUpdate.DUPLICATE,
            PeerUpdate.OUT_OF_ORDER,
            PeerUpdate.FROM_FUTURE,
            PeerUpdate.INVALID,
            PeerUpdate.OWN_SYSID,
            PeerUpdate.WRONG_COMPONENT,
        ]
        counts = table.counters().counts
        assert counts == {r.value: 1 for r in results}
        (view,) = table.snapshot(t0 + 0.25)
        assert view.sysid == 2 and not view.stale
        assert view.age_s == pytest.approx(0.25, abs=1e-6)
        # constant-velocity dead reckoning by the age: 1 m/s north for 0.25 s
        np.testing.assert_allclose(view.pos_ned_m, [10.25, 5.0, -20.0], atol=POS_ATOL)


def test_garbled_and_forged_packets_dropped_and_counted():
    key = bytes(range(32))
    port = free_udp_port()
    rx = open_connection(f"udpin:127.0.0.1:{port}", source_system=1, signing=SigningConfig(key))
    good = open_connection(f"udpout:127.0.0.1:{port}", source_system=2, signing=SigningConfig(key))
    forger = open_connection(
        f"udpout:127.0.0.1:{port}", source_system=3, signing=SigningConfig(bytes(32))
    )
    unsigned = open_connection(f"udpout:127.0.0.1:{port}", source_system=4)
    table = PeerTable(peer_timeout_s=0.5, own_sysid=1, origin=ORIGIN)
    with rx, good, forger, unsigned:
        st = dict(t_us=T0_US, pos=[0.0, 0.0, -10.0], vel=[0.0, 0.0, 0.0])
        _send_state(forger, **st)
        _send_state(unsigned, **st)
        frame = bytearray(
            encode_utm_global_position(
                good.mav,
                time_utc_us=T0_US,
                sysid=2,
                origin=ORIGIN,
                pos_ned_m=[1, 1, -10],
                vel_ned_m_s=[0, 0, 0],
                emergency=False,
                next_pos_ned_m=[1, 1, -10],
                period_s=0.1,
            ).pack(good.mav)
        )
        frame[20] ^= 0x55
        good.conn.write(bytes(frame))  # garbled on the way
        _send_state(good, **st)
        results = _feed(table, rx, now_s=T0_US * 1e-6)
        assert results == [PeerUpdate.ACCEPTED]
        assert [v.sysid for v in table.snapshot(T0_US * 1e-6)] == [2]
        c = rx.counters()
        assert (c.rx_ok, c.rx_bad, c.rx_rejected_signature) == (1, 1, 2)


def test_silent_peer_becomes_stale_logged_once(caplog):
    t0 = T0_US * 1e-6
    rx, tx = link_pair(1, 2)
    table = PeerTable(peer_timeout_s=0.5, own_sysid=1, origin=ORIGIN)
    with rx, tx, caplog.at_level(logging.WARNING, logger="mavlink_bridge.peers"):
        _send_state(tx, t_us=T0_US, pos=[0.0, 0.0, -10.0], vel=[0.0, 2.0, 0.0])
        assert _feed(table, rx, now_s=t0) == [PeerUpdate.ACCEPTED]
        assert not table.snapshot(t0 + 0.4)[0].stale
        views = [table.snapshot(t0 + 0.6 + 0.1 * k)[0] for k in range(5)]
        assert all(v.stale for v in views)  # kept, flagged: the caller bounds its reachable set
        np.testing.assert_allclose(views[-1].pos_ned_m, [0.0, 2.0 * 1.0, -10.0], atol=POS_ATOL)
        stale_logs = [r for r in caplog.records if "stale" in r.getMessage()]
        assert len(stale_logs) == 1
        _send_state(tx, t_us=T0_US + 1_100_000, pos=[0.0, 2.2, -10.0], vel=[0.0, 2.0, 0.0])
        _feed(table, rx, now_s=t0 + 1.1)
        assert not table.snapshot(t0 + 1.15)[0].stale
        table.snapshot(t0 + 2.0)
        assert table.counters().stale_transitions == 2


def test_predictor_argument_and_heartbeat_emergency():
    t0 = T0_US * 1e-6
    calls = []

    def stop_predictor(state, age_s):
        calls.append((state.sysid, state.emergency, age_s))
        if state.emergency:
            return state.r_e_pos_ned_m.copy(), np.zeros(3)
        return state.pos_ned_m + state.vel_ned_m_s * age_s, state.vel_ned_m_s

    rx, tx = link_pair(1, 5)
    table = PeerTable(peer_timeout_s=1.0, own_sysid=1, origin=ORIGIN, predictor=stop_predictor)
    with rx, tx:
        _send_state(tx, t_us=T0_US, pos=[5.0, 0.0, -10.0], vel=[1.0, 0.0, 0.0])
        tx.send(encode_companion_heartbeat(tx.mav, emergency=True))
        assert _feed(table, rx, now_s=t0 + 0.01) == [PeerUpdate.ACCEPTED, PeerUpdate.HEARTBEAT]
        (v,) = table.snapshot(t0 + 0.2)
        assert v.emergency and v.r_e_pos_ned_m is None  # heard by heartbeat, no r_e yet
        assert calls[-1] == (5, False, pytest.approx(0.2))
        _send_state(
            tx,
            t_us=T0_US + 100_000,
            pos=[5.1, 0, -10.0],
            vel=[1.0, 0, 0],
            emergency=True,
            nxt=[6.0, 0.0, -10.0],
        )
        _feed(table, rx, now_s=t0 + 0.11)
        (v,) = table.snapshot(t0 + 0.3)
        assert v.emergency and calls[-1][1] is True
        np.testing.assert_allclose(v.pos_ned_m, [6.0, 0.0, -10.0], atol=POS_ATOL)


def test_jump_is_accepted_flagged_and_counted():
    t0 = T0_US * 1e-6
    rx, tx = link_pair(1, 2)
    table = PeerTable(peer_timeout_s=1.0, own_sysid=1, origin=ORIGIN, max_speed_m_s=20.0)
    with rx, tx:
        _send_state(tx, t_us=T0_US, pos=[0.0, 0.0, -10.0], vel=[5.0, 0.0, 0.0])
        _send_state(tx, t_us=T0_US + 100_000, pos=[0.5, 0.0, -10.0], vel=[5.0, 0.0, 0.0])
        _feed(table, rx, now_s=t0 + 0.1)
        assert not table.snapshot(t0 + 0.1)[0].jumped
        # 100 m in 0.1 s: impossible for this vehicle
        _send_state(tx, t_us=T0_US + 200_000, pos=[100.0, 0.0, -10.0], vel=[5.0, 0.0, 0.0])
        assert _feed(table, rx, now_s=t0 + 0.2) == [PeerUpdate.ACCEPTED]
        (v,) = table.snapshot(t0 + 0.2)
        assert v.jumped
        np.testing.assert_allclose(v.pos_ned_m, [100.0, 0.0, -10.0], atol=POS_ATOL)
        assert table.counters().counts["jump"] == 1
