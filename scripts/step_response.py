"""How one vehicle follows the bridge's horizontal setpoints: acceleration doublets and velocity
steps along north, fitted to a first-order lag with dead time (gain K, delay d, time constant tau).

Works against anything that speaks MAVLink as PX4 or ArduCopter do: our simulator (either flavour)
or a real autopilot's SITL. It uses pymavlink only and sends what the bridge sends
(SET_POSITION_TARGET_LOCAL_NED; x/y acceleration, or x/y velocity, with the altitude held), at the
bridge's 10 Hz, stamped with the vehicle's own clock. Vehicle time is read from
LOCAL_POSITION_NED, so the numbers do not depend on the machine's load.

    python scripts/step_response.py tcp:127.0.0.1:5760 --json out.json      # real ArduCopter SITL
    python -m sitl_sim --autopilot ardupilot --tcp 5860 &                    # ours, same conventions
    python scripts/step_response.py tcp:127.0.0.1:5860 --json ours.json

The fit: the achieved acceleration (velocity differentiated with a Savitzky-Golay filter) against
the commanded one; for velocity steps, the velocity against the command. For every delay d on a
20 ms grid and tau on a grid, K is the least-squares gain; the (d, tau) with the smallest residual
wins; acceleration fits also try a jerk (rate) limit, as ArduCopter shapes its targets with
``PSC_JERK_XY``. ``rms`` is that residual, ``peak`` the largest achieved value against the command's.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np
from pymavlink import mavutil
from scipy.signal import savgol_filter

M = mavutil.mavlink
ACCEL_ONLY_XY = 3135                                # x/y/z acceleration used
PX4_ACCEL_XY_POS_Z = 3387                           # x/y acceleration, z position
VELOCITY_ONLY = 3527                                # x/y/z velocity used
PERIOD = 0.1                                        # the bridge's control period (s)


class Vehicle:
    """One MAVLink vehicle, driven synchronously with pymavlink."""

    def __init__(self, url: str, altitude: float):
        self.conn = mavutil.mavlink_connection(url, source_system=250, source_component=191, retries=30)
        hb = self.conn.wait_heartbeat(timeout=30)
        if hb is None:
            sys.exit(f"step_response: no HEARTBEAT from {url} within 30 s")
        self.ardupilot = hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
        self.sys, self.comp = self.conn.target_system, self.conn.target_component
        self.altitude = altitude
        self.samples: list[tuple[float, float, float, float]] = []   # t, north, v_north, down
        self.t = 0.0
        self.command = 0.0
        self.log: list[tuple[float, float]] = []                    # t, command (when it took effect)
        for msg_id, hz in ((M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50), (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10),
                           (M.MAVLINK_MSG_ID_HEARTBEAT, 1)):
            self.conn.mav.command_long_send(self.sys, self.comp, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                            msg_id, int(1e6 / hz), 0, 0, 0, 0, 0)

    def pump(self, seconds: float | None = None, until=None, timeout: float = 60.0, must: bool = True) -> None:
        """Read messages for ``seconds`` of vehicle time, or until ``until(msg)``, answering the
        position stream with setpoints; past the wall ``timeout`` exit (``must``) or return."""
        end = None if seconds is None else self.t + seconds
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = self.conn.recv_match(blocking=True, timeout=0.5)
            if msg is None:
                continue
            if msg.get_type() == "LOCAL_POSITION_NED":
                self.t = msg.time_boot_ms / 1000.0
                self.samples.append((self.t, msg.x, msg.vx, msg.z))
                self._maybe_send()
            if (end is not None and self.t >= end) or (until is not None and until(msg)):
                return
        if must:
            sys.exit("step_response: the vehicle stopped answering")

    # -- setpoints at the bridge's rate, stamped with the vehicle's clock ---------------------------
    kind = "accel"
    _next = 0.0

    def _maybe_send(self) -> None:
        if self.t < self._next or not self.streaming:
            return
        self._next = self.t + PERIOD
        self.log.append((self.t, self.command))
        down = self.samples[-1][3]
        vz = 0.0
        if len(self.samples) > 1:
            (t0, _, _, z0), (t1, _, _, z1) = self.samples[-2:]
            vz = (z1 - z0) / max(t1 - t0, 1e-3)
        if self.kind == "accel":
            if self.ardupilot:   # acceleration only: z from the bridge's altitude PD (NED: down)
                az = float(np.clip(1.5 * (-self.altitude - down) - 1.5 * vz, -2, 2))
                self._send(ACCEL_ONLY_XY, acc=(self.command, 0.0, az))
            else:
                self._send(PX4_ACCEL_XY_POS_Z, z=-self.altitude, acc=(self.command, 0.0, 0.0))
        else:
            vzc = float(np.clip(1.0 * (-self.altitude - down), -1, 1))
            self._send(VELOCITY_ONLY, vel=(self.command, 0.0, vzc))

    streaming = False

    def _send(self, mask, z=0.0, vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0)) -> None:
        self.conn.mav.set_position_target_local_ned_send(
            int(self.t * 1000) & 0xFFFFFFFF, self.sys, self.comp, M.MAV_FRAME_LOCAL_NED, mask,
            0.0, 0.0, z, *vel, *acc, 0.0, 0.0)

    # -- phases ---------------------------------------------------------------------------------------
    def command_ack(self, command: int, *params, timeout: float = 5.0) -> int:
        self.conn.mav.command_long_send(self.sys, self.comp, command, 0, *(list(params) + [0] * 7)[:7])
        box = {}

        def ack(msg):
            if msg.get_type() == "COMMAND_ACK" and msg.command == command:
                box["r"] = msg.result
                return True
            return False

        self.pump(until=ack, timeout=timeout, must=False)
        return box.get("r", -1)

    def set_mode(self, name: str) -> None:
        mode = self.conn.mode_mapping()[name]   # PX4: (base mode, main, sub); ArduPilot: a number
        params = mode if isinstance(mode, tuple) else (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)
        result = self.command_ack(M.MAV_CMD_DO_SET_MODE, *params)
        if result != M.MAV_RESULT_ACCEPTED:
            sys.exit(f"step_response: mode {name} refused (result {result})")

    def take_off(self) -> None:
        """Arm (retrying while an ArduCopter EKF is not ready) and climb to ``altitude``."""
        if self.ardupilot:
            self.set_mode("GUIDED")
        deadline = time.monotonic() + 120
        while self.command_ack(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) != M.MAV_RESULT_ACCEPTED:
            if time.monotonic() > deadline:
                sys.exit("step_response: arming refused for 120 s")
            time.sleep(1.0)
        if self.ardupilot:
            self.command_ack(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, self.altitude)
        else:
            self.command_ack(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
        self.pump(until=lambda m: m.get_type() == "LOCAL_POSITION_NED" and -m.z > 0.9 * self.altitude, timeout=60)
        self.pump(seconds=3.0)
        self.streaming = True
        self.pump(seconds=1.0)
        if not self.ardupilot:
            self.set_mode("OFFBOARD")
        self.pump(seconds=3.0)

    def land(self) -> None:
        self.streaming = False
        self.command_ack(M.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, 0, 0, 0)


def run_profile(v: Vehicle, kind: str, amplitude: float) -> dict:
    """One doublet (acceleration: +A for 1 s, -A for 1 s) or step (velocity: A for 3 s, then 0)."""
    v.kind = kind
    v.command = 0.0
    v.pump(seconds=2.0)
    start = len(v.samples)
    log_start = len(v.log)
    t0 = v.t
    phases = [(amplitude, 1.0), (-amplitude, 1.0), (0.0, 3.0)] if kind == "accel" else [(amplitude, 3.0), (0.0, 3.0)]
    for value, seconds in phases:
        v.command = value
        v.pump(seconds=seconds)
    v.command = 0.0
    t, _, vel, _ = np.array(v.samples[start:]).T
    cmd_t, cmd = np.array(v.log[log_start:]).T
    return t - t0, vel, cmd_t - t0, cmd, kind, amplitude   # fitted after landing: the fit takes seconds


TAUS = (0.02, 0.05, 0.08, 0.1, 0.13, 0.16, 0.2, 0.25, 0.3, 0.4, 0.5, 0.65, 0.8, 1.0)
JERKS = (math.inf, 40.0, 20.0, 10.0, 7.0, 5.0, 3.0)   # m/s^3; tried for acceleration only


def _lag(u: np.ndarray, tau: float, jerk: float, dt: float = 0.01) -> np.ndarray:
    """``u`` through a first-order lag ``tau`` whose rate is limited to ``jerk`` per second."""
    x = np.zeros_like(u)
    a = 1.0 - math.exp(-dt / tau)
    step = jerk * dt
    for k in range(1, len(u)):
        x[k] = x[k - 1] + min(max(a * (u[k - 1] - x[k - 1]), -step), step)
    return x


def fit(t, vel, cmd_t, cmd, kind: str, amplitude: float) -> dict:
    """First-order lag with dead time from the command to the achieved acceleration (or velocity)."""
    grid = np.arange(max(t[0], 0.0), t[-1], 0.01)
    v = np.interp(grid, t, vel)
    y = savgol_filter(v, 21, 2, deriv=1, delta=0.01) if kind == "accel" else v
    u_of = lambda tt: cmd[np.clip(np.searchsorted(cmd_t, tt, side="right") - 1, 0, len(cmd) - 1)]  # noqa: E731
    best = None
    for jerk in JERKS:
        for d in np.arange(0.0, 1.0, 0.02):
            u = np.where(grid - d >= cmd_t[0], u_of(grid - d), 0.0)
            for tau in TAUS:
                x = _lag(u, tau, jerk if kind == "accel" else math.inf)
                gain = float(x @ y / max(x @ x, 1e-9))
                rms = float(np.sqrt(np.mean((gain * x - y) ** 2)))
                if best is None or rms < best[0]:
                    best = (rms, float(d), tau, gain, jerk)
    rms, d, tau, gain, jerk = best
    return {"kind": kind, "amplitude": amplitude, "gain": round(gain, 3), "delay_s": round(d, 2),
            "tau_s": tau, "jerk_limit": None if math.isinf(jerk) else jerk, "rms": round(rms, 3), "peak": round(float(np.max(np.abs(y))), 3),
            "lag_63_s": round(d + tau, 2)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("url", help="the vehicle, as pymavlink spells it (tcp:127.0.0.1:5760, udpin:0.0.0.0:14540)")
    parser.add_argument("--accel", default="0.5,1,2", help="acceleration doublet amplitudes, m/s^2 (default 0.5,1,2)")
    parser.add_argument("--velocity", default="0.5,1,2", help="velocity step amplitudes, m/s (default 0.5,1,2)")
    parser.add_argument("--altitude", type=float, default=2.0, help="hover altitude above home, m (default 2)")
    parser.add_argument("--json", help="write the fits here")
    args = parser.parse_args(argv)
    try:
        accels = [float(x) for x in args.accel.split(",") if x]
        vels = [float(x) for x in args.velocity.split(",") if x]
    except ValueError:
        parser.error("--accel/--velocity take comma-separated numbers")
    v = Vehicle(args.url, args.altitude)
    v.take_off()
    raw = [run_profile(v, "accel", a) for a in accels] + [run_profile(v, "velocity", a) for a in vels]
    v.land()
    rows = [fit(*r) for r in raw]
    out = {"url": args.url, "autopilot": "ardupilot" if v.ardupilot else "px4", "fits": rows}
    for r in rows:
        print(f"{out['autopilot']:9s} {r['kind']:8s} {r['amplitude']:4.1f}: K {r['gain']:.2f}  delay {r['delay_s']:.2f} s"
              f"  tau {r['tau_s']:.2f} s  jerk {r['jerk_limit'] or '-'}  peak {r['peak']:.2f}  rms {r['rms']:.3f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
