"""Free UDP ports on 127.0.0.1 for tests that must pick fixed port numbers."""

from __future__ import annotations

import socket


def free_udp_base(n: int) -> int:
    """A port P with P .. P+n-1 all free for UDP (for clients that bind them)."""
    for _ in range(100):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(("127.0.0.1", 0))
            base = probe.getsockname()[1]
        if base + n > 65535:
            continue
        socks = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + k))
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
        return base
    raise RuntimeError(f"no {n} consecutive free UDP ports found")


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
