"""Helpers for tests and benchmarks on 127.0.0.1 (real sockets, nothing else)."""

from __future__ import annotations

import socket

from .connection import Link, open_connection

__all__ = ["free_udp_port", "link_pair"]


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def link_pair(
    sysid_a: int = 1,
    sysid_b: int = 2,
    *,
    compid_a: int = 191,
    compid_b: int = 191,
    **kwargs: object,
) -> tuple[Link, Link]:
    """(listener ``udpin`` on a free port, sender ``udpout`` to it); B must send first."""
    port = free_udp_port()
    a = open_connection(
        f"udpin:127.0.0.1:{port}", source_system=sysid_a, source_component=compid_a, **kwargs
    )
    b = open_connection(
        f"udpout:127.0.0.1:{port}", source_system=sysid_b, source_component=compid_b, **kwargs
    )
    return a, b
