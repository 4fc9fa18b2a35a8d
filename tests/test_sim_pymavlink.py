"""pymavlink against the simulator: the whole offboard flow, PARAMs, addressing, bad input."""

import math
import socket
import time

import numpy as np
import pytest
from pymavlink import mavutil

from sitl_sim import PortInUseError, Simulator
from sitl_sim.testing import free_port_bases

mav = mavutil.mavlink
SPEEDUP = 10.0


@pytest.fixture
def sim_factory():
    sims = []

    def make(n=1, **kw):
        vb, cb = free_port_bases(n)
        sim = Simulator(num_drones=n, speedup=kw.pop("speedup", SPEEDUP), vehicle_base=vb,
                        client_base=cb, bind_host="127.0.0.1", **kw).start()
        sims.append(sim)
        return sim

    yield make
    for s in sims:
        s.stop()


def connect(sim, i=0, **kw):
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{sim.client_base + i}", source_system=255, **kw)
    assert m.wait_heartbeat(timeout=5) is not None
    return m


def command(m, cmd, *params, nan=True):
    p = list(params) + [math.nan if nan else 0.0] * (7 - len(params))
    m.mav.command_long_send(m.target_system, m.target_component, cmd, 0, *p)
    end = time.monotonic() + 3
    while time.monotonic() < end:
        ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=1)
        if ack is not None and ack.command == cmd:
            return ack.result
    raise AssertionError(f"no COMMAND_ACK for {cmd}")


