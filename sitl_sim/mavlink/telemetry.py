"""Telemetry streams: which message each drone sends at which rate, built from one snapshot.

Rates are in simulated time (as PX4 SITL with a speed factor). Defaults follow PX4's onboard
link where MAVLINK.md names one (LOCAL_POSITION_NED ~30 Hz), else modest rates;
SET_MESSAGE_INTERVAL changes them per drone. VFR_HUD, ALTITUDE and MISSION_CURRENT are what a
ground station shows (QGroundControl's instruments and plan view).
"""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .. import fence, frames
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
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 4.0,          # PX4's rates on its normal (GCS) link
    mavlink.MAVLINK_MSG_ID_ALTITUDE: 1.0,
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
}
STREAMED = list(DEFAULT_RATES_HZ)
SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
           | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY)
PREARM = mavlink.MAV_SYS_STATUS_PREARM_CHECK
GEOFENCE = mavlink.MAV_SYS_STATUS_GEOFENCE


class Snapshot:
    """Every telemetry quantity of all drones at one instant, computed vectorized and kept as
    Python lists (cheap to index and pack), MAVLink units."""

    def __init__(self, sim):
        ph, ap = sim.physics, sim.autopilot
        t = sim.time
        self.time_boot_ms = int(t * 1000) & 0xFFFFFFFF
        self.time_usec = int(t * 1e6)
        rel = ph.pos - sim.homes
        vel_ned = frames.enu_to_ned(ph.vel)
        self.pos_ned = frames.enu_to_ned(rel).tolist()
        self.vel_ned = vel_ned.tolist()
        roll, pitch, yaw = frames.euler_frd_ned(ph.rot)
        self.att = np.stack([roll, pitch, yaw], axis=1).tolist()
        self.rates = frames.rates_flu_to_frd(ph.omega_body).tolist()
        world = ph.pos
        if sim.gps_noise > 0:
            world = world + sim.rng.normal(0.0, sim.gps_noise, world.shape)
        lat, lon, alt = sim.origin.to_geodetic(world)
        hdg = np.mod(np.degrees(yaw), 360.0)
        rel_alt = world[:, 2] - sim.homes[:, 2]
        vel_cm = np.rint(vel_ned * 100)
        # GLOBAL_POSITION_INT / GPS_RAW_INT integer fields, one row per drone.
        self.gpi = np.stack([np.rint(lat * 1e7), np.rint(lon * 1e7), np.rint(alt * 1000),
                             np.rint(rel_alt * 1000), vel_cm[:, 0], vel_cm[:, 1], vel_cm[:, 2],
                             np.rint(hdg * 100) % 36000], axis=1).astype(np.int64).tolist()
        ground = np.hypot(vel_ned[:, 0], vel_ned[:, 1])
        throttle = 100.0 * ap.cascade.thrust / (4.0 * ap.quad.max_motor_thrust)
        # VFR_HUD (no wind: airspeed = ground speed) and ALTITUDE, one row per drone.
        self.hud = np.stack([ground, ground, np.rint(hdg) % 360, np.clip(np.rint(throttle), 0, 100), alt,
                             vel_ned[:, 2] * -1.0], axis=1).tolist()
        self.alt = np.stack([alt, alt, rel[:, 2], rel_alt, world[:, 2] - ap.rest_z], axis=1).tolist()
        self.terrain_amsl = sim.origin.alt      # the ground is flat at world z = 0
        cog = np.mod(np.degrees(np.arctan2(vel_ned[:, 1], vel_ned[:, 0])), 360.0)
        self.gps = np.stack([np.rint(ground * 100), np.rint(cog * 100) % 36000], axis=1).astype(np.int64).tolist()
        remaining = ap.battery_remaining()
        voltage = 3.0 + 1.2 * remaining                      # 1S LiPo, linear is close enough here
        self.battery = np.stack([np.rint(voltage * 1000), np.rint(ap.current_a * 100),
                                 np.rint(remaining * 100), np.rint(ap.used_mah)], axis=1).astype(np.int64).tolist()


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
        due = (self.next_due <= t + 1e-6) & alive[:, None]
        if not due.any():
            return
        snap = Snapshot(self.sim)
        ii, kk = np.nonzero(due)
        nxt = self.next_due[ii, kk] + self.interval[ii, kk]
        self.next_due[ii, kk] = np.where(nxt <= t + 1e-6, t + self.interval[ii, kk], nxt)
        ls = self.sim.lockstep
        for i, k in zip(ii.tolist(), kk.tolist()):
            endpoints[i].send(build(self.sim, snap, i, self.ids[k]))
            if ls is not None and self.ids[k] == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
                ls.sent[i] = t

    def statustext(self, endpoint, text: str, severity: int = mavlink.MAV_SEVERITY_WARNING) -> None:
        """STATUSTEXT (mode changes, failsafes, fence breaches), as autopilots report them to every client."""
        endpoint.send(mavlink.MAVLink_statustext_message(severity, text[:50].encode()))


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
    if ap.landing[i]:
        return mavlink.MAV_LANDED_STATE_LANDING
    return mavlink.MAV_LANDED_STATE_IN_AIR


