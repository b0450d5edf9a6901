"""tlog writer/reader: pymavlink format, mavlogdump reads it, a killed writer keeps records."""

from __future__ import annotations

import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
import time

import pytest

from mavlink_bridge.connection import mavlink
from mavlink_bridge.tlog import TlogWriter, read_tlog


def _mav(sysid: int = 3):
    return mavlink.MAVLink(None, srcSystem=sysid, srcComponent=191)


def _walk(data: bytes) -> tuple[list[tuple[int, bytes]], int]:
    """Independent record walker (MAVLINK_NOTES 6): 8-byte >Q stamp + one v2 frame."""
    out, i = [], 0
    while i + 8 + 12 <= len(data):
        (usec,) = struct.unpack(">Q", data[i : i + 8])
        f = data[i + 8 :]
        assert f[0] == 0xFD
        n = 12 + f[1] + (13 if f[2] & 1 else 0)
        if len(f) < n:
            break
        out.append((usec, bytes(f[:n])))
        i += 8 + n
    return out, i


def _mavlogdump_cmd() -> list[str]:
    exe = shutil.which("mavlogdump.py")
    return [exe] if exe else [sys.executable, "-m", "pymavlink.tools.mavlogdump"]


def _mavlogdump_json(path) -> list[dict]:
    out = subprocess.run(
        [*_mavlogdump_cmd(), "--format", "json", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def _messages(n: int):
    mav = _mav()
    msgs = []
    for k in range(n):
        if k % 3 == 0:
            msgs.append(mav.heartbeat_encode(18, 8, 0, 0, 4))
        else:
            msgs.append(mav.system_time_encode(1_700_000_000_000_000 + k, k))
        msgs[-1].pack(mav)
    return msgs


def test_round_trip_with_injected_clock(tmp_path):
    path = tmp_path / "a.tlog"
    t = [1_750_000_000.0]

    def clock() -> float:
        t[0] += 0.01
        return t[0]

    msgs = _messages(30)
    with TlogWriter(path, wall_clock=clock) as w:
        for m in msgs:
            w.write_msg(m)
    data = path.read_bytes()
    walked, used = _walk(data)
    assert used == len(data) and len(walked) == 30
    assert [f for _, f in walked] == [bytes(m.get_msgbuf()) for m in msgs]
    recs = list(read_tlog(path))
    assert [r.msg.get_type() for r in recs] == [m.get_type() for m in msgs]
    for k, r in enumerate(recs):
        assert r.timestamp_s == pytest.approx(1_750_000_000.0 + 0.01 * (k + 1), abs=1e-5)
    assert [r.msg.time_boot_ms for r in read_tlog(path, types=["SYSTEM_TIME"])] == [
        m.time_boot_ms for m in msgs if m.get_type() == "SYSTEM_TIME"
    ]


def test_mavlogdump_reads_our_file(tmp_path):
    path = tmp_path / "b.tlog"
    msgs = _messages(12)
    with TlogWriter(path) as w:
        for m in msgs:
            w.write_msg(m)
    rows = _mavlogdump_json(path)
    assert [r["meta"]["type"] for r in rows] == [m.get_type() for m in msgs]
    st = [r["data"]["time_boot_ms"] for r in rows if r["meta"]["type"] == "SYSTEM_TIME"]
    assert st == [m.time_boot_ms for m in msgs if m.get_type() == "SYSTEM_TIME"]


def test_signed_link_tlog_readable_by_mavlogdump(tmp_path):
    from mavlink_bridge.signing import SigningConfig
    from mavlink_bridge.testing import link_pair

    path = tmp_path / "signed.tlog"
    w = TlogWriter(path)
    a, b = link_pair(1, 2, signing=SigningConfig(bytes(range(32))))
    a.set_tlog(w)
    with a, b:
        b.mav.heartbeat_send(18, 8, 0, 0, 4)
        assert a.recv(["HEARTBEAT"], 1.0) is not None
        a.mav.system_time_send(5, 6)
    w.close()
    data = path.read_bytes()
    walked, used = _walk(data)
    assert used == len(data) and len(walked) == 2
    assert all(f[2] & 1 for _, f in walked)  # both directions recorded with their signatures
    rows = _mavlogdump_json(path)
    assert [r["meta"]["type"] for r in rows] == ["HEARTBEAT", "SYSTEM_TIME"]


def test_manual_flush_buffers_until_flush(tmp_path):
    path = tmp_path / "c.tlog"
    w = TlogWriter(path, flush="manual")
    for m in _messages(5):
        w.write_msg(m)
    assert path.stat().st_size == 0
    w.flush()
    assert len(list(read_tlog(path))) == 5
    w.close()


def test_torn_last_record_reads_to_last_complete(tmp_path):
    path = tmp_path / "d.tlog"
    with TlogWriter(path) as w:
        for m in _messages(10):
            w.write_msg(m)
    data = path.read_bytes()
    path.write_bytes(data[:-5])  # a writer that died inside the last record
    assert len(list(read_tlog(path))) == 9
    assert len(_mavlogdump_json(path)) == 9


_WRITER = textwrap.dedent(
    """
    import sys
    from mavlink_bridge.connection import mavlink
    from mavlink_bridge.tlog import TlogWriter
    mav = mavlink.MAVLink(None, srcSystem=4, srcComponent=191)
    w = TlogWriter(sys.argv[1])
    k = 0
    while True:
        m = mav.system_time_encode(k, k)
        m.pack(mav)
        w.write_msg(m)
        k += 1
        if k == 200:
            sys.stdout.write("ready\\n"); sys.stdout.flush()
    """
)


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGINT])
def test_killed_writer_leaves_readable_tlog(tmp_path, sig):
    path = tmp_path / "killed.tlog"
    p = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert p.stdout.readline().strip() == "ready"
        time.sleep(0.05)
        os.kill(p.pid, sig)
        p.wait(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    data = path.read_bytes()
    walked, used = _walk(data)
    assert len(walked) >= 200
    assert used == len(data)  # one os.write per record: no torn record even under SIGKILL
    # record k holds SYSTEM_TIME(k): every record up to the last one is there, in order
    recs = list(read_tlog(path))
    assert [r.msg.time_boot_ms for r in recs] == list(range(len(walked)))
    rows = _mavlogdump_json(path)
    assert len(rows) == len(walked)
    assert rows[-1]["data"]["time_boot_ms"] == len(walked) - 1
