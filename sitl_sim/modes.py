"""Flight modes: the autopilot's internal modes and how each flavour encodes them on MAVLink.

PX4: ``custom_mode = (main_mode << 16) | (sub_mode << 24)`` (MANUAL 1, ALTCTL 2, POSCTL 3,
AUTO 4, OFFBOARD 6; AUTO sub-modes TAKEOFF 2, LOITER 3, LAND 6). ArduCopter: plain mode numbers
(STABILIZE 0, ALT_HOLD 2, GUIDED 4, LOITER 5, LAND 9, POSHOLD 16, BRAKE 17).
"""

from __future__ import annotations

from pymavlink import mavutil

mav = mavutil.mavlink

# Internal modes (what the vehicle does).
POSCTL, HOLD, TAKEOFF, LAND, OFFBOARD = 1, 2, 3, 4, 5
NAMES = {POSCTL: "POSCTL", HOLD: "HOLD", TAKEOFF: "TAKEOFF", LAND: "LAND", OFFBOARD: "OFFBOARD"}


def px4_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


class PX4Modes:
    autopilot = mav.MAV_AUTOPILOT_PX4
    name = "px4"
    _encode = {
        POSCTL: px4_mode(3),
        HOLD: px4_mode(4, 3),
        TAKEOFF: px4_mode(4, 2),
        LAND: px4_mode(4, 6),
        OFFBOARD: px4_mode(6),
    }
    labels = {POSCTL: "POSCTL", HOLD: "AUTO.LOITER", TAKEOFF: "AUTO.TAKEOFF", LAND: "AUTO.LAND",
              OFFBOARD: "OFFBOARD"}

    def encode(self, mode: int, custom: int | None = None) -> int:
        return self._encode[mode]

    def decode(self, custom_mode: int):
        """Internal mode for a PX4 custom_mode, or None if this simulator does not fly it."""
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        if main in (2, 3):                 # ALTCTL, POSCTL: no RC here, so they hold position
            return POSCTL
        if main == 6:
            return OFFBOARD
        if main == 4:
            return {2: TAKEOFF, 3: HOLD, 6: LAND, 0: HOLD}.get(sub)
        return None

    def from_command(self, base: float, main: float, sub: float):
        """DO_SET_MODE (param1 base_mode, param2 main, param3 sub) → custom_mode."""
        return px4_mode(int(main), int(sub) if sub == sub else 0)


class ArduCopterModes:
    autopilot = mav.MAV_AUTOPILOT_ARDUPILOTMEGA
    name = "ardupilot"
    STABILIZE, ALT_HOLD, GUIDED, LOITER, LAND_MODE, POSHOLD, BRAKE = 0, 2, 4, 5, 9, 16, 17
    _decode = {0: POSCTL, 2: POSCTL, 4: OFFBOARD, 5: HOLD, 9: LAND, 16: HOLD, 17: HOLD}
    _encode = {POSCTL: 0, HOLD: 5, TAKEOFF: 4, LAND: 9, OFFBOARD: 4}
    labels = {POSCTL: "STABILIZE", HOLD: "LOITER", TAKEOFF: "GUIDED", LAND: "LAND", OFFBOARD: "GUIDED"}

    def encode(self, mode: int, custom: int | None = None) -> int:
        # Keep the number the client asked for (BRAKE, POSHOLD) while it means the same mode.
        if custom is not None and self._decode.get(custom) == mode:
            return custom
        return self._encode[mode]

    def decode(self, custom_mode: int):
        return self._decode.get(int(custom_mode))

    def from_command(self, base: float, main: float, sub: float):
        return int(main)


def flavour(name: str):
    if name == "px4":
        return PX4Modes()
    if name == "ardupilot":
        return ArduCopterModes()
    raise ValueError(f"unknown autopilot flavour {name!r}: use 'px4' or 'ardupilot'")
