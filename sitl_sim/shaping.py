"""ArduCopter's kinematic shaping of GUIDED velocity and acceleration targets, vectorized.

ArduCopter does not hand a GUIDED velocity or acceleration target to its controllers as sent: its
position controller (``AC_PosControl::input_vel_accel_xy``, ``AP_Math/control.cpp``
``shape_vel_accel_xy``) runs the target forward in time and shapes a path to it whose
acceleration is limited by ``WPNAV_ACCEL`` and whose jerk is limited by ``PSC_JERK_XY``; the
controllers then track that shaped velocity with the shaped acceleration as feed-forward. Here,
per drone and control tick, horizontally only:

* an acceleration target (``input_accel_xy``): the shaped acceleration ``a_s`` moves towards it by
  at most ``PSC_JERK_XY·dt``;
* a velocity target (``input_vel_accel_xy``; with an acceleration, the input velocity runs on with
  it, ``v_in += a_in·dt``): the wanted acceleration is ``a_in + sqrt_controller(v_in - v_s)`` with
  gain ``kpa = PSC_JERK_XY / WPNAV_ACCEL`` (a velocity error below ``jerk / kpa²`` is corrected
  linearly, a larger one along a square root), its norm limited to ``WPNAV_ACCEL``, and ``a_s``
  moves towards that by at most ``PSC_JERK_XY·dt``;
* either way the shaped velocity integrates it (``v_s += a_s·dt``), and the cascade tracks
  ``v_s`` with ``a_s`` as feed-forward (ArduCopter stabilises an acceleration target's velocity
  too, unless ``GUID_OPTIONS`` says otherwise).

What follows: an acceleration step is reached along a ramp of ``PSC_JERK_XY`` (2 m/s² in 0.4 s at
the default 5 m/s³); a velocity step is approached with a time constant of ``1 / kpa`` (0.5 s by
default) after the jerk ramp. ``PSC_JERK_XY`` 0 turns the shaping off (targets go to the cascade
as sent, as before 2026-12). The fit to real ArduCopter SITL is in docs/results/autopilot_response.
"""

from __future__ import annotations

import numpy as np


def sqrt_controller(error: np.ndarray, p: float, limit: float, dt: float) -> np.ndarray:
    """ArduPilot's ``sqrt_controller`` on the norm of each row of ``error`` (N, 2): ``p·e`` up to
    ``limit / p²``, ``sqrt(2·limit·(|e| - limit / (2 p²)))`` beyond, never more than ``|e| / dt``."""
    norm = np.sqrt((error ** 2).sum(axis=1))
    linear = limit / (p * p)
    out = np.where(norm > linear, np.sqrt(2.0 * limit * np.maximum(norm - 0.5 * linear, 0.0)), p * norm)
    out = np.minimum(out, norm / dt)
    return error * (out / np.maximum(norm, 1e-12))[:, None]


def _limit_norm(v: np.ndarray, limit: float) -> np.ndarray:
    norm = np.sqrt((v ** 2).sum(axis=1))
    return v * np.minimum(1.0, limit / np.maximum(norm, 1e-12))[:, None]


class GuidedShaping:
    """The shaped horizontal targets of ``n`` drones (module docstring); ENU m/s and m/s²."""

    def __init__(self, n: int, params: dict):
        self.params = params
        self.active = np.zeros(n, bool)
        self.by_velocity = np.zeros(n, bool)   # the target has a velocity (else: acceleration only)
        self.v_in = np.zeros((n, 2))
        self.a_in = np.zeros((n, 2))
        self.v_s = np.zeros((n, 2))
        self.a_s = np.zeros((n, 2))

    @property
    def on(self) -> bool:
        return self.params.get("PSC_JERK_XY", 0.0) > 0

    def target(self, i: int, vel_xy, acc_xy, vel_now) -> None:
        """A new velocity and/or acceleration target (NaN = not given) for drone ``i``, flying at
        ``vel_now`` (3,); the shaped path starts from the drone's own velocity."""
        if not self.active[i]:
            self.active[i] = True
            self.v_s[i] = self.v_in[i] = vel_now[:2]
            self.a_s[i] = 0.0
        vel_xy, acc_xy = np.asarray(vel_xy, float), np.asarray(acc_xy, float)
        self.a_in[i] = np.where(np.isfinite(acc_xy), acc_xy, 0.0)
        self.by_velocity[i] = bool(np.isfinite(vel_xy).all())
        if self.by_velocity[i]:
            self.v_in[i] = vel_xy

    def stop(self, i: int) -> None:
        """Drone ``i`` no longer flies a velocity/acceleration target."""
        self.active[i] = False

    def update(self, dt: float):
        """Advance one control tick; the shaped ``(velocity, acceleration)`` (N, 2) of every drone
        (meaningful where ``active``)."""
        jerk = float(self.params["PSC_JERK_XY"])
        accel = float(self.params["WPNAV_ACCEL"]) / 100.0
        kpa = jerk / accel
        on = self.active[:, None]
        by_vel = (self.active & self.by_velocity)[:, None]
        self.v_in = np.where(by_vel, self.v_in + self.a_in * dt, self.v_in)
        correction = np.where(by_vel, sqrt_controller(self.v_in - self.v_s, kpa, jerk, dt), 0.0)
        wanted = _limit_norm(self.a_in + correction, accel)
        self.a_s = np.where(on, self.a_s + _limit_norm(wanted - self.a_s, jerk * dt), self.a_s)
        self.v_s = np.where(on, self.v_s + self.a_s * dt, self.v_s)
        return self.v_s, self.a_s
