"""Autopilot flavours, detected from HEARTBEAT.autopilot: how to enter and recognise each mode.

PX4 (``MAV_AUTOPILOT_PX4``): ``custom_mode = (main << 16) | (sub << 24)``; acceleration
setpoints need OFFBOARD (main 6), which PX4 accepts only while setpoints already stream (> 2 Hz)
and leaves for Hold after ``COM_OF_LOSS_T`` (1 s) without one. Takeoff param7 is AMSL.
ArduPilot (``MAV_AUTOPILOT_ARDUPILOTMEGA``): plain mode numbers; setpoints need GUIDED (4), which
is entered *before* arming and takeoff; takeoff param7 is relative; ``GUID_TIMEOUT`` (3 s)
without a velocity/acceleration target stops the vehicle but keeps GUIDED.

Mode names and numbers are pymavlink's (``mavutil.px4_map``, ``mavutil.mode_mapping_acm``).
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink import mavutil

mav = mavutil.mavlink
_PX4_NAME = {(main, sub): name for name, (_, main, sub) in mavutil.px4_map.items()}
_ACM_NUMBER = {name: number for number, name in mavutil.mode_mapping_acm.items()}


def _px4(name: str) -> tuple:
    """DO_SET_MODE (main, sub) of a PX4 mode by pymavlink's name."""
    return mavutil.px4_map[name][1:]


def _acm(name: str) -> tuple:
    """DO_SET_MODE (mode number, 0) of an ArduCopter mode by pymavlink's name."""
    return _ACM_NUMBER[name], 0


def px4_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


@dataclass(frozen=True)
class Flavour:
    name: str
    autopilot: int
    offboard_label: str
    #: DO_SET_MODE (param2, param3) per action
    offboard: tuple
    hold: tuple
    land_mode: tuple
    guided_before_arm: bool      #: ArduPilot: GUIDED first, then arm and take off
    takeoff_amsl: bool           #: PX4: NAV_TAKEOFF param7 is AMSL; ArduPilot: relative
    setpoint_timeout_s: float    #: vehicle seconds without a setpoint before the failsafe
    #: PX4: the acceleration of a velocity setpoint is a feed-forward held as sent; ArduCopter
    #: integrates it into its velocity target, so it gets velocity only (``send_velocity``)
    velocity_feedforward: bool
    #: what ``--setpoint auto`` sends: ArduCopter shapes acceleration targets through its jerk limit
    #: (``PSC_JERK_XY``) and formed only on velocity setpoints; PX4 follows accelerations at once
    #: (docs/autopilots.md, docs/safety.md)
    auto_setpoint: str

    def custom_mode(self, pair: tuple) -> int:
        main, sub = pair
        return px4_mode(main, sub) if self.name == "px4" else main

    def is_offboard(self, custom_mode: int) -> bool:
        if self.name == "px4":
            return (custom_mode >> 16) & 0xFF == self.offboard[0]
        return custom_mode == self.offboard[0]

    def mode_name(self, custom_mode: int) -> str:
        if self.name == "px4":
            main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
            if main == mavutil.PX4_CUSTOM_MAIN_MODE_AUTO:    # PX4's labels: AUTO.LOITER, AUTO.LAND, …
                return "AUTO." + _PX4_NAME[main, sub] if (main, sub) in _PX4_NAME else "AUTO"
            return _PX4_NAME.get((main, 0), f"MODE{main}")   # only AUTO has sub-modes
        return mavutil.mode_mapping_acm.get(custom_mode, f"MODE{custom_mode}")


PX4 = Flavour("px4", mav.MAV_AUTOPILOT_PX4, "OFFBOARD", offboard=_px4("OFFBOARD"), hold=_px4("LOITER"),
              land_mode=_px4("LAND"), guided_before_arm=False, takeoff_amsl=True, setpoint_timeout_s=1.0,
              velocity_feedforward=True, auto_setpoint="accel")
ARDUPILOT = Flavour("ardupilot", mav.MAV_AUTOPILOT_ARDUPILOTMEGA, "GUIDED", offboard=_acm("GUIDED"),
                    hold=_acm("LOITER"), land_mode=_acm("LAND"), guided_before_arm=True, takeoff_amsl=False,
                    setpoint_timeout_s=3.0, velocity_feedforward=False,
                    auto_setpoint="velocity")
FLAVOURS = {f.autopilot: f for f in (PX4, ARDUPILOT)}


def detect(heartbeat) -> Flavour:
    """The flavour of the vehicle that sent ``heartbeat``; ValueError for one we cannot fly."""
    try:
        return FLAVOURS[heartbeat.autopilot]
    except KeyError:
        raise ValueError(f"autopilot type {heartbeat.autopilot} is neither PX4 ({mav.MAV_AUTOPILOT_PX4}) "
                         f"nor ArduPilot ({mav.MAV_AUTOPILOT_ARDUPILOTMEGA})") from None
