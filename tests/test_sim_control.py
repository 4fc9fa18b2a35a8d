"""Controllers alone, without MAVLink: hover holds, steps settle, the autopilot's rules."""

import numpy as np
import pytest

from sitl_sim.autopilot import Autopilot
from sitl_sim.control import Cascade
from sitl_sim.params import CF2X, px4_defaults
from sitl_sim.physics import PhysicsOptions, QuadPhysics
from sitl_sim import modes as M
from pymavlink import mavutil

NAN = np.full((1, 3), np.nan)


def fly(pos_sp, seconds, yaw=np.pi / 2, start_z=0.0, substeps=4):
    homes = np.array([[0.0, 0.0, start_z]])
    ph = QuadPhysics(homes)
    c = Cascade(1, px4_defaults(), CF2X, ph.motor_pos, ph.spin)
    track = []
    for _ in range(int(seconds * 240 / substeps)):
        ph.rpm_cmd = c.update(ph.dt * substeps, ph.pos, ph.vel, ph.rot, ph.omega_body,
                              np.array([pos_sp], float), NAN, NAN, np.array([yaw]))
        ph.step(substeps)
        track.append(ph.pos[0].copy())
    ph.close()
    return np.array(track), ph


def test_hover_holds():
    track, _ = fly([0.0, 0.0, 1.0], 6.0)
    late = track[-60:]                           # the last second (60 Hz control)
    assert np.abs(late - [0, 0, 1.0]).max() < 0.05


def test_step_response_settles_without_big_overshoot():
    homes = np.array([[0.0, 0.0, 0.0]])
    ph = QuadPhysics(homes)
    c = Cascade(1, px4_defaults(), CF2X, ph.motor_pos, ph.spin)
    sp = np.array([[0.0, 0.0, 1.0]])
    xs = []
    for k in range(int(10 * 60)):
        if k == 4 * 60:
            sp = np.array([[1.0, 0.0, 1.0]])
        ph.rpm_cmd = c.update(ph.dt * 4, ph.pos, ph.vel, ph.rot, ph.omega_body, sp, NAN, NAN, np.array([np.pi / 2]))
        ph.step(4)
        xs.append(ph.pos[0, 0])
    xs = np.array(xs[4 * 60:])
    assert xs.max() < 1.25                       # overshoot under 25 %
    assert abs(xs[-60:].mean() - 1.0) < 0.05     # settled within 6 s
    ph.close()


def test_60hz_control_matches_240hz():
    a, _ = fly([0.5, 0.0, 1.0], 4.0, substeps=1)
    b, _ = fly([0.5, 0.0, 1.0], 4.0, substeps=4)
    assert np.abs(a[-1] - b[-1]).max() < 0.05


def test_autopilot_rules_arm_offboard_and_loss():
    homes = np.zeros((2, 3))
    ph = QuadPhysics(homes + [[0, 0, 0], [1, 0, 0]])
    ap = Autopilot(ph.pos * [1, 1, 0], CF2X, px4_defaults(), "px4", ph.motor_pos, ph.spin)
    ok = mavutil.mavlink.MAV_RESULT_ACCEPTED
    # OFFBOARD refused without streaming setpoints, accepted with them.
    assert ap.set_mode(0, M.PX4Modes().encode(M.OFFBOARD), ph.pos) != ok
    assert ap.setpoint(0, [np.nan] * 3, [0, 0, 0.5], [np.nan] * 3, None)
    assert not ap.setpoint(0, [np.nan] * 3, [np.inf, 0, 0], [np.nan] * 3, None)
    assert ap.set_mode(0, M.PX4Modes().encode(M.OFFBOARD), ph.pos) == ok
    assert ap.arm(0, ph.pos) == ok
    t = 0.0
    for _ in range(60):                          # 1 s of climbing at 0.5 m/s, setpoint fresh
        ph.rpm_cmd = ap.control(4 / 240, ph.pos, ph.vel, ph.rot, ph.omega_body)
        ph.step(4)
        t += 4 / 240
        ap.setpoint(0, [np.nan] * 3, [0, 0, 0.5], [np.nan] * 3, None)
        ap.supervise(t, ph.pos, ph.vel)
    assert ap.mode[0] == M.OFFBOARD and not ap.landed[0] and ph.pos[0, 2] > 0.2
    assert ap.disarm(0) != ok                    # no disarm in the air
    for _ in range(90):                          # stop streaming: Hold after COM_OF_LOSS_T
        ph.rpm_cmd = ap.control(4 / 240, ph.pos, ph.vel, ph.rot, ph.omega_body)
        ph.step(4)
        t += 4 / 240
        ap.supervise(t, ph.pos, ph.vel)
    assert ap.mode[0] == M.HOLD
    assert ap.armed[1] == False and ap.landed[1]
    ph.close()


