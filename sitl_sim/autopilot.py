"""The autopilot of every drone, vectorized: mode state machine, land detector, battery, cascade.

PX4 semantics (flavour ``px4``): arming only when landed; OFFBOARD accepted only while setpoints
stream; no setpoint for ``COM_OF_LOSS_T`` in OFFBOARD → Hold; takeoff to ``MIS_TAKEOFF_ALT`` then
Hold; land then auto-disarm after ``COM_DISARM_LAND``; disarm ``COM_DISARM_PRFLT`` after arming
without takeoff; battery at ``BAT_LOW_THR`` → Land, empty → motors stop. AUTO.MISSION (only with
a mission), AUTO.RTL and orbits are flown by ``sitl_sim.navigator``.
ArduCopter semantics (flavour ``ardupilot``): GUIDED takes position, velocity and acceleration
targets at any time; ``GUID_TIMEOUT`` without a velocity/acceleration target → stop and hold,
still GUIDED; NAV_TAKEOFF in GUIDED with param7 = altitude above home.

All positions here are ENU world coordinates; the MAVLink layer converts to and from NED.
Per-drone Python runs only on events (commands, transitions), never per control step.
"""

from __future__ import annotations

import numpy as np
from pymavlink import mavutil

from . import fence
from . import modes as M
from .control import Cascade
from .navigator import Navigator
from .params import QuadParams
from .physics import START_YAW
from .shaping import GuidedShaping

R = mavutil.mavlink
NAN3 = (np.nan, np.nan, np.nan)


