"""MAVLink 2 signing over real UDP sockets on 127.0.0.1: accepted, rejected, counted."""

from __future__ import annotations

import os
import socket
import stat

import pytest

from mavlink_bridge.connection import Link, mavlink, open_connection
from mavlink_bridge.signing import (
    SigningConfig,
    SigningKeyError,
    generate_key_file,
    load_key,
    setup_signing,
    signing_counters,
)
from mavlink_bridge.testing import free_udp_port

KEY = bytes(range(32))
OTHER = bytes(range(1, 33))


def _rx(accept_unsigned: bool = False, key: bytes = KEY) -> tuple[Link, int]:
    port = free_udp_port()
    rx = open_connection(f"udpin:127.0.0.1:{port}", source_system=1)
    setup_signing(rx, key, accept_unsigned=accept_unsigned)
    return rx, port


def _tx(port: int, sysid: int, key: bytes | None) -> Link:
    tx = open_connection(f"udpout:127.0.0.1:{port}", source_system=sysid)
    if key is not None:
        setup_signing(tx, key)
    return tx


def _drain(link: Link, timeout_s: float = 0.3) -> list:
    got = []
    while (m := link.recv(timeout_s=timeout_s)) is not None:
        got.append(m)
        timeout_s = 0.05
    return got


def _signed_frame(sysid: int, key: bytes, status: int = 4) -> bytes:
    """A real signed frame as it goes on the wire (captured from a raw socket)."""
    cap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cap.bind(("127.0.0.1", 0))
    cap.settimeout(2.0)
    with cap:
        tx = _tx(cap.getsockname()[1], sysid, key)
        tx.mav.heartbeat_send(18, 8, 0, 0, status)
        data, _ = cap.recvfrom(1024)
        tx.close()
    assert data[2] & 0x01  # incompat flag SIGNED
    return data


def _send_raw(port: int, *frames: bytes) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for f in frames:
            s.sendto(f, ("127.0.0.1", port))


def test_right_key_accepted_wrong_key_and_unsigned_rejected():
    rx, port = _rx()
    good, bad, plain = _tx(port, 2, KEY), _tx(port, 3, OTHER), _tx(port, 4, None)
    with rx, good, bad, plain:
        for _ in range(3):
            good.mav.heartbeat_send(18, 8, 0, 0, 4)
            bad.mav.heartbeat_send(18, 8, 0, 0, 4)
            plain.mav.heartbeat_send(18, 8, 0, 0, 4)
        got = _drain(rx)
        assert sorted({m.get_srcSystem() for m in got}) == [2]
        assert len(got) == 3 and all(m.get_signed() for m in got)
        c = rx.counters()
        assert (c.rx_ok, c.rx_rejected_signature, c.rx_bad) == (3, 6, 0)
        s = signing_counters(rx)
        assert (s.good, s.bad, s.unsigned_accepted, s.rejected) == (3, 3, 0, 6)


def test_replayed_packet_rejected():
    frame = _signed_frame(2, KEY)
    rx, port = _rx()
    with rx:
        _send_raw(port, frame, frame, frame)
        got = _drain(rx)
        assert len(got) == 1 and got[0].get_srcSystem() == 2
        assert rx.counters().rx_rejected_signature == 2


def _recrc(frame: bytearray) -> None:
    n = frame[1]
    msgid = frame[7] | frame[8] << 8 | frame[9] << 16
    crc = mavlink.x25crc(bytes(frame[1 : 10 + n]))
    crc.accumulate(bytes([mavlink.mavlink_map[msgid].crc_extra]))
    frame[10 + n : 12 + n] = crc.crc.to_bytes(2, "little")


def test_tampered_byte_rejected():
    rx, port = _rx()
    with rx:
        t1 = bytearray(_signed_frame(2, KEY, status=4))
        t1[10 + 7] ^= 0x02  # system_status byte; CRC now wrong: garbled
        t2 = bytearray(_signed_frame(2, KEY, status=4))
        t2[10 + 7] = 6  # claims EMERGENCY, CRC recomputed: only the signature catches it
        _recrc(t2)
        _send_raw(port, bytes(t1), bytes(t2))
        assert _drain(rx) == []
        c = rx.counters()
        assert (c.rx_ok, c.rx_bad, c.rx_rejected_signature) == (0, 1, 1)


def test_accept_unsigned_still_rejects_bad_signatures():
    rx, port = _rx(accept_unsigned=True)
    bad, plain = _tx(port, 3, OTHER), _tx(port, 4, None)
    with rx, bad, plain:
        bad.mav.heartbeat_send(18, 8, 0, 0, 4)
        plain.mav.heartbeat_send(18, 8, 0, 0, 4)
        got = _drain(rx)
        assert [m.get_srcSystem() for m in got] == [4]
        assert rx.counters().rx_rejected_signature == 1
        assert signing_counters(rx).unsigned_accepted >= 1


def test_forged_future_timestamp_does_not_lock_out_the_real_sender():
    frame = bytearray(_signed_frame(2, KEY))
    forged = bytearray(frame)
    # timestamp bytes (48-bit LE) sit at -12:-6; push it a year ahead, signature left stale
    ts = int.from_bytes(forged[-12:-6], "little") + 100_000 * 3600 * 24 * 365
    forged[-12:-6] = ts.to_bytes(6, "little")
    rx, port = _rx()
    with rx:
        _send_raw(port, bytes(forged))
        assert _drain(rx, 0.2) == []
        _send_raw(port, bytes(frame))
        got = _drain(rx)
        assert len(got) == 1 and got[0].get_srcSystem() == 2


def test_signing_through_open_connection_round_trip():
    port = free_udp_port()
    cfg = SigningConfig(KEY)
    a = open_connection(f"udpin:127.0.0.1:{port}", source_system=1, signing=cfg)
    b = open_connection(f"udpout:127.0.0.1:{port}", source_system=2, signing=cfg)
    with a, b:
        b.mav.heartbeat_send(18, 8, 0, 0, 4)
        m = a.recv(["HEARTBEAT"], 1.0)
        assert m is not None and m.get_signed()
        a.mav.heartbeat_send(18, 8, 0, 0, 6)
        r = b.recv(["HEARTBEAT"], 1.0)
        assert r is not None and r.get_signed() and r.system_status == 6
    assert "key=<32 bytes>" in repr(cfg)


def test_key_files(tmp_path):
    p = tmp_path / "team.key"
    key = generate_key_file(p)
    assert stat.S_IMODE(os.stat(p).st_mode) == 0o600
    assert load_key(p) == key and len(key) == 32
    with pytest.raises(SigningKeyError):
        generate_key_file(p)
    raw = tmp_path / "raw.key"
    raw.write_bytes(OTHER)
    assert load_key(raw) == OTHER
    short = tmp_path / "short.key"
    short.write_text("abcd\n")
    with pytest.raises(SigningKeyError, match="short.key"):
        load_key(short)
    with pytest.raises(SigningKeyError, match="missing.key"):
        load_key(tmp_path / "missing.key")