def test_battery_low_lands_and_empty_stops_motors():
    ph = QuadPhysics(np.zeros((1, 3)))
    ap = Autopilot(np.zeros((1, 3)), CF2X, px4_defaults(), "px4", ph.motor_pos, ph.spin, battery_mah=1.0)
    ap.arm(0, ph.pos)
    ap.takeoff(0, 1.0, ph.pos)
    t, modes = 0.0, set()
    for _ in range(60 * 40):
        ph.rpm_cmd = ap.control(4 / 240, ph.pos, ph.vel, ph.rot, ph.omega_body)
        ph.step(4)
        t += 4 / 240
        ap.supervise(t, ph.pos, ph.vel)
        modes.add(int(ap.mode[0]))
        if ap.dead[0]:
            break
    assert M.LAND in modes
    assert ap.dead[0] and not ap.armed[0]
    assert (ap.control(4 / 240, ph.pos, ph.vel, ph.rot, ph.omega_body) == 0).all()
    ph.close()


def test_drone_contacts_are_counted_once_per_onset_and_per_pair():
    import pybullet as p

    r = CF2X.collision_radius
    ph = QuadPhysics(np.array([[0.0, 0.0, 1.0], [1.5 * r, 0.0, 1.0], [5.0, 0.0, 1.0]]))   # 0 and 1 overlap
    try:
        for _ in range(3):                      # one contact, however long it lasts
            ph.step(1)
            ph.count_contacts()
        assert ph.collisions_drone == 1 and ph.collisions_drone_per.tolist() == [1, 1, 0]
        p.resetBasePositionAndOrientation(ph.bodies[1], [0.0, 3.0, 1.0], [0, 0, 0, 1], physicsClientId=ph.client)
        ph.step(1)
        ph.count_contacts()
        p.resetBasePositionAndOrientation(ph.bodies[2], [0.0, 3.0 + 1.5 * r, 1.0], [0, 0, 0, 1],
                                          physicsClientId=ph.client)
        ph.step(1)
        ph.count_contacts()                     # a new pair: 1 and 2
        assert ph.collisions_drone == 2 and ph.collisions_drone_per.tolist() == [1, 2, 1]
    finally:
        ph.close()


def test_a_drone_resting_on_the_ground_stays_where_it_is():
    ph = QuadPhysics(np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 0.0]]))
    try:
        ph.step(240)                            # settle on the plane
        settled = ph.pos.copy()
        ph.step(240 * 100)                      # 100 s with the motors off
        assert np.abs(ph.pos - settled).max() < 1e-4, ph.pos - settled
    finally:
        ph.close()


def test_a_parked_drone_is_static_until_its_motors_spin_then_flies_as_one_never_parked():
    """Resting with the motors off a drone is made static (PyBullet's contact solver skips it);
    commanded to spin it is dynamic again with its mass and inertia: the same climb as a drone
    never parked, and a drone that lands on it is counted and does not move it."""
    import pybullet as p

    ph = QuadPhysics(np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]]))
    try:
        ph.step(240)
        assert ph.parked.all() and (ph.vel == 0).all()
        assert p.getDynamicsInfo(ph.bodies[0], -1, physicsClientId=ph.client)[0] == 0.0
        lift = np.sqrt(2.0 * CF2X.weight / (4 * CF2X.kf))   # motor speed for twice the weight
        start = ph.pos[0, 2]
        ph.rpm_cmd[0] = lift
        ph.step(1)
        assert not ph.parked[0] and ph.parked[1]
        assert p.getDynamicsInfo(ph.bodies[0], -1, physicsClientId=ph.client)[0] == CF2X.mass
        ph.step(120)
        climbed = ph.pos[0, 2] - start
        fresh = QuadPhysics(np.array([[0.0, 0.0, 0.0]]), options=PhysicsOptions(park=False))
        try:                                    # the same second on the ground, never parked
            fresh.step(240)
            assert not fresh.parked.any()
            start = fresh.pos[0, 2]
            fresh.rpm_cmd[0] = lift
            fresh.step(1)
            fresh.step(120)
            assert climbed == pytest.approx(fresh.pos[0, 2] - start, rel=1e-3) and climbed > 0.2
        finally:
            fresh.close()
        ph.rpm_cmd[0] = 0.0                     # motors off over the parked drone: it falls onto it
        p.resetBasePositionAndOrientation(ph.bodies[0], [2.0, 0.0, 0.3], [0, 0, 0, 1], physicsClientId=ph.client)
        under = ph.pos[1].copy()
        for _ in range(240):
            ph.step(1)
            ph.count_contacts()
        assert ph.collisions_drone == 1 and np.abs(ph.pos[1] - under).max() == 0.0
    finally:
        ph.close()
