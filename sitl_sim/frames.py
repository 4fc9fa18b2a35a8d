"""ENU ↔ NED and ENU ↔ geodetic: the only place the simulator converts frames.

World ENU (x east, y north, z up, metres) is the local tangent plane of one shared geodetic
origin on the WGS-84 ellipsoid; ``pymap3d`` does the geodesy (``enu2geodetic`` and its inverse),
so a client that uses the same library recovers ENU world positions exactly. Every drone's
LOCAL_POSITION_NED is instead relative to its own home.
"""

from __future__ import annotations

import math

import numpy as np
import pymap3d
from scipy.spatial.transform import Rotation

# PX4 SITL's default home (Zürich): PX4_HOME_LAT / PX4_HOME_LON / PX4_HOME_ALT.
DEFAULT_ORIGIN = (47.397742, 8.545594, 488.0)


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """(…, 3) ENU vectors → NED."""
    v = np.asarray(v, float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


ned_to_enu = enu_to_ned  # the swap is its own inverse


def yaw_enu_to_ned(yaw: np.ndarray) -> np.ndarray:
    """Heading: ENU yaw (from east, counter-clockwise) ↔ NED yaw (from north, clockwise)."""
    return np.mod(np.pi / 2 - np.asarray(yaw) + np.pi, 2 * np.pi) - np.pi


yaw_ned_to_enu = yaw_enu_to_ned


def euler_frd_ned(rot: np.ndarray):
    """Roll, pitch, yaw (N,) each as MAVLink's ATTITUDE wants them (FRD body in NED), from
    FLU→ENU rotation matrices (N, 3, 3)."""
    roll = np.arctan2(rot[:, 2, 1], rot[:, 2, 2])
    pitch = np.arcsin(np.clip(rot[:, 2, 0], -1.0, 1.0))      # = −pitch_FLU
    yaw = yaw_enu_to_ned(np.arctan2(rot[:, 1, 0], rot[:, 0, 0]))
    return roll, pitch, yaw


def rates_flu_to_frd(omega: np.ndarray) -> np.ndarray:
    return omega * np.array([1.0, -1.0, -1.0])


rates_frd_to_flu = rates_flu_to_frd


def heading_to_enu(v_frd: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """(…, 3) vectors (forward, right, down) in the frame turned by the heading only, as
    MAV_FRAME_BODY_NED/BODY_FRD setpoints and sticks are read → ENU. ``heading``: ENU yaw (…,)."""
    v = np.asarray(v_frd, float)
    c, s = np.cos(heading), np.sin(heading)
    # forward is (cos h, sin h) in ENU, right is (sin h, -cos h)
    return np.stack([v[..., 0] * c + v[..., 1] * s, v[..., 0] * s - v[..., 1] * c, -v[..., 2]], axis=-1)


# A FRD→NED attitude as an FLU→ENU one: R_enu_flu = P · R_ned_frd · D (P swaps NED and ENU, D flips y, z).
_P = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_D = np.diag([1.0, -1.0, -1.0])


def attitude_ned_to_enu(q_wxyz) -> np.ndarray:
    """MAVLink attitude quaternion (w, x, y, z), FRD body in NED, → rotation matrix (3, 3) FLU→ENU,
    the convention of ``QuadPhysics.rot``. Raises ValueError for a zero or non-finite quaternion."""
    w, x, y, z = (float(c) for c in q_wxyz)
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(norm) or norm < 1e-6:
        raise ValueError("attitude quaternion must be finite and non-zero")
    r_ned = Rotation.from_quat([x / norm, y / norm, z / norm, w / norm]).as_matrix()
    return _P @ r_ned @ _D


class GeodeticOrigin:
    """The shared origin (lat°, lon°, alt m AMSL) that maps ENU world metres to geodetic
    coordinates. The simulated world has no geoid: altitude AMSL is pymap3d's ellipsoidal height."""

    def __init__(self, lat: float, lon: float, alt: float):
        self.lat, self.lon, self.alt = float(lat), float(lon), float(alt)

    def to_geodetic(self, enu: np.ndarray):
        """ENU (N, 3) → (lat deg, lon deg, alt m AMSL), each (N,)."""
        e, n, u = np.moveaxis(np.asarray(enu, float), -1, 0)
        return pymap3d.enu2geodetic(e, n, u, self.lat, self.lon, self.alt)

    def to_enu(self, lat, lon, alt) -> np.ndarray:
        """Geodetic (deg, deg, m AMSL) → ENU metres (…, 3)."""
        return np.stack(pymap3d.geodetic2enu(lat, lon, alt, self.lat, self.lon, self.alt), axis=-1)
