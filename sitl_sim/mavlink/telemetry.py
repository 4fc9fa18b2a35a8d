"""Telemetry streams: which message each drone sends at which rate, built from one snapshot.

Rates are in simulated time (as PX4 SITL with a speed factor). Defaults follow PX4's onboard
link where MAVLINK.md names one (LOCAL_POSITION_NED ~30 Hz), else modest rates;
SET_MESSAGE_INTERVAL changes them per drone.
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .. import frames
from .. import modes as M

DEFAULT_RATES_HZ = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 30.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 30.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
}
STREAMED = list(DEFAULT_RATES_HZ)
SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
           | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY)
PREARM = mavlink.MAV_SYS_STATUS_PREARM_CHECK


class Snapshot:
    """Every telemetry quantity of all drones at one instant, vectorized, MAVLink units."""

    def __init__(self, sim):
        ph, ap = sim.physics, sim.autopilot
        t = sim.time
        self.time_boot_ms = int(t * 1000) & 0xFFFFFFFF
        self.time_usec = int(t * 1e6)
        rel = ph.pos - sim.homes
        self.pos_ned = frames.enu_to_ned(rel)
        self.vel_ned = frames.enu_to_ned(ph.vel)
        self.roll, self.pitch, self.yaw = frames.euler_frd_ned(ph.rot)
        self.rates = frames.rates_flu_to_frd(ph.omega_body)
        world = ph.pos
        if sim.gps_noise > 0:
            world = world + sim.rng.normal(0.0, sim.gps_noise, world.shape)
        self.lat, self.lon, self.alt = sim.origin.to_geodetic(world)
        self.rel_alt = world[:, 2] - sim.homes[:, 2]
        self.hdg = np.mod(np.degrees(self.yaw), 360.0)
        self.remaining = ap.battery_remaining()
        self.voltage = 3.0 + 1.2 * self.remaining           # 1S LiPo, linear is close enough here
        self.current = ap.current_a
        self.used = ap.used_mah


def _i(x) -> int:
    return int(round(float(x)))


class Streams:
    """Per-drone message intervals and due times; builds and queues due messages."""

    def __init__(self, sim, n: int):
        self.sim = sim
        self.ids = list(STREAMED)
        self.col = {m: k for k, m in enumerate(self.ids)}
        self.interval = np.array([[1.0 / DEFAULT_RATES_HZ[m] for m in self.ids]] * n)
        self.next_due = np.zeros_like(self.interval)

    def set_interval(self, i: int, msgid: int, interval_us: float) -> bool:
        """SET_MESSAGE_INTERVAL semantics: -1 off, 0 default, else µs. False if not streamable."""
        if msgid not in self.col:
            return False
        k = self.col[msgid]
        if interval_us < 0:
            self.interval[i, k] = np.inf
        elif interval_us == 0:
            self.interval[i, k] = 1.0 / DEFAULT_RATES_HZ[msgid]
        else:
            self.interval[i, k] = max(interval_us * 1e-6, 1e-3)
        self.next_due[i, k] = self.sim.time
        return True

    def get_interval_us(self, i: int, msgid: int) -> int:
        if msgid not in self.col:
            return 0
        v = self.interval[i, self.col[msgid]]
        return -1 if not np.isfinite(v) else int(v * 1e6)

    def tick(self, t: float, endpoints, alive: np.ndarray) -> None:
        due = (self.next_due <= t) & alive[:, None]
        if not due.any():
            return
        snap = Snapshot(self.sim)
        ii, kk = np.nonzero(due)
        nxt = self.next_due[ii, kk] + self.interval[ii, kk]
        self.next_due[ii, kk] = np.where(nxt <= t, t + self.interval[ii, kk], nxt)
        for i, k in zip(ii.tolist(), kk.tolist()):
            endpoints[i].send(build(self.sim, snap, i, self.ids[k]))


def heartbeat(sim, i: int):
    ap = sim.autopilot
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if ap.armed[i]:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    if ap.dead[i]:
        state = mavlink.MAV_STATE_EMERGENCY
    elif ap.armed[i]:
        state = mavlink.MAV_STATE_ACTIVE
    else:
        state = mavlink.MAV_STATE_STANDBY
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, ap.modes.autopilot, base, int(ap.custom_mode[i]), state, 3)


def landed_state(ap, i: int) -> int:
    if ap.landed[i]:
        return mavlink.MAV_LANDED_STATE_ON_GROUND
    if ap.mode[i] == M.TAKEOFF:
        return mavlink.MAV_LANDED_STATE_TAKEOFF
    if ap.mode[i] == M.LAND:
        return mavlink.MAV_LANDED_STATE_LANDING
    return mavlink.MAV_LANDED_STATE_IN_AIR


def build(sim, s: Snapshot, i: int, msgid: int):
    """The message ``msgid`` for drone i from snapshot ``s``."""
    ap = sim.autopilot
    if msgid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
        return heartbeat(sim, i)
    if msgid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
        r = s.rates[i]
        return mavlink.MAVLink_attitude_message(s.time_boot_ms, s.roll[i], s.pitch[i], s.yaw[i], r[0], r[1], r[2])
    if msgid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
        p, v = s.pos_ned[i], s.vel_ned[i]
        return mavlink.MAVLink_local_position_ned_message(s.time_boot_ms, p[0], p[1], p[2], v[0], v[1], v[2])
    if msgid == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
        v = s.vel_ned[i] * 100
        return mavlink.MAVLink_global_position_int_message(
            s.time_boot_ms, _i(s.lat[i] * 1e7), _i(s.lon[i] * 1e7), _i(s.alt[i] * 1000),
            _i(s.rel_alt[i] * 1000), _i(v[0]), _i(v[1]), _i(v[2]), _i(s.hdg[i] * 100) % 36000)
    if msgid == mavlink.MAVLINK_MSG_ID_GPS_RAW_INT:
        v = s.vel_ned[i]
        cog = math.degrees(math.atan2(v[1], v[0])) % 360.0
        return mavlink.MAVLink_gps_raw_int_message(
            s.time_usec, mavlink.GPS_FIX_TYPE_3D_FIX, _i(s.lat[i] * 1e7), _i(s.lon[i] * 1e7),
            _i(s.alt[i] * 1000), 80, 120, _i(math.hypot(v[0], v[1]) * 100), _i(cog * 100) % 36000, 12)
    if msgid == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
        health = SENSORS | (PREARM if ap.landed[i] and not ap.dead[i] else 0)
        return mavlink.MAVLink_sys_status_message(
            SENSORS | PREARM, SENSORS | PREARM, health, 250, _i(s.voltage[i] * 1000),
            _i(s.current[i] * 100), _i(s.remaining[i] * 100), 0, 0, 0, 0, 0, 0)
    if msgid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
        return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, landed_state(ap, i))
    if msgid == mavlink.MAVLINK_MSG_ID_BATTERY_STATUS:
        cells = [_i(s.voltage[i] * 1000)] + [65535] * 9
        return mavlink.MAVLink_battery_status_message(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767, cells,
            _i(s.current[i] * 100), _i(s.used[i]), -1, _i(s.remaining[i] * 100))
    if msgid == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
        lat, lon, alt = sim.origin.to_geodetic(sim.homes[i])
        return mavlink.MAVLink_home_position_message(
            _i(lat * 1e7), _i(lon * 1e7), _i(alt * 1000), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
            0.0, 0.0, 0.0, s.time_usec)
    if msgid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)
        version = (1 << 24) | (15 << 16) | (0 << 8) | 255   # 1.15.0 release, PX4 style
        return mavlink.MAVLink_autopilot_version_message(
            caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 1000 + i, [0] * 18)
    return None
