"""PX4-style control cascade, vectorized over N drones (numpy, no per-drone loop).

position → velocity → acceleration → thrust vector → attitude → body rates → motor mix.

Setpoints follow PX4's trajectory-setpoint convention: a NaN component is "not controlled".
A finite position is tracked (velocity is its feed-forward); a NaN position with a finite
velocity is velocity control; with both NaN the acceleration is used open-loop. World frame
ENU, body frame FLU. Each class is usable without the simulator (see tests/test_sim_control.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .params import GRAVITY, QuadParams


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N, 3) arrays (np.cross is slow for small N)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _nan0(a: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(a), a, 0.0)


class PositionControl:
    """Position P and velocity PI to an acceleration setpoint (PX4 ``PositionControl``)."""

    def __init__(self, n: int, params: dict):
        self.n = n
        self.params = params
        self.vel_int = np.zeros((n, 3))
        self.speed_xy = np.full(n, np.inf)   # per-drone horizontal speed limit under MPC_XY_VEL_MAX (missions)
        self.refresh()

    def refresh(self) -> None:
        """Re-read the gains from ``params`` (after a PARAM_SET)."""
        prm = self.params
        self.kp = np.array([prm["MPC_XY_P"], prm["MPC_XY_P"], prm["MPC_Z_P"]])
        self.kv = np.array([prm["MPC_XY_VEL_P_ACC"], prm["MPC_XY_VEL_P_ACC"], prm["MPC_Z_VEL_P_ACC"]])
        self.ki = np.array([prm["MPC_XY_VEL_I_ACC"], prm["MPC_XY_VEL_I_ACC"], prm["MPC_Z_VEL_I_ACC"]])
        self.vmax = (prm["MPC_XY_VEL_MAX"], prm["MPC_Z_VEL_MAX_DN"], prm["MPC_Z_VEL_MAX_UP"])

    def reset(self, mask: np.ndarray) -> None:
        self.vel_int[mask] = 0.0

    def update(self, dt: float, pos, vel, pos_sp, vel_sp, acc_sp) -> np.ndarray:
        """Acceleration setpoint (N, 3) from state and (NaN-able) setpoints, all (N, 3)."""
        has_pos = np.isfinite(pos_sp)
        vel_cmd = np.where(has_pos, self.kp * (pos_sp - pos), 0.0) + _nan0(vel_sp)
        # Horizontal speed limit on the norm, vertical asymmetric (PX4 MPC_* limits).
        vxy, vdn, vup = self.vmax
        vxy = np.minimum(vxy, self.speed_xy)
        hnorm = np.sqrt(vel_cmd[:, 0] ** 2 + vel_cmd[:, 1] ** 2)
        vel_cmd[:, :2] *= np.minimum(1.0, vxy / np.maximum(hnorm, 1e-9))[:, None]
        np.clip(vel_cmd[:, 2], -vdn, vup, out=vel_cmd[:, 2])
        has_vel = has_pos | np.isfinite(vel_sp)
        err = np.where(has_vel, vel_cmd - vel, 0.0)
        # Anti-windup: clamp, and reset where velocity is not controlled.
        self.vel_int = np.where(has_vel, np.clip(self.vel_int + self.ki * err * dt, -3.0, 3.0), 0.0)
        return np.where(has_vel, self.kv * err + self.vel_int, 0.0) + _nan0(acc_sp)


class AttitudeControl:
    """Acceleration → thrust vector (tilt-limited) → body-rate setpoint, tilt before yaw.

    As PX4's ``AttitudeControl`` the error is split: the tilt error turns the current thrust axis
    onto the desired one by the shortest rotation, whatever the heading; the heading error,
    wrapped to ±180°, only adds a yaw rate. So a yaw setpoint can never hold up or bend the tilt a
    velocity or acceleration setpoint asks for (a single SO(3) error vanishes at a 180° yaw error,
    and is weak near it).
    """

    def __init__(self, n: int, params: dict, quad: QuadParams):
        self.n = n
        self.params = params
        self.quad = quad
        self.refresh()

    def refresh(self) -> None:
        prm = self.params
        self.kp = np.array([prm["MC_ROLL_P"], prm["MC_PITCH_P"], prm["MC_YAW_P"]])
        self.tilt_tan = np.tan(np.deg2rad(prm["MPC_TILTMAX_AIR"]))
        self.gravity = np.array([0.0, 0.0, GRAVITY])

    def thrust_vector(self, acc_sp: np.ndarray) -> np.ndarray:
        """Desired force (N, 3), world frame, with PX4's tilt limit and a minimum lift."""
        m = self.quad.mass
        f = m * (acc_sp + self.gravity)
        np.maximum(f[:, 2], 0.1 * m * GRAVITY, out=f[:, 2])
        h = np.sqrt(f[:, 0] ** 2 + f[:, 1] ** 2)
        scale = np.minimum(1.0, self.tilt_tan * f[:, 2] / np.maximum(h, 1e-12))
        f[:, :2] *= scale[:, None]
        return f

    def update(self, rot: np.ndarray, force_sp: np.ndarray, yaw_sp: np.ndarray, yaw_rate=None):
        """Rate setpoint (N, 3) FLU and collective thrust (N,) in newtons; ``yaw_sp`` ENU rad,
        ``yaw_rate`` (N,) ENU rad/s a feed-forward added to the heading's rate (NaN = none), as
        PX4's ``yawspeed`` setpoint."""
        b3_d = force_sp / np.sqrt((force_sp ** 2).sum(axis=1))[:, None]
        z = rot[:, :, 2]                                                  # current thrust axis
        axis = _cross(z, b3_d)
        s = np.sqrt((axis ** 2).sum(axis=1))
        angle = np.arctan2(s, (z * b3_d).sum(axis=1))
        # Upside down (axis undefined): turn about the body x axis.
        axis = np.where((s > 1e-9)[:, None], axis / np.maximum(s, 1e-12)[:, None], rot[:, :, 0])
        tilt_body = (rot * (axis * angle[:, None])[:, :, None]).sum(axis=1)   # Rᵀ (world error)
        heading = np.arctan2(rot[:, 1, 0], rot[:, 0, 0])
        yaw_err = np.mod(yaw_sp - heading + np.pi, 2 * np.pi) - np.pi
        rate_sp = np.empty_like(tilt_body)
        rate_sp[:, :2] = self.kp[:2] * tilt_body[:, :2]
        rate_sp[:, 2] = self.kp[2] * yaw_err                              # tilt_body[:, 2] is 0
        if yaw_rate is not None:
            rate_sp[:, 2] += _nan0(yaw_rate)
        np.clip(rate_sp, -10.0, 10.0, out=rate_sp)
        thrust = (force_sp * z).sum(axis=1)                               # project on body z (PX4)
        return rate_sp, np.maximum(thrust, 0.0)


