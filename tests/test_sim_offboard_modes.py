"""Body-frame velocity and attitude offboard, and manual control (MANUAL_CONTROL in POSCTL and
ALTCTL), through pymavlink against a stepped simulator: every duration here is vehicle time."""

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from scipy.spatial.transform import Rotation

from sitl_sim.params import GRAVITY


VEL_YAWRATE = 0x05C7        # velocity and yaw rate used (MAVSDK set_velocity_body)
POS_ONLY = 3576
ATT_ONLY = 7                # body rates ignored (MAVSDK set_attitude)
RATES_ONLY = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
PX4_OFFBOARD, PX4_POSCTL, PX4_ALTCTL, PX4_HOLD = (6, 0), (3, 0), (2, 0), (4, 3)


def heading(s):
    """ENU heading (rad) of drone 0."""
    r = s.sim.physics.rot[0]
    return math.atan2(r[1, 0], r[0, 0])


def stream(s, send, seconds, period=0.05):
    """Call ``send`` every ``period`` s of vehicle time for ``seconds``; the unwrapped heading turned."""
    turned, last = 0.0, heading(s)
    for _ in range(int(round(seconds / period))):
        send()
        s.step(period)
        now = heading(s)
        turned += (now - last + math.pi) % (2 * math.pi) - math.pi
        last = now
    return turned


def set_mode(s, main_sub):
    if s.sim.autopilot.ardupilot:
        return s.command(mavlink.MAV_CMD_DO_SET_MODE, 1, main_sub)
    return s.command(mavlink.MAV_CMD_DO_SET_MODE, 129, *main_sub)


def quaternion(roll_deg, pitch_deg, yaw_deg):
    """MAVLink (w, x, y, z) of FRD in NED from Euler angles, as MAVSDK's set_attitude builds it."""
    x, y, z, w = Rotation.from_euler("ZYX", [yaw_deg, pitch_deg, roll_deg], degrees=True).as_quat()
    return [w, x, y, z]


def test_body_velocity_flies_along_the_heading_and_turns_at_the_yaw_rate(stepped):
    s = stepped()
    s.take_off(2.0)
    yaw_rate = math.radians(30)                       # NED: clockwise

    def send():
        s.m.mav.set_position_target_local_ned_send(int(s.sim.time * 1e3), 1, 1, mavlink.MAV_FRAME_BODY_NED,
                                                   VEL_YAWRATE, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, yaw_rate)

    send()
    s.step(0.05)
    assert set_mode(s, PX4_OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED   # body setpoints stream
    z0 = s.sim.physics.pos[0, 2]
    turned = stream(s, send, 3.0)
    assert -math.radians(100) < turned < -math.radians(70)           # ~90° clockwise in 3 s
    vel = s.sim.physics.vel[0]
    h = heading(s)
    assert abs(math.hypot(vel[0], vel[1]) - 1.0) < 0.2
    along = (vel[0] * math.cos(h) + vel[1] * math.sin(h)) / math.hypot(vel[0], vel[1])
    assert along > math.cos(math.radians(25))                        # flying forward, wherever that is
    assert abs(s.sim.physics.pos[0, 2] - z0) < 0.2
    # Without the yaw rate the heading stays where it is.
    s.m.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_BODY_NED, VEL_YAWRATE | 2048,
                                               0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    s.step(0.5)
    assert abs(stream(s, lambda: s.m.mav.set_position_target_local_ned_send(
        0, 1, 1, mavlink.MAV_FRAME_BODY_NED, VEL_YAWRATE | 2048, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0), 2.0)) < 0.05


@pytest.mark.parametrize("frame", [mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_NED,
                                   mavlink.MAV_FRAME_BODY_OFFSET_NED])
def test_ardupilot_position_targets_in_offset_and_body_frames(stepped, frame):
    s = stepped(autopilot="ardupilot")
    s.take_off(2.0)
    here = s.sim.physics.pos[0] - s.sim.homes[0]

    def east():                                      # hold here facing east (NED yaw 90°)
        s.m.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, POS_ONLY & ~1024,
                                                   here[1], here[0], -here[2], 0, 0, 0, 0, 0, 0, math.pi / 2, 0)

    stream(s, east, 3.0)
    assert abs(heading(s)) < 0.05
    s.drain()
    s.m.mav.set_position_target_local_ned_send(0, 1, 1, frame, POS_ONLY, 1.0, 0.5, -0.5, 0, 0, 0, 0, 0, 0, 0, 0)
    s.recv("ATTITUDE")
    pos = s.sim.physics.pos[0]
    target = s.sim.autopilot.pos_sp[0] - pos         # ArduCopter: every frame but LOCAL_NED is an offset
    if frame == mavlink.MAV_FRAME_LOCAL_OFFSET_NED:
        expected = [0.5, 1.0, 0.5]                   # NED: 1 north, 0.5 east, 0.5 up
    else:
        expected = [1.0, -0.5, 0.5]                  # facing east: 1 forward = east, 0.5 right = south
    assert np.allclose(target, expected, atol=0.05)


