"""Link: bounded typed receive, bad bytes counted, both-direction tlog hook, tlog replay seam."""

from __future__ import annotations

import random
import socket
import time

import pytest

from mavlink_bridge.connection import ConnectionError_, Link, MessageSource, open_connection
from mavlink_bridge.testing import free_udp_port, link_pair
from mavlink_bridge.tlog import TlogWriter, read_tlog


def _hb(link: Link, status: int = 4) -> None:
    link.mav.heartbeat_send(18, 8, 0, 0, status)


def test_round_trip_and_typed_receive():
    a, b = link_pair(1, 2)
    with a, b:
        assert b.conn.WIRE_PROTOCOL_VERSION == "2.0"
        b.mav.system_time_send(123_000_000, 456)
        _hb(b)
        m = a.recv(["HEARTBEAT"], timeout_s=1.0)
        assert m is not None and m.get_type() == "HEARTBEAT"
        assert (m.get_srcSystem(), m.get_srcComponent()) == (2, 191)
        assert m.get_msgbuf()[0] == 0xFD  # MAVLink 2 on the wire
        # the SYSTEM_TIME before it was read, counted and skipped by the typed receive
        assert a.counters().rx_ok == 2
        _hb(a, 6)  # udpin answers the address it heard from
        r = b.recv(timeout_s=1.0)
        assert r is not None and r.system_status == 6 and r.get_srcSystem() == 1
        assert isinstance(a, MessageSource)


def test_recv_timeout_is_bounded():
    a, b = link_pair()
    with a, b:
        for timeout in (0.0, 0.05, 0.2):
            t0 = time.monotonic()
            assert a.recv(["HEARTBEAT"], timeout_s=timeout) is None
            assert time.monotonic() - t0 < timeout + 0.05
        # a flood of messages of the wrong type cannot hold a typed receive past its deadline
        for _ in range(300):
            b.mav.system_time_send(1, 1)
        t0 = time.monotonic()
        assert a.recv(["HEARTBEAT"], timeout_s=0.02) is None
        assert time.monotonic() - t0 < 0.5


def test_garbled_bytes_counted_never_raise():
    a, b = link_pair()
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    port = a.conn.port.getsockname()[1]
    with a, b, raw:
        good = bytes(b.mav.heartbeat_encode(18, 8, 0, 0, 4).pack(b.mav))
        flipped = bytearray(good)
        flipped[12] ^= 0xFF  # payload byte: CRC fails
        raw.sendto(bytes(flipped), ("127.0.0.1", port))
        raw.sendto(b"\x00\x01\x02 not mavlink", ("127.0.0.1", port))
        rng = random.Random(7)
        for _ in range(50):
            raw.sendto(
                bytes(rng.randrange(256) for _ in range(rng.randrange(1, 80))),
                (
                    "127.0.0.1",
                    port,
                ),
            )
        time.sleep(0.05)
        while a.recv(timeout_s=0.05) is not None:
            pass
        c = a.counters()
        assert c.rx_bad >= 2
        # one datagram is parsed alone: a garbled frame cannot swallow the next good one
        raw.sendto(good, ("127.0.0.1", port))
        got = a.recv(["HEARTBEAT"], timeout_s=0.5)
        assert got is not None and got.system_status == 4
        assert a.counters().rx_ok == 1


def test_tlog_hook_records_both_directions_and_replays(tmp_path):
    path = tmp_path / "link.tlog"
    w = TlogWriter(path)
    a, b = link_pair(1, 2, tlog=None)
    a.set_tlog(w)
    with a, b:
        _hb(b, 4)
        assert a.recv(["HEARTBEAT"], 1.0) is not None
        _hb(a, 6)
        a.mav.system_time_send(42, 43)
        assert b.recv(["HEARTBEAT"], 1.0) is not None
    w.close()
    recs = list(read_tlog(path))
    assert [(r.msg.get_type(), r.msg.get_srcSystem()) for r in recs] == [
        ("HEARTBEAT", 2),
        ("HEARTBEAT", 1),
        ("SYSTEM_TIME", 1),
    ]
    assert recs[0].msg.system_status == 4 and recs[1].msg.system_status == 6
    # the same seam reads the log: a replay runs the code that flew
    rep = open_connection(str(path), source_system=9)
    assert rep.is_replay
    types = []
    while (m := rep.recv(timeout_s=1.0)) is not None:
        types.append(m.get_type())
    assert types == ["HEARTBEAT", "HEARTBEAT", "SYSTEM_TIME"] and rep.eof
    assert rep.counters().rx_ok == 3
    with pytest.raises(ConnectionError_):
        rep.send(m)
    rep.close()


@pytest.mark.parametrize("url", ["/dev/formation-no-such-tty,921600", "/dev/ttyX,fast"])
def test_bad_serial_url_is_a_named_error(url):
    with pytest.raises(ConnectionError_):
        open_connection(url, source_system=1)


def test_port_in_use_is_a_named_error():
    port = free_udp_port()
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    with s, pytest.raises(ConnectionError_):
        open_connection(f"udpin:127.0.0.1:{port}", source_system=1)


def test_tcp_round_trip_and_refused_is_bounded():
    port = free_udp_port()
    t0 = time.monotonic()
    with pytest.raises(ConnectionError_):
        open_connection(f"tcp:127.0.0.1:{port}", source_system=1, connect_retries=0)
    assert time.monotonic() - t0 < 3.0
    srv = open_connection(f"tcpin:127.0.0.1:{port}", source_system=1)
    cli = open_connection(f"tcp:127.0.0.1:{port}", source_system=2, connect_retries=0)
    with srv, cli:
        _hb(cli, 4)
        m = srv.recv(["HEARTBEAT"], 1.0)
        assert m is not None and m.get_srcSystem() == 2
        _hb(srv, 6)
        r = cli.recv(["HEARTBEAT"], 1.0)
        assert r is not None and r.system_status == 6
