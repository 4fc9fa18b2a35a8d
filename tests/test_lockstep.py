"""Lockstep between the simulator and an external controller, over real MAVLink sockets.

The controller here is the bridge's own vehicle (pymavlink backend) in this process, the
simulator runs in a thread: the simulator must wait for every answer, slow down with a slow
controller instead of running ahead of it, and fail safe when the controller falls silent.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridge.frames import GeodeticOrigin
from bridge.vehicle import MavlinkVehicle
from sitl_sim.lockstep import Lockstep
from sitl_sim.modes import HOLD, OFFBOARD
from sitl_sim.sim import Simulator

from bridge_helpers import free_udp_block


def test_lockstep_owes_only_gated_vehicles_their_newest_sample():
    ls = Lockstep(3, timeout_s=0.5)
    alive, armed = np.ones(3, bool), np.array([False, True, True])
    ls.sent[:] = 1.0
    assert not ls.ready(now_wall=0.0)                              # nobody answered: the clock waits
    assert list(ls.owing(alive, armed, 1.0)) == []                 # ... and nobody is gated yet
    ls.on_setpoint(0, 0.9, now=1.0)
    ls.on_setpoint(1, 1.0, now=1.0)
    assert not ls.ready(now_wall=0.0)                              # 2 has not answered
    ls.on_setpoint(2, 0.5, now=1.0)
    assert ls.ready(now_wall=0.0)
    assert list(ls.owing(alive, armed, 1.0)) == [0, 2]             # disarmed on the ground too
    ls.on_setpoint(0, 5.0, now=1.0)                                # a stamp from the future answers nothing
    assert list(ls.owing(alive, armed, 1.0)) == [0, 2]
    ls.on_setpoint(0, 0.999, now=1.0)                              # within time_boot_ms resolution
    assert list(ls.owing(alive, armed, 1.0)) == [2]
    ls.sent[2] = 2.0
    assert list(ls.owing(alive, np.array([False, True, False]), 2.0)) == []   # 2 disarmed: out of the gate
    ls.on_setpoint(2, 2.0, now=2.0)                                # the answer of that very sample
    assert list(ls.owing(alive, np.array([False, True, False]), 2.0)) == []
    ls.sent[2] = 2.1
    ls.on_setpoint(2, 2.033, now=2.1)                              # a later one: back in the gate
    assert list(ls.owing(alive, np.array([False, True, False]), 2.1)) == [2]
    ls.sent[1] = 2.0
    ls.exclude(1)
    assert 1 not in ls.owing(alive, armed, 2.0) and ls.timeouts[1] == 1
    ls.on_mode(1)                                                  # a commanded mode: back in the gate
    ls.on_setpoint(1, 1.9, now=2.0)
    assert 1 in ls.owing(alive, armed, 2.0)
    late = Lockstep(2, timeout_s=0.5)
    late.first_heard = 10.0                                        # a client spoke at wall 10 s
    assert not late.ready(10.4) and late.ready(10.6)               # nobody answers: start after the timeout
    with pytest.raises(ValueError):
        Lockstep(1, timeout_s=0)


SENDS = {"accel": lambda v: v.send_acceleration((0.0, 0.0, 0.0), altitude=2.0),
         "velocity": lambda v: v.send_velocity((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), altitude=2.0)}


async def _fly_one(sim, client_port, hold_s, delay_s=0.0, silent_after_s=None, run_on_s=0.0, setpoint="accel"):
    """Take off, stream setpoints (``SENDS[setpoint]``) answering every sample (sleeping
    ``delay_s`` in each answer), enter OFFBOARD, fly ``hold_s`` wall seconds; ``silent_after_s``:
    then stop answering for that long, and on until simulated time ran ``run_on_s`` past the
    silence (a loaded machine steps the simulator slowly; at most 30 wall seconds more). Returns
    [(wall, sim time)] samples taken while answering and while silent."""
    origin = GeodeticOrigin(sim.origin.lat, sim.origin.lon, sim.origin.alt)
    vehicle = MavlinkVehicle(f"udpin:127.0.0.1:{client_port}", origin)
    answering = {"on": False}

    def answer(tel):
        if answering["on"]:
            if delay_s:
                time.sleep(delay_s)
            SENDS[setpoint](vehicle)

    vehicle.position_listeners.append(answer)
    await vehicle.open()
    try:
        await vehicle.wait_ready(10)
        await vehicle.arm()
        await vehicle.takeoff(2.0)
        deadline = time.monotonic() + 20
        while vehicle.telemetry.rel_alt < 1.8:
            assert time.monotonic() < deadline, "no take-off"
            await asyncio.sleep(0.02)
        answering["on"] = True
        await asyncio.sleep(0.3)
        await vehicle.start_offboard()
        trace = []
        t_end = time.monotonic() + hold_s
        while time.monotonic() < t_end:
            trace.append(("answering", time.monotonic(), sim.time))
            await asyncio.sleep(0.05)
        if silent_after_s is not None:
            answering["on"] = False
            t_end, t_silent = time.monotonic() + silent_after_s, sim.time
            while time.monotonic() < t_end or (sim.time - t_silent < run_on_s and time.monotonic() < t_end + 30):
                trace.append(("silent", time.monotonic(), sim.time))
                await asyncio.sleep(0.02)
        return trace
    finally:
        vehicle.close()


def _sim(lockstep_timeout=0.6, speedup=20.0):
    base, client = free_udp_block(1), free_udp_block(1)
    sim = Simulator(1, speedup=speedup, vehicle_base=base, client_base=client, lockstep=True,
                    lockstep_timeout=lockstep_timeout)
    return sim, client


def test_lockstep_slows_down_with_a_slow_controller_and_never_times_out():
    sim, client = _sim(lockstep_timeout=2.0)
    sim.start()
    try:
        trace = asyncio.run(_fly_one(sim, client, hold_s=1.5, delay_s=0.05))
        assert sim.autopilot.mode[0] == OFFBOARD
    finally:
        sim.stop()
    flying = [(w, t) for kind, w, t in trace if kind == "answering"][5:]
    rate = (flying[-1][1] - flying[0][1]) / (flying[-1][0] - flying[0][0])
    # 30 samples per simulated second, each answered after >= 50 ms: at most ~0.67x, not 20x
    assert rate < 1.0, f"simulated time ran at {rate:.2f}x with a 50 ms controller"
    assert sim.lockstep.timeouts[0] == 0 and sim.lockstep.waits > 10


@pytest.mark.parametrize("setpoint", ["accel", "velocity"])
def test_lockstep_waits_for_a_silent_controller_then_holds_the_vehicle(setpoint):
    sim, client = _sim(lockstep_timeout=0.6)
    sim.start()
    try:
        trace = asyncio.run(_fly_one(sim, client, hold_s=0.5, silent_after_s=1.5, run_on_s=1.5,
                                     setpoint=setpoint))
    finally:
        sim.stop()
    silent = [(w, t) for kind, w, t in trace if kind == "silent"]
    w0, t0 = silent[0]
    frozen = [t for w, t in silent if w - w0 < 0.45]
    # waiting: at most one more sample period passes while the answer is missing
    assert max(frozen) - t0 < 0.1, f"simulated time ran on {max(frozen) - t0:.2f} s without an answer"
    assert silent[-1][1] - t0 > 1.0, "after the timeout the simulator must run on"
    assert sim.lockstep.timeouts[0] == 1
    assert sim.autopilot.mode[0] == HOLD        # PX4's offboard-loss failsafe


class GroundVehicle:
    """The vehicle interface of the controller with its ground-phase commands, recording every
    setpoint and command with the vehicle time it went out at (no MAVLink: the same over real
    sockets is tests/test_safety_flight.py)."""

    backend = "test"

    def __init__(self):
        from bridge import flavours
        from bridge.vehicle import Telemetry

        self.flavour = flavours.PX4
        self.telemetry = Telemetry(custom_mode=self.flavour.custom_mode(self.flavour.hold),
                                   landed_state=mavlink.MAV_LANDED_STATE_ON_GROUND)
        self.position_listeners, self.sent, self.sysid = [], [], 1

    def _out(self, what):
        self.sent.append((what, self.telemetry.time_s))

    def send_acceleration(self, accel, altitude=None):
        self._out("setpoint")

    def send_brake(self, altitude=None):
        self._out("setpoint")

    async def _command(self, what):
        await asyncio.sleep(0.001)   # the acknowledgement's round trip
        self._out(what)

    async def arm(self):
        await self._command("arm")
        self.telemetry.armed = True

    async def takeoff(self, altitude):
        await self._command("takeoff")

    async def start_offboard(self):
        await self._command("offboard")
        self.telemetry.custom_mode = self.flavour.custom_mode(self.flavour.offboard)

    async def land(self):
        await self._command("land")

    async def disarm(self):
        await self._command("disarm")
        self.telemetry.armed = False
        return True

    async def open(self):
        pass

    async def wait_ready(self, timeout):
        pass


def test_lockstep_ground_commands_go_out_at_a_sample_before_its_answer():
    """In lockstep a controller answers from its first sample; arming and take-off go out at the
    next sample, OFFBOARD at the first sample at the formation altitude, landing at the sample after
    the one it was scheduled from, and the disarm at the first sample on the ground: each before
    that sample's answer, whenever the coroutine that sends it gets to run."""
    from bridge.agent import Agent, AgentConfig
    from bridge.link.channel import ChannelModel
    from bridge.link.local import LocalLink

    async def main():
        v = GroundVehicle()
        agent = Agent(0, v, LocalLink(ChannelModel()).endpoint(0), None, AgentConfig(lockstep=True, speedup=5))
        agent.lost = lambda: False
        tel = v.telemetry
        await agent.connect(5)

        async def sample(t, z, answered=True):
            tel.time_s, tel.position, tel.velocity, tel.rel_alt = t, np.array([0.0, 0.0, z]), np.zeros(3), z
            for f in v.position_listeners:
                f(tel)
            while answered and (not v.sent or v.sent[-1] != ("setpoint", t)):   # a lockstep simulator waits
                await asyncio.sleep(0.001)

        takeoff = asyncio.ensure_future(agent.take_off(5))
        await asyncio.sleep(0.01)                   # the coroutine may run late: nothing changes
        for k in range(12):
            await sample(round(k / 30, 3), min(2.0, 0.25 * k))
        await takeoff
        agent.schedule_land(0.4)                    # as the fleet does, at a sample
        land = asyncio.ensure_future(agent.land(5))
        tel.landed_state = mavlink.MAV_LANDED_STATE_IN_AIR
        for k in range(12, 16):
            await sample(round(k / 30, 3), 0.0)
        tel.landed_state = mavlink.MAV_LANDED_STATE_ON_GROUND
        await sample(round(16 / 30, 3), 0.0, answered=False)
        assert await land
        return v.sent

    sent = asyncio.run(main())
    commands = [(what, t) for what, t in sent if what != "setpoint"]
    assert commands == [("arm", 0.033), ("takeoff", 0.033), ("offboard", 0.267), ("land", 0.433),
                        ("disarm", 0.533)]
    for what, t in commands[:-1]:   # each went out before its sample's one answer
        answers = [k for k, s in enumerate(sent) if s == ("setpoint", t)]
        assert len(answers) == 1 and sent.index((what, t)) < answers[0], (what, t)
    assert ("setpoint", 0.533) not in sent   # disarmed: that sample is left unanswered
    assert [t for what, t in sent if what == "setpoint"][0] == 0.0   # answered from the first sample
