"""The simulator's and the bridge's frame modules: two thin faces of one geodesy (pymap3d), so a
drone the simulator places at an ENU point is where the bridge reads it, over a whole flying field."""

import numpy as np
import pymap3d

from bridge import frames as bridge_frames
from sitl_sim import frames as sim_frames

ORIGIN = (-35.363262, 149.165237, 584.0)   # ArduPilot SITL's home: southern hemisphere, east longitude


def test_simulator_and_bridge_agree_with_each_other_and_pymap3d_over_a_kilometre():
    rng = np.random.default_rng(0)
    enu = np.concatenate([rng.uniform(-1000.0, 1000.0, (64, 3)) * [1, 1, 0.05],
                          [[1000.0, 0.0, 0.0], [0.0, 1000.0, 0.0], [-707.0, 707.0, 30.0]]])
    sim, bridge = sim_frames.GeodeticOrigin(*ORIGIN), bridge_frames.GeodeticOrigin(*ORIGIN)
    geo = np.stack(sim.to_geodetic(enu), axis=-1)
    ref = np.stack(pymap3d.enu2geodetic(*enu.T, *ORIGIN), axis=-1)
    m_per_deg = np.radians(1.0) * 6.4e6
    assert np.abs(geo[:, :2] - ref[:, :2]).max() * m_per_deg < 1e-3 and np.abs(geo[:, 2] - ref[:, 2]).max() < 1e-3
    back = bridge.to_enu(*geo.T)                   # what the bridge reads from the simulator's telemetry
    assert back.shape == enu.shape and np.abs(back - enu).max() < 1e-3
    assert np.abs(sim.to_enu(*geo.T) - back).max() < 1e-3
    assert np.abs(np.stack(bridge.to_geodetic(enu), axis=-1) - geo).max() * m_per_deg < 1e-3
    one = bridge.to_enu(*geo[0])                   # scalars in, one (3,) vector out
    assert one.shape == (3,) and np.allclose(one, enu[0], atol=1e-3)


def test_enu_ned_swap_is_the_same_on_both_sides():
    v = np.array([[1.0, 2.0, 3.0], [-4.0, 5.0, -6.0]])
    assert np.array_equal(sim_frames.enu_to_ned(v), [[2.0, 1.0, -3.0], [5.0, -4.0, 6.0]])
    assert np.array_equal(bridge_frames.enu_to_ned(v), sim_frames.enu_to_ned(v))
    assert np.array_equal(bridge_frames.ned_to_enu(bridge_frames.enu_to_ned(v)), v)


def test_attitude_quaternion_and_heading_frame_to_enu():
    from scipy.spatial.transform import Rotation

    # NED yaw 90° (east), pitch -10° (nose down), roll 5° (right wing down), as MAVSDK builds it
    x, y, z, w = Rotation.from_euler("ZYX", [90, -10, 5], degrees=True).as_quat()
    rot = sim_frames.attitude_ned_to_enu([w, x, y, z])
    assert np.allclose(rot @ rot.T, np.eye(3))
    assert abs(np.arctan2(rot[1, 0], rot[0, 0])) < 1e-9       # nose east: ENU heading 0
    axis = rot[:, 2]                                          # thrust axis leans forward (east), right (south)
    assert axis[0] > 0.15 and axis[1] < -0.05 and axis[2] > 0.95
    # Heading north: forward is north, right is east, down is -up.
    assert np.allclose(sim_frames.heading_to_enu(np.array([1.0, 0.5, -0.2]), np.pi / 2), [0.5, 1.0, 0.2])
    assert np.allclose(sim_frames.rates_frd_to_flu(sim_frames.rates_flu_to_frd(np.array([1.0, 2.0, 3.0]))),
                       [1.0, 2.0, 3.0])
