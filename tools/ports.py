"""Free loopback ports for the processes the tools and tests start (never PX4's fixed ones)."""

from __future__ import annotations

import socket

LOOPBACK = "127.0.0.1"


def free_ports(n: int, kind: str = "udp", host: str = LOOPBACK) -> list[int]:
    """n distinct ports nobody uses right now on host (held open together while choosing)."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM if kind == "udp" else socket.SOCK_STREAM)
             for _ in range(n)]
    try:
        for s in socks:
            s.bind((host, 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def free_port(kind: str = "udp", host: str = LOOPBACK) -> int:
    """One port nobody uses right now on host (kind "udp" or "tcp")."""
    return free_ports(1, kind, host)[0]
