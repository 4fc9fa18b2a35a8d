"""The ArduPilot flavour's shaping of GUIDED velocity/acceleration targets (sitl_sim.shaping), as
ArduCopter's position controller does with PSC_JERK_XY and WPNAV_ACCEL."""

from __future__ import annotations

import numpy as np
import pytest

from sitl_sim.params import ardupilot_defaults
from sitl_sim.shaping import GuidedShaping, sqrt_controller

DT = 0.004   # a control tick


def _run(shaping, seconds):
    out = []
    for _ in range(int(round(seconds / DT))):
        v, a = shaping.update(DT)
        out.append((v[0].copy(), a[0].copy()))
    return out


def test_an_acceleration_target_is_reached_along_the_jerk_limit_and_not_overshot():
    s = GuidedShaping(1, ardupilot_defaults())            # PSC_JERK_XY 5 m/s³
    s.target(0, (np.nan, np.nan), (0.0, 2.0), np.zeros(3))
    path = _run(s, 1.0)
    a = np.array([p[1][1] for p in path])
    assert a[int(0.2 / DT) - 1] == pytest.approx(1.0, abs=0.03)   # 5 m/s³ · 0.2 s
    assert a[int(0.4 / DT)] == pytest.approx(2.0, abs=1e-6) and a.max() <= 2.0 + 1e-9
    assert np.abs(np.diff(a)).max() <= 5.0 * DT + 1e-9
    assert path[-1][0][1] == pytest.approx(2.0 * (1.0 - 0.2), abs=0.02)   # v = ∫a: the ramp costs 0.2 s


def test_a_velocity_target_is_approached_with_time_constant_one_over_kpa():
    prm = ardupilot_defaults()
    s = GuidedShaping(1, prm)
    s.target(0, (1.0, 0.0), (np.nan, np.nan), np.zeros(3))
    path = _run(s, 4.0)
    v = np.array([p[0][0] for p in path])
    a = np.array([p[1][0] for p in path])
    kpa = prm["PSC_JERK_XY"] / (prm["WPNAV_ACCEL"] / 100)        # 2 /s
    assert a.max() <= prm["WPNAV_ACCEL"] / 100 + 1e-9
    t63 = (np.argmax(v >= 0.63) + 1) * DT
    assert 1 / kpa < t63 < 1 / kpa + 0.4                          # the time constant, after the jerk ramp
    assert v[-1] == pytest.approx(1.0, abs=0.01) and v.max() < 1.02


def test_sqrt_controller_is_linear_then_square_root():
    e = np.array([[0.5, 0.0], [0.0, 3.0]])
    out = sqrt_controller(e, 2.0, 5.0, 0.01)                     # linear up to 5 / 2² = 1.25 m/s
    assert out[0] == pytest.approx([1.0, 0.0])
    assert out[1] == pytest.approx([0.0, np.sqrt(2 * 5.0 * (3.0 - 0.625))])


def _velocity_after(autopilot, jerk, seconds=0.3):
    from pymavlink.dialects.v20 import common as mavlink

    from bridge_helpers import free_udp_block
    from sitl_sim.modes import OFFBOARD
    from sitl_sim.sim import Simulator

    sim = Simulator(1, speedup=0, autopilot=autopilot, vehicle_base=free_udp_block(1), client_base=free_udp_block(1))
    try:
        if jerk is not None:
            sim.set_param("PSC_JERK_XY", jerk)
        ap, pos = sim.autopilot, sim.physics.pos
        if autopilot == "ardupilot":
            ap.set_mode(0, ap.modes.encode(OFFBOARD), pos)
        assert ap.arm(0, pos) == mavlink.MAV_RESULT_ACCEPTED
        assert ap.takeoff(0, 2.0, pos) == mavlink.MAV_RESULT_ACCEPTED
        sim.run_for(6.0)
        if autopilot == "px4":
            ap.setpoint(0, (np.nan,) * 3, (np.nan,) * 3, (0.0, 0.0, 0.0), None)
            ap.set_mode(0, ap.modes.encode(OFFBOARD), pos)
        v0 = sim.physics.vel[0, 1]
        for _ in range(int(round(seconds / 0.1))):                # the bridge's 10 Hz, 2 m/s² north
            ap.setpoint(0, (np.nan,) * 3, (np.nan,) * 3, (0.0, 2.0, 0.0), None)
            sim.run_for(0.1)
        return sim.physics.vel[0, 1] - v0, sim.autopilot.shaping
    finally:
        sim.close()


def test_the_ardupilot_flavour_shapes_acceleration_targets_unless_psc_jerk_xy_is_0():
    shaped, shaping = _velocity_after("ardupilot", None)
    raw, _ = _velocity_after("ardupilot", 0.0)
    px4, none = _velocity_after("px4", None)
    assert shaping is not None and none is None
    # a jerk-limited ramp to 2 m/s² (0.4 s) gains far less speed in 0.3 s than a 0.15 s lag does
    assert shaped < 0.7 * raw and raw == pytest.approx(px4, abs=0.05)
    assert 0.0 < shaped < 0.5 * 5.0 * 0.3 ** 2 + 0.02                # never ahead of the ramp itself
