"""Free ports on 127.0.0.1 for tests that must pick fixed port numbers.

A test that hands a port number to a peer (a stand-in in another process, a broker)
must choose the number before anyone binds it, so between the probe and the peer's bind
another process could take it. Two things keep that from happening in the suite:

- the ports come from below the kernel's ephemeral range
  (``/proc/sys/net/ipv4/ip_local_port_range``), where no ``bind(0)`` or outgoing socket
  of any process lands, and
- each pytest process (each ``pytest-xdist`` worker, ``PYTEST_XDIST_WORKER``) owns a
  slice of that span of its own and walks it with a cursor, so two workers never probe
  the same port and one worker never hands out a port twice in a row.

A port some other program on the machine holds is skipped by the probe.
"""

from __future__ import annotations

import itertools
import os
import socket
from collections.abc import Iterator
from pathlib import Path

#: The span the workers share out: from here up to the ephemeral range's first port.
SPAN_START = 10000


def _ephemeral_low() -> int:
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768  # Linux's default


def worker_ports() -> range:
    """This process's own slice of ports: worker k of n takes the k-th n-th of the span."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    k = int(worker[2:]) if worker.startswith("gw") and worker[2:].isdigit() else 0
    n = max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
    stop = _ephemeral_low()
    if stop - SPAN_START < 200 * n:  # an unusual range: fall back to the whole port space
        start, stop = 1024, 65536
    else:
        start = SPAN_START
    width = (stop - start) // n
    return range(start + k * width, start + (k + 1) * width)


#: This process's ports (read once: the worker and the kernel's range do not change).
PORTS = worker_ports()


def _cursor() -> Iterator[int]:
    # Start where this process's id says, so runs one after another use other ports
    # (a TCP port closed a moment ago may still be in TIME_WAIT).
    first = os.getpid() % len(PORTS)
    return itertools.cycle([*PORTS[first:], *PORTS[:first]])


_next = _cursor()


def _free(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as probe:
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_udp_base(n: int) -> int:
    """A port P with P .. P+n-1 all free for UDP (for clients that bind them)."""
    for _ in range(len(PORTS)):
        base = next(_next)
        if base + n > PORTS.stop:
            continue
        if all(_free(base + k, socket.SOCK_DGRAM) for k in range(n)):
            for _ in range(n - 1):  # the cursor moves past the whole block
                next(_next)
            return base
    raise RuntimeError(f"no {n} consecutive free UDP ports in {PORTS}")


def free_tcp_port() -> int:
    """A port free for a TCP listener (a broker, a server in another process)."""
    for _ in range(len(PORTS)):
        port = next(_next)
        if _free(port, socket.SOCK_STREAM):
            return port
    raise RuntimeError(f"no free TCP port in {PORTS}")


def bind_consecutive(n: int, step: int = 1) -> list[socket.socket]:
    """n UDP sockets bound to free ports base + step·i on 127.0.0.1 (kept bound, no race)."""
    for _ in range(50):
        first = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        first.bind(("127.0.0.1", 0))
        base = first.getsockname()[1]
        socks = [first]
        try:
            for i in range(1, n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + step * i))
            return socks
        except OSError:
            for s in socks:
                s.close()
    raise RuntimeError("no free consecutive UDP ports")
