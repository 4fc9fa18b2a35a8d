"""The autopilots' own geofence, from their parameters: a circle around home and a ceiling.

PX4: ``GF_MAX_HOR_DIST`` / ``GF_MAX_VER_DIST`` (m from home, 0 = off) and ``GF_ACTION``
(0 none, 1 warning, 2 Hold, 3 Return, 4 Terminate, 5 Land). ArduCopter: ``FENCE_ENABLE``,
``FENCE_TYPE`` (bit 1 max altitude, bit 2 circle), ``FENCE_RADIUS``, ``FENCE_ALT_MAX`` (m) and
``FENCE_ACTION`` (0 report only, 1 RTL or Land, 2 Land, 3 SmartRTL or RTL or Land, 4 Brake or
Land, 5 SmartRTL or Land). This simulator has no Return mode: every return action lands where the
vehicle is (docs/sim.md). The fence acts once per breach: a vehicle back inside is armed again.
"""

from __future__ import annotations

import numpy as np

from . import modes as M

PX4_DEFAULTS = {"GF_MAX_HOR_DIST": 0.0, "GF_MAX_VER_DIST": 0.0, "GF_ACTION": 2.0}
ARDUPILOT_DEFAULTS = {"FENCE_ENABLE": 0.0, "FENCE_TYPE": 7.0, "FENCE_RADIUS": 300.0, "FENCE_ALT_MAX": 100.0,
                      "FENCE_ACTION": 1.0}
# action → internal mode (None: report only)
PX4_ACTIONS = {0: None, 1: None, 2: M.HOLD, 3: M.LAND, 4: "terminate", 5: M.LAND}
ARDUPILOT_ACTIONS = {0: None, 1: M.LAND, 2: M.LAND, 3: M.LAND, 4: M.HOLD, 5: M.LAND}


def limits(params: dict, ardupilot: bool) -> tuple[float, float, object]:
    """(horizontal m, vertical m, action) with inf for an axis that is off."""
    if ardupilot:
        if not params.get("FENCE_ENABLE", 0):
            return np.inf, np.inf, None
        kind = int(params.get("FENCE_TYPE", 7))
        hor = params["FENCE_RADIUS"] if kind & 2 else np.inf
        ver = params["FENCE_ALT_MAX"] if kind & 1 else np.inf
        return float(hor), float(ver), ARDUPILOT_ACTIONS.get(int(params["FENCE_ACTION"]), M.LAND)
    hor = params.get("GF_MAX_HOR_DIST", 0.0) or np.inf
    ver = params.get("GF_MAX_VER_DIST", 0.0) or np.inf
    return float(hor), float(ver), PX4_ACTIONS.get(int(params.get("GF_ACTION", 2)), M.HOLD)


def breached(pos: np.ndarray, homes: np.ndarray, hor: float, ver: float) -> np.ndarray:
    """(N,) bool: outside the circle of radius ``hor`` around home, or above ``ver`` over it."""
    d = np.hypot(pos[:, 0] - homes[:, 0], pos[:, 1] - homes[:, 1])
    return (d > hor) | (pos[:, 2] - homes[:, 2] > ver)