class RateControl:
    """Body-rate P controller with gyroscopic compensation → body torque (N, 3)."""

    def __init__(self, params: dict, quad: QuadParams):
        self.params = params
        self.inertia = np.array(quad.inertia)
        self.refresh()

    def refresh(self) -> None:
        prm = self.params
        self.gain = self.inertia * np.array([prm["MC_ROLLRATE_P"], prm["MC_PITCHRATE_P"], prm["MC_YAWRATE_P"]])

    def update(self, omega_body: np.ndarray, rate_sp: np.ndarray) -> np.ndarray:
        return self.gain * (rate_sp - omega_body) + _cross(omega_body, self.inertia * omega_body)


class Mixer:
    """Collective thrust and body torques → motor RPM commands for the quad X of ``physics``."""

    def __init__(self, quad: QuadParams, motor_pos: np.ndarray, spin: np.ndarray):
        self.quad = quad
        alloc = np.stack([np.ones(4), motor_pos[:, 1], -motor_pos[:, 0], spin * quad.km / quad.kf])
        self.inv = np.linalg.inv(alloc)                                     # (4, 4)
        self.fmax = quad.max_motor_thrust
        # Yaw has the least authority; PX4 gives roll/pitch priority, approximated by a yaw cap.
        self.max_yaw_torque = 0.2 * self.fmax * quad.km / quad.kf

    def update(self, thrust: np.ndarray, torque: np.ndarray) -> np.ndarray:
        wrench = np.empty((thrust.shape[0], 4))
        wrench[:, 0] = np.minimum(thrust, 4 * self.fmax)
        wrench[:, 1:3] = torque[:, :2]
        wrench[:, 3] = np.clip(torque[:, 2], -self.max_yaw_torque, self.max_yaw_torque)
        f = wrench @ self.inv.T
        np.clip(f, 0.0, self.fmax, out=f)
        return np.sqrt(f * (1.0 / self.quad.kf))


