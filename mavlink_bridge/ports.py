"""Free UDP port ranges on loopback, for simulated fleets (vehicle i on base + i)."""

from __future__ import annotations

import random
import socket


def udp_ports_free(base: int, count: int, host: str = "127.0.0.1") -> bool:
    """Whether UDP ports ``base .. base + count - 1`` can all be bound on ``host`` now."""
    if base < 1 or base + count > 65536:
        return False
    socks: list[socket.socket] = []
    try:
        for k in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            s.bind((host, base + k))
        return True
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()


def free_udp_base(count: int, preferred: int | None = None, host: str = "127.0.0.1", tries: int = 200) -> int:
    """A base port whose ``count`` consecutive UDP ports are free: ``preferred`` if it is, else a random one.

    Raises:
        OSError: no free range found in ``tries`` attempts.
    """
    if preferred is not None and udp_ports_free(preferred, count, host):
        return preferred
    rng = random.Random()
    for _ in range(tries):
        base = rng.randrange(20000, 60000)
        if udp_ports_free(base, count, host):
            return base
    raise OSError(f"no {count} consecutive free UDP ports on {host}")
