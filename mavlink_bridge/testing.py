"""Helpers for tests and benchmarks on 127.0.0.1 (real sockets, nothing else)."""

from __future__ import annotations

import random
import socket

from .connection import Link, open_connection

__all__ = ["free_udp_port", "free_port_range", "link_pair"]


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_port_range(count: int, stride: int = 1) -> int:
    """A base port b such that the UDP ports b + stride * k (k < count) on 127.0.0.1 were all
    free a moment ago (for a SITL world or a team link that take consecutive ports)."""
    for _ in range(200):
        base = random.randrange(20000, 50000, 10)
        socks: list[socket.socket] = []
        try:
            for k in range(count):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + stride * k))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no free range of {count} UDP ports (stride {stride}) on 127.0.0.1")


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
