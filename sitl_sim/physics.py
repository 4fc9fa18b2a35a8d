"""PyBullet world of N quadcopters: rigid bodies, rotor thrust and torque, contacts.

World frame ENU (x east, y north, z up); body frame FLU (x forward, y left, z up). Motor speeds
are in RPM as in gym-pybullet-drones. One PyBullet client in DIRECT mode per world.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import pybullet as p

from .params import CF2X, GRAVITY, QuadParams

URDF = os.path.join(os.path.dirname(__file__), "assets", "cf2x.urdf")


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3), body→world, from PyBullet quaternions (N, 4) as (x, y, z, w)."""
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    r = np.empty((q.shape[0], 3, 3))
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - z * w)
    r[:, 0, 2] = 2 * (x * z + y * w)
    r[:, 1, 0] = 2 * (x * y + z * w)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - x * w)
    r[:, 2, 0] = 2 * (x * z - y * w)
    r[:, 2, 1] = 2 * (y * z + x * w)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def motor_layout(params: QuadParams):
    """Motor positions (4, 3) in the body frame and spin signs (4,) for a quad X.

    Motors at 45°, 135°, 225°, 315° from the nose; diagonal pairs spin the same way. ``spin``
    is the sign of each motor's reaction torque about body z.
    """
    angles = np.deg2rad([45.0, 135.0, 225.0, 315.0])
    pos = np.stack([params.arm * np.cos(angles), params.arm * np.sin(angles), np.zeros(4)], axis=1)
    spin = np.array([-1.0, 1.0, -1.0, 1.0])
    return pos, spin


@dataclass
class PhysicsOptions:
    """Optional aerodynamic effects (all off by default, as in the issue)."""

    drag: bool = False
    ground_effect: bool = False
    downwash: bool = False


