"""Wait until every autopilot streams LOCAL_POSITION_NED, then close the links.

``python -m tools.real_sitl.wait_position URL [URL ...] [--timeout S]`` (pymavlink URLs, e.g.
``tcp:127.0.0.1:5760``). ``start_ardupilot.sh`` runs it before it writes ``ready``: an ArduCopter
SITL instance runs only once a client is connected to its SERIAL0, and streams
LOCAL_POSITION_NED only once its EKF has an origin (27-41 s). The launcher's pre-flight check
waits for the local origin (which ArduCopter SITL reports at once, from ``--home``) but not
that long for the position, so it is waited for here. Every link is opened first, so that every
instance starts at once; ArduCopter accepts the companion's connection after this one closes.
Exit 0 when every autopilot streamed a position, 1 on a time-out (naming the URLs).
"""

from __future__ import annotations

import argparse
import sys
import time

from pymavlink import mavutil

LOCAL_POSITION_NED = 32


def main(argv: list[str] | None = None) -> int:
    prog = "python -m tools.real_sitl.wait_position"
    ap = argparse.ArgumentParser(prog=prog, description=__doc__)
    ap.add_argument("urls", nargs="+")
    ap.add_argument("--timeout", type=float, default=180.0, help="[s] for all of them")
    ap.add_argument("--source-system", type=int, default=250)
    a = ap.parse_args(argv)
    end = time.monotonic() + a.timeout
    links = {u: mavutil.mavlink_connection(u, source_system=a.source_system) for u in a.urls}
    asked: dict[str, float] = {}
    done: dict[str, float] = {}
    t_start = time.monotonic()
    try:
        while len(done) < len(links) and time.monotonic() < end:
            for u, m in links.items():
                if u in done:
                    continue
                now = time.monotonic()
                if m.target_system and now - asked.get(u, -1e9) > 5.0:
                    m.mav.command_long_send(
                        m.target_system, m.target_component or 1,
                        mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                        LOCAL_POSITION_NED, 200_000, 0, 0, 0, 0, 0,
                    )  # fmt: skip
                    asked[u] = now
                msg = m.recv_match(type=["HEARTBEAT", "LOCAL_POSITION_NED"], timeout=0.05)
                if msg is None:
                    continue
                if msg.get_type() == "HEARTBEAT" and not m.target_system:
                    m.target_system, m.target_component = msg.get_srcSystem(), 1
                elif msg.get_type() == "LOCAL_POSITION_NED":
                    done[u] = time.monotonic() - t_start
                    print(f"{u}: LOCAL_POSITION_NED after {done[u]:.1f} s", flush=True)
    finally:
        for m in links.values():
            m.close()
    missing = [u for u in links if u not in done]
    if missing:
        print(f"no LOCAL_POSITION_NED within {a.timeout:g} s: {' '.join(missing)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
