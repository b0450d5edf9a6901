"""Timing figures read back from companion tlogs, written independently of the runtime.

Every tlog stamp is team time (``--clock-ref``); a companion logs its own UTM_GLOBAL_POSITION
broadcasts when it sends them and its peers' when it reads them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mavlink_bridge.tlog import read_tlog


def peer_state_ages(tlog: Path, vid: int) -> np.ndarray:
    """At each of ``vid``'s step records: how much older than the step's state time the newest
    state received from each peer is [s] (UTM_GLOBAL_POSITION ``time`` vs the record's
    ``time_usec``). Shape (steps * peers,)."""
    last: dict[int, float] = {}
    ages = []
    for rec in read_tlog(tlog, types=["UTM_GLOBAL_POSITION", "DEBUG_FLOAT_ARRAY"]):
        m = rec.msg
        if m.get_type() == "UTM_GLOBAL_POSITION":
            if m.get_srcSystem() != vid:
                last[m.get_srcSystem()] = m.time * 1e-6
        elif last:
            ages.extend(m.time_usec * 1e-6 - t for t in last.values())
    return np.array(ages)


def link_latencies(tlogs: dict[int, Path]) -> np.ndarray:
    """Per received peer state: its read stamp in the receiver's tlog minus its send stamp in
    the sender's (matched by sender and state time) [s]. Shape (matched messages,)."""
    sent: dict[tuple[int, int], float] = {}
    got: list[tuple[int, int, float]] = []
    for vid, path in tlogs.items():
        for rec in read_tlog(path, types=["UTM_GLOBAL_POSITION"]):
            key = (rec.msg.get_srcSystem(), rec.msg.time)
            if key[0] == vid:
                sent[key] = rec.timestamp_s
            else:
                got.append((*key, rec.timestamp_s))
    return np.array([t - sent[(s, tm)] for s, tm, t in got if (s, tm) in sent])
