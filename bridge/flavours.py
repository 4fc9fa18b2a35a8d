"""Autopilot flavours, detected from HEARTBEAT.autopilot: how to enter and recognise each mode.

PX4 (``MAV_AUTOPILOT_PX4``): ``custom_mode = (main << 16) | (sub << 24)``; acceleration
setpoints need OFFBOARD (main 6), which PX4 accepts only while setpoints already stream (> 2 Hz)
and leaves for Hold after ``COM_OF_LOSS_T`` (1 s) without one. Takeoff param7 is AMSL.
ArduPilot (``MAV_AUTOPILOT_ARDUPILOTMEGA``): plain mode numbers; setpoints need GUIDED (4), which
is entered *before* arming and takeoff; takeoff param7 is relative; ``GUID_TIMEOUT`` (3 s)
without a velocity/acceleration target stops the vehicle but keeps GUIDED.
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink import mavutil

mav = mavutil.mavlink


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
            names = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 6: "OFFBOARD"}
            auto = {2: "AUTO.TAKEOFF", 3: "AUTO.LOITER", 4: "AUTO.MISSION", 5: "AUTO.RTL", 6: "AUTO.LAND"}
            return auto.get(sub, "AUTO") if main == 4 else names.get(main, f"MODE{main}")
        names = {0: "STABILIZE", 2: "ALT_HOLD", 4: "GUIDED", 5: "LOITER", 6: "RTL", 9: "LAND",
                 16: "POSHOLD", 17: "BRAKE"}
        return names.get(custom_mode, f"MODE{custom_mode}")


PX4 = Flavour("px4", mav.MAV_AUTOPILOT_PX4, "OFFBOARD", offboard=(6, 0), hold=(4, 3), land_mode=(4, 6),
              guided_before_arm=False, takeoff_amsl=True, setpoint_timeout_s=1.0)
ARDUPILOT = Flavour("ardupilot", mav.MAV_AUTOPILOT_ARDUPILOTMEGA, "GUIDED", offboard=(4, 0), hold=(5, 0),
                    land_mode=(9, 0), guided_before_arm=True, takeoff_amsl=False, setpoint_timeout_s=3.0)
FLAVOURS = {f.autopilot: f for f in (PX4, ARDUPILOT)}


def detect(heartbeat) -> Flavour:
    """The flavour of the vehicle that sent ``heartbeat``; ValueError for one we cannot fly."""
    try:
        return FLAVOURS[heartbeat.autopilot]
    except KeyError:
        raise ValueError(f"autopilot type {heartbeat.autopilot} is neither PX4 ({mav.MAV_AUTOPILOT_PX4}) "
                         f"nor ArduPilot ({mav.MAV_AUTOPILOT_ARDUPILOTMEGA})") from None