class Autopilot:
    """Autopilots of ``n`` drones whose homes are ``homes`` (N, 3), ENU world metres."""

    def __init__(self, homes: np.ndarray, quad: QuadParams, params: dict, flavour: str,
                 motor_pos, spin, battery_mah: float | None = None):
        n = len(homes)
        self.n = n
        self.quad = quad
        self.params = params
        self.modes = M.flavour(flavour)
        self.ardupilot = flavour == "ardupilot"
        self.homes = np.asarray(homes, float)
        self.cascade = Cascade(n, params, quad, motor_pos, spin)
        self.armed = np.zeros(n, bool)
        self.landed = np.ones(n, bool)
        self.dead = np.zeros(n, bool)          # killed or battery empty: motors stay off
        self.mode = np.full(n, M.HOLD if not self.ardupilot else M.POSCTL)
        self.custom_mode = np.array([self.modes.encode(m) for m in self.mode])
        self.pos_sp = np.full((n, 3), np.nan)
        self.vel_sp = np.full((n, 3), np.nan)
        self.acc_sp = np.full((n, 3), np.nan)
        self.yaw_sp = np.full(n, START_YAW)    # as the drones spawn
        self.off_sp = np.full((n, 9), np.nan)  # last offboard setpoint (pos, vel, acc), kept in any mode
        self.off_yaw = np.full(n, np.nan)
        self.last_sp = np.full(n, -np.inf)     # sim time of the last valid setpoint
        self.sp_timed = np.zeros(n, bool)      # the active GUIDED target is velocity/acceleration
        self.takeoff_z = np.zeros(n)
        self.armed_at = np.zeros(n)
        self.landed_at = np.zeros(n)
        self.flew = np.zeros(n, bool)          # left the ground since arming
        self.low_battery_acted = np.zeros(n, bool)
        cap = params["BAT_CAPACITY"] if battery_mah is None else battery_mah
        self.capacity_mah = np.full(n, float(cap))
        self.used_mah = np.zeros(n)
        self.current_a = np.zeros(n)
        self.idle_rpm = 0.35 * quad.hover_rpm
        self.rest_z = quad.collision_height / 2.0
        self.time = 0.0
        self.landing = np.zeros(n, bool)          # descending to land (LAND, or a mission's or RTL's landing)
        self.fence_breached = np.zeros(n, bool)   # outside the autopilot's own fence now
        self.fence_breaches = np.zeros(n, int)    # how often it acted
        self.zones = [fence.Zones([]) for _ in range(n)]   # each drone's uploaded fence plan
        self.events: list[tuple[int, str, int]] = []   # (drone, STATUSTEXT, severity) for the MAVLink layer
        self.nav = Navigator(self)
        #: ArduCopter shapes GUIDED velocity/acceleration targets (PSC_JERK_XY; sitl_sim.shaping)
        self.shaping = GuidedShaping(n, params) if self.ardupilot else None
        self.vel_now = np.zeros((n, 3))   # velocity at the last control tick (a shaped path starts there)

    # -- events (per drone, from MAVLink commands or the Python API) -------------------------------
    def enter(self, i: int, mode: int, pos: np.ndarray, custom: int | None = None) -> None:
        """Fly ``mode`` from now on (a STATUSTEXT says so when the mode changes)."""
        before = self.custom_mode[i]
        self.mode[i] = mode
        self.custom_mode[i] = self.modes.encode(mode, custom)
        if self.custom_mode[i] != before:
            self.events.append((i, f"Flight mode {self.modes.labels[mode]}", R.MAV_SEVERITY_INFO))
        self.acc_sp[i] = NAN3
        self.vel_sp[i] = NAN3
        self.sp_timed[i] = False
        self.landing[i] = mode == M.LAND
        self.cascade.position.speed_xy[i] = np.inf
        if mode in (M.HOLD, M.POSCTL):
            self.pos_sp[i] = pos[i]
        elif mode == M.LAND:
            self.pos_sp[i] = (pos[i, 0], pos[i, 1], np.nan)
            self.vel_sp[i] = (np.nan, np.nan, -self.land_speed())
        elif mode in M.NAVIGATED:
            self.nav.enter(i, mode, pos)
        elif mode == M.TAKEOFF:
            self.pos_sp[i] = (pos[i, 0], pos[i, 1], self.takeoff_z[i])
        elif mode == M.OFFBOARD:
            if self.ardupilot or not np.isfinite(self.off_sp[i]).any():
                self.pos_sp[i] = pos[i]     # GUIDED starts by holding where it is
            else:
                self._apply_setpoint(i)

    def land_speed(self) -> float:
        return self.params["LAND_SPEED"] / 100 if self.ardupilot else self.params["MPC_LAND_SPEED"]

    def set_mode(self, i: int, custom_mode: int, pos: np.ndarray) -> int:
        """Switch drone i to a flavour-encoded custom mode; returns a MAV_RESULT."""
        mode = self.modes.decode(custom_mode)
        if mode is None:
            return R.MAV_RESULT_UNSUPPORTED
        if self.dead[i]:
            return R.MAV_RESULT_DENIED
        if mode == M.MISSION and not self.nav.has_mission(i) and not self.ardupilot:
            self.events.append((i, "No mission available", R.MAV_SEVERITY_WARNING))
            return R.MAV_RESULT_DENIED          # PX4 refuses; ArduCopter takes AUTO and holds
        if mode == M.OFFBOARD and not self.ardupilot:
            if self.time - self.last_sp[i] > self.params["COM_OF_LOSS_T"]:
                return R.MAV_RESULT_DENIED      # PX4: setpoints must already be streaming
        if mode == M.TAKEOFF:
            self.takeoff_z[i] = self.homes[i, 2] + self.params["MIS_TAKEOFF_ALT"]
        self.enter(i, mode, pos, custom_mode)
        return R.MAV_RESULT_ACCEPTED

    def arm(self, i: int, pos: np.ndarray) -> int:
        if self.armed[i]:
            return R.MAV_RESULT_ACCEPTED
        if self.dead[i] or not self.landed[i]:
            return R.MAV_RESULT_DENIED
        if self.mode[i] == M.OFFBOARD and not self.ardupilot and \
                self.time - self.last_sp[i] > self.params["COM_OF_LOSS_T"]:
            return R.MAV_RESULT_DENIED
        self.armed[i] = True
        self.armed_at[i] = self.time
        self.flew[i] = False
        self.low_battery_acted[i] = False
        self.cascade.position.vel_int[i] = 0.0
        if self.mode[i] in (M.HOLD, M.POSCTL):
            self.pos_sp[i] = pos[i]
        self.nav.on_arm(i)
        return R.MAV_RESULT_ACCEPTED

    def disarm(self, i: int, force: bool = False) -> int:
        if self.armed[i] and not self.landed[i] and not force:
            return R.MAV_RESULT_DENIED          # PX4 refuses to disarm in the air unless forced
        self.armed[i] = False
        return R.MAV_RESULT_ACCEPTED

    def takeoff(self, i: int, rel_alt: float | None, pos: np.ndarray) -> int:
        """NAV_TAKEOFF: climb ``rel_alt`` (m above home; None → MIS_TAKEOFF_ALT / PILOT_TKOFF_ALT)."""
        if self.dead[i]:
            return R.MAV_RESULT_DENIED
        if rel_alt is None or not np.isfinite(rel_alt):
            rel_alt = self.params["PILOT_TKOFF_ALT"] / 100 if self.ardupilot else self.params["MIS_TAKEOFF_ALT"]
        if not 0.1 <= rel_alt <= 500:
            return R.MAV_RESULT_DENIED
        if self.ardupilot and (self.mode[i] != M.OFFBOARD or not self.armed[i] or not self.landed[i]):
            return R.MAV_RESULT_FAILED          # ArduCopter: GUIDED, armed and on the ground
        self.takeoff_z[i] = self.homes[i, 2] + rel_alt
        self.enter(i, M.TAKEOFF, pos)
        return R.MAV_RESULT_ACCEPTED

    def land(self, i: int, pos: np.ndarray) -> int:
        if self.dead[i]:
            return R.MAV_RESULT_DENIED
        self.enter(i, M.LAND, pos)
        return R.MAV_RESULT_ACCEPTED

    def return_to_launch(self, i: int, pos: np.ndarray) -> int:
        """RTL (NAV_RETURN_TO_LAUNCH or the mode): on the ground it is accepted and stays there."""
        if self.dead[i]:
            return R.MAV_RESULT_DENIED
        self.enter(i, M.RTL, pos)
        return R.MAV_RESULT_ACCEPTED

    def reposition(self, i: int, target, speed: float, yaw: float, change_mode: bool, pos: np.ndarray) -> int:
        """DO_REPOSITION to ``target`` (world ENU, NaN = keep that coordinate): PX4 holds there
        (AUTO.LOITER), ArduCopter flies there in GUIDED; in the air only. The mode switches only
        with MAV_DO_REPOSITION_FLAGS_CHANGE_MODE unless it is already the one."""
        mode = M.OFFBOARD if self.ardupilot else M.HOLD
        if self.dead[i] or not self.armed[i] or self.landed[i]:
            return R.MAV_RESULT_DENIED
        if self.mode[i] != mode:
            if not change_mode:
                return R.MAV_RESULT_DENIED
            self.enter(i, mode, pos)
        self.pos_sp[i] = np.where(np.isfinite(target), target, pos[i])
        self.vel_sp[i], self.acc_sp[i], self.sp_timed[i] = NAN3, NAN3, False
        self.cascade.position.speed_xy[i] = speed if np.isfinite(speed) and speed > 0 else np.inf
        if np.isfinite(yaw):
            self.yaw_sp[i] = yaw
        return R.MAV_RESULT_ACCEPTED

    def orbit(self, i: int, centre, z: float, radius: float, speed: float, yaw_mode: float, radians: float,
              pos: np.ndarray) -> int:
        """DO_ORBIT (PX4 flavour, in the air): see ``sitl_sim.navigator``."""
        if self.ardupilot:
            return R.MAV_RESULT_UNSUPPORTED
        if self.dead[i] or not self.armed[i] or self.landed[i]:
            return R.MAV_RESULT_DENIED
        if not (np.isfinite(radius) and 0.5 <= abs(radius) <= 1000):
            return R.MAV_RESULT_DENIED
        self.nav.orbit(i, pos, centre, z, radius, speed, yaw_mode, radians)
        return R.MAV_RESULT_ACCEPTED

    def setpoint(self, i: int, pos, vel, acc, yaw) -> bool:
        """Offboard/guided target, ENU world (NaN = not set). False if rejected as invalid."""
        sp = np.concatenate([pos, vel, acc])
        given = ~np.isnan(sp)
        if not given.any() or not np.isfinite(sp[given]).all():
            return False
        if (np.abs(sp[0:3][given[0:3]]) > 1e4).any() or (np.abs(sp[3:9][given[3:9]]) > 100).any():
            return False
        if yaw is not None and not np.isfinite(yaw):
            return False
        self.off_sp[i] = sp
        if yaw is not None:
            self.off_yaw[i] = yaw
        self.last_sp[i] = self.time
        if self.mode[i] == M.OFFBOARD:
            self._apply_setpoint(i)
        return True

    def _apply_setpoint(self, i: int) -> None:
        sp = self.off_sp[i]
        self.pos_sp[i], self.vel_sp[i] = sp[0:3], sp[3:6]
        self.acc_sp[i] = np.clip(sp[6:9], -20.0, 20.0)
        self.sp_timed[i] = bool(np.isnan(sp[0:3]).all())
        if self.shaping is not None and self.sp_timed[i]:
            self.shaping.target(i, sp[3:5], sp[6:8], self.vel_now[i])
        if np.isfinite(self.off_yaw[i]):
            self.yaw_sp[i] = self.off_yaw[i]

    # -- vectorized supervision (transitions) ------------------------------------------------------
    def supervise(self, t: float, pos: np.ndarray, vel: np.ndarray) -> None:
        """Mode transitions, land detector, battery: vectorized; per-drone code only on a change."""
        self.time = t
        prm = self.params
        agl = pos[:, 2] - self.homes[:, 2] - self.rest_z
        speed = np.sqrt((vel ** 2).sum(axis=1))
        low_thrust = self.cascade.thrust < 0.8 * self.quad.weight
        touch = (agl < 0.05) & (speed < 0.3) & ((self.mode == M.LAND) | low_thrust | ~self.armed)
        new_landed = ~self.landed & touch
        took_off = self.landed & (agl > 0.1)
        self.landed[took_off] = False
        self.flew[took_off] = True
        self.landed[new_landed] = True
        self.landed_at[new_landed] = t
        for i in np.nonzero(new_landed)[0]:
            if self.mode[i] == M.TAKEOFF or self.mode[i] == M.HOLD:
                self.enter(i, self.mode[i], pos)
            elif self.mode[i] in M.NAVIGATED:
                self.nav.on_landed(i, pos)
        # Takeoff complete → Hold (PX4) / keep holding the target in GUIDED (ArduCopter).
        done = (self.mode == M.TAKEOFF) & self.armed & (pos[:, 2] >= self.takeoff_z - 0.1)
        for i in np.nonzero(done)[0]:
            self.enter(i, M.OFFBOARD if self.ardupilot else M.HOLD, pos)
            self.pos_sp[i, 2] = self.takeoff_z[i]
        stale = t - self.last_sp
        if self.ardupilot:
            lost = (self.mode == M.OFFBOARD) & self.sp_timed & (stale > prm["GUID_TIMEOUT"])
        else:
            lost = (self.mode == M.OFFBOARD) & (stale > prm["COM_OF_LOSS_T"])
        for i in np.nonzero(lost)[0]:
            if not self.ardupilot:
                self.events.append((int(i), f"Failsafe: no offboard setpoint for {prm['COM_OF_LOSS_T']:g} s, Hold",
                                    R.MAV_SEVERITY_WARNING))
            self.offboard_lost(i, pos)
        self.nav.update(t, pos)
        self._fence(pos)
        # Battery: drains with thrust (power ∝ thrust^1.5, hover current from the datasheet).
        remaining = self.battery_remaining()
        low = (remaining <= prm["BAT_LOW_THR"]) & self.armed & ~self.landed & ~self.low_battery_acted
        for i in np.nonzero(low)[0]:
            self.low_battery_acted[i] = True
            self.events.append((int(i), "Failsafe: low battery, land", R.MAV_SEVERITY_CRITICAL))
            if self.mode[i] != M.LAND:
                self.enter(i, M.LAND, pos)
        empty = (remaining <= 0.0) & ~self.dead
        for i in np.nonzero(empty & self.armed)[0]:
            self.events.append((int(i), "Battery empty: motors stop", R.MAV_SEVERITY_EMERGENCY))
        self.dead |= empty
        self.armed &= ~self.dead
        # Auto-disarm on the ground.
        delay_pre = prm["DISARM_DELAY"] if self.ardupilot else prm["COM_DISARM_PRFLT"]
        disarm = self.armed & self.landed & np.where(
            self.flew, t - np.maximum(self.landed_at, self.armed_at) > prm["COM_DISARM_LAND"],
            t - self.armed_at > delay_pre)
        self.armed &= ~disarm

    def _fence(self, pos: np.ndarray) -> None:
        hor, ver, action = fence.limits(self.params, self.ardupilot)
        zoned = [i for i, z in enumerate(self.zones) if z] if fence.zones_on(self.params, self.ardupilot) else []
        if not (np.isfinite(hor) or np.isfinite(ver) or zoned):
            self.fence_breached[:] = False
            return
        out = fence.breached(pos, self.homes, hor, ver)
        for i in zoned:
            out[i] |= not self.zones[i].allows(pos[i], every_inclusion=self.ardupilot)
        out &= self.armed & ~self.landed
        for i in np.nonzero(out & ~self.fence_breached)[0]:
            self.fence_breaches[i] += 1
            if action == "terminate":
                self.kill(i)
                label = "terminate"
            elif action is not None and self.mode[i] != M.LAND:
                label = self.modes.labels[action]
                self.events.append((int(i), f"Geofence breach: {label}", R.MAV_SEVERITY_CRITICAL))
                self.enter(i, action, pos)
                continue
            else:
                label = "report only"
            self.events.append((int(i), f"Geofence breach: {label}", R.MAV_SEVERITY_CRITICAL))
        self.fence_breached = out

    def offboard_lost(self, i: int, pos: np.ndarray) -> None:
        """The external controller fell silent: PX4 → Hold (COM_OF_LOSS_T's action); ArduCopter
        GUIDED stops and holds where it is, still GUIDED (GUID_TIMEOUT)."""
        if self.mode[i] != M.OFFBOARD:
            return
        if self.ardupilot:
            self.pos_sp[i], self.vel_sp[i], self.acc_sp[i] = pos[i], NAN3, NAN3
            self.sp_timed[i] = False
        else:
            self.enter(i, M.HOLD, pos)

    def battery_remaining(self) -> np.ndarray:
        return np.clip(1.0 - self.used_mah / self.capacity_mah, 0.0, 1.0)

    def kill(self, i: int) -> None:
        self.dead[i] = True
        self.armed[i] = False

    # -- control (vectorized, every control tick) --------------------------------------------------
    def control(self, dt: float, pos, vel, rot, omega_body) -> np.ndarray:
        """Motor RPM commands (N, 4) for this control tick."""
        vel_sp, acc_sp = self.vel_sp, self.acc_sp
        if self.shaping is not None:
            shaped = self.shaping.active & (self.mode == M.OFFBOARD) & self.sp_timed
            self.shaping.active = shaped
            if self.shaping.on and shaped.any():
                v_s, a_s = self.shaping.update(dt)
                vel_sp, acc_sp = vel_sp.copy(), acc_sp.copy()
                vel_sp[shaped, :2], acc_sp[shaped, :2] = v_s[shaped], a_s[shaped]
        self.vel_now = vel
        rpm = self.cascade.update(dt, pos, vel, rot, omega_body, self.pos_sp, vel_sp, acc_sp, self.yaw_sp)
        flying_mode = ((self.mode == M.TAKEOFF) | (self.mode == M.OFFBOARD) & ~(self.ardupilot & self.landed)
                       | M.navigated(self.mode) & ~self.landing)
        idle = self.armed & self.landed & ~flying_mode
        off = ~self.armed | self.dead
        rpm[idle] = self.idle_rpm
        rpm[off] = 0.0
        if idle.any() or off.any():
            self.cascade.position.reset(idle | off)
            self.cascade.thrust[idle | off] = 0.0
        thrust_ratio = self.cascade.thrust / self.quad.weight
        self.current_a = np.where(self.armed, 0.1 + self.quad.hover_current * thrust_ratio ** 1.5, 0.0)
        self.used_mah += self.current_a * dt / 3.6
        return rpm
