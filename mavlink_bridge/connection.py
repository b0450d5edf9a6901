"""One MAVLink 2 link from a pymavlink URL, with a typed, bounded receive: the transport seam.

Everything above this module (autopilot adapters, peer exchange, the companion runtime, replay)
reads messages through :class:`MessageSource`, so a live UDP/TCP/serial link and a recorded
``.tlog`` run the same code (STYLE section 1). Bad bytes never raise out of :meth:`Link.recv`:
they are dropped and counted.

URLs (pymavlink ``mavutil`` syntax): ``udpin:127.0.0.1:14540``, ``udpout:127.0.0.1:14540``,
``udp:HOST:PORT`` (listen), ``udpbcast:192.168.1.255:14550``, ``tcp:127.0.0.1:5760``,
``tcpin:0.0.0.0:5760``, serial ``/dev/ttyUSB0,921600``, or a ``*.tlog`` path for replay.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

# MAVLink 2 always: pymavlink chooses the wire version from this variable when the dialect loads.
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # mavutil was imported earlier without it
    mavutil.set_dialect(mavutil.current_dialect)

mavlink = mavutil.mavlink

__all__ = [
    "Link",
    "LinkCounters",
    "MessageSource",
    "ConnectionError_",
    "open_connection",
    "mavlink",
]

log = logging.getLogger(__name__)

_POLL_S = 0.005  # longest single select() inside a bounded receive [s]
_SIGNATURE_REASON = "Invalid signature"
_MAX_LATE_FRAMES = 256
_TLOG_SUFFIXES = (".tlog", ".mavlink", ".raw")


class ConnectionError_(RuntimeError):  # noqa: N801 (avoid shadowing the builtin)
    """A URL could not be opened (bad syntax, port in use, device missing)."""


@dataclass(frozen=True)
class LinkCounters:
    """Receive/transmit counters of a :class:`Link` (a snapshot).

    Attributes
    ----------
    rx_ok : int
        Frames decoded and accepted (CRC and, with signing, signature good).
    rx_bad : int
        Garbled data: bad prefix, bad length, bad CRC, undecodable payload (pymavlink BAD_DATA).
    rx_rejected_signature : int
        Frames dropped by MAVLink 2 signing: unsigned, wrong key, replayed, old timestamp.
    rx_unknown : int
        Well-formed frames of a message id outside the dialect (dropped).
    tx : int
        Frames sent.
    """

    rx_ok: int = 0
    rx_bad: int = 0
    rx_rejected_signature: int = 0
    rx_unknown: int = 0
    tx: int = 0


@runtime_checkable
class MessageSource(Protocol):
    """What the layers above read from: a live link or a recorded log, the same interface."""

    def recv(self, types: Iterable[str] | None = None, timeout_s: float = 0.0) -> Any | None:
        """Next accepted message (of one of ``types``), or None after ``timeout_s``."""

    def counters(self) -> LinkCounters:
        """Counter snapshot."""

    def close(self) -> None:
        """Release the transport."""


class _TlogSink(Protocol):
    def write_frame(self, frame: bytes) -> None: ...


class _TxTap:
    """Stands in for pymavlink's output file: records each frame in the tlog, then writes it."""

    def __init__(self, link: Link, conn: Any) -> None:
        self._link = link
        self._conn = conn

    def write(self, buf: bytes) -> Any:
        self._link._record_tx(buf)  # noqa: SLF001
        return self._conn.write(buf)


