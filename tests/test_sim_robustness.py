"""Fuzzing, MAVLink 2 signing and the ArduPilot flavour."""

import os
import random
import socket
import time

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from sitl_sim import Simulator
from sitl_sim.testing import free_port_bases

mav = mavutil.mavlink


def start(n=1, speedup=10.0, **kw):
    vb, cb = free_port_bases(n)
    return Simulator(num_drones=n, speedup=speedup, vehicle_base=vb, client_base=cb,
                     bind_host="127.0.0.1", **kw).start()


def client(sim, i=0):
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{sim.client_base + i}", source_system=255)
    assert m.wait_heartbeat(timeout=5)
    return m


def ack_for(m, cmd, timeout=2.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        a = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
        if a is not None and a.command == cmd:
            return a.result
    return None


def fuzz_datagrams(rng: random.Random, count: int):
    """Garbage, truncated and bit-flipped frames, and valid frames with random fields that are
    not valid commands for system 1 (other targets, or messages a vehicle does not act on)."""
    enc = mavlink.MAVLink(None, srcSystem=200, srcComponent=1)
    valid = [
        lambda: mavlink.MAVLink_command_long_message(rng.randrange(2, 256), rng.randrange(256),
                                                     rng.randrange(65536), 0, *[rng.uniform(-1e6, 1e6)] * 7),
        lambda: mavlink.MAVLink_set_position_target_local_ned_message(
            0, rng.randrange(2, 256), 1, 1, rng.randrange(65536), *[rng.uniform(-50, 50)] * 11),
        lambda: mavlink.MAVLink_heartbeat_message(rng.randrange(40), rng.randrange(20), 0, rng.randrange(2 ** 32), 0, 3),
        lambda: mavlink.MAVLink_set_mode_message(rng.randrange(2, 256), rng.randrange(256), rng.randrange(2 ** 32)),
        lambda: mavlink.MAVLink_param_set_message(rng.randrange(2, 256), 1, b"MIS_TAKEOFF_ALT", 99.0, 9),
    ]
    for k in range(count):
        kind = k % 4
        if kind == 0:
            yield bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
        else:
            frame = bytearray(rng.choice(valid)().pack(enc))
            if kind == 1:
                frame = frame[:rng.randrange(1, len(frame))]
            elif kind == 2:
                for _ in range(rng.randrange(1, 4)):
                    frame[rng.randrange(len(frame))] ^= 1 << rng.randrange(8)
            yield bytes(frame) * rng.choice([1, 1, 3])


def test_fuzz_does_not_crash_stall_or_change_state():
    sim = start(1)
    m = client(sim)
    before = sim.state()
    rng = random.Random(5)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    target = ("127.0.0.1", sim.vehicle_base)
    sent = 0
    for d in fuzz_datagrams(rng, 6000):
        s.sendto(d, target)
        sent += 1
        if sent % 500 == 0:
            time.sleep(0.005)
    for _ in range(2000):                      # a flood of one valid frame for another vehicle
        s.sendto(next(fuzz_datagrams(rng, 2)), target)
    time.sleep(0.3)
    after = sim.state()
    assert sim._thread.is_alive()
    assert not after["armed"][0] and after["mode"] == before["mode"]
    assert np.allclose(after["pos"], before["pos"], atol=1e-3)
    assert sim.params["MIS_TAKEOFF_ALT"] == 2.5
    assert after["time"] > before["time"]
    assert m.recv_match(type="ATTITUDE", blocking=True, timeout=2) is not None   # telemetry flows
    while m.recv_match(blocking=False) is not None:
        pass
    m.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    assert ack_for(m, mav.MAV_CMD_COMPONENT_ARM_DISARM, 5.0) == mav.MAV_RESULT_ACCEPTED, \
        (sim.endpoints[0].received, sim.endpoints[0].bad_frames, sim.state()["armed"])  # still commandable
    s.close()
    sim.stop()


def test_signing_rejects_unsigned_and_wrong_key_accepts_right_key():
    key = os.urandom(32)
    sim = start(1, signing_key=key.hex())
    try:
        plain = client(sim)                           # telemetry readable without the key
        hb = plain.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
        assert hb is not None and not hb._signed  # readable without the key (signature unverified) ...
        assert hb._header.incompat_flags & mav.MAVLINK_IFLAG_SIGNED  # ... but the frame is signed
        plain.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert ack_for(plain, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) is None
        plain.close()
        wrong = client(sim)
        wrong.setup_signing(os.urandom(32), sign_outgoing=True)
        wrong.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        time.sleep(0.3)
        assert not sim.state()["armed"][0]
        wrong.close()
        assert sim.state()["rejected_signature"][0] >= 2
        good = client(sim)
        good.setup_signing(key, sign_outgoing=True)
        good.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert ack_for(good, mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_ACCEPTED
        assert good.recv_match(type="ATTITUDE", blocking=True, timeout=2)._signed
        good.close()
    finally:
        sim.stop()


def test_ardupilot_flavour_guided_takeoff_velocity_timeout():
    sim = start(1, autopilot="ardupilot")
    try:
        m = client(sim)
        hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
        assert hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
        m.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)   # GUIDED
        assert ack_for(m, mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_ACCEPTED
        # no arming before its estimator has a position (GPS_RAW_INT reports a fix from then on)
        assert m.recv_match(type="GPS_RAW_INT", condition="GPS_RAW_INT.fix_type>=3", blocking=True, timeout=5)
        m.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert ack_for(m, mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_ACCEPTED
        m.mav.command_long_send(1, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 1.5)
        assert ack_for(m, mav.MAV_CMD_NAV_TAKEOFF) == mav.MAV_RESULT_ACCEPTED
        end = time.monotonic() + 5
        while time.monotonic() < end and sim.state()["pos"][0, 2] < 1.4:
            time.sleep(0.02)
        hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
        assert hb.custom_mode == 4
        p0 = sim.state()["pos"][0].copy()
        for _ in range(10):                         # velocity east, once: GUIDED takes it any time
            m.mav.set_position_target_local_ned_send(0, 1, 1, 1, 3527, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0)
            time.sleep(0.02)
        last = sim.time                             # waits below in vehicle time: a loaded machine slows it
        _wait_sim(sim, last + 1.0)                  # < GUID_TIMEOUT (3 s)
        assert sim.state()["pos"][0, 0] - p0[0] > 1.0
        _wait_sim(sim, last + 3.0 + 2.0)            # > GUID_TIMEOUT: stops, still GUIDED
        v = sim.state()["vel"][0]
        assert np.linalg.norm(v) < 0.3 and sim.state()["mode"][0] == "GUIDED"
        m.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 9)            # LAND
        end = time.monotonic() + 6
        while time.monotonic() < end and sim.state()["armed"][0]:
            time.sleep(0.05)
        assert sim.state()["landed"][0] and not sim.state()["armed"][0]
    finally:
        sim.stop()


def _wait_sim(sim, until: float, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while sim.time < until and time.monotonic() < end:
        time.sleep(0.02)


def test_kill_fault_stops_motors_and_silences_link():
    sim = start(2, kills=[(1, 0.5)])
    try:
        m0 = client(sim, 0)
        time.sleep(0.3)
        assert sim.state()["dead"][1] and not sim.state()["dead"][0]
        s1 = mavutil.mavlink_connection(f"udpin:127.0.0.1:{sim.client_base + 1}", source_system=255)
        assert s1.wait_heartbeat(timeout=1) is None
        assert m0.recv_match(type="HEARTBEAT", blocking=True, timeout=3) is not None
    finally:
        sim.stop()
