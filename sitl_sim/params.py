"""Physical constants of the simulated quadcopter and the autopilot's tunable parameters.

One table per thing, each constant cited, so no magic number hides in the control code.

CF2X (Bitcraze Crazyflie 2.x in X configuration). Sources:
  [GPD] gym-pybullet-drones, ``gym_pybullet_drones/assets/cf2x.urdf`` (J. Panerati et al., 2021),
        whose values come from [F] and [B].
  [F]   J. Förster, "System Identification of the Crazyflie 2.0 Nano Quadrocopter", ETH Zürich,
        BSc thesis, 2015 (thrust/torque coefficients, inertia).
  [B]   Bitcraze, Crazyflie 2.1 datasheet (mass 27 g with battery, 250 mAh 1S LiPo, ~7 min flight).
  [S]   G. Shi et al., "Neural Lander", ICRA 2019 (ground-effect model used by [GPD]).
  [PX4] PX4 sim_gz / gazebo motor model defaults (first-order motor time constant).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

GRAVITY = 9.8  # m/s², as in [GPD]


@dataclass(frozen=True)
class QuadParams:
    """Rigid-body and propulsion constants of one quadcopter (SI units, RPM for motor speed)."""

    mass: float = 0.027                 # kg                    [GPD] [B]
    arm: float = 0.0397                 # m, centre to motor    [GPD]
    ixx: float = 1.4e-5                 # kg m²                 [GPD] [F]
    iyy: float = 1.4e-5                 # kg m²                 [GPD] [F]
    izz: float = 2.17e-5                # kg m²                 [GPD] [F]
    kf: float = 3.16e-10                # N / RPM², thrust      [GPD] [F]
    km: float = 7.94e-12                # N m / RPM², yaw drag  [GPD] [F]
    thrust2weight: float = 2.25         # max thrust / weight   [GPD]
    prop_radius: float = 2.31348e-2     # m                     [GPD]
    collision_radius: float = 0.06      # m, cylinder           [GPD]
    collision_height: float = 0.025     # m, cylinder           [GPD]
    drag_xy: float = 9.1785e-7          # kg/RPM, rotor drag    [GPD]
    drag_z: float = 10.311e-7           # kg/RPM                [GPD]
    ground_effect: float = 11.36859     # coefficient           [GPD] [S]
    downwash: tuple = (2267.18, 0.16, -0.11)  # (c1, c2, c3)    [GPD]
    motor_tau: float = 0.02             # s, first-order lag    [PX4] (gz: 0.0125 up, 0.025 down)
    battery_mah: float = 250.0          # mAh, 1S LiPo          [B]
    hover_current: float = 2.1          # A: 250 mAh / ~7 min   [B]

    @property
    def weight(self) -> float:
        return self.mass * GRAVITY

    @property
    def max_rpm(self) -> float:
        """RPM at which the four motors lift ``thrust2weight`` times the weight ([GPD])."""
        return math.sqrt(self.thrust2weight * self.weight / (4.0 * self.kf))

    @property
    def hover_rpm(self) -> float:
        return math.sqrt(self.weight / (4.0 * self.kf))

    @property
    def max_motor_thrust(self) -> float:
        return self.kf * self.max_rpm ** 2

    @property
    def inertia(self) -> tuple:
        return (self.ixx, self.iyy, self.izz)


CF2X = QuadParams()


def px4_defaults() -> dict:
    """PX4 parameters the simulated autopilot uses, with PX4's names and defaults
    (velocity limits scaled down for a 27 g quad). Exposed over the MAVLink PARAM protocol."""
    return {
        "MIS_TAKEOFF_ALT": 2.5,    # m above home
        "COM_OF_LOSS_T": 1.0,      # s without offboard setpoint → failsafe (Hold)
        "COM_DISARM_LAND": 2.0,    # s landed before auto-disarm
        "COM_DISARM_PRFLT": 10.0,  # s armed on the ground without takeoff before auto-disarm
        "MPC_XY_VEL_MAX": 3.0,     # m/s
        "MPC_Z_VEL_MAX_UP": 1.5,   # m/s
        "MPC_Z_VEL_MAX_DN": 1.0,   # m/s
        "MPC_TKO_SPEED": 1.0,      # m/s climb during takeoff
        "MPC_LAND_SPEED": 0.5,     # m/s descent during land
        "MPC_TILTMAX_AIR": 45.0,   # deg
        "MPC_XY_P": 0.95, "MPC_Z_P": 1.0,
        "MPC_XY_VEL_P_ACC": 1.8, "MPC_XY_VEL_I_ACC": 0.4,
        "MPC_Z_VEL_P_ACC": 4.0, "MPC_Z_VEL_I_ACC": 2.0,
        "MC_ROLL_P": 6.5, "MC_PITCH_P": 6.5, "MC_YAW_P": 2.8,
        "MC_ROLLRATE_P": 40.0, "MC_PITCHRATE_P": 40.0, "MC_YAWRATE_P": 12.0,  # 1/s, times inertia
        "BAT_LOW_THR": 0.15,       # remaining fraction at which the vehicle lands
        "BAT_CAPACITY": 250.0,     # mAh
        "GF_MAX_HOR_DIST": 0.0,    # m from home, 0 = off (sitl_sim.fence)
        "GF_MAX_VER_DIST": 0.0,    # m above home, 0 = off
        "GF_ACTION": 2.0,          # 0 none, 1 warning, 2 Hold, 3 Return, 4 Terminate, 5 Land
        # Missions and Return (sitl_sim.navigator), PX4's names and defaults.
        "NAV_ACC_RAD": 2.0,        # m, waypoint acceptance radius when the item gives none
        "NAV_MC_ALT_RAD": 0.8,     # m, vertical acceptance
        "RTL_RETURN_ALT": 60.0,    # m above the destination, limited by the cone below
        "RTL_CONE_ANG": 45.0,      # deg half-angle of the cone above the destination (0 = none)
        "RTL_MIN_DIST": 10.0,      # m, within this horizontal distance the cone applies
        "RTL_LAND_DELAY": 0.0,     # s hovering at the destination before landing (-1 = hover)
    }


def ardupilot_defaults() -> dict:
    """ArduCopter names for the parameters that differ in the ArduPilot flavour."""
    params = px4_defaults()
    params.update({
        "GUID_TIMEOUT": 3.0,       # s without a velocity/acceleration target → stop (stay GUIDED)
        "DISARM_DELAY": 10.0,      # s armed on the ground before auto-disarm
        "LAND_SPEED": 50.0,        # cm/s
        "PILOT_TKOFF_ALT": 250.0,  # cm (used when NAV_TAKEOFF carries no altitude)
        "FENCE_ENABLE": 0.0,       # sitl_sim.fence
        "FENCE_TYPE": 7.0,         # bit 1 max altitude, bit 2 circle, bit 4 the uploaded fence (polygons, circles)
        "FENCE_RADIUS": 300.0,     # m
        "FENCE_ALT_MAX": 100.0,    # m
        "FENCE_ACTION": 1.0,       # 0 report, 1 RTL or Land, 2 Land, 3 SmartRTL or RTL, 4 Brake, 5 Land
        "WPNAV_RADIUS": 200.0,     # cm, waypoint acceptance radius
        "RTL_ALT": 1500.0,         # cm above home to return at, limited by the cone
        "RTL_CONE_SLOPE": 3.0,     # return altitude at most slope × distance (≥ 2.5 m; < 0.5 = no cone)
        "RTL_CLIMB_MIN": 0.0,      # cm climbed at least before returning
        "RTL_LOIT_TIME": 5000.0,   # ms hovering above home before landing
        # GUIDED velocity/acceleration targets are shaped (sitl_sim.shaping); 0 = sent as they come
        "PSC_JERK_XY": 5.0,        # m/s³, jerk limit of the shaped horizontal path
        "WPNAV_ACCEL": 250.0,      # cm/s², acceleration limit of the shaped horizontal path
    })
    for name in ("GF_MAX_HOR_DIST", "GF_MAX_VER_DIST", "GF_ACTION", "NAV_ACC_RAD", "RTL_RETURN_ALT",
                 "RTL_CONE_ANG", "RTL_MIN_DIST", "RTL_LAND_DELAY"):
        params.pop(name)
    return params