class Link:
    """A MAVLink 2 connection: send, bounded typed receive, counters, both-direction tlog hook.

    Create with :func:`open_connection`. One loop owns a link's receive side; sends from another
    thread (the companion's setpoint keep-alive) hold :attr:`lock`, which :meth:`send` takes.

    Parameters
    ----------
    conn : mavutil.mavfile
        The pymavlink connection object.
    url : str
        The URL it was opened from (for messages).
    monotonic : callable, optional
        Real-time clock used to bound receive waits [s]; default ``time.monotonic``.
    """

    def __init__(
        self, conn: Any, url: str, *, monotonic: Callable[[], float] = time.monotonic
    ) -> None:
        self.conn = conn
        self.url = url
        self._monotonic = monotonic
        self._is_file = url.lower().endswith(_TLOG_SUFFIXES)
        self._rx_ok = 0
        self._rx_bad = 0
        self._rx_sig = 0
        self._rx_unknown = 0
        self._tx = 0
        self._tlog: _TlogSink | None = None
        self.eof = False
        self._queue: deque[Any] = deque()
        self._datagram = isinstance(conn, mavutil.mavudp)
        self.signing_enabled = False
        self.reject_bad_signature_always = True
        self.lock = threading.RLock()  # one frame at a time on the wire (and in the tlog)
        conn.mav.set_send_callback(self._on_sent)
        if not self._is_file:
            conn.mav.file = _TxTap(self, conn)

    # -- properties -------------------------------------------------------------------------
    @property
    def mav(self) -> Any:
        """The pymavlink ``MAVLink`` encoder: ``link.mav.heartbeat_send(...)`` etc."""
        return self.conn.mav

    @property
    def source_system(self) -> int:
        """Our system id."""
        return int(self.conn.mav.srcSystem)

    @property
    def source_component(self) -> int:
        """Our component id."""
        return int(self.conn.mav.srcComponent)

    @property
    def is_replay(self) -> bool:
        """True when reading a recorded log instead of a live transport."""
        return self._is_file

    # -- tlog hook --------------------------------------------------------------------------
    def set_tlog(self, writer: _TlogSink | None) -> None:
        """Record every frame sent and every frame accepted on receive to ``writer``.

        ``writer.write_frame(frame_bytes)`` is called once per frame (see tlog.TlogWriter).
        Dropped input (bad CRC, rejected signature) is not recorded.
        """
        self._tlog = writer

    def _on_sent(self, msg: Any, *args: Any, **kwargs: Any) -> None:
        self._tx += 1  # its tlog record was written just before it went out (_TxTap)

    def _record_tx(self, frame: bytes) -> None:
        # recorded (and stamped) before the frame goes out: a process preempted between the
        # write and the record would otherwise stamp it late (a peer could read it "before" it
        # was sent)
        if self._tlog is not None:
            self._tlog.write_frame(bytes(frame))

    # -- send / receive ---------------------------------------------------------------------
    def send(self, msg: Any) -> None:
        """Send a pymavlink message object (encoded with our sysid/compid, signed if enabled)."""
        if self._is_file:
            raise ConnectionError_(f"{self.url}: a replayed log cannot send")
        with self.lock:
            self.conn.mav.send(msg)

    def _read_datagram(self) -> Any | None:
        # One UDP datagram carries whole frames. Parse it alone and discard any partial frame
        # left over: otherwise pymavlink's parser waits for the rest of a garbled "frame" and
        # swallows the good frames of the next datagrams into it.
        data = self.conn.recv()
        if not data:
            return None
        mav = self.conn.mav
        try:
            msgs = mav.parse_buffer(data) or []
        except mavlink.MAVError:
            self._rx_bad += 1
            msgs = []
        if mav.buf_len() > 0:
            self._rx_bad += 1
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        for m in msgs:
            self.conn.post_message(m)
        self._queue.extend(msgs)
        return self._queue.popleft() if self._queue else False

    def _read_one(self) -> Any | None:
        try:
            if self._queue:
                return self._queue.popleft()
            if self._datagram:
                return self._read_datagram()
            return self.conn.recv_msg()
        except mavlink.MAVError as exc:  # non-robust paths; counted, never raised
            self._rx_bad += 1
            log.debug("%s: MAVError %s", self.url, exc)
            return False
        except (OSError, ValueError, IndexError) as exc:
            # e.g. ECONNRESET on some platforms, a torn struct at the end of a log
            self._rx_bad += 1
            log.debug("%s: receive error %s", self.url, exc)
            return False

    def _accept(self, m: Any) -> bool:
        mtype = m.get_type()
        if mtype == "BAD_DATA":
            if _SIGNATURE_REASON in str(getattr(m, "reason", "")):
                self._rx_sig += 1
            else:
                self._rx_bad += 1
            return False
        if m.get_msgId() < 0 or mtype.startswith("UNKNOWN"):
            self._rx_unknown += 1
            return False
        if self.signing_enabled and self.reject_bad_signature_always:
            buf = m.get_msgbuf()
            # pymavlink consults allow_unsigned_callback for badly signed frames too; a frame
            # that carries a signature block that did not verify is never accepted here.
            if len(buf) > 2 and buf[0] == 0xFD and (buf[2] & 0x01) and not m.get_signed():
                self._rx_sig += 1
                return False
        self._rx_ok += 1
        if self._tlog is not None and not self._is_file:
            self._tlog.write_frame(bytes(m.get_msgbuf()))
        return True

    def recv(self, types: Iterable[str] | None = None, timeout_s: float = 0.0) -> Any | None:
        """Next accepted message, waiting at most ``timeout_s`` (real time).

        Parameters
        ----------
        types : iterable of str, optional
            Message names (``"HEARTBEAT"``); others are read, counted and discarded.
        timeout_s : float
            Longest wait [s]; 0 polls once through whatever is already buffered.

        Returns
        -------
        pymavlink message or None
            None on time-out or, for a log, at its end (``self.eof`` then True).
        """
        wanted = None if types is None else {types} if isinstance(types, str) else set(types)
        deadline = self._monotonic() + max(0.0, float(timeout_s))
        late = 0  # frames read after the deadline: a flood of traffic cannot hold us here
        while True:
            m = self._read_one()
            if m is None:
                if self._is_file:
                    self.eof = True
                    return None
                remaining = deadline - self._monotonic()
                if remaining <= 0.0:
                    return None
                try:
                    self.conn.select(min(remaining, _POLL_S))
                except (OSError, ValueError):
                    time.sleep(min(remaining, _POLL_S))
                continue
            if m is not False and self._accept(m):
                if wanted is None or m.get_type() in wanted:
                    return m
            if not self._is_file and self._monotonic() > deadline:
                late += 1
                if late > _MAX_LATE_FRAMES:
                    return None

    def recv_all(self, max_messages: int = 1000) -> list[Any]:
        """Everything already buffered (no waiting), at most ``max_messages``."""
        out = []
        for _ in range(max_messages):
            m = self.recv(None, 0.0)
            if m is None:
                break
            out.append(m)
        return out

    def counters(self) -> LinkCounters:
        """Counter snapshot."""
        return LinkCounters(
            rx_ok=self._rx_ok,
            rx_bad=self._rx_bad,
            rx_rejected_signature=self._rx_sig,
            rx_unknown=self._rx_unknown,
            tx=self._tx,
        )

    def close(self) -> None:
        """Close the transport (idempotent)."""
        try:
            self.conn.close()
        except Exception:  # noqa: BLE001 - closing must not raise
            pass

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_connection(
    url: str,
    *,
    source_system: int,
    source_component: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
    signing: Any = None,
    tlog: _TlogSink | None = None,
    monotonic: Callable[[], float] = time.monotonic,
    connect_retries: int = 3,
) -> Link:
    """Open a MAVLink 2 :class:`Link` from a pymavlink URL.

    Parameters
    ----------
    url : str
        ``udpin:H:P``, ``udpout:H:P``, ``udp:H:P``, ``udpbcast:H:P``, ``tcp:H:P``, ``tcpin:H:P``,
        serial ``DEVICE[,BAUD]`` (default 57600), or a ``.tlog`` path (replay, receive only).
    source_system : int
        Our sysid (1..255): the vehicle's id.
    source_component : int
        Our compid; 191 (MAV_COMP_ID_ONBOARD_COMPUTER) for the companion.
    signing : signing.SigningConfig, optional
        When given, MAVLink 2 signing is set up (see :func:`mavlink_bridge.signing.setup_signing`).
    tlog : TlogWriter, optional
        Records both directions.
    monotonic : callable
        Clock bounding the receive waits.
    connect_retries : int
        ``tcp:`` only: connection attempts after the first (about 1 s apart).

    Raises
    ------
    ConnectionError_
        If the URL cannot be opened.
    """
    if not 1 <= source_system <= 255:
        raise ValueError(f"source_system must be 1..255, got {source_system}")
    kwargs: dict[str, Any] = {
        "source_system": source_system,
        "source_component": source_component,
        "robust_parsing": True,
        "autoreconnect": False,
        "retries": max(0, int(connect_retries)),
    }
    device = url
    is_log = url.lower().endswith(_TLOG_SUFFIXES)
    if is_log:
        if not os.path.isfile(url):
            raise ConnectionError_(f"{url}: no such log file")
    elif ":" not in url and "," in url:  # serial "/dev/ttyUSB0,921600"
        device, baud = url.split(",", 1)
        try:
            kwargs["baud"] = int(baud)
        except ValueError as exc:
            raise ConnectionError_(f"{url}: baud rate {baud!r} is not an integer") from exc
    try:
        conn = mavutil.mavlink_connection(device, **kwargs)
    except (OSError, ValueError, mavutil.mavlink.MAVError) as exc:
        raise ConnectionError_(f"{url}: {exc}") from exc
    conn.mav.robust_parsing = True
    if conn.WIRE_PROTOCOL_VERSION != "2.0":
        conn.close()
        raise ConnectionError_(f"{url}: pymavlink did not load a MAVLink 2 dialect")
    link = Link(conn, url, monotonic=monotonic)
    if tlog is not None:
        link.set_tlog(tlog)
    if signing is not None:
        from .signing import setup_signing

        setup_signing(link, signing.key, accept_unsigned=signing.accept_unsigned)
    return link