def _attitude(sim, s, i):
    a, r = s.att[i], s.rates[i]
    return mavlink.MAVLink_attitude_message(s.time_boot_ms, a[0], a[1], a[2], r[0], r[1], r[2])


def _local_position(sim, s, i):
    p, v = s.pos_ned[i], s.vel_ned[i]
    return mavlink.MAVLink_local_position_ned_message(s.time_boot_ms, p[0], p[1], p[2], v[0], v[1], v[2])


def _global_position(sim, s, i):
    if not sim.autopilot.position_ok():   # as ArduCopter before its EKF has a position: lat/lon 0
        return mavlink.MAVLink_global_position_int_message(s.time_boot_ms, 0, 0, *s.gpi[i][2:])
    return mavlink.MAVLink_global_position_int_message(s.time_boot_ms, *s.gpi[i])


def _gps_raw(sim, s, i):
    g, (vel, cog) = s.gpi[i], s.gps[i]
    if not sim.autopilot.position_ok():
        return mavlink.MAVLink_gps_raw_int_message(s.time_usec, mavlink.GPS_FIX_TYPE_NO_FIX, 0, 0, 0,
                                                   9999, 9999, 0, 0, 0)
    return mavlink.MAVLink_gps_raw_int_message(s.time_usec, mavlink.GPS_FIX_TYPE_3D_FIX, g[0], g[1], g[2],
                                               80, 120, vel, cog, 12)


def _sys_status(sim, s, i):
    ap = sim.autopilot
    mv, ca, pct, _ = s.battery[i]
    zoned = bool(ap.zones[i]) and fence.zones_on(sim.params, ap.ardupilot)
    fence_on = GEOFENCE if zoned or any(np.isfinite(fence.limits(sim.params, ap.ardupilot)[:2])) else 0
    health = SENSORS | GEOFENCE * (not ap.fence_breached[i]) | (PREARM if ap.landed[i] and not ap.dead[i] else 0)
    return mavlink.MAVLink_sys_status_message(SENSORS | PREARM | GEOFENCE, SENSORS | PREARM | fence_on, health,
                                              250, mv, ca, pct,
                                              0, 0, 0, 0, 0, 0)


def _extended_sys_state(sim, s, i):
    return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED,
                                                      landed_state(sim.autopilot, i))


def _battery(sim, s, i):
    mv, ca, pct, used = s.battery[i]
    return mavlink.MAVLink_battery_status_message(
        0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767, [mv] + [65535] * 9,
        ca, used, -1, pct)


def _home(sim, s, i):
    lat, lon, alt = sim.origin.to_geodetic(sim.homes[i])
    return mavlink.MAVLink_home_position_message(
        _i(lat * 1e7), _i(lon * 1e7), _i(alt * 1000), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
        0.0, 0.0, 0.0, s.time_usec)


def _vfr_hud(sim, s, i):
    return mavlink.MAVLink_vfr_hud_message(*s.hud[i][:2], int(s.hud[i][2]), int(s.hud[i][3]), *s.hud[i][4:])


def _altitude(sim, s, i):
    amsl, mono, local, rel, ground = s.alt[i]
    return mavlink.MAVLink_altitude_message(s.time_usec, mono, amsl, local, rel, s.terrain_amsl, ground)


def _mission_current(sim, s, i):
    return mavlink.MAVLink_mission_current_message(*sim.autopilot.nav.state(i))


# Only what works (docs/sim.md): mission protocol with MISSION_ITEM_INT and legacy MISSION_ITEM for
# plans, fences and rally points, COMMAND_INT, typed parameters, local-NED setpoints, MAVLink 2.
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET)


def _autopilot_version(sim, s, i):
    # how integer parameters travel in PARAM_VALUE's float field (sitl_sim.params)
    caps = CAPABILITIES | (mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST if sim.flavour == "ardupilot"
                           else mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
    version = (1 << 24) | (15 << 16) | (0 << 8) | 255   # 1.15.0 release, PX4 style
    return mavlink.MAVLink_autopilot_version_message(
        caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 1000 + i, [0] * 18)


BUILDERS = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: lambda sim, s, i: heartbeat(sim, i),
    mavlink.MAVLINK_MSG_ID_ATTITUDE: _attitude,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: _local_position,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _global_position,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: _gps_raw,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: _sys_status,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: _extended_sys_state,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: _battery,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: _home,
    mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: _autopilot_version,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: _vfr_hud,
    mavlink.MAVLINK_MSG_ID_ALTITUDE: _altitude,
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: _mission_current,
}


def build(sim, s: Snapshot, i: int, msgid: int):
    """The message ``msgid`` for drone i from snapshot ``s`` (None if not one we build)."""
    fn = BUILDERS.get(msgid)
    return None if fn is None else fn(sim, s, i)