def wait_until(pred, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return False


def latest(m, kind, timeout=2.0, fresh=True):
    while fresh and m.recv_match(blocking=False) is not None:   # drop the backlog
        pass
    msg = m.recv_match(type=kind, blocking=True, timeout=timeout)
    assert msg is not None, f"no {kind}"
    return msg


def stream(m, seconds, type_mask, sim=None, **fields):
    """Stream SET_POSITION_TARGET_LOCAL_NED at ~50 Hz wall for ``seconds`` of wall time, or, with
    ``sim``, of simulated time (a loaded machine steps the simulator slower than its speed-up)."""
    v = dict(x=0, y=0, z=0, vx=0, vy=0, vz=0, afx=0, afy=0, afz=0, yaw=0)
    v.update(fields)
    clock = (lambda: sim.time) if sim is not None else time.monotonic
    end, wall_end = clock() + seconds, time.monotonic() + 60
    while clock() < end and time.monotonic() < wall_end:
        m.mav.set_position_target_local_ned_send(0, m.target_system, 1, mav.MAV_FRAME_LOCAL_NED, type_mask,
                                                 v["x"], v["y"], v["z"], v["vx"], v["vy"], v["vz"],
                                                 v["afx"], v["afy"], v["afz"], v["yaw"], 0)
        m.recv_match(blocking=False)
        time.sleep(0.02)


def test_offboard_flow_velocity_acceleration_loss_land(sim_factory):
    sim = sim_factory(1)
    m = connect(sim)
    hb = latest(m, "HEARTBEAT")
    assert hb.autopilot == mav.MAV_AUTOPILOT_PX4 and hb.type == mav.MAV_TYPE_QUADROTOR
    assert m.target_system == 1
    assert command(m, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert command(m, mav.MAV_CMD_NAV_TAKEOFF) == mav.MAV_RESULT_ACCEPTED
    assert wait_until(lambda: sim.state()["pos"][0, 2] > 2.3)
    # OFFBOARD is refused before setpoints stream, accepted while they do (pymavlink set_mode).
    assert command(m, mav.MAV_CMD_DO_SET_MODE, 29, 6, 0) == mav.MAV_RESULT_DENIED
    stream(m, 3.0, 3527, sim=sim, vx=1.0)             # simulated seconds from here on
    m.set_mode("OFFBOARD")
    stream(m, 1.0, 3527, sim=sim, vx=1.0)
    assert sim.state()["mode"][0] == "OFFBOARD"
    p0 = sim.state()["pos"][0].copy()
    stream(m, 5.0, 3527, sim=sim, vx=1.0)            # NED north → ENU +y
    p1 = sim.state()["pos"][0].copy()
    assert p1[1] - p0[1] > 1.0 and abs(p1[0] - p0[0]) < 0.3
    stream(m, 8.0, 3135, sim=sim, afy=1.0, afx=-1.0)  # east accel, braking north
    silent = sim.time                                # the last setpoint went out
    p2 = sim.state()["pos"][0].copy()
    assert p2[0] - p1[0] > 0.5                       # moved east (ENU +x)
    lpn = latest(m, "LOCAL_POSITION_NED")
    assert lpn.y > 0.3 and lpn.z < -1.0              # own NED frame, origin at home
    # Streaming stopped: Hold after COM_OF_LOSS_T (1 s) plus a supervision tick, in simulated time
    # (seen here at most one wall poll late: 0.2 s of simulated time at speed-up 10, more under load)
    switched = []
    assert wait_until(lambda: sim.state()["mode"][0] == "AUTO.LOITER" and not switched.append(sim.time), timeout=30)
    assert 0.5 < switched[0] - silent < 2.5
    assert command(m, mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
    assert wait_until(lambda: sim.state()["landed"][0], timeout=10)
    assert wait_until(lambda: not sim.state()["armed"][0], timeout=5)   # COM_DISARM_LAND
    ext = latest(m, "EXTENDED_SYS_STATE")
    assert ext.landed_state == mav.MAV_LANDED_STATE_ON_GROUND


def test_geodetic_telemetry_places_drones_in_one_frame(sim_factory):
    sim = sim_factory(2, homes=[(0.0, 0.0), (3.0, 4.0)])
    gp = [latest(connect(sim, i), "GLOBAL_POSITION_INT") for i in range(2)]
    enu = [sim.origin.to_enu(g.lat * 1e-7, g.lon * 1e-7, g.alt * 1e-3) for g in gp]
    assert np.allclose(enu[1][:2] - enu[0][:2], [3.0, 4.0], atol=0.03)


def test_params_acks_and_addressing(sim_factory):
    sim = sim_factory(1)
    m = connect(sim)
    m.mav.param_request_read_send(1, 1, b"MIS_TAKEOFF_ALT", -1)
    pv = latest(m, "PARAM_VALUE", fresh=False)
    assert pv.param_id == "MIS_TAKEOFF_ALT" and pv.param_value == pytest.approx(2.5)
    m.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 1.5, mav.MAV_PARAM_TYPE_REAL32)
    assert latest(m, "PARAM_VALUE", fresh=False).param_value == pytest.approx(1.5)
    assert sim.params["MIS_TAKEOFF_ALT"] == 1.5
    assert command(m, 31000) == mav.MAV_RESULT_UNSUPPORTED            # unknown command
    assert command(m, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 245, 200000) == mav.MAV_RESULT_ACCEPTED
    assert command(m, mav.MAV_CMD_REQUEST_MESSAGE, 148) == mav.MAV_RESULT_ACCEPTED
    assert latest(m, "AUTOPILOT_VERSION", fresh=False).capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    # A command for another system id is ignored: no ack, no arming.
    m.mav.command_long_send(7, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    assert m.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5) is None
    assert not sim.state()["armed"][0]
    # Absurd setpoints are rejected, never reach physics.
    m.mav.set_position_target_local_ned_send(0, 1, 1, 1, 3576, 1e9, 0, -2, 0, 0, 0, 0, 0, 0, 0, 0)
    m.mav.set_position_target_local_ned_send(0, 1, 1, 1, 3527, 0, 0, 0, float("nan"), 0, 0, 0, 0, 0, 0, 0)
    assert wait_until(lambda: sim.commands.rejected_setpoints[0] == 2, timeout=2)


def test_port_in_use_is_one_clear_error():
    vb, cb = free_port_bases(2)
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("0.0.0.0", vb + 1))
    try:
        with pytest.raises(PortInUseError, match=f"UDP port {vb + 1} .*already in use"):
            Simulator(num_drones=2, vehicle_base=vb, client_base=cb)
    finally:
        blocker.close()
    Simulator(num_drones=2, vehicle_base=vb, client_base=cb).close()   # everything was released


def test_tcp_like_ardupilot_sitl_pymavlink_and_a_second_client():
    """``tcp_base``: drone i serves TCP tcp_base + 10·i; pymavlink's own ``tcp:`` client gets the
    heartbeat and a COMMAND_ACK, and again after it disconnected and connected anew."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        base = s.getsockname()[1]
    sim = Simulator(num_drones=2, speedup=SPEEDUP, autopilot="ardupilot", tcp_base=base, bind_host="127.0.0.1").start()
    try:
        assert sim.ports() == [(base, None), (base + 10, None)]
        for _ in range(2):
            m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{base + 10}", source_system=255)
            hb = m.wait_heartbeat(timeout=5)
            assert hb is not None and m.target_system == 2 and hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
            m.mav.command_long_send(2, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
            ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
            assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
            m.close()
        assert sim.endpoints[1].connections == 2 and sim.endpoints[1].bad_frames == 0
    finally:
        sim.stop()


@pytest.mark.parametrize("yaw_deg", [0.0, 177.0, 180.0])
def test_velocity_reversal_with_a_yaw_flip_reverses_at_once(yaw_deg):
    """Flying north at 2 m/s, one setpoint asks for 2 m/s south and a heading turned by
    ``yaw_deg`` (MAVSDK's velocity+yaw type_mask): the velocity reverses within the same vehicle
    time whatever the yaw, without overshoot, and the heading ends where it was asked. The
    simulator is stepped here (vehicle time, not wall time). Drones start facing north."""
    vb, cb = free_port_bases(1)
    sim = Simulator(num_drones=1, speedup=0, vehicle_base=vb, client_base=cb, bind_host="127.0.0.1")
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{cb}", source_system=255)
    try:
        sim.run_for(0.5)
        assert m.wait_heartbeat(timeout=5) is not None
        att = latest(m, "ATTITUDE", fresh=False)
        assert abs(att.yaw) < 1e-3                     # facing north at rest
        ap, pos = sim.autopilot, sim.physics.pos
        ap.arm(0, pos)
        ap.takeoff(0, 2.0, pos)
        sim.run_for(5.0)

        def send(vn, yaw):
            m.mav.set_position_target_local_ned_send(int(sim.time * 1000), 1, 1, mav.MAV_FRAME_LOCAL_NED, 2503,
                                                     0, 0, 0, vn, 0, 0, 0, 0, 0, yaw, 0)
        send(2.0, 0.0)
        sim.run_for(0.05)
        m.set_mode("OFFBOARD")
        for _ in range(60):
            send(2.0, 0.0)
            sim.run_for(0.05)
        assert sim.state()["mode"][0] == "OFFBOARD" and sim.physics.vel[0, 1] > 1.8
        t0, reversed_at, slowest = sim.time, None, 0.0
        for _ in range(60):
            send(-2.0, math.radians(yaw_deg))
            sim.run_for(0.05)
            vn = sim.physics.vel[0, 1]                  # ENU y = north
            slowest = min(slowest, vn)
            if reversed_at is None and vn < 0:
                reversed_at = sim.time - t0
        yaw = math.atan2(sim.physics.rot[0, 1, 0], sim.physics.rot[0, 0, 0])   # ENU heading
        assert reversed_at is not None and reversed_at < 0.8, reversed_at   # 0.5 s without a yaw change
        assert slowest > -2.5                                               # no overshoot past 2 m/s
        heading_ned = math.degrees(math.pi / 2 - yaw) % 360
        assert abs((heading_ned - yaw_deg + 180) % 360 - 180) < 2
    finally:
        m.close()
        sim.close()