def test_px4_takes_local_and_body_ned_only_and_ignores_a_body_position(stepped):
    s = stepped()
    s.take_off(2.0)
    sent = 0
    for frame in (mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED, mavlink.MAV_FRAME_BODY_FRD):
        s.m.mav.set_position_target_local_ned_send(0, 1, 1, frame, VEL_YAWRATE, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0)
        sent += 1
    s.step(0.1)
    assert s.sim.commands.rejected_setpoints[0] == sent       # "coordinate frame unsupported"
    assert set_mode(s, PX4_OFFBOARD) == mavlink.MAV_RESULT_DENIED
    s.m.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_BODY_NED, 0b110111111000,
                                               5, 5, 5, 0, 0, 0, 0, 0, 0, 0, 0)
    s.step(0.1)                                      # a position only: nothing left, refused
    assert s.sim.commands.rejected_setpoints[0] == sent + 1


def test_attitude_target_pitch_accelerates_forward_at_hover_thrust_then_loss_holds(stepped):
    s = stepped()
    s.take_off(2.0)
    hover = s.sim.params["MPC_THR_HOVER"]
    q = quaternion(0.0, -10.0, 0.0)                  # nose down 10°, facing north

    def send():
        s.m.mav.set_attitude_target_send(int(s.sim.time * 1e3), 1, 1, ATT_ONLY, q, 0, 0, 0, hover)

    send()
    s.step(0.05)
    assert set_mode(s, PX4_OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED   # attitude targets stream
    z0, v0 = s.sim.physics.pos[0, 2], s.sim.physics.vel[0].copy()
    stream(s, send, 2.0)
    dv = s.sim.physics.vel[0] - v0
    # g·tan(10°) = 1.7 m/s² north for 2 s, less what the short tilt-up takes
    assert 2.5 < dv[1] < 3.8 and abs(dv[0]) < 0.3
    assert abs(s.sim.physics.pos[0, 2] - z0) < 0.5   # hover thrust, tilted: it sinks a little (cos 10°)
    assert abs(heading(s) - math.pi / 2) < 0.05
    s.step(1.5)                                      # COM_OF_LOSS_T (1 s) without a target
    assert s.sim.state()["mode"][0] == "AUTO.LOITER"


def test_attitude_target_body_rates_and_thrust(stepped):
    s = stepped()
    s.take_off(2.0)
    hover = s.sim.params["MPC_THR_HOVER"]

    def send(thrust):
        return lambda: s.m.mav.set_attitude_target_send(0, 1, 1, RATES_ONLY, [1, 0, 0, 0], 0, 0, -1.0, thrust)

    send(hover)()
    s.step(0.05)
    assert set_mode(s, PX4_OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
    turned = stream(s, send(hover), 1.0)
    assert 0.8 < turned < 1.1                        # NED -1 rad/s is counter-clockwise: ENU +1 rad/s
    z0 = s.sim.physics.pos[0, 2]
    stream(s, send(min(1.0, 1.5 * hover)), 1.0)      # 1.5 × the weight: climbs at ~g/2
    assert s.sim.physics.pos[0, 2] - z0 > 1.0
    assert s.sim.commands.rejected_setpoints[0] == 0
    s.m.mav.set_attitude_target_send(0, 1, 1, RATES_ONLY, [1, 0, 0, 0], 0, 0, 0, 1.5)   # thrust beyond 1
    s.step(0.1)
    assert s.sim.commands.rejected_setpoints[0] == 1


def test_ardupilot_guided_attitude_thrust_is_a_climb_rate(stepped):
    s = stepped(autopilot="ardupilot")
    s.take_off(2.0)
    q = quaternion(0.0, -10.0, 0.0)

    def send(thrust):
        return lambda: s.m.mav.set_attitude_target_send(0, 1, 1, ATT_ONLY, q, 0, 0, 0, thrust)

    z0 = s.sim.physics.pos[0, 2]
    stream(s, send(0.5), 2.0)                        # 0.5: hold the altitude, tilted or not
    assert abs(s.sim.physics.pos[0, 2] - z0) < 0.15
    assert s.sim.physics.vel[0, 1] > 2.5
    stream(s, send(0.7), 2.0)                        # (0.7 - 0.5) · 2 · WPNAV_SPEED_UP 2.5 m/s = 1 m/s
    assert abs(s.sim.physics.vel[0, 2] - 1.0) < 0.15
    s.sim.set_param("GUID_OPTIONS", 8)               # bit 3: thrust is thrust, MOT_THST_HOVER hovers
    level, vz = quaternion(0.0, 0.0, 0.0), s.sim.physics.vel[0, 2]
    stream(s, lambda: s.m.mav.set_attitude_target_send(0, 1, 1, ATT_ONLY, level, 0, 0, 0, 0.35), 2.0)
    assert abs(s.sim.physics.vel[0, 2] - vz) < 0.15   # the weight, no more: the climb neither grows nor stops


def manual(s, x=0, y=0, z=500, r=0, target=1):
    return lambda: s.m.mav.manual_control_send(target, x, y, z, r, 0)


def test_posctl_sticks_fly_a_velocity_and_centred_sticks_hold(stepped):
    s = stepped()
    s.take_off(2.0)
    assert set_mode(s, PX4_POSCTL) == mavlink.MAV_RESULT_ACCEPTED
    p0 = s.sim.physics.pos[0].copy()
    stream(s, manual(s, x=1000), 4.0)                # full forward (north)
    v = s.sim.physics.vel[0]
    # the velocity PI overshoots a step by ~10 % before its integrator bleeds off
    assert abs(v[1] - s.sim.params["MPC_VEL_MANUAL"]) < 0.3 and abs(v[0]) < 0.1
    assert abs(s.sim.physics.pos[0, 2] - p0[2]) < 0.1
    stream(s, manual(s), 5.0)                        # centred: brake, then lock the position
    held = s.sim.physics.pos[0].copy()
    stream(s, manual(s), 3.0)
    assert np.abs(s.sim.physics.pos[0] - held).max() < 0.15     # the integrator's last creep
    assert np.abs(s.sim.physics.vel[0]).max() < 0.05
    held = s.sim.physics.pos[0].copy()
    stream(s, manual(s, y=1000, target=2), 2.0)      # another vehicle's sticks
    assert np.abs(s.sim.physics.pos[0] - held).max() < 0.1
    turned = stream(s, manual(s, r=1000), 1.0)       # full yaw right: MPC_MAN_Y_MAX clockwise
    assert -math.radians(150) < turned < -math.radians(100)
    s.step(1.0)                                      # no sticks for COM_RC_LOSS_T: centred, holds
    here = s.sim.physics.pos[0].copy()
    s.step(2.0)
    assert np.abs(s.sim.physics.pos[0] - here).max() < 0.1


def test_altctl_throttle_holds_altitude_and_a_full_stick_tilts(stepped):
    s = stepped()
    s.take_off(2.0)
    assert set_mode(s, PX4_ALTCTL) == mavlink.MAV_RESULT_ACCEPTED
    assert s.sim.state()["mode"][0] == "ALTCTL"
    z0 = s.sim.physics.pos[0, 2]
    stream(s, manual(s), 3.0)                        # throttle 0.5: altitude held
    assert abs(s.sim.physics.pos[0, 2] - z0) < 0.05
    v0 = s.sim.physics.vel[0].copy()
    stream(s, manual(s, x=1000), 1.0)                # full forward: tan(MPC_MAN_TILT_MAX) · g, open loop
    accel = (s.sim.physics.vel[0, 1] - v0[1]) / 1.0
    expected = math.tan(math.radians(s.sim.params["MPC_MAN_TILT_MAX"])) * GRAVITY
    assert 0.75 * expected < accel < 1.05 * expected
    assert abs(s.sim.physics.pos[0, 2] - z0) < 0.15
    stream(s, manual(s, z=1000), 2.0)                # full throttle: MPC_Z_VEL_MAX_UP
    assert abs(s.sim.physics.vel[0, 2] - s.sim.params["MPC_Z_VEL_MAX_UP"]) < 0.15
    stream(s, manual(s, z=0), 12.0)                  # full down to the ground, and landed
    assert s.sim.autopilot.landed[0]
    s.step(2.5)                                      # COM_DISARM_LAND
    assert not s.sim.autopilot.armed[0]
    assert s.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    stream(s, manual(s), 1.0)                        # armed, throttle centred: stays down
    assert s.sim.autopilot.landed[0]
    stream(s, manual(s, z=900), 2.0)                 # throttle over 65 %: takes off
    assert s.sim.physics.pos[0, 2] - s.sim.homes[0, 2] > 1.0
