"""Helpers for tests and scripts that start simulators side by side: free UDP port ranges."""

from __future__ import annotations

import random
import socket


def ports_free(base: int, count: int, host: str = "0.0.0.0") -> bool:
    socks = []
    try:
        for i in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            s.bind((host, base + i))
        return True
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()


def free_port_bases(count: int, rng: random.Random | None = None) -> tuple[int, int]:
    """(vehicle_base, client_base): two ranges of ``count`` free UDP ports, 100 apart."""
    rng = rng or random.Random()
    for _ in range(200):
        client = rng.randrange(20000, 60000 - count - 200)
        if ports_free(client, count) and ports_free(client + 100, count):
            return client + 100, client
    raise RuntimeError("no free UDP port range found")
