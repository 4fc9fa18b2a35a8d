"""Arm, take off, hold, land and wait for auto-disarm — with pymavlink, against PX4 SITL or sitl_sim.

    python -m sitl_sim --drones 1 &
    python examples/takeoff_land_pymavlink.py --connect udpin:0.0.0.0:14540
"""

import argparse
import math
import time

from pymavlink import mavutil


def command(m, cmd, *params) -> int:
    """COMMAND_LONG and its COMMAND_ACK result (unused params NaN, as MAVSDK sends to PX4)."""
    p = list(params) + [math.nan] * (7 - len(params))
    m.mav.command_long_send(m.target_system, m.target_component, cmd, 0, *p)
    while True:
        ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
        if ack is None:
            raise SystemExit(f"no COMMAND_ACK for command {cmd}")
        if ack.command == cmd:
            return ack.result


def wait(m, what: str, check, timeout: float = 60.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        msg = m.recv_match(blocking=True, timeout=1)
        if msg is not None and check(msg):
            return msg
    raise SystemExit(f"timed out waiting for {what}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--connect", default="udpin:0.0.0.0:14540", help="pymavlink connection string")
    parser.add_argument("--hold", type=float, default=2.0, help="wall seconds to hold before landing")
    args = parser.parse_args()

    m = mavutil.mavlink_connection(args.connect, source_system=255)
    m.wait_heartbeat(timeout=10)
    print(f"heartbeat from system {m.target_system}, mode {m.flightmode}")

    ok = mavutil.mavlink.MAV_RESULT_ACCEPTED
    assert command(m, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ok, "arming refused"
    assert command(m, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF) == ok, "takeoff refused"  # MIS_TAKEOFF_ALT
    pos = wait(m, "takeoff altitude", lambda x: x.get_type() == "LOCAL_POSITION_NED" and x.z < -2.3)
    print(f"took off: {-pos.z:.2f} m above home")
    time.sleep(args.hold)

    assert command(m, mavutil.mavlink.MAV_CMD_NAV_LAND) == ok, "land refused"
    wait(m, "landing", lambda x: x.get_type() == "EXTENDED_SYS_STATE"
         and x.landed_state == mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND)
    wait(m, "auto-disarm", lambda x: x.get_type() == "HEARTBEAT" and x.get_srcComponent() == 1
         and not x.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    print("landed and disarmed")


if __name__ == "__main__":
    main()
