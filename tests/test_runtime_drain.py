"""A flood on the autopilot link cannot hold the companion loop: one read of the links is bounded
in wall time, and the team link is read in the same call (real UDP sockets on 127.0.0.1)."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import numpy as np

from companion.clock import ScaledClock
from companion.config import load_scenario
from companion.runtime import RuntimeOptions, open_runtime
from mavlink_bridge.connection import mavlink
from mavlink_bridge.peers import encode_utm_global_position
from mavlink_bridge.testing import free_udp_port

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "launch_three.toml"


def test_a_flood_of_autopilot_messages_does_not_hold_the_loop():
    scenario = load_scenario(CONFIG)
    ap_port, team_port = free_udp_port(), free_udp_port()
    rt = open_runtime(
        scenario,
        RuntimeOptions(vehicle_index=0, drain_budget_s=0.02),
        autopilot_url=f"udpin:127.0.0.1:{ap_port}",
        peers_url=f"udpin:127.0.0.1:{team_port}",
        clock=ScaledClock(1.0),
        tlog_path=None,
    )
    ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    peer = mavlink.MAVLink(None, srcSystem=2, srcComponent=191)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    sent = 0
    try:
        # 40 frames per datagram, 150 datagrams: 6,000 messages waiting on the autopilot link
        for d in range(150):
            buf = b""
            for j in range(40):
                k = d * 40 + j
                m = ap.local_position_ned_encode(k * 20, 0.0, 0.0, -10.0, 0.0, 0.0, 0.0)
                buf += bytes(m.pack(ap))
            s.sendto(buf, ("127.0.0.1", ap_port))
            sent += 40
        origin = rt.origin
        m = encode_utm_global_position(
            peer, time_utc_us=int(time.time() * 1e6), sysid=2, origin=origin,
            pos_ned_m=np.array([0.0, 0.0, -10.0]), vel_ned_m_s=np.zeros(3), emergency=False,
            next_pos_ned_m=np.array([0.0, 0.0, -10.0]), period_s=0.2,
        )  # fmt: skip
        s.sendto(bytes(m.pack(peer)), ("127.0.0.1", team_port))
        time.sleep(0.2)
        c0 = time.thread_time()  # CPU time: what the call did, not how long others ran
        rt._drain()  # noqa: SLF001
        took = time.thread_time() - c0
        read_once = rt.ap_link.counters().rx_ok
        assert took < 0.05, took  # the budget (20 ms) plus one message's intake, not all 6,000
        assert 0 < read_once < sent
        assert rt.core.peers.counters().counts.get("accepted", 0) == 1  # the team link too
        before = read_once
        for _ in range(2000):  # later calls read on until the socket is empty
            rt._drain()  # noqa: SLF001
            n = rt.ap_link.counters().rx_ok
            if n == before:
                break
            before = n
        # (the kernel's receive buffer may have dropped some of the 150 datagrams)
        assert rt.ap_link.counters().rx_ok > 2 * read_once
    finally:
        s.close()
        rt.keeper.stop()
        rt.ap_link.close()
        rt.team_link.close()
