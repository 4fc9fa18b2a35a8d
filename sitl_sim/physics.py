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
START_YAW = np.pi / 2   # ENU yaw: every drone spawns facing north (NED yaw 0), docs/sim.md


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


PARK_HEIGHT = 0.2   #: m: a drone at rest with its motors stopped lower than this is parked (QuadPhysics)


@dataclass
class PhysicsOptions:
    """Optional aerodynamic effects (all off by default, as in the issue), and parking."""

    drag: bool = False
    ground_effect: bool = False
    downwash: bool = False
    park: bool = True     #: make drones resting with their motors stopped static (QuadPhysics)


class QuadPhysics:
    """N quadcopters in one PyBullet world stepped at ``rate`` Hz.

    State arrays, refreshed after every :meth:`step` (world frame unless noted):
    ``pos`` (N, 3), ``quat`` (N, 4), ``rot`` (N, 3, 3), ``vel`` (N, 3), ``omega_body`` (N, 3),
    ``rpm`` (N, 4). Contacts are counted in ``collisions_drone`` and ``collisions_ground``.

    A drone at rest near the ground with its motors stopped is made static (``parked``): PyBullet's
    contact solver works on every body resting on the plane each step (``consdecaf bench sim``
    compares the simulator on the ground parked and not), and a landed, disarmed drone does not
    move anyway. It is dynamic again, with its mass and inertia, in the step its motors are told to
    spin. While parked it is an obstacle: a drone that hits it bounces off and does not push it.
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
        north = p.getQuaternionFromEuler([0.0, 0.0, START_YAW])
        for h in homes:
            b = p.loadURDF(URDF, [h[0], h[1], h[2] + self.rest_z], north, flags=p.URDF_USE_INERTIA_FROM_FILE,
                           physicsClientId=cid)
            # Rolling friction: without it a resting cylinder creeps ~17 µm/s on the plane.
            p.changeDynamics(b, -1, linearDamping=0.0, angularDamping=0.0, rollingFriction=0.01,
                             physicsClientId=cid)
            self.bodies.append(b)
        self._body_index = {b: i for i, b in enumerate(self.bodies)}
        info = p.getDynamicsInfo(self.bodies[0], -1, physicsClientId=cid) if self.bodies else (0.0, 0.0, ())
        self._mass, self._inertia_diag = info[0], info[2]   # the URDF's, restored when a parked drone wakes
        self.parked = np.zeros(self.n, bool)
        self.motor_pos, self.spin = motor_layout(params)
        # thrust (N, 4) @ _arm_xy → body torques about x and y.
        self._arm_xy = np.stack([self.motor_pos[:, 1], -self.motor_pos[:, 0]], axis=1)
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
        """Refresh the state arrays: three cheap PyBullet calls per body, one array conversion."""
        cid = self.client
        rows = []
        for b in self.bodies:
            pos, quat = p.getBasePositionAndOrientation(b, physicsClientId=cid)
            vel, omega = p.getBaseVelocity(b, physicsClientId=cid)
            rows.append(pos + quat + vel + omega + p.getMatrixFromQuaternion(quat))
        a = np.array(rows)
        self.pos, self.quat, self.vel, self.omega = a[:, 0:3], a[:, 3:7], a[:, 7:10], a[:, 10:13]
        self.rot = a[:, 13:22].reshape(-1, 3, 3)
        self.omega_body = (self.rot * self.omega[:, :, None]).sum(axis=1)   # Rᵀ ω

    # -- forces -----------------------------------------------------------------------------------
    def body_wrench(self) -> tuple[np.ndarray, np.ndarray]:
        """Force and torque on each body in its own frame, (N, 3) each, from the motor speeds.

        Optional effects use the state of the last :meth:`read_state`.
        """
        prm, opt = self.params, self.options
        rpm2 = self.rpm * self.rpm
        thrust = prm.kf * rpm2                                        # (N, 4)
        if opt.ground_effect:
            # [GPD] / Shi et al.: f_ge = kf rpm² · c (r / 4h)², per motor, near-level only.
            h = np.maximum(self.pos[:, 2:3] - self.rest_z, 0.01)
            ge = prm.ground_effect * (prm.prop_radius / (4.0 * h)) ** 2
            thrust = thrust * (1.0 + np.where(np.abs(self.rot[:, 2:3, 2]) > 0.7, ge, 0.0))
        force = np.zeros((self.n, 3))
        force[:, 2] = thrust.sum(axis=1)
        torque = np.empty((self.n, 3))
        torque[:, 0:2] = thrust @ self._arm_xy
        torque[:, 2] = (prm.km * rpm2) @ self.spin
        if opt.drag:
            # [GPD]: rotor drag proportional to the sum of rotor speeds and the body velocity.
            v_body = (self.rot * self.vel[:, :, None]).sum(axis=1)
            k = np.array([prm.drag_xy, prm.drag_xy, prm.drag_z])
            force -= k * self.rpm.sum(axis=1, keepdims=True) * (2 * np.pi / 60) * v_body
        if opt.downwash and self.n > 1:
            force += (self.rot * self._downwash()[:, :, None]).sum(axis=1)
        return force, torque

    def _downwash(self) -> np.ndarray:
        """[GPD] downwash: a drone below another feels a downward force, (N, 3) world frame."""
        c1, c2, c3 = self.params.downwash
        d = self.pos[None, :, :] - self.pos[:, None, :]      # d[i, j] = pos j - pos i
        dz = np.maximum(d[..., 2], 0.01)                      # j above i
        dxy = np.linalg.norm(d[..., :2], axis=-1)
        alpha = c1 * (self.params.prop_radius / (4 * dz)) ** 2
        beta = np.maximum(c2 * dz + c3, 1e-3)
        fz = np.where(d[..., 2] > 0.01, -alpha * np.exp(-0.5 * (dxy / beta) ** 2), 0.0).sum(axis=1)
        out = np.zeros((self.n, 3))
        out[:, 2] = fz
        return out

    # -- stepping ---------------------------------------------------------------------------------
    def step(self, substeps: int = 1) -> None:
        """``substeps`` physics steps at the current motor commands, then read the state once.

        Forces are applied in the body (link) frame, so PyBullet rotates them with the body at
        every substep and the state need not be read in between.
        """
        cid = self.client
        if self.parked.any():
            for i in np.nonzero(self.parked & (self.rpm_cmd.max(axis=1) > 0))[0]:
                p.changeDynamics(self.bodies[i], -1, mass=self._mass, localInertiaDiagonal=self._inertia_diag,
                                 physicsClientId=cid)
                self.parked[i] = False
        # Motor lag over all substeps at once: rpm_k = cmd + (rpm_0 - cmd)·(1 - α)^k.
        decay = (1.0 - min(1.0, self.dt / self.params.motor_tau)) ** np.arange(1, substeps + 1)
        rpm0, cmd = self.rpm, self.rpm_cmd
        origin = (0.0, 0.0, 0.0)
        for k in range(substeps):
            self.rpm = cmd + (rpm0 - cmd) * decay[k]
            force, torque = self.body_wrench()
            for b, f, t in zip(self.bodies, force.tolist(), torque.tolist()):
                p.applyExternalForce(b, -1, f, origin, p.LINK_FRAME, physicsClientId=cid)
                p.applyExternalTorque(b, -1, t, p.LINK_FRAME, physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)
            self.steps += 1
        self.time = self.steps * self.dt
        self.read_state()
        self._park()

    def _park(self) -> None:
        """Make static every drone that rests near the ground with its motors stopped (see the
        class docstring): speeds under 1 mm/s and 0.01 rad/s, below 0.2 m, no motor turning."""
        if not self.options.park:
            return
        rest = (~self.parked & (self.pos[:, 2] < PARK_HEIGHT) & (self.rpm_cmd.max(axis=1) <= 0)
                & (self.rpm.max(axis=1) < 1.0) & (np.abs(self.vel).max(axis=1) < 1e-3)
                & (np.abs(self.omega).max(axis=1) < 1e-2))
        for i in np.nonzero(rest)[0]:
            b = self.bodies[i]
            p.changeDynamics(b, -1, mass=0.0, physicsClientId=self.client)
            p.resetBaseVelocity(b, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), physicsClientId=self.client)  # a static
            self.vel[i] = self.omega[i] = self.omega_body[i] = 0.0   # body keeps a velocity it is given
            self.parked[i] = True

    def count_contacts(self) -> None:
        """Count contact onsets: drone-drone always, drone-ground when not expected.

        Drone pairs come from PyBullet's contact list of the last step (one call, whatever the swarm
        size); the ground is asked only for drones whose height crossed the touch-down band.
        """
        cid = self.client
        low = self.pos[:, 2] < self.rest_z + 0.02
        for i in np.nonzero(low != self.in_contact_ground)[0]:
            touching = bool(low[i]) and bool(p.getContactPoints(self.bodies[i], self.plane, physicsClientId=cid))
            if touching and not self.in_contact_ground[i] and not self.expect_ground[i]:
                self.collisions_ground[i] += 1
            self.in_contact_ground[i] = touching
        pairs = set()
        index = self._body_index
        for c in p.getContactPoints(physicsClientId=cid):
            i, j = index.get(c[1]), index.get(c[2])
            if i is not None and j is not None and i != j:
                pairs.add((min(i, j), max(i, j)))
        for i, j in pairs - self._drone_pairs:
            self.collisions_drone += 1
            self.collisions_drone_per[i] += 1
            self.collisions_drone_per[j] += 1
        self._drone_pairs = pairs

    def close(self) -> None:
        if self.client is not None:
            p.disconnect(physicsClientId=self.client)
            self.client = None
