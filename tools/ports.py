"""Free loopback ports for the processes the tools and tests start (never PX4's fixed ones).

Ports are handed out from a block of PORT_RANGE of this process's own, each checked free when
handed out, rather than taken from the OS's ephemeral ports: a port the OS has
handed out once and that was closed again can be handed to any socket that binds port 0 (a
client's, in another test) before the vehicle it was meant for binds it. PORT_RANGE lies
below Linux's ephemeral range, so the OS never hands its ports out. Under pytest-xdist each
worker (PYTEST_XDIST_WORKER gwK of PYTEST_XDIST_WORKER_COUNT) has a block of its own, so no
two workers of one run can hand out the same port; within its block a process starts at a
place of its own (from its test run's id, else its pid) and goes round, so another run on the
machine is kept off by the check and, mostly, by starting elsewhere.
"""

from __future__ import annotations

import functools
import os
import socket
import zlib

LOOPBACK = "127.0.0.1"
#: [first, end) of the ports handed out: above PX4's (14540-14599, 18570-18599) and zenoh's
#: (7447-7500), below Linux's default ephemeral range (32768-60999).
PORT_RANGE = (20000, 32768)


_KINDS = {"udp": socket.SOCK_DGRAM, "tcp": socket.SOCK_STREAM}


def _is_free(port: int, host: str, kind: str) -> bool:
    """Whether a socket of kind ("udp", "tcp") can bind port on host now."""
    with socket.socket(socket.AF_INET, _KINDS[kind]) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


class PortAllocator:
    """Hands out ports of [first, end) that are free when handed out, going round from start."""

    def __init__(self, first: int, end: int, start: int) -> None:
        if not first <= start < end:
            raise ValueError(f"start {start} outside [{first}, {end})")
        self.first, self.end = first, end
        self._next = start

    @staticmethod
    def for_this_process() -> PortAllocator:
        """This process's block of PORT_RANGE: its pytest-xdist worker's, or all of it."""
        first, end = PORT_RANGE
        worker = os.environ.get("PYTEST_XDIST_WORKER", "")
        workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
        index = int(worker[2:]) if worker.startswith("gw") and worker[2:].isdigit() else 0
        size = (end - first) // max(workers, index + 1)
        first += index * size
        seed = os.environ.get("PYTEST_XDIST_TESTRUNUID") or str(os.getpid())
        return PortAllocator(first, first + size, first + zlib.crc32(seed.encode()) % size)

    def take(self, n: int = 1, kind: str = "udp", host: str = LOOPBACK) -> int:
        """The first of n consecutive ports of kind ("udp", "tcp") that are free now and were not
        handed out by this allocator since it last went round."""
        if not 0 < n <= self.end - self.first:
            raise ValueError(f"{n} consecutive ports do not fit in [{self.first}, {self.end})")
        for _ in range(self.end - self.first):
            if self._next + n > self.end:
                self._next = self.first
            base = self._next
            self._next += n
            if all(_is_free(port, host, kind) for port in range(base, base + n)):
                return base
        raise OSError(f"no {n} consecutive free ports in [{self.first}, {self.end}) on {host}")


@functools.cache
def _allocator() -> PortAllocator:
    return PortAllocator.for_this_process()


def free_port_run(n: int, kind: str = "udp", host: str = LOOPBACK) -> int:
    """The first of n consecutive ports nobody uses right now on host (kind "udp" or "tcp")."""
    return _allocator().take(n, kind, host)


def free_ports(n: int, kind: str = "udp", host: str = LOOPBACK) -> list[int]:
    """n distinct ports nobody uses right now on host (kind "udp" or "tcp")."""
    return [_allocator().take(1, kind, host) for _ in range(n)]


def free_port(kind: str = "udp", host: str = LOOPBACK) -> int:
    """One port nobody uses right now on host (kind "udp" or "tcp")."""
    return free_ports(1, kind, host)[0]
