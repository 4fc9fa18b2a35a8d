"""Manual flight, vectorized: MANUAL_CONTROL sticks → setpoints in POSCTL and ALTCTL, as PX4's
flight tasks make them (``Sticks``, ``StickYaw``, ``StickTiltXY``, ``FlightTaskManualAltitude``,
``FlightTaskManualPosition``).

Sticks: MANUAL_CONTROL x (pitch, forward +), y (roll, right +), r (yaw, clockwise +) in
±1000 and z (throttle) 0..1000 become [-1, 1] each, the throttle centred at 500 (up +); the
shaped sticks have a deadzone ``MPC_HOLD_DZ`` and an expo curve ((1-e)·v + e·v³, ``MPC_*_EXPO``).
Both modes: the throttle is a climb rate up to ``MPC_Z_VEL_MAX_UP`` / ``_DN``, and a centred
throttle locks the altitude once slower than ``MPC_HOLD_MAX_Z``; the yaw stick a yaw rate up to
``MPC_MAN_Y_MAX``, the heading locked while it is centred. ALTCTL: pitch and roll (linear, at most
unit length, turned by the heading) are an acceleration of tan(``MPC_MAN_TILT_MAX``)·g at full
stick, open loop. POSCTL: they are a velocity of ``MPC_VEL_MANUAL`` at full (shaped) stick, and
centred sticks lock the position once slower than ``MPC_HOLD_MAX_XY``. Sticks older than
``COM_RC_LOSS_T`` read as centred. World frame ENU.
"""

from __future__ import annotations

import numpy as np

from . import frames
from .params import GRAVITY

INVALID = 32767   # INT16_MAX: MAVLink's "this axis is not sent"


def expo_deadzone(v: np.ndarray, e: float, dz: float) -> np.ndarray:
    """PX4 ``math::expo_deadzone``: the deadzone taken out and the rest rescaled to [-1, 1], then expo."""
    v = np.clip(v, -1.0, 1.0)
    d = np.where(np.abs(v) > dz, (v - np.sign(v) * dz) / (1.0 - dz), 0.0)
    return (1.0 - e) * d + e * d ** 3


def _unit_length(xy: np.ndarray) -> np.ndarray:
    norm = np.sqrt((xy ** 2).sum(axis=1))
    return xy / np.maximum(norm, 1.0)[:, None]


