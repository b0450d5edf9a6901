"""tlog writer and reader in pymavlink's format (MAVLINK_NOTES section 6).

A .tlog is a concatenation of records ``>Q`` (microseconds since the Unix epoch, low 2 bits =
link number) followed by one raw MAVLink frame, no header. :class:`TlogWriter` hands each record
to the kernel in a single ``os.write`` (flush per record, the default) or once per
:meth:`TlogWriter.flush` (per control period). Once ``os.write`` returns the bytes belong to the
kernel's page cache, so SIGINT, SIGTERM or SIGKILL of the process loses nothing already written
(only a power cut could; ``fsync`` is left to :meth:`TlogWriter.close`). A regular-file write is
not split by a signal, so a killed writer leaves whole records only.
"""

from __future__ import annotations

import os
import struct
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Literal

from .connection import mavutil

__all__ = ["TlogRecord", "TlogWriter", "read_tlog"]

_HDR = struct.Struct(">Q")


class TlogWriter:
    """Append MAVLink frames to a tlog with wall-clock timestamps.

    Parameters
    ----------
    path : str or os.PathLike
        File to create (or append to with ``append=True``).
    flush : {"record", "manual"}
        ``"record"``: one ``os.write`` per record (nothing is ever buffered in the process).
        ``"manual"``: records are buffered until :meth:`flush` (call once per control period).
    wall_clock : callable
        Seconds since the Unix epoch for the record stamps; default ``time.time``. A replay or a
        lockstep SITL passes its own clock.
    link_id : int
        0..3, stored in the two low bits of each stamp as pymavlink/MAVProxy do.
    append : bool
        Append to an existing file instead of truncating it.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        flush: Literal["record", "manual"] = "record",
        wall_clock: Callable[[], float] = time.time,
        link_id: int = 0,
        append: bool = False,
    ) -> None:
        if flush not in ("record", "manual"):
            raise ValueError(f"flush must be 'record' or 'manual', got {flush!r}")
        if not 0 <= link_id <= 3:
            raise ValueError("link_id must be 0..3")
        self.path = os.fspath(path)
        self._mode = flush
        self._clock = wall_clock
        self._link = link_id
        flags = os.O_WRONLY | os.O_CREAT | (os.O_APPEND if append else os.O_TRUNC)
        self._fd: int | None = os.open(self.path, flags, 0o644)
        self._buf = bytearray()
        self.records = 0
        self.bytes_written = 0

    def _stamp(self) -> int:
        return (int(self._clock() * 1e6) & ~3) | self._link

    def write_frame(self, frame: bytes, timestamp_s: float | None = None) -> None:
        """Append one record: stamp (now, or ``timestamp_s``) + the raw frame bytes."""
        if self._fd is None:
            return  # closed during shutdown: dropping is the only safe thing
        usec = self._stamp() if timestamp_s is None else (int(timestamp_s * 1e6) & ~3) | self._link
        rec = _HDR.pack(usec) + bytes(frame)
        self.records += 1
        if self._mode == "record":
            self._write_all(rec)
        else:
            self._buf += rec

    def write_msg(self, msg: Any, timestamp_s: float | None = None) -> None:
        """Append a pymavlink message (its encoded buffer, signature included)."""
        self.write_frame(bytes(msg.get_msgbuf()), timestamp_s)

    def _write_all(self, data: bytes) -> None:
        assert self._fd is not None
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        self.bytes_written += len(data)

    def flush(self) -> None:
        """Hand buffered records to the kernel (no-op in ``"record"`` mode)."""
        if self._buf and self._fd is not None:
            data, self._buf = bytes(self._buf), bytearray()
            self._write_all(data)

    def close(self, fsync: bool = True) -> None:
        """Flush, optionally fsync, close (idempotent)."""
        if self._fd is None:
            return
        self.flush()
        if fsync:
            try:
                os.fsync(self._fd)
            except OSError:
                pass
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class TlogRecord:
    """One record read back: stamp [s since the Unix epoch] and the pymavlink message."""

    timestamp_s: float
    msg: Any


def read_tlog(path: str | os.PathLike[str], types: list[str] | None = None) -> Iterator[TlogRecord]:
    """Iterate over the decodable records of a tlog (pymavlink's reader, BAD_DATA skipped).

    Parameters
    ----------
    path : str or os.PathLike
        The .tlog file. A torn last record (a killed writer mid-record) ends the iteration.
    types : list of str, optional
        Message names to keep.
    """
    conn = mavutil.mavlink_connection(os.fspath(path), robust_parsing=True)
    try:
        while True:
            try:
                m = conn.recv_match(type=types) if types else conn.recv_msg()
            except (mavutil.mavlink.MAVError, struct.error, ValueError, IndexError):
                break
            if m is None:
                break
            if m.get_type() == "BAD_DATA":
                continue
            yield TlogRecord(float(m._timestamp), m)
    finally:
        conn.close()
