"""The navigator: what a drone flies in MISSION, RTL and ORBIT, as position setpoints for the cascade.

Mission (PX4 AUTO.MISSION, ArduCopter AUTO): NAV_TAKEOFF climbs where the drone is (then flies to
the item's position if it has one); NAV_WAYPOINT, NAV_LOITER_TIME and NAV_LOITER_UNLIM fly to the
position, count as reached within the acceptance radius (param2, else ``NAV_ACC_RAD`` /
``WPNAV_RADIUS``) and ``NAV_MC_ALT_RAD`` vertically, then hold param1 seconds (LOITER_UNLIM: for
ever); a position item started on the ground takes off first, to at least ``MIS_TAKEOFF_ALT`` (PX4
inserts that takeoff; ArduCopter would want a NAV_TAKEOFF); NAV_LAND flies to its position, if it
has one, and lands; NAV_RETURN_TO_LAUNCH switches to RTL; DO_CHANGE_SPEED sets the horizontal
speed; camera and gimbal items are accepted and passed (no payload here). Every item sends
MISSION_ITEM_REACHED when done, as PX4 does. The heading turns towards the next position (PX4
``MPC_YAW_MODE`` 0, ArduCopter ``WP_YAW_BEHAVIOR`` 2) unless the item gives one (param4).
After the last item the drone hovers where it is (or stays landed), still in the mission mode.

Return (RTL): to the closest of home and the rally points, climbing first to the return altitude
(:func:`return_altitude`, never below the current one), then hovering ``RTL_LAND_DELAY`` s
(ArduCopter ``RTL_LOIT_TIME`` ms) above it and landing. Started on the ground it stays there.

Orbit (PX4 DO_ORBIT): a circle of radius |param1| (positive clockwise seen from above) at
param2 m/s (default 1) round a centre, facing the centre (param3 yaw behaviour 0), the tangent (3)
or holding the heading (else), for param4 radians (0 = for ever), then Hold.

Positions here are world ENU metres (the MAVLink layer converts the items, ``sitl_sim.mission``).
Per-drone Python runs only for drones in one of these modes, at the supervision rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from . import modes as M

NAN3 = (np.nan, np.nan, np.nan)
POSITIONS = {mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_LOITER_TIME, mavlink.MAV_CMD_NAV_LOITER_UNLIM}
PASSED = {mavlink.MAV_CMD_DO_MOUNT_CONTROL, mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
          mavlink.MAV_CMD_IMAGE_START_CAPTURE, mavlink.MAV_CMD_IMAGE_STOP_CAPTURE,
          mavlink.MAV_CMD_VIDEO_START_CAPTURE, mavlink.MAV_CMD_VIDEO_STOP_CAPTURE,
          mavlink.MAV_CMD_DO_SET_CAM_TRIGG_DIST, mavlink.MAV_CMD_SET_CAMERA_MODE,
          mavlink.MAV_CMD_SET_CAMERA_ZOOM, mavlink.MAV_CMD_SET_CAMERA_FOCUS,
          mavlink.MAV_CMD_DO_SET_ROI_LOCATION, mavlink.MAV_CMD_DO_SET_ROI_NONE}
MISSION_COMMANDS = POSITIONS | PASSED | {mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_LAND,
                                         mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink.MAV_CMD_DO_CHANGE_SPEED}
ORBIT_SPEED = 1.0          # m/s when DO_ORBIT gives none (PX4's orbit default)


@dataclass(frozen=True)
class NavItem:
    """One mission item to fly: its sequence number, command, param1..4, position (world ENU
    metres) and heading (ENU yaw, rad), NaN where the item leaves them to the vehicle."""

    seq: int
    command: int
    params: tuple
    target: tuple = NAN3
    yaw: float = np.nan


@dataclass
class _Mission:
    items: list = field(default_factory=list)
    first: int = 0             # ArduCopter's item 0 is home, not flown
    current: int = 0
    phase: str = "start"
    lift_z: float = np.nan     # the altitude a takeoff climbs to
    until: float = 0.0         # the end of a hold
    started: bool = False
    finished: bool = False
    speed: float = np.inf


@dataclass
class _Return:
    phase: str
    dest: np.ndarray
    z: float
    until: float = 0.0


@dataclass
class _Orbit:
    centre: tuple
    z: float
    radius: float
    speed: float
    yaw_mode: int
    limit: float
    swept: float = 0.0
    angle: float = np.nan
    heading: float = 0.0


def return_altitude(params: dict, ardupilot: bool, distance: float) -> float:
    """Metres above the destination to return at, from a horizontal ``distance`` to it, before
    the "never descend" rule.

    PX4 (``RTL::calculate_return_alt_from_cone_half_angle``): ``RTL_RETURN_ALT``; within
    ``NAV_ACC_RAD`` of the destination 2 × distance; within ``RTL_MIN_DIST`` at most
    distance / tan(``RTL_CONE_ANG``) and at least 2 × ``NAV_ACC_RAD``. ArduCopter
    (``ModeRTL::compute_return_target``): ``RTL_ALT``, at most ``RTL_CONE_SLOPE`` × distance but at
    least 2.5 m when the slope is 0.5 or more, plus ``RTL_CLIMB_MIN`` over the current altitude
    (added by the caller through the second rule)."""
    if ardupilot:
        alt = params["RTL_ALT"] / 100.0
        if params["RTL_CONE_SLOPE"] >= 0.5:
            alt = min(alt, max(distance * params["RTL_CONE_SLOPE"], 2.5))
        return alt
    alt, acc = params["RTL_RETURN_ALT"], params["NAV_ACC_RAD"]
    if distance <= acc:
        alt = 2.0 * distance
    else:
        cone = params["RTL_CONE_ANG"]
        if 0 < cone and distance <= params["RTL_MIN_DIST"]:
            alt = min(alt, distance / math.tan(math.radians(min(max(cone, 1.0), 89.0))))
        alt = max(alt, 2.0 * acc)
    return alt


def land_delay(params: dict, ardupilot: bool) -> float:
    """Seconds a return hovers above its destination before landing (inf: it never lands)."""
    if ardupilot:
        return params["RTL_LOIT_TIME"] / 1000.0
    delay = params["RTL_LAND_DELAY"]
    return np.inf if delay < 0 else delay


class Navigator:
    """Mission, return and orbit state of every drone of the autopilot ``ap``."""

    def __init__(self, ap):
        self.ap = ap
        n = ap.n
        self.missions = [_Mission() for _ in range(n)]
        self.returns: list[_Return | None] = [None] * n
        self.orbits: list[_Orbit | None] = [None] * n
        self.rally = [np.zeros((0, 3)) for _ in range(n)]
        self.reached: list[tuple[int, int]] = []   # (drone, seq) for MISSION_ITEM_REACHED
        self.changed: set[int] = set()            # drones whose current item changed (MISSION_CURRENT)

    # -- plans and mission state (from the MAVLink layer) ------------------------------------------
    def load(self, i: int, items: list, pos: np.ndarray) -> None:
        """A new mission (NavItems in sequence order); a running mission restarts on it."""
        first = 1 if self.ap.ardupilot else 0      # ArduCopter's item 0 is home
        self.missions[i] = _Mission(items=list(items), first=first, current=first)
        self.changed.add(i)
        if self.ap.mode[i] == M.MISSION:
            if self.has_mission(i):
                self.ap.enter(i, M.MISSION, pos)
            else:
                self.ap.enter(i, M.HOLD, pos)

    def set_current(self, i: int, seq: int, pos: np.ndarray) -> bool:
        m = self.missions[i]
        if not m.first <= seq < len(m.items):
            return False
        m.current, m.phase, m.finished = seq, "start", False
        self.changed.add(i)
        return True

    def state(self, i: int) -> tuple[int, int, int, int]:
        """MISSION_CURRENT's (seq, total, mission_state, mission_mode)."""
        m = self.missions[i]
        in_mode = self.ap.mode[i] == M.MISSION
        if len(m.items) <= m.first:
            return 0, 0xFFFF, mavlink.MISSION_STATE_NO_MISSION, int(in_mode)
        if m.finished:
            st = mavlink.MISSION_STATE_COMPLETE
        elif not m.started:
            st = mavlink.MISSION_STATE_NOT_STARTED
        else:
            st = mavlink.MISSION_STATE_ACTIVE if in_mode else mavlink.MISSION_STATE_PAUSED
        return min(m.current, len(m.items) - 1), len(m.items) - m.first, st, 1 if in_mode else 2

    def has_mission(self, i: int) -> bool:
        return len(self.missions[i].items) > self.missions[i].first

    # -- entering the modes (from Autopilot.enter, after the common reset) -------------------------
    def enter(self, i: int, mode: int, pos: np.ndarray) -> None:
        ap = self.ap
        ap.pos_sp[i] = pos[i]
        if mode == M.MISSION:
            m = self.missions[i]
            if m.finished:
                m.current, m.finished = m.first, False
                self.changed.add(i)
            m.phase, m.started = "start", True
            ap.cascade.position.speed_xy[i] = m.speed
        elif mode == M.RTL:
            self._plan_return(i, pos)

    def on_arm(self, i: int) -> None:
        if self.ap.mode[i] == M.MISSION and not self.missions[i].finished:
            self.missions[i].phase = "start"
            self.ap.landing[i] = False

    def on_landed(self, i: int, pos: np.ndarray) -> None:
        ap = self.ap
        if ap.mode[i] == M.MISSION:
            m = self.missions[i]
            if m.phase == "descend":
                self._next(i, pos)
        elif ap.mode[i] == M.RTL and self.returns[i] is not None:
            self.returns[i].phase = "landed"

    def orbit(self, i: int, pos: np.ndarray, centre, z: float, radius: float, speed: float, yaw_mode: int,
              radians: float) -> None:
        """Start (or change) an orbit; NaN centre / z / speed keep the current one (or the drone's)."""
        old = self.orbits[i] if self.ap.mode[i] == M.ORBIT else None
        cx, cy = centre
        if not (np.isfinite(cx) and np.isfinite(cy)):
            cx, cy = old.centre if old else (pos[i, 0], pos[i, 1])
        if not np.isfinite(z):
            z = old.z if old else pos[i, 2]
        if not np.isfinite(speed) or speed <= 0:
            speed = old.speed if old else ORBIT_SPEED
        limit = np.inf if not np.isfinite(radians) or radians <= 0 else radians
        heading = float(self.ap.yaw_sp[i])
        self.ap.enter(i, M.ORBIT, pos)
        self.orbits[i] = _Orbit((cx, cy), z, radius, speed, int(yaw_mode) if np.isfinite(yaw_mode) else 0,
                                limit, heading=heading)

    # -- flying (every supervision tick) -----------------------------------------------------------
    def update(self, t: float, pos: np.ndarray) -> None:
        ap = self.ap
        for i in np.nonzero(M.navigated(ap.mode) & ap.armed & ~ap.dead)[0]:
            if ap.mode[i] == M.MISSION:
                self._fly_mission(i, t, pos)
            elif ap.mode[i] == M.RTL:
                self._fly_return(i, t, pos)
            else:
                self._fly_orbit(i, pos)

    def _acceptance(self, item: NavItem) -> float:
        if item.params[1] > 0:
            return float(item.params[1])
        prm = self.ap.params
        return prm["WPNAV_RADIUS"] / 100.0 if self.ap.ardupilot else prm["NAV_ACC_RAD"]

    def _goto(self, i: int, target, pos: np.ndarray, yaw=np.nan) -> float:
        """Position setpoint ``target`` (NaN components: stay); heading towards it unless ``yaw``.
        Returns the horizontal distance to it."""
        ap = self.ap
        sp = np.where(np.isfinite(target), target, pos[i])
        ap.pos_sp[i], ap.vel_sp[i], ap.acc_sp[i] = sp, NAN3, NAN3
        dx, dy = sp[0] - pos[i, 0], sp[1] - pos[i, 1]
        d = math.hypot(dx, dy)
        if np.isfinite(yaw):
            ap.yaw_sp[i] = yaw
        elif d > 1.0:
            ap.yaw_sp[i] = math.atan2(dy, dx)
        return d

    def _descend(self, i: int, xy) -> None:
        ap = self.ap
        ap.landing[i] = True
        ap.pos_sp[i] = (xy[0], xy[1], np.nan)
        ap.vel_sp[i] = (np.nan, np.nan, -ap.land_speed())

    def _next(self, i: int, pos: np.ndarray, report: bool = True) -> None:
        """The current item is done: MISSION_ITEM_REACHED (unless sent already), then the next."""
        m = self.missions[i]
        if report:
            self.reached.append((i, m.items[m.current].seq))
        if m.current + 1 < len(m.items):
            m.current += 1
            m.phase = "start"
        else:
            m.finished = True
            landed = bool(self.ap.landed[i])
            self.ap.events.append((i, "Mission finished, " + ("landed" if landed else "hovering"),
                                   mavlink.MAV_SEVERITY_INFO))
            if not landed:
                self._goto(i, pos[i], pos)
        self.changed.add(i)

    def _fly_mission(self, i: int, t: float, pos: np.ndarray) -> None:
        ap, m = self.ap, self.missions[i]
        for _ in range(len(m.items) + 1):          # items that need no flying pass in one tick
            if m.finished or m.current >= len(m.items):
                return
            item = m.items[m.current]
            c, target = item.command, np.array(item.target, float)
            if c in PASSED:
                self._next(i, pos)
            elif c == mavlink.MAV_CMD_DO_CHANGE_SPEED:
                if np.isfinite(item.params[1]) and item.params[1] > 0:
                    m.speed = float(item.params[1])
                    ap.cascade.position.speed_xy[i] = m.speed
                self._next(i, pos)
            elif c == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                self._next(i, pos)
                ap.enter(i, M.RTL, pos)
                return
            elif c == mavlink.MAV_CMD_NAV_LAND:
                if m.phase == "start":
                    m.phase = "approach" if np.isfinite(target[:2]).all() else "descend"
                if m.phase == "approach":
                    if self._goto(i, (target[0], target[1], np.nan), pos) > self._acceptance(item):
                        return
                    m.phase = "descend"
                if ap.landed[i] and ap.landing[i]:   # touched down (on_landed when it happened in flight)
                    self._next(i, pos)
                    continue
                self._descend(i, target[:2] if np.isfinite(target[:2]).all() else pos[i, :2])
                return
            else:                                  # takeoff or a position item
                if self._fly_position(i, t, pos, m, item, target):
                    return

    def _fly_position(self, i, t, pos, m: _Mission, item: NavItem, target) -> bool:
        """NAV_TAKEOFF / WAYPOINT / LOITER_*: True while it is still being flown."""
        ap, prm = self.ap, self.ap.params
        takeoff = item.command == mavlink.MAV_CMD_NAV_TAKEOFF
        home_z = ap.homes[i, 2]
        if m.phase == "start":
            ap.landing[i] = False
            lift = takeoff or ap.landed[i]
            m.phase = "lift" if lift else "go"
            if lift:
                floor = home_z + (prm["PILOT_TKOFF_ALT"] / 100.0 if ap.ardupilot else prm["MIS_TAKEOFF_ALT"])
                z = target[2] if np.isfinite(target[2]) else floor
                m.lift_z = z if takeoff else max(z, floor)
        if m.phase == "lift":
            self._goto(i, (pos[i, 0], pos[i, 1], m.lift_z), pos, yaw=ap.yaw_sp[i])
            if pos[i, 2] < m.lift_z - 0.1:
                return True
            if takeoff and not np.isfinite(target[:2]).all():
                self._next(i, pos)
                return False
            m.phase = "go"
        if m.phase == "go":
            d = self._goto(i, target, pos, yaw=item.yaw)
            dz = abs(target[2] - pos[i, 2]) if np.isfinite(target[2]) else 0.0
            if d > self._acceptance(item) or dz > prm["NAV_MC_ALT_RAD"]:
                return True
            self.reached.append((i, item.seq))
            hold = 0.0 if takeoff else float(item.params[0]) if np.isfinite(item.params[0]) else 0.0
            m.phase, m.until = "hold", t + (np.inf if item.command == mavlink.MAV_CMD_NAV_LOITER_UNLIM else hold)
        if t < m.until:
            return True
        self._next(i, pos, report=False)
        return False

    def _plan_return(self, i: int, pos: np.ndarray) -> None:
        ap = self.ap
        if ap.landed[i]:
            self.returns[i] = _Return("landed", pos[i].copy(), pos[i, 2])
            ap.landing[i] = True
            return
        spots = np.concatenate([ap.homes[i:i + 1], self.rally[i]])
        dist = np.hypot(spots[:, 0] - pos[i, 0], spots[:, 1] - pos[i, 1])
        k = int(np.argmin(dist))
        dest = spots[k].copy()
        dest[2] = ap.homes[i, 2]                    # the ground is flat: land at ground level
        alt = return_altitude(ap.params, ap.ardupilot, float(dist[k]))
        climb_min = ap.params["RTL_CLIMB_MIN"] / 100.0 if ap.ardupilot else 0.0
        z = max(dest[2] + alt, pos[i, 2] + climb_min)
        self.returns[i] = _Return("climb", dest, z)
        where = "home" if k == 0 else f"rally point {k - 1}"
        ap.events.append((i, f"RTL: return to {where} at {z - dest[2]:.1f} m", mavlink.MAV_SEVERITY_INFO))

    def _fly_return(self, i: int, t: float, pos: np.ndarray) -> None:
        r, ap = self.returns[i], self.ap
        if r is None or r.phase == "landed":
            return
        if r.phase == "climb":
            self._goto(i, (pos[i, 0], pos[i, 1], r.z), pos, yaw=ap.yaw_sp[i])
            if pos[i, 2] < r.z - 0.1:
                return
            r.phase = "return"
        if r.phase == "return":
            if self._goto(i, (r.dest[0], r.dest[1], r.z), pos) > 0.1:
                return
            r.phase, r.until = "hover", t + land_delay(ap.params, ap.ardupilot)
        if r.phase == "hover":
            if t < r.until:
                return
            r.phase = "land"
        self._descend(i, r.dest[:2])

    def _fly_orbit(self, i: int, pos: np.ndarray) -> None:
        o, ap = self.orbits[i], self.ap
        if o is None:
            return
        cx, cy = o.centre
        rx, ry = pos[i, 0] - cx, pos[i, 1] - cy
        angle = math.atan2(ry, rx)
        if np.isfinite(o.angle):
            o.swept += abs((angle - o.angle + math.pi) % (2 * math.pi) - math.pi)
        o.angle = angle
        if o.swept >= o.limit:
            ap.enter(i, M.HOLD, pos)
            return
        r = abs(o.radius)
        turn = -1.0 if o.radius > 0 else 1.0        # clockwise from above is negative about ENU z
        ux, uy = math.cos(angle), math.sin(angle)
        ap.pos_sp[i] = (cx + r * ux, cy + r * uy, o.z)
        ap.vel_sp[i] = (-turn * uy * o.speed, turn * ux * o.speed, np.nan)
        ap.acc_sp[i] = (-ux * o.speed ** 2 / r, -uy * o.speed ** 2 / r, np.nan) if r > 0 else NAN3
        if o.yaw_mode == mavlink.ORBIT_YAW_BEHAVIOUR_HOLD_FRONT_TO_CIRCLE_CENTER:
            ap.yaw_sp[i] = math.atan2(-uy, -ux)
        elif o.yaw_mode == mavlink.ORBIT_YAW_BEHAVIOUR_HOLD_FRONT_TANGENT_TO_CIRCLE:
            ap.yaw_sp[i] = math.atan2(turn * ux, -turn * uy)
        else:
            ap.yaw_sp[i] = o.heading
