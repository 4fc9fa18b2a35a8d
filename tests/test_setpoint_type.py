"""Acceleration against velocity setpoints, over real MAVLink: the bridge's own vehicle (pymavlink
backend) in this process, the simulator in a thread, both autopilot flavours.

What each type_mask asks of the autopilot, and what a setpoint that goes stale (its controller
stalled) does: an acceleration keeps adding speed until the offboard-loss failsafe; a velocity
holds it (docs/safety.md, "A stalled controller"). The controller's side, sample by sample, is in
tests/test_failsafe.py; whole flights in tests/test_safety_flight.py.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from bridge.frames import GeodeticOrigin
from bridge.vehicle import VELOCITY_ACCELERATION_XY_POSITION_Z, VELOCITY_ONLY, MavlinkVehicle
from sitl_sim.sim import Simulator

from bridge_helpers import free_udp_block

SPEEDUP = 5.0   # the simulator runs free beside the client in this process: polled every 10 ms wall


async def _wait(cond, what: str, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, what
        await asyncio.sleep(0.01)


async def _fly(sim, client: int, phases):
    """Take off, then per phase ``(command, until, stale_s)``: answer every sample with
    ``command(vehicle)`` for at least 1 s of simulated time and until ``until(velocity)`` holds, then
    fall silent for ``stale_s`` of simulated time after the last setpoint the simulator received
    (its own clock: a loaded machine delays setpoints, it does not stretch the silence). Per phase:
    the simulator's time, ENU velocity and offboard setpoint (pos, vel, acc) when the answers stop;
    the time of the last setpoint received; its time, velocity and position at the end of the silence."""
    origin = GeodeticOrigin(sim.origin.lat, sim.origin.lon, sim.origin.alt)
    vehicle = MavlinkVehicle(f"udpin:127.0.0.1:{client}", origin)
    send = {"fn": lambda: vehicle.send_velocity((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), altitude=2.0)}
    vehicle.position_listeners.append(lambda tel: send["fn"] and send["fn"]())
    await vehicle.open()
    ap = sim.autopilot
    out = []
    try:
        await vehicle.wait_ready(10)
        if vehicle.flavour.guided_before_arm:
            await vehicle.start_offboard()
        await vehicle.arm()
        await vehicle.takeoff(2.0)
        await _wait(lambda: vehicle.telemetry.rel_alt > 1.85, "no take-off")
        await asyncio.sleep(0.05)
        await vehicle.start_offboard()
        for command, until, stale_s in phases:
            send["fn"] = lambda: command(vehicle)
            t0 = sim.time
            await _wait(lambda: sim.time > t0 + 1.0 and until(sim.state()["vel"][0]),
                        "the vehicle never did what the setpoint asks")
            send["fn"] = None
            last = (sim.time, sim.state()["vel"][0].copy(), ap.off_sp[0].copy())
            await _wait(lambda: sim.time > ap.last_sp[0] + stale_s, "the simulator stopped")
            out.append((last, float(ap.last_sp[0]),
                        (sim.time, sim.state()["vel"][0].copy(), sim.state()["pos"][0].copy())))
        return out
    finally:
        vehicle.close()


def _run(autopilot: str, phases):
    base, client = free_udp_block(1), free_udp_block(1)
    sim = Simulator(1, speedup=SPEEDUP, vehicle_base=base, client_base=client, autopilot=autopilot,
                    bind_host="127.0.0.1")
    sim.start()
    try:
        return asyncio.run(_fly(sim, client, phases))
    finally:
        sim.stop()


def test_the_bridge_velocity_masks_are_what_each_autopilot_takes():
    # PX4: x/y velocity and acceleration (feed-forward), z position; nothing else.
    assert VELOCITY_ACCELERATION_XY_POSITION_Z == 3363
    # ArduCopter GUIDED: velocity only (it would integrate an acceleration sent beside it).
    assert VELOCITY_ONLY == 3527


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_a_stale_velocity_setpoint_holds_the_speed_a_stale_acceleration_adds_to(autopilot):
    north = lambda v: v.send_velocity((0.0, 1.0, 0.0), (0.0, 0.5, 0.0), altitude=2.0)   # noqa: E731
    south = lambda v: v.send_acceleration((0.0, -1.0, 0.0), altitude=2.0)                # noqa: E731
    # both silences shorter than PX4's COM_OF_LOSS_T (1 s): the vehicle flies on the last setpoint
    at_speed = lambda v: abs(v[1] - 1.0) < 0.2   # noqa: E731
    (velocity, accel) = _run(autopilot, [(north, at_speed, 0.7), (south, lambda v: True, 0.7)])
    (t1, v1, sp), t_last, (t2, v2, pos) = velocity
    # the simulator honours the mask: which fields it took, per flavour (ENU inside it)
    given = np.isfinite(sp)
    if autopilot == "px4":   # z position, x/y velocity with the acceleration as feed-forward
        assert list(given) == [False, False, True, True, True, False, True, True, False]
        assert sp[7] == pytest.approx(0.5)
    else:                    # velocity only, on all three axes
        assert list(given) == [False, False, False, True, True, True, False, False, False]
    assert sp[4] == pytest.approx(1.0)
    assert v1[1] == pytest.approx(1.0, abs=0.35) and abs(v1[0]) < 0.2
    # stale, from the last setpoint the simulator received: the speed stays at the setpoint's (PX4's
    # feed-forward adds at most a / MPC_XY_VEL_P_ACC ~ 0.3 m/s), the height too
    assert 0.7 <= t2 - t_last < 1.0 and 0.6 < v2[1] < 1.0 + 0.4 and abs(v2[0]) < 0.2
    assert pos[2] == pytest.approx(2.0, abs=0.3)
    # a stale acceleration goes on adding speed until COM_OF_LOSS_T / GUID_TIMEOUT
    (t1, v1, sp), t_last, (t2, v2, _) = accel
    assert np.isnan(sp[3:6]).all() and sp[7] == pytest.approx(-1.0)
    assert t2 - t_last < 1.0 and v2[1] - v1[1] < -0.5 * 1.0 * (t2 - t1)
