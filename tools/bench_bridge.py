"""Benchmarks of mavlink_bridge: tlog write cost per record, peer-message encode/decode, and a
UDP round trip on 127.0.0.1. Called by ``formation bench`` as ``bench_bridge(quick=...)``."""

from __future__ import annotations

import os
import statistics
import tempfile
import time

import numpy as np


def _percentiles(samples_s: list[float]) -> dict:
    a = np.asarray(samples_s) * 1e6
    return {"p50_us": float(np.percentile(a, 50)), "p99_us": float(np.percentile(a, 99))}


def bench_tlog(n: int = 20_000, per_period: int = 20) -> dict:
    """Cost per record of TlogWriter: flush per record (one os.write) vs per control period."""
    from mavlink_bridge.connection import mavlink
    from mavlink_bridge.tlog import TlogWriter

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    msg = mav.local_position_ned_encode(1, 1.0, 2.0, 3.0, 0.1, 0.2, 0.3)
    frame = bytes(msg.pack(mav))
    out: dict = {"record_bytes": len(frame) + 8}
    with tempfile.TemporaryDirectory() as d:
        for mode in ("record", "manual"):
            path = os.path.join(d, f"{mode}.tlog")
            w = TlogWriter(path, flush=mode)
            t0 = time.perf_counter()
            for k in range(n):
                w.write_frame(frame)
                if mode == "manual" and (k + 1) % per_period == 0:
                    w.flush()
            w.flush()
            dt = time.perf_counter() - t0
            w.close(fsync=False)
            out[f"{mode}_us_per_record"] = dt / n * 1e6
    out["manual_flush_every_records"] = per_period
    return out


def bench_peers(n: int = 5_000) -> dict:
    """UTM_GLOBAL_POSITION encode+pack and decode into PeerState, per message."""
    from mavlink_bridge.connection import mavlink
    from mavlink_bridge.geo import GeoOrigin
    from mavlink_bridge.peers import decode_utm_global_position, encode_utm_global_position

    origin = GeoOrigin(47.397742, 8.545594, 488.0)
    tx = mavlink.MAVLink(None, srcSystem=2, srcComponent=191)
    rx = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    enc, dec = [], []
    for k in range(n):
        t0 = time.perf_counter()
        m = encode_utm_global_position(
            tx,
            time_utc_us=1_797_000_000_000_000 + k,
            sysid=2,
            origin=origin,
            pos_ned_m=[10.0, 20.0, -30.0],
            vel_ned_m_s=[1.0, 2.0, 0.0],
            emergency=False,
            next_pos_ned_m=[10.1, 20.2, -30.0],
            period_s=0.1,
        )
        buf = m.pack(tx)
        t1 = time.perf_counter()
        (r,) = rx.parse_buffer(buf)
        decode_utm_global_position(r, origin, 0.0)
        t2 = time.perf_counter()
        enc.append(t1 - t0)
        dec.append(t2 - t1)
    return {"encode": _percentiles(enc), "decode": _percentiles(dec)}


def bench_udp_round_trip(n: int = 2_000) -> dict:
    """HEARTBEAT out and back between two Links on 127.0.0.1 (send + recv + answer + recv)."""
    from mavlink_bridge.testing import link_pair

    a, b = link_pair(1, 2)
    rtt = []
    with a, b:
        b.mav.heartbeat_send(18, 8, 0, 0, 4)
        a.recv(["HEARTBEAT"], 1.0)
        for _ in range(n):
            t0 = time.perf_counter()
            b.mav.heartbeat_send(18, 8, 0, 0, 4)
            m = a.recv(["HEARTBEAT"], 1.0)
            a.mav.heartbeat_send(18, 8, 0, 0, 4)
            r = b.recv(["HEARTBEAT"], 1.0)
            if m is None or r is None:
                continue
            rtt.append(time.perf_counter() - t0)
    res = _percentiles(rtt)
    res["lost"] = n - len(rtt)
    res["mean_us"] = statistics.fmean(rtt) * 1e6 if rtt else float("nan")
    return res


def bench_bridge(quick: bool = False) -> dict:
    """All bridge benchmarks (``quick``: fewer samples)."""
    k = 5 if quick else 1
    return {
        "tlog": bench_tlog(n=20_000 // k),
        "peers": bench_peers(n=5_000 // k),
        "udp_round_trip": bench_udp_round_trip(n=2_000 // k),
    }


if __name__ == "__main__":
    import json

    print(json.dumps(bench_bridge(), indent=2))
