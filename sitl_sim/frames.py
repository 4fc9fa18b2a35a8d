"""ENU ↔ NED and ENU ↔ geodetic: the only place the simulator converts frames.

World ENU (x east, y north, z up, metres) maps to geodetic coordinates around one shared origin
with the flat-earth (equirectangular) approximation, exact to millimetres over a few km::

    lat = lat0 + degrees(north / R)
    lon = lon0 + degrees(east / (R · cos(radians(lat0))))
    alt = alt0 + up                      (AMSL, metres)      with R = 6378137 m (WGS-84 a)

A client recovers ENU world positions with the inverse; every drone's LOCAL_POSITION_NED is
instead relative to its own home.
"""

from __future__ import annotations

import math

import numpy as np

EARTH_RADIUS = 6378137.0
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


class GeodeticOrigin:
    """The shared origin that maps ENU world metres to latitude, longitude and altitude."""

    def __init__(self, lat: float, lon: float, alt: float):
        self.lat, self.lon, self.alt = float(lat), float(lon), float(alt)
        self._m_per_deg_lat = math.radians(1.0) * EARTH_RADIUS
        self._m_per_deg_lon = self._m_per_deg_lat * math.cos(math.radians(self.lat))

    def to_geodetic(self, enu: np.ndarray):
        """ENU (N, 3) → (lat deg, lon deg, alt m AMSL), each (N,)."""
        enu = np.asarray(enu, float)
        return (self.lat + enu[..., 1] / self._m_per_deg_lat,
                self.lon + enu[..., 0] / self._m_per_deg_lon,
                self.alt + enu[..., 2])

    def to_enu(self, lat, lon, alt) -> np.ndarray:
        return np.stack([(np.asarray(lon) - self.lon) * self._m_per_deg_lon,
                         (np.asarray(lat) - self.lat) * self._m_per_deg_lat,
                         np.asarray(alt) - self.alt], axis=-1)
