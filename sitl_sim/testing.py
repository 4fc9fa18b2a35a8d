"""Helpers for tests and scripts that start simulators side by side: free UDP port ranges, and
a take-off straight through the autopilot (no MAVLink)."""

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


def take_off(sim, altitude: float = 2.0, settle_s: float = 6.0, drones=None) -> None:
    """Arm ``drones`` (default all) of a stepped simulator (``speedup=0``) and climb to
    ``altitude`` m, through its autopilot: the ArduPilot flavour in GUIDED, once its estimator has
    a position (``ekf_delay_s``); then ``settle_s`` s of vehicle time. Raises AssertionError if the
    autopilot refuses."""
    from pymavlink.dialects.v20 import common as mavlink

    from .modes import OFFBOARD

    ap, pos = sim.autopilot, sim.physics.pos
    drones = range(sim.n) if drones is None else drones
    if ap.ardupilot and sim.time < ap.ekf_delay_s:
        sim.run_for(ap.ekf_delay_s - sim.time)
    for i in drones:
        if ap.ardupilot:
            ap.set_mode(i, ap.modes.encode(OFFBOARD), pos)   # GUIDED
        assert ap.arm(i, pos) == mavlink.MAV_RESULT_ACCEPTED, f"drone {i} not armed"
        assert ap.takeoff(i, altitude, pos) == mavlink.MAV_RESULT_ACCEPTED, f"drone {i} did not take off"
    sim.run_for(settle_s)