class ManualControl:
    """The sticks of N drones and the locks their centred sticks set (ENU, NaN = not locked)."""

    def __init__(self, n: int, params: dict):
        self.params = params
        self.sticks = np.zeros((n, 4))          # pitch, roll, throttle (centred, up +), yaw (clockwise +)
        self.stamp = np.full(n, -np.inf)        # sim time of the last MANUAL_CONTROL
        self.lock_xy = np.full((n, 2), np.nan)
        self.lock_z = np.full(n, np.nan)
        self.lock_yaw = np.full(n, np.nan)

    def input(self, i: int, x: int, y: int, z: int, r: int, t: float) -> None:
        """One MANUAL_CONTROL (x, y, r in ±1000; z 0..1000, 500 centred)."""
        axes = [0.0 if v == INVALID else v / 1000.0 for v in (x, y, r)]
        throttle = 0.0 if z == INVALID else (min(max(z / 1000.0, 0.0), 1.0) - 0.5) * 2.0
        self.sticks[i] = (axes[0], axes[1], throttle, axes[2])
        self.stamp[i] = t

    def reset(self, i: int) -> None:
        """The mode was entered: locks are set anew where the drone is (FlightTask::activate)."""
        self.lock_xy[i] = np.nan
        self.lock_z[i] = np.nan
        self.lock_yaw[i] = np.nan

    def want_takeoff(self, t: float) -> np.ndarray:
        """Throttle above 65 % (PX4 ``_checkTakeoff``)."""
        return (self._sticks(t)[:, 2] > 0.3)

    def _sticks(self, t: float) -> np.ndarray:
        fresh = (t - self.stamp) <= self.params["COM_RC_LOSS_T"]
        return np.where(fresh[:, None], self.sticks, 0.0)

    def update(self, t: float, on: np.ndarray, position: np.ndarray, pos, vel, heading, ap) -> None:
        """Write the setpoints of the drones ``on`` (ALTCTL, or POSCTL where ``position``) into the
        autopilot ``ap`` (``pos_sp``, ``vel_sp``, ``acc_sp``, ``yaw_sp``, ``yaw_rate``)."""
        prm = self.params
        s = self._sticks(t)[on]
        p, v, h = pos[on], vel[on], heading[on]
        dz = prm["MPC_HOLD_DZ"]
        xy_e = expo_deadzone(s[:, :2], prm["MPC_XY_MAN_EXPO"], dz)
        z_e = expo_deadzone(s[:, 2], prm["MPC_Z_MAN_EXPO"], dz)
        r_e = expo_deadzone(s[:, 3], prm["MPC_YAW_EXPO"], dz)

        # Yaw (StickYaw): a rate while the stick is out, the heading locked when it is centred.
        yaw_rate = -r_e * np.deg2rad(prm["MPC_MAN_Y_MAX"])                 # NED clockwise → ENU
        turning = yaw_rate != 0.0
        lock_yaw = self.lock_yaw[on]
        lock_yaw = np.where(turning, np.nan, np.where(np.isfinite(lock_yaw), lock_yaw, h))
        frame_yaw = np.where(np.isfinite(lock_yaw), lock_yaw, h)           # rotateIntoHeadingFrame

        # Vertical (FlightTaskManualAltitude::_scaleSticks, _updateAltitudeLock).
        vz = np.where(s[:, 2] < 0.0, prm["MPC_Z_VEL_MAX_DN"], prm["MPC_Z_VEL_MAX_UP"]) * z_e
        brake_z = z_e == 0.0
        lock_z = self.lock_z[on]
        lock_z = np.where(brake_z, np.where(np.isfinite(lock_z) | (np.abs(v[:, 2]) >= prm["MPC_HOLD_MAX_Z"]),
                                            lock_z, p[:, 2]), np.nan)

        # Horizontal: ALTCTL tilts (StickTiltXY), POSCTL flies a velocity (FlightTaskManualPosition).
        sel = position[on]
        tilt = _unit_length(s[:, :2])
        acc = frames.heading_to_enu(np.column_stack([tilt, np.zeros(len(s))]), frame_yaw)[:, :2]
        acc *= np.tan(np.deg2rad(prm["MPC_MAN_TILT_MAX"])) * GRAVITY
        vxy = frames.heading_to_enu(np.column_stack([_unit_length(xy_e), np.zeros(len(s))]), frame_yaw)[:, :2]
        vxy *= prm["MPC_VEL_MANUAL"]
        brake_xy = (xy_e == 0.0).all(axis=1)
        lock_xy = self.lock_xy[on]
        slow = np.sqrt((v[:, :2] ** 2).sum(axis=1)) < prm["MPC_HOLD_MAX_XY"]
        new_lock = brake_xy & slow & ~np.isfinite(lock_xy[:, 0])
        lock_xy = np.where((brake_xy & sel)[:, None], np.where(new_lock[:, None], p[:, :2], lock_xy), np.nan)

        self.lock_yaw[on], self.lock_z[on], self.lock_xy[on] = lock_yaw, lock_z, lock_xy
        nan = np.full(len(s), np.nan)
        ap.pos_sp[on] = np.column_stack([lock_xy, lock_z])
        ap.vel_sp[on] = np.column_stack([np.where(sel[:, None], vxy, np.nan), vz])
        ap.acc_sp[on] = np.column_stack([np.where(sel[:, None], np.nan, acc), nan])
        ap.yaw_sp[on] = np.where(turning, h, lock_yaw)
        ap.yaw_rate[on] = yaw_rate
