"""The controller's failsafes, sample by sample: late decisions brake, a run of them holds the
vehicle, the fence stops a drone before it leaves, the autopilot's own mode change is obeyed;
and the autopilots' own fence in the simulator. End-to-end versions: tests/test_safety_flight.py."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridge import flavours
from bridge.agent import POLICY, STOPPED, Agent, AgentConfig
from bridge.fence import Fence
from bridge.link.local import LocalLink
from bridge.link.channel import ChannelModel
from bridge.vehicle import Telemetry


class Recorder:
    """The vehicle interface the controller uses, recording what it sends (no MAVLink here:
    the same paths over real sockets are in tests/test_safety_flight.py)."""

    backend = "test"

    def __init__(self, flavour=flavours.PX4):
        self.telemetry = Telemetry(armed=True, custom_mode=flavour.custom_mode(flavour.offboard))
        self.flavour = flavour
        self.sysid = 1
        self.position_listeners = []
        self.sent: list[tuple] = []
        self.holds = 0

    def send_acceleration(self, accel, altitude=None):
        self.sent.append(("accel", self.telemetry.time_s, tuple(accel)))

    def send_velocity(self, velocity, accel, altitude=None):
        self.sent.append(("velocity", self.telemetry.time_s, tuple(velocity), tuple(accel)))

    def send_brake(self, altitude=None):
        self.sent.append(("brake", self.telemetry.time_s))

    async def hold(self):
        self.holds += 1

    def sample(self, t, p=(0.0, 0.0, 2.0), v=(0.0, 0.0, 0.0)):
        tel = self.telemetry
        tel.time_s, tel.position, tel.velocity, tel.rel_alt = t, np.array(p, float), np.array(v, float), p[2]
        for f in self.position_listeners:
            f(tel)


class StraightOut:
    """A test policy that flies straight east at full acceleration."""

    message_size, n_max, delta_obs = 0, 8, 3.0
    env_config = {"dt": 0.1}
    guard = None

    def reset(self):
        pass

    def step(self, p, v, nbr_p, nbr_v, msgs, destination, agent_index=None, obstacles=None):
        return np.array([0.5, 0.0]), None


def _agent(cfg=None, flavour=flavours.PX4):
    vehicle = Recorder(flavour)
    link = LocalLink(ChannelModel(range_m=3.0))
    agent = Agent(0, vehicle, link.endpoint(0), StraightOut(), cfg or AgentConfig())
    agent.streaming = True
    return agent, vehicle


def _run(coro_fn):
    async def main():
        result = coro_fn()
        await asyncio.sleep(0)   # let scheduled mode changes run
        return result
    return asyncio.run(main())


def test_every_sample_is_answered_and_decisions_come_once_a_period():
    def go():
        agent, v = _agent()
        agent.engage(1.0)
        for k in range(30, 60):                  # 30 Hz telemetry from t = 1.0 s
            v.sample(round(k / 30, 3))
        return agent, v
    agent, v = _run(go)
    assert len(v.sent) == 30                      # one setpoint per sample, each stamped with it
    assert [s[1] for s in v.sent] == [round(k / 30, 3) for k in range(30, 60)]
    assert agent.state == POLICY and agent.decisions == 10 and agent.late == 0


@pytest.mark.parametrize("flavour, lead", [(flavours.PX4, 0.1), (flavours.ARDUPILOT, 0.3)])
def test_velocity_setpoints_lead_the_acceleration_and_repeat_unchanged(flavour, lead):
    """The velocity the decision's acceleration reaches after the lead (PX4: one period, with the
    acceleration as feed-forward; ArduPilot: velocity_lead_s), repeated as it was between decisions:
    what the vehicle holds if the next decision never comes."""
    def go():
        agent, v = _agent(AgentConfig(setpoint="velocity"), flavour)
        agent.engage(1.0)
        for k in range(30, 36):                  # 30 Hz, drifting east at 1 m/s
            v.sample(round(k / 30, 3), v=(1.0, 0.0, 0.0))
        return agent, v
    agent, v = _run(go)
    assert [s[0] for s in v.sent] == ["velocity"] * 6 and agent.decisions == 2
    first, *repeats = v.sent[:3]
    assert first[2][:2] == pytest.approx((1.0 + 0.5 * lead, 0.0))    # StraightOut: 0.5 m/s² east
    assert first[3][:2] == pytest.approx((0.5, 0.0))
    assert all(r[2:] == first[2:] for r in repeats)                 # repeated, not recomputed
    with pytest.raises(ValueError, match="setpoint must be one of"):
        AgentConfig(setpoint="position")


@pytest.mark.parametrize("flavour, expected", [(flavours.PX4, "accel"), (flavours.ARDUPILOT, "velocity")])
def test_auto_setpoints_are_velocities_on_ardupilot_and_accelerations_on_px4(flavour, expected):
    """The default, ``setpoint="auto"``: ArduCopter shapes acceleration targets through its jerk
    limit and formed only on velocities (docs/autopilots.md); a backend that cannot send velocity
    setpoints (MAVSDK's) gets accelerations."""
    def go(velocity_backend=True):
        agent, v = _agent(AgentConfig(), flavour)
        if not velocity_backend:
            v.send_velocity = None
        agent.engage(1.0)
        for k in range(30, 36):
            v.sample(round(k / 30, 3))
        return agent, v
    agent, v = _run(go)
    assert agent.config.setpoint == "auto" and agent.setpoint == expected
    assert {s[0] for s in v.sent} == {expected}
    agent, v = _run(lambda: go(velocity_backend=False))
    assert agent.setpoint == "accel" and {s[0] for s in v.sent} == {"accel"}


def test_late_decisions_brake_and_a_run_of_them_holds_the_vehicle():
    def go():
        agent, v = _agent(AgentConfig(failsafe_run=3, failsafe_misses=5, failsafe_window=10))
        agent.engage(1.0)
        v.sample(1.0)
        t = 1.0
        for late in (True, False, True, False, True, False, True, False):   # every other one late
            t = round(t + (0.25 if late else 0.1), 3)
            v.sample(t)
        braked = [s for s in v.sent if s[0] == "brake"]
        assert len(braked) == 4 and agent.state == POLICY     # 4 of 9: braked, still flying
        for _ in range(3):                       # three in a row
            t = round(t + 0.25, 3)
            v.sample(t)
        v.sample(round(t + 0.5, 3))              # the next sample stops the controller
        return agent, v
    agent, v = _run(go)
    assert agent.state == STOPPED and agent.failsafe["reason"] == "deadline"
    assert v.holds == 1 and v.sent[-1][0] == "brake"
    sent = len(v.sent)
    v.sample(5.0)
    assert len(v.sent) == sent                    # a stopped controller sends nothing more


def test_fence_stops_a_drone_before_its_stopping_point_leaves():
    fence = Fence((0.0, 0.0), radius=5.0, ceiling=5.0, brake_decel=1.0)
    assert fence.breach((3.9, 0, 2), (1.0, 0, 0), 2.0) is None      # stops at 4.4 m
    assert fence.breach((4.6, 0, 2), (1.0, 0, 0), 2.0) == "horizontal"   # would stop at 5.1 m
    assert fence.breach((4.6, 0, 2), (-1.0, 0, 0), 2.0) is None     # heading back in
    assert fence.breach((0, 0, 4.8), (0, 0, 1.0), 4.8) == "ceiling"
    around = Fence.around([(-2, -2), (2, 2), (0, 10)], margin=5.0, ceiling=5.0)
    assert around.centre == (0.0, 4.0) and around.radius == pytest.approx(math.hypot(2, 6) + 5.0)
    with pytest.raises(ValueError):
        Fence((0.0, 0.0), radius=0.0, ceiling=5.0)

    def go():
        agent, v = _agent(AgentConfig(fence=fence))
        agent.engage(1.0)
        x, vx, t = 0.0, 0.0, 1.0
        while agent.state != STOPPED and t < 30:
            sampled = x, vx
            v.sample(round(t, 3), (x, 0.0, 2.0), (vx, 0.0, 0.0))
            vx = min(vx + 0.5 / 30, 2.0)          # what the straight-out policy does
            x += vx / 30
            t += 1 / 30
        return agent, v, sampled
    agent, v, (x, vx) = _run(go)
    assert agent.failsafe["reason"] == "fence" and v.holds == 1
    stop = x + vx ** 2 / 2                         # braking at 1 m/s² from where it was stopped
    assert 4.8 < stop <= 5.1      # inside, up to how far the stopping point moves in one sample


def test_the_autopilot_leaving_offboard_stops_the_controller():
    def go():
        agent, v = _agent()
        agent.engage(1.0)
        v.sample(1.0)
        v.sample(1.1)
        v.telemetry.custom_mode = flavours.PX4.custom_mode(flavours.PX4.hold)   # its own failsafe
        v.sample(1.2)
        return agent, v
    agent, v = _run(go)
    assert agent.state == STOPPED and agent.failsafe["reason"] == "mode"
    assert v.holds == 0                           # it is already holding: no command needed


def test_a_released_controller_brakes_instead_of_leaving_its_last_decision():
    """A drone declared lost (its telemetry fell behind) or dropped stops deciding: its vehicle
    gets a brake, not the last acceleration until the autopilot's own timeout."""
    def go():
        agent, v = _agent()
        agent.engage(1.0)
        for k in range(30, 36):
            v.sample(round(k / 30, 3))
        agent.release("lost")
        agent.release("end")                      # once only
        return agent, v
    agent, v = _run(go)
    assert v.sent[-2][0] == "accel" and v.sent[-1][0] == "brake"
    assert [s[0] for s in v.sent].count("brake") == 1 and agent.stop_reason == "lost"


def test_scheduled_release_happens_at_its_vehicle_time():
    def go():
        agent, v = _agent()
        agent.engage(1.0)
        agent.schedule_release(2.0, "dropped")
        for k in range(30, 90):
            v.sample(round(k / 30, 3))
        return agent, v
    agent, v = _run(go)
    assert agent.stop_reason == "dropped"
    assert max(s[1] for s in v.sent if s[0] == "accel") < 2.0   # no decision at or after it ...
    assert v.sent[-1][0] == "brake"                              # ... but a brake


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_simulator_fence_from_the_autopilots_parameters(flavour):
    from sitl_sim.modes import HOLD, LAND, OFFBOARD
    from sitl_sim.sim import Simulator
    from bridge_helpers import free_udp_block

    sim = Simulator(1, speedup=0, autopilot=flavour, vehicle_base=free_udp_block(1), client_base=free_udp_block(1))
    try:
        if flavour == "px4":
            sim.set_param("GF_MAX_HOR_DIST", 3.0)
            sim.set_param("GF_ACTION", 2.0)
            expected = HOLD
        else:
            sim.set_param("FENCE_ENABLE", 1.0)
            sim.set_param("FENCE_RADIUS", 3.0)
            sim.set_param("FENCE_ACTION", 2.0)
            expected = LAND
        ap, pos = sim.autopilot, sim.physics.pos
        if flavour == "ardupilot":
            ap.set_mode(0, ap.modes.encode(OFFBOARD), pos)
        assert ap.arm(0, pos) == mavlink.MAV_RESULT_ACCEPTED
        assert ap.takeoff(0, 2.0, pos) == mavlink.MAV_RESULT_ACCEPTED
        sim.run_for(6.0)
        if flavour == "px4":
            ap.setpoint(0, (np.nan,) * 3, (1.0, 0.0, 0.0), (np.nan,) * 3, None)
            ap.set_mode(0, ap.modes.encode(OFFBOARD), pos)
        else:
            ap.setpoint(0, (np.nan,) * 3, (1.0, 0.0, 0.0), (np.nan,) * 3, None)
        for _ in range(100):                       # fly east at 1 m/s until the fence acts
            ap.setpoint(0, (np.nan,) * 3, (1.0, 0.0, 0.0), (np.nan,) * 3, None)
            sim.run_for(0.1)
            if ap.fence_breaches[0]:
                break
        assert ap.fence_breaches[0] == 1 and ap.mode[0] == expected
        sim.run_for(3.0)
        assert np.hypot(*(sim.physics.pos[0, :2] - sim.homes[0, :2])) < 4.5
    finally:
        sim.close()


def test_a_silent_neighbour_leaves_the_policy_but_stays_in_the_guard():
    """Forgotten by the policy after ``neighbour_timeout_s``; kept in the separation guard for
    ``obstacle_memory_s``, where its autopilot takes it: on along its last velocity until the
    flavour's setpoint timeout (PX4 COM_OF_LOSS_T 1 s), braking, then at rest."""
    from bridge.link.packet import Packet

    agent, _ = _agent(AgentConfig(neighbour_timeout_s=0.5, obstacle_memory_s=10.0, obstacle_brake=1.0))
    now = [1.0]
    agent.link.clock = lambda: now[0]
    agent.link.deliver(Packet(1, 0, 1.0, np.array([1.0, 0.0, 2.0]), np.array([0.5, 0.0, 0.0]), None))
    heard, obstacles = agent._neighbours()
    assert [pk.sender for pk, _ in heard] == [1] and obstacles is None
    now[0] = 2.0                                   # silent for 1 s
    heard, (ps, vs) = agent._neighbours()
    assert heard == []
    np.testing.assert_allclose(ps, [[1.5, 0.0]])
    np.testing.assert_allclose(vs, [[0.5, 0.0]])
    now[0] = 5.0                                   # 1 s coasting + 0.5 / (2 · 1) s braking: at rest
    _, (ps, vs) = agent._neighbours()
    np.testing.assert_allclose(ps, [[1.625, 0.0]])
    np.testing.assert_allclose(vs, [[0.0, 0.0]])
    now[0] = 11.5                                  # past the memory
    assert agent._neighbours() == ([], None)
    # a leaving drone is not counted from its leaving packet on, but kept clear of while it brakes
    # (0.5 m/s at 1 m/s²: 0.25 s) and leaving_clear_s (1 s) more, as it begins to descend
    agent.link.deliver(Packet(2, 0, 11.5, np.array([0.0, 1.0, 2.0]), np.array([0.5, 0.0, 0.0]), None, leaving=True))
    heard, (ps, _) = agent._neighbours()
    assert heard == [] and ps.tolist() == [[0.0, 1.0]]
    now[0] = 12.7
    _, (ps, vs) = agent._neighbours()
    np.testing.assert_allclose(ps, [[0.125, 1.0]])
    np.testing.assert_allclose(vs, [[0.0, 0.0]])
    now[0] = 12.8
    assert agent._neighbours() == ([], None)
    # past its clearing time but still within the neighbour timeout: counted by nobody
    agent.config.leaving_clear_s = 0.1
    agent.link.deliver(Packet(3, 0, 12.8, np.array([0.0, 2.0, 2.0]), np.zeros(3), None, leaving=True))
    now[0] = 13.0
    assert agent._neighbours() == ([], None)


def test_a_stopping_controller_tells_its_neighbours_it_is_leaving():
    def go():
        agent, v = _agent()
        other = agent.link.hub.endpoint(1)
        other.position = np.array([0.5, 0.0, 2.0])
        other.clock = lambda: 10.0
        agent.engage(1.0)
        for k in range(30, 36):
            v.sample(round(k / 30, 3))
        agent.release("dropped")
        return other
    other = _run(go)
    (packet, _), = other.neighbours(20.0)
    assert packet.sender == 0 and packet.leaving
