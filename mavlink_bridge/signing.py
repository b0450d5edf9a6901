"""MAVLink 2 message signing with a per-team 32-byte key (MAVLINK_NOTES section 5).

Key file: 64 hex characters (whitespace ignored) or exactly 32 raw bytes, mode 0600. Make one
with :func:`generate_key_file` (or ``python -m mavlink_bridge.signing KEYFILE``).

pymavlink does the cryptography (SHA-256, 48-bit signature, 10 us timestamps, per-stream replay
protection); this module adds what it lacks for a team link:

- a badly signed frame is never accepted, even when unsigned frames are (pymavlink consults its
  ``allow_unsigned_callback`` for bad signatures too; :class:`~mavlink_bridge.connection.Link`
  drops such frames and counts them);
- a forged frame cannot poison the replay window: pymavlink stores a stream's timestamp before it
  checks the signature, so one forged packet with a far-future timestamp would lock the genuine
  sender out. Here the stored timestamp is restored when the signature check fails.
"""

from __future__ import annotations

import logging
import os
import secrets
import stat
import sys
from dataclasses import dataclass
from typing import Any

__all__ = [
    "SigningConfig",
    "SigningCounters",
    "SigningKeyError",
    "generate_key_file",
    "load_key",
    "setup_signing",
    "signing_counters",
]

log = logging.getLogger(__name__)
KEY_LEN = 32


class SigningKeyError(ValueError):
    """The key file is missing, unreadable or not a 32-byte key."""


@dataclass(frozen=True)
class SigningConfig:
    """Key and policy for :func:`mavlink_bridge.connection.open_connection`."""

    key: bytes
    accept_unsigned: bool = False

    def __post_init__(self) -> None:
        if len(self.key) != KEY_LEN:
            raise SigningKeyError(f"signing key must be {KEY_LEN} bytes, got {len(self.key)}")

    def __repr__(self) -> str:  # never print the key
        return f"SigningConfig(key=<{KEY_LEN} bytes>, accept_unsigned={self.accept_unsigned})"


@dataclass(frozen=True)
class SigningCounters:
    """pymavlink's signing counters on one link (a snapshot).

    Attributes
    ----------
    good : int
        Frames with a valid signature.
    bad : int
        Signed frames whose signature or timestamp did not verify (wrong key, replay, tamper).
    unsigned_accepted : int
        Frames accepted by the unsigned policy.
    rejected : int
        Frames rejected by the unsigned policy (unsigned, or badly signed).
    """

    good: int
    bad: int
    unsigned_accepted: int
    rejected: int


def load_key(path: str | os.PathLike[str]) -> bytes:
    """Read a 32-byte key from ``path`` (64 hex characters, or 32 raw bytes).

    Raises
    ------
    SigningKeyError
        Naming the file and what was wrong.
    """
    p = os.fspath(path)
    try:
        with open(p, "rb") as f:
            data = f.read(4096)
        mode = os.stat(p).st_mode
    except OSError as exc:
        raise SigningKeyError(f"{p}: cannot read signing key: {exc.strerror}") from exc
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        log.warning("%s: signing key readable by group/others (chmod 600 it)", p)
    text = data.strip()
    if len(text) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(data) == KEY_LEN:
        return bytes(data)
    raise SigningKeyError(
        f"{p}: expected {2 * KEY_LEN} hex characters or {KEY_LEN} raw bytes, got {len(data)} bytes"
    )


def generate_key_file(path: str | os.PathLike[str], *, overwrite: bool = False) -> bytes:
    """Create a new random key (``secrets``) as hex text in ``path`` with mode 0600."""
    p = os.fspath(path)
    key = secrets.token_bytes(KEY_LEN)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(p, flags, 0o600)
    except FileExistsError as exc:
        raise SigningKeyError(f"{p}: exists (pass overwrite=True to replace it)") from exc
    try:
        os.write(fd, (key.hex() + "\n").encode("ascii"))
    finally:
        os.close(fd)
    os.chmod(p, 0o600)
    return key


def _guard_replay_window(mav: Any) -> None:
    """Wrap ``mav.check_signature`` so a failed check does not move the stream timestamp."""
    original = mav.check_signature

    def check_signature(msgbuf: Any, src_system: int, src_component: int) -> bool:
        link_id = msgbuf[-13]
        key = (link_id, src_system, src_component)
        table = mav.signing.stream_timestamps
        had, before = key in table, table.get(key)
        ok = original(msgbuf, src_system, src_component)
        if not ok:
            if had:
                table[key] = before
            else:
                table.pop(key, None)
        return ok

    mav.check_signature = check_signature


def setup_signing(
    link: Any,
    key: bytes,
    accept_unsigned: bool = False,
    *,
    initial_timestamp: int | None = None,
    link_id: int | None = None,
) -> None:
    """Sign everything ``link`` sends with ``key`` and reject unsigned or badly signed input.

    Parameters
    ----------
    link : connection.Link
        The link (its pymavlink connection is configured in place).
    key : bytes
        The 32-byte team key.
    accept_unsigned : bool
        Accept unsigned frames (counted in ``unsigned_accepted``). Badly signed frames are
        rejected either way.
    initial_timestamp : int, optional
        Signing timestamp in 10 us units since 2015-01-01; default from the wall clock.
    link_id : int, optional
        Signing link id; default pymavlink's per-process counter.
    """
    if len(key) != KEY_LEN:
        raise SigningKeyError(f"signing key must be {KEY_LEN} bytes, got {len(key)}")

    def allow(_mav: Any, _msgid: int) -> bool:
        return accept_unsigned

    link.conn.setup_signing(
        key,
        sign_outgoing=True,
        allow_unsigned_callback=allow,
        initial_timestamp=initial_timestamp,
        link_id=link_id,
    )
    _guard_replay_window(link.conn.mav)
    link.signing_enabled = True


def signing_counters(link: Any) -> SigningCounters:
    """Snapshot of pymavlink's signing counters of ``link``."""
    s = link.conn.mav.signing
    return SigningCounters(
        good=int(s.goodsig_count),
        bad=int(s.badsig_count),
        unsigned_accepted=int(s.unsigned_count),
        rejected=int(s.reject_count),
    )


def main(argv: list[str] | None = None) -> int:
    """``python -m mavlink_bridge.signing KEYFILE``: write a new team key (mode 0600)."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        sys.stderr.write("usage: python -m mavlink_bridge.signing KEYFILE\n")
        return 2
    try:
        generate_key_file(args[0])
    except SigningKeyError as exc:
        sys.stderr.write(f"{exc}\n")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
