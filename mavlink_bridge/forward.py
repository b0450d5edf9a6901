"""Live view: forward an autopilot's MAVLink stream to a ground station, never blocking.

On a vehicle the companion is the one reader of its autopilot's link (a serial port or a UDP
port has one reader), so it forwards what it reads, as mavlink-router does on a companion
computer: every accepted frame that the autopilot's side sent (any component but the
companion itself) is copied as raw bytes, unchanged (sysid, sequence numbers and all), to one
ground-station address. With every companion of a team forwarding to the same address,
QGroundControl or MAVProxy there shows the whole team (``formation launch --gcs``).

Frames addressed to the vehicle's own system (``target_system`` = its sysid: the command
acknowledgements the autopilot sends the companion, say) are not forwarded, as a router would
not: the ground station did not ask for them.

The forward must never delay the control loop: a non-blocking UDP socket, one ``sendto`` per
frame, and a frame that cannot be sent at once (socket buffer full, no route, ICMP error) is
dropped and counted. It is one-way: what the ground station sends back is not relayed to the
autopilot (a view; take control over the RC link or a link of the GCS's own).

Use :func:`forward_link` on a :class:`~mavlink_bridge.connection.Link` with its tlog writer:
the forward rides the link's receive record hook, so it sees exactly what is recorded.
"""

from __future__ import annotations

import re
import socket
import struct
from functools import cache
from typing import Any, Protocol

__all__ = [
    "ForwardingSink",
    "GcsForward",
    "GcsUrlError",
    "forward_link",
    "frame_source",
    "frame_target",
    "parse_gcs_url",
]

_V2, _V1 = 0xFD, 0xFE


class GcsUrlError(ValueError):
    """A ground-station URL that cannot be used (the message says what is expected)."""


class _Sink(Protocol):
    def write_frame(self, frame: bytes) -> None: ...


def parse_gcs_url(url: str) -> tuple[str, str, int]:
    """``udpout:HOST:PORT`` or ``udpbcast:HOST:PORT`` -> (scheme, host, port); raises
    :class:`GcsUrlError` naming what was expected otherwise."""
    scheme, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme not in ("udpout", "udpbcast") or not host or not port.isdigit():
        raise GcsUrlError(
            f"ground-station URL {url!r}: expected udpout:HOST:PORT or udpbcast:HOST:PORT "
            "(e.g. udpout:127.0.0.1:14550, where QGroundControl or MAVProxy listens)"
        )
    if not 1 <= int(port) <= 65535:
        raise GcsUrlError(f"ground-station URL {url!r}: port must be in [1, 65535]")
    return scheme, host, int(port)


class GcsForward:
    """A non-blocking UDP sender to one ground-station address (drops on a full buffer).

    Parameters
    ----------
    url : str
        ``udpout:HOST:PORT`` (or ``udpbcast:`` for a broadcast address).
    """

    def __init__(self, url: str) -> None:
        scheme, host, port = parse_gcs_url(url)
        self.url = url
        self.addr = (host, port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        if scheme == "udpbcast":
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        self.sent = 0
        self.dropped = 0

    def send(self, frame: bytes) -> None:
        """Send one frame now or drop it (never waits, never raises)."""
        try:
            self.sock.sendto(frame, self.addr)
            self.sent += 1
        except OSError:  # EAGAIN (buffer full), ECONNREFUSED, ENETUNREACH: a view may miss it
            self.dropped += 1

    def counters(self) -> dict[str, int]:
        return {"sent": self.sent, "dropped": self.dropped}

    def close(self) -> None:
        self.sock.close()


def frame_source(frame: bytes) -> tuple[int, int] | None:
    """(sysid, compid) from a raw MAVLink 1 or 2 frame's header, None if it is not one."""
    if len(frame) >= 7 and frame[0] == _V2:
        return frame[5], frame[6]
    if len(frame) >= 5 and frame[0] == _V1:
        return frame[3], frame[4]
    return None


@cache
def _target_offset(msgid: int) -> int | None:
    """Payload offset of ``target_system`` in message ``msgid``, None if it has none."""
    from .connection import mavlink

    cls = mavlink.mavlink_map.get(msgid)
    if cls is None or "target_system" not in cls.ordered_fieldnames:
        return None
    tokens = re.findall(r"\d*[a-zA-Z?]", cls.unpacker.format.lstrip("<"))
    k = cls.ordered_fieldnames.index("target_system")
    return sum(struct.calcsize("<" + t) for t in tokens[:k])


def frame_target(frame: bytes) -> int | None:
    """``target_system`` of a raw MAVLink frame, None if its message has none (0 = broadcast).
    MAVLink 2 trims trailing zero bytes off a payload: a byte beyond its end is 0."""
    if len(frame) >= 10 and frame[0] == _V2:
        start, msgid = 10, frame[7] | frame[8] << 8 | frame[9] << 16
    elif len(frame) >= 6 and frame[0] == _V1:
        start, msgid = 6, frame[5]
    else:
        return None
    off = _target_offset(msgid)
    if off is None:
        return None
    return frame[start + off] if off < frame[1] else 0


class ForwardingSink:
    """A link record sink that passes every frame to ``inner`` (the tlog, may be None) and
    forwards those not sent by ``own`` = (sysid, compid), i.e. what the link received, unless
    they are addressed to ``own``'s system."""

    def __init__(self, inner: _Sink | None, forward: GcsForward, own: tuple[int, int]) -> None:
        self.inner = inner
        self.forward = forward
        self.own = own

    def write_frame(self, frame: bytes, *args: Any, **kwargs: Any) -> None:
        if self.inner is not None:
            self.inner.write_frame(frame, *args, **kwargs)
        src = frame_source(frame)
        if src is not None and src != self.own and frame_target(frame) != self.own[0]:
            self.forward.send(frame)


def forward_link(link: Any, tlog: _Sink | None, url: str) -> GcsForward:
    """Forward what ``link`` receives to the ground station at ``url``; ``tlog`` (the writer
    the link records to, or None) keeps recording everything. Returns the forward (counters,
    close)."""
    fwd = GcsForward(url)
    link.set_tlog(ForwardingSink(tlog, fwd, (link.source_system, link.source_component)))
    return fwd