class QuadPhysics:
    """N quadcopters in one PyBullet world stepped at ``rate`` Hz.

    State arrays, refreshed after every :meth:`step` (world frame unless noted):
    ``pos`` (N, 3), ``quat`` (N, 4), ``rot`` (N, 3, 3), ``vel`` (N, 3), ``omega_body`` (N, 3),
    ``rpm`` (N, 4). Contacts are counted in ``collisions_drone`` and ``collisions_ground``.
    """

    def __init__(self, homes: np.ndarray, params: QuadParams = CF2X, rate: float = 240.0,
                 options: PhysicsOptions | None = None):
        self.params = params
        self.options = options or PhysicsOptions()
        self.n = len(homes)
        self.dt = 1.0 / rate
        self.time = 0.0
        self.steps = 0
        self.client = p.connect(p.DIRECT)
        cid = self.client
        p.setGravity(0, 0, -GRAVITY, physicsClientId=cid)
        p.setTimeStep(self.dt, physicsClientId=cid)
        self.plane = p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid),
                                       physicsClientId=cid)
        homes = np.asarray(homes, dtype=float)
        self.rest_z = params.collision_height / 2.0
        self.bodies = []
        for h in homes:
            b = p.loadURDF(URDF, [h[0], h[1], h[2] + self.rest_z], flags=p.URDF_USE_INERTIA_FROM_FILE,
                           physicsClientId=cid)
            p.changeDynamics(b, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=cid)
            self.bodies.append(b)
        self.motor_pos, self.spin = motor_layout(params)
        self.inertia = np.array(params.inertia)
        self.rpm = np.zeros((self.n, 4))
        self.rpm_cmd = np.zeros((self.n, 4))
        self.pos = np.zeros((self.n, 3))
        self.quat = np.zeros((self.n, 4))
        self.vel = np.zeros((self.n, 3))
        self.omega = np.zeros((self.n, 3))
        self.in_contact_ground = np.zeros(self.n, bool)
        self.collisions_drone = 0
        self.collisions_ground = np.zeros(self.n, int)
        self.collisions_drone_per = np.zeros(self.n, int)
        self._drone_pairs: set = set()
        self.expect_ground = np.ones(self.n, bool)  # set by the autopilot: landed / landing / taking off
        self.read_state()

    # -- state ------------------------------------------------------------------------------------
    def read_state(self) -> None:
        cid = self.client
        for i, b in enumerate(self.bodies):
            pos, quat = p.getBasePositionAndOrientation(b, physicsClientId=cid)
            vel, omega = p.getBaseVelocity(b, physicsClientId=cid)
            self.pos[i] = pos
            self.quat[i] = quat
            self.vel[i] = vel
            self.omega[i] = omega
        self.rot = quat_to_rot(self.quat)
        self.omega_body = np.einsum("nji,nj->ni", self.rot, self.omega)

    # -- forces -----------------------------------------------------------------------------------
    def wrench(self) -> tuple[np.ndarray, np.ndarray]:
        """Total force and torque on each body, world frame, (N, 3) each, from the motor speeds."""
        prm, opt = self.params, self.options
        rpm2 = self.rpm ** 2
        thrust = prm.kf * rpm2                                        # (N, 4)
        if opt.ground_effect:
            # [GPD] / Shi et al.: f_ge = kf rpm² · c (r / 4h)², applied per motor.
            h = np.maximum(self.pos[:, 2:3] - self.rest_z, 0.01)
            ge = prm.ground_effect * (prm.prop_radius / (4.0 * h)) ** 2
            thrust = thrust * (1.0 + np.where(np.abs(self.rot[:, 2:3, 2]) > 0.7, ge, 0.0))
        f_body = np.zeros((self.n, 3))
        f_body[:, 2] = thrust.sum(axis=1)
        tau = np.empty((self.n, 3))
        tau[:, 0] = thrust @ self.motor_pos[:, 1]
        tau[:, 1] = -(thrust @ self.motor_pos[:, 0])
        tau[:, 2] = (prm.km * rpm2) @ self.spin
        force = np.einsum("nij,nj->ni", self.rot, f_body)
        if opt.drag:
            # [GPD]: rotor drag proportional to the sum of RPMs and the body-frame velocity.
            v_body = np.einsum("nji,nj->ni", self.rot, self.vel)
            k = np.array([prm.drag_xy, prm.drag_xy, prm.drag_z])
            d_body = -k * self.rpm.sum(axis=1, keepdims=True) * v_body * (2 * np.pi / 60)
            force += np.einsum("nij,nj->ni", self.rot, d_body)
        if opt.downwash and self.n > 1:
            force += self._downwash()
        torque = np.einsum("nij,nj->ni", self.rot, tau)
        return force, torque

    def _downwash(self) -> np.ndarray:
        """[GPD] downwash: a drone below another feels a downward force, (N, 3)."""
        c1, c2, c3 = self.params.downwash
        d = self.pos[None, :, :] - self.pos[:, None, :]      # d[i, j] = pos j - pos i
        dz = d[..., 2]                                        # > 0: j above i
        dxy = np.linalg.norm(d[..., :2], axis=-1)
        above = dz > 0.01
        alpha = c1 * (self.params.prop_radius / (4 * np.maximum(dz, 0.01))) ** 2
        beta = c2 * np.maximum(dz, 0.01) + c3
        fz = np.where(above, -alpha * np.exp(-0.5 * (dxy / np.maximum(beta, 1e-3)) ** 2), 0.0).sum(axis=1)
        out = np.zeros((self.n, 3))
        out[:, 2] = fz
        return out

    # -- stepping ---------------------------------------------------------------------------------
    def step(self) -> None:
        """One physics step: motor lag, forces, PyBullet step, new state."""
        alpha = min(1.0, self.dt / self.params.motor_tau)
        self.rpm += alpha * (self.rpm_cmd - self.rpm)
        force, torque = self.wrench()
        cid = self.client
        for i, b in enumerate(self.bodies):
            p.applyExternalForce(b, -1, force[i], self.pos[i], p.WORLD_FRAME, physicsClientId=cid)
            p.applyExternalTorque(b, -1, torque[i], p.WORLD_FRAME, physicsClientId=cid)
        p.stepSimulation(physicsClientId=cid)
        self.steps += 1
        self.time = self.steps * self.dt
        self.read_state()

    def count_contacts(self) -> None:
        """Count contact onsets: drone-drone always, drone-ground when not expected.

        Only pairs closer than two collision radii are asked, so the cost stays low.
        """
        cid = self.client
        r = self.params.collision_radius
        low = self.pos[:, 2] < self.rest_z + 0.02
        for i in np.nonzero(low != self.in_contact_ground)[0]:
            touching = bool(low[i]) and bool(p.getContactPoints(self.bodies[i], self.plane, physicsClientId=cid))
            if touching and not self.in_contact_ground[i] and not self.expect_ground[i]:
                self.collisions_ground[i] += 1
            self.in_contact_ground[i] = touching
        pairs = set()
        if self.n > 1:
            d = np.linalg.norm(self.pos[:, None, :] - self.pos[None, :, :], axis=-1)
            ii, jj = np.nonzero(np.triu(d < 2 * r + 0.01, 1))
            for i, j in zip(ii.tolist(), jj.tolist()):
                if p.getContactPoints(self.bodies[i], self.bodies[j], physicsClientId=cid):
                    pairs.add((i, j))
        for i, j in pairs - self._drone_pairs:
            self.collisions_drone += 1
            self.collisions_drone_per[i] += 1
            self.collisions_drone_per[j] += 1
        self._drone_pairs = pairs

    def close(self) -> None:
        if self.client is not None:
            p.disconnect(physicsClientId=self.client)
            self.client = None
