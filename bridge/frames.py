"""ENU ↔ NED and geodetic ↔ ENU at the bridge's MAVLink boundary: the only place it converts frames.

Every drone's LOCAL_POSITION_NED is relative to its *own* home, so drones cannot compare them.
The bridge therefore places every drone in one shared ENU frame (x east, y north, z up, metres)
from GLOBAL_POSITION_INT: the local tangent plane of one common geodetic origin on the WGS-84
ellipsoid, computed by ``pymap3d`` (``geodetic2enu`` and its inverse), as ``sitl_sim`` does.

The default origin is PX4 SITL's default home (Zürich), which is also where ``sitl_sim`` puts
ENU (0, 0, 0); pass another one (``--origin lat,lon,alt``) for other vehicles.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import pymap3d

PX4_DEFAULT_ORIGIN = (47.397742, 8.545594, 488.0)  # PX4_HOME_LAT / PX4_HOME_LON / PX4_HOME_ALT
WGS84 = pymap3d.Ellipsoid.from_name("wgs84")       # pymap3d's default, looked up once


def enu_to_ned(v) -> np.ndarray:
    """``(..., 3)`` ENU vector(s) → NED (swap x/y, negate z)."""
    v = np.asarray(v, float)
    if v.ndim == 1:   # one vector, on every setpoint and sample: without stack's overhead
        return np.array((v[1], v[0], -v[2]))
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


ned_to_enu = enu_to_ned  # the swap is its own inverse


@dataclass(frozen=True)
class GeodeticOrigin:
    """The common origin ``(lat°, lon°, alt m AMSL)`` of the shared ENU frame. Only heights
    relative to the origin matter, so altitude AMSL serves as pymap3d's ellipsoidal height."""

    lat: float
    lon: float
    alt: float

    @classmethod
    def parse(cls, text: str) -> "GeodeticOrigin":
        parts = [float(v) for v in text.split(",")]
        if len(parts) != 3 or not all(math.isfinite(p) for p in parts) or abs(parts[0]) > 90:
            raise ValueError(f"origin must be 'lat,lon,alt' (degrees, degrees, metres AMSL), got {text!r}")
        return cls(*parts)

    def to_enu(self, lat, lon, alt) -> np.ndarray:
        """Geodetic (degrees, degrees, metres AMSL) → ENU metres ``(..., 3)``: pymap3d's
        ``geodetic2enu`` with the origin's ECEF position computed once."""
        x, y, z = pymap3d.geodetic2ecef(lat, lon, alt, WGS84)
        x0, y0, z0 = self._ecef
        enu = pymap3d.uvw2enu(x - x0, y - y0, z - z0, self.lat, self.lon)
        return np.array(enu, float) if np.ndim(lat) == 0 else np.stack(enu, axis=-1)

    @functools.cached_property
    def _ecef(self) -> tuple:
        return pymap3d.geodetic2ecef(self.lat, self.lon, self.alt, WGS84)

    def to_geodetic(self, enu) -> tuple:
        """ENU metres ``(..., 3)`` → (lat°, lon°, alt m AMSL), each ``(...)``."""
        e, n, u = np.moveaxis(np.asarray(enu, float), -1, 0)
        return pymap3d.enu2geodetic(e, n, u, self.lat, self.lon, self.alt)


def global_position_int_to_enu(msg, origin: GeodeticOrigin) -> tuple[np.ndarray, np.ndarray, float]:
    """GLOBAL_POSITION_INT → (position ENU (3,), velocity ENU (3,), altitude above home m)."""
    pos = origin.to_enu(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
    vel = np.array((msg.vy * 0.01, msg.vx * 0.01, msg.vz * -0.01))   # NED cm/s → ENU m/s
    return pos, vel, msg.relative_alt * 1e-3
