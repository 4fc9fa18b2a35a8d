"""Flight modes: the autopilot's internal modes and how each flavour encodes them on MAVLink.

The MAVLink names and numbers come from pymavlink: PX4's ``(main, sub)`` pairs from
``mavutil.px4_map`` (``custom_mode = (main << 16) | (sub << 24)``), ArduCopter's mode numbers from
``mavutil.mode_mapping_acm``. What stays here is only the simulator's choice of which of those
modes each internal mode flies as, and what it makes of the ones it has no RC or mission for.
"""

from __future__ import annotations

from pymavlink import mavutil

mav = mavutil.mavlink

# Internal modes (what the vehicle does). MISSION, RTL and ORBIT are flown by sitl_sim.navigator.
# POSCTL and ALTCTL fly MANUAL_CONTROL sticks (sitl_sim.manual) in the PX4 flavour.
POSCTL, HOLD, TAKEOFF, LAND, OFFBOARD, MISSION, RTL, ORBIT, ALTCTL = 1, 2, 3, 4, 5, 6, 7, 8, 9
NAMES = {POSCTL: "POSCTL", HOLD: "HOLD", TAKEOFF: "TAKEOFF", LAND: "LAND", OFFBOARD: "OFFBOARD",
         MISSION: "MISSION", RTL: "RTL", ORBIT: "ORBIT", ALTCTL: "ALTCTL"}
NAVIGATED = (MISSION, RTL, ORBIT)


def navigated(mode):
    """Bool array: which drones fly a mode of ``sitl_sim.navigator`` (cheaper than np.isin)."""
    return (mode == MISSION) | (mode == RTL) | (mode == ORBIT)


_ACM_NUMBER = {name: number for number, name in mavutil.mode_mapping_acm.items()}


def px4_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


class PX4Modes:
    autopilot = mav.MAV_AUTOPILOT_PX4
    name = "px4"
    # pymavlink's PX4 name for each internal mode (POSCTL and ALTCTL fly MANUAL_CONTROL sticks).
    _flies_as = {POSCTL: "POSCTL", HOLD: "LOITER", TAKEOFF: "TAKEOFF", LAND: "LAND", OFFBOARD: "OFFBOARD",
                 MISSION: "MISSION", RTL: "RTL", ALTCTL: "ALTCTL"}
    _decode = {name: mode for mode, name in _flies_as.items()}
    _by_main_sub = {(main, sub): name for name, (_, main, sub) in mavutil.px4_map.items()}
    _encode = {mode: px4_mode(*mavutil.px4_map[name][1:]) for mode, name in _flies_as.items()}
    # PX4's own labels: AUTO sub-modes as AUTO.<sub> (AUTO.LOITER is what QGC calls Hold).
    labels = {mode: ("AUTO." if mavutil.px4_map[name][1] == mavutil.PX4_CUSTOM_MAIN_MODE_AUTO else "") + name
              for mode, name in _flies_as.items()}
    # Orbit (MAV_CMD_DO_ORBIT only): PX4's POSCTL main mode with its ORBIT sub-mode (px4_custom_mode.h),
    # which pymavlink does not name; entered by a mode switch it reads as POSCTL.
    _encode[ORBIT] = px4_mode(mavutil.PX4_CUSTOM_MAIN_MODE_POSCTL, 1)
    labels[ORBIT] = "ORBIT"

    def encode(self, mode: int, custom: int | None = None) -> int:
        return self._encode[mode]

    def decode(self, custom_mode: int):
        """Internal mode for a PX4 custom_mode, or None if this simulator does not fly it."""
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        if main != mavutil.PX4_CUSTOM_MAIN_MODE_AUTO:
            sub = 0                        # only AUTO has sub-modes
        elif sub == 0:
            return HOLD                    # bare AUTO (DO_SET_MODE main 4, no sub), which pymavlink does not name
        return self._decode.get(self._by_main_sub.get((main, sub)))

    def from_command(self, base: float, main: float, sub: float):
        """DO_SET_MODE (param1 base_mode, param2 main, param3 sub) → custom_mode."""
        return px4_mode(int(main), int(sub) if sub == sub else 0)


class ArduCopterModes:
    autopilot = mav.MAV_AUTOPILOT_ARDUPILOTMEGA
    name = "ardupilot"
    # ArduCopter's name for each internal mode (also its label), and the other modes it accepts.
    # ORBIT is PX4's (DO_ORBIT is unsupported in this flavour); it only needs a label and a number.
    labels = {POSCTL: "STABILIZE", HOLD: "LOITER", TAKEOFF: "GUIDED", LAND: "LAND", OFFBOARD: "GUIDED",
              MISSION: "AUTO", RTL: "RTL", ORBIT: "CIRCLE", ALTCTL: "ALT_HOLD"}
    _encode = {mode: _ACM_NUMBER[name] for mode, name in labels.items()}
    _decode = {_ACM_NUMBER[name]: mode for name, mode in {
        "STABILIZE": POSCTL, "ALT_HOLD": POSCTL, "GUIDED": OFFBOARD, "LOITER": HOLD, "LAND": LAND,
        "POSHOLD": HOLD, "BRAKE": HOLD, "AUTO": MISSION, "RTL": RTL}.items()}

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