@dataclass
class AttitudeTarget:
    """SET_ATTITUDE_TARGET for N drones, flown instead of the position controller's output where
    ``active``: an attitude ``rot`` (N, 3, 3) FLU→ENU (NaN: none, fly ``rates``), a collective
    thrust (N,) in newtons (NaN: what holds the vertical velocity setpoint, as ArduCopter's
    climb-rate thrust), and body rates (N, 3) FLU rad/s (with no attitude; NaN reads as 0)."""

    active: np.ndarray
    rot: np.ndarray
    collective: np.ndarray
    rates: np.ndarray

    @classmethod
    def empty(cls, n: int) -> "AttitudeTarget":
        return cls(np.zeros(n, bool), np.full((n, 3, 3), np.nan), np.full(n, np.nan), np.full((n, 3), np.nan))


class Cascade:
    """The whole cascade for N drones: one call from state and setpoints to motor RPM commands."""

    def __init__(self, n: int, params: dict, quad: QuadParams, motor_pos, spin):
        self.position = PositionControl(n, params)
        self.attitude = AttitudeControl(n, params, quad)
        self.rate = RateControl(params, quad)
        self.mixer = Mixer(quad, motor_pos, spin)
        self.thrust = np.zeros(n)

    def refresh(self) -> None:
        """Re-read every gain from the shared parameter dict."""
        self.position.refresh()
        self.attitude.refresh()
        self.rate.refresh()

    def update(self, dt, pos, vel, rot, omega_body, pos_sp, vel_sp, acc_sp, yaw_sp, yaw_rate=None,
               target: AttitudeTarget | None = None) -> np.ndarray:
        acc = self.position.update(dt, pos, vel, pos_sp, vel_sp, acc_sp)
        force = self.attitude.thrust_vector(acc)
        on = target is not None and target.active.any()
        if on:
            force, yaw_sp, collective = self._attitude_target(target, force, yaw_sp)
        rate_sp, thrust = self.attitude.update(rot, force, yaw_sp, yaw_rate)
        if on:
            thrust = np.where(target.active, collective, thrust)
            rates_only = target.active & ~np.isfinite(target.rot[:, 0, 0])
            rate_sp[rates_only] = _nan0(target.rates[rates_only])
        self.thrust = thrust
        torque = self.rate.update(omega_body, rate_sp)
        return self.mixer.update(thrust, torque)

    def _attitude_target(self, target: AttitudeTarget, force, yaw_sp):
        """The thrust vector and heading an attitude target asks for, and its collective."""
        att = target.active & np.isfinite(target.rot[:, 0, 0])
        axis = np.where(att[:, None], target.rot[:, :, 2], 0.0)
        # NaN collective: the thrust along the target's axis whose vertical part holds the vertical
        # velocity the position controller asks for (ArduCopter's climb-rate thrust).
        lift = force[:, 2] / np.maximum(axis[:, 2], 0.2)
        collective = np.where(np.isfinite(target.collective), target.collective, np.where(att, lift, force[:, 2]))
        collective = np.maximum(collective, 0.0)
        force = np.where(att[:, None], axis * np.maximum(collective, 1e-6)[:, None], force)
        yaw_sp = np.where(att, np.arctan2(target.rot[:, 1, 0], target.rot[:, 0, 0]), yaw_sp)
        return force, yaw_sp, collective
