"""The autopilots' own geofence: a circle around home and a ceiling from their parameters, and the
zones of an uploaded fence plan (MAV_MISSION_TYPE_FENCE: inclusion/exclusion circles and polygons).

PX4: ``GF_MAX_HOR_DIST`` / ``GF_MAX_VER_DIST`` (m from home, 0 = off) and ``GF_ACTION``
(0 none, 1 warning, 2 Hold, 3 Return, 4 Terminate, 5 Land); an uploaded fence plan always counts,
and the vehicle must be inside at least one inclusion zone (PX4's ``Geofence::checkPolygons``).
ArduCopter: ``FENCE_ENABLE``, ``FENCE_TYPE`` (bit 1 max altitude, bit 2 circle, bit 4 the uploaded
fence), ``FENCE_RADIUS``, ``FENCE_ALT_MAX`` (m) and ``FENCE_ACTION`` (0 report only, 1 RTL or Land,
2 Land, 3 SmartRTL or RTL or Land, 4 Brake or Land, 5 SmartRTL or Land); the vehicle must be inside
every inclusion zone. Both: outside every exclusion zone. There is no SmartRTL here (RTL instead
for 3, Land for 5). The fence acts once per breach: a vehicle back inside is armed again.
"""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from . import modes as M

# action → internal mode (None: report only)
PX4_ACTIONS = {0: None, 1: None, 2: M.HOLD, 3: M.RTL, 4: "terminate", 5: M.LAND}
ARDUPILOT_ACTIONS = {0: None, 1: M.RTL, 2: M.LAND, 3: M.RTL, 4: M.HOLD, 5: M.LAND}
ZONE_ITEMS = {mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION,
              mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION}
INCLUSIONS = {mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION}
CIRCLES = {mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION}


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


def zones_on(params: dict, ardupilot: bool) -> bool:
    """Whether an uploaded fence plan is checked: always on PX4, FENCE_TYPE bit 4 on ArduCopter."""
    if ardupilot:
        return bool(params.get("FENCE_ENABLE", 0)) and bool(int(params.get("FENCE_TYPE", 7)) & 4)
    return True


def breached(pos: np.ndarray, homes: np.ndarray, hor: float, ver: float) -> np.ndarray:
    """(N,) bool: outside the circle of radius ``hor`` around home, or above ``ver`` over it."""
    d = np.hypot(pos[:, 0] - homes[:, 0], pos[:, 1] - homes[:, 1])
    return (d > hor) | (pos[:, 2] - homes[:, 2] > ver)


class Zones:
    """One vehicle's fence plan in world ENU metres: each zone is ``(inclusion, circle, shape)``
    with ``shape`` (cx, cy, r) for a circle or a ``matplotlib.path.Path`` for a polygon."""

    def __init__(self, zones: list):
        self.zones = zones

    def __bool__(self) -> bool:
        return bool(self.zones)

    def allows(self, xy, every_inclusion: bool) -> bool:
        """Inside the inclusion zones (at least one, or ``every_inclusion``) and outside every
        exclusion zone; True when the plan has no zone at all."""
        included, any_inclusion = [], False
        for inclusion, circle, shape in self.zones:
            if circle:
                inside = np.hypot(xy[0] - shape[0], xy[1] - shape[1]) <= shape[2]
            else:
                inside = bool(shape.contains_point((xy[0], xy[1])))
            if inclusion:
                any_inclusion = True
                included.append(inside)
            elif inside:
                return False
        if not any_inclusion:
            return True
        return all(included) if every_inclusion else any(included)


def zones_from_items(items: list) -> Zones:
    """Zones from fence items ``(command, param1, x, y)`` in upload order (x, y ENU metres).
    Polygon vertices come in runs of ``param1`` vertices each; raises ValueError (for the upload's
    MISSION_ACK) on a polygon whose vertices disagree on their count or has fewer than 3, or a
    circle without a positive radius."""
    zones, k = [], 0
    while k < len(items):
        command, p1, x, y = items[k]
        if command not in ZONE_ITEMS:
            k += 1                                  # e.g. NAV_FENCE_RETURN_POINT: kept, not used here
            continue
        if command in CIRCLES:
            if not p1 > 0:
                raise ValueError(f"fence circle {k}: radius {p1} must be positive")
            zones.append((command in INCLUSIONS, True, (x, y, float(p1))))
            k += 1
            continue
        count = int(p1)
        run = items[k:k + count]
        if count < 3 or len(run) < count or any(c != command or int(q) != count for c, q, _, _ in run):
            raise ValueError(f"fence polygon at item {k}: {count} vertices announced, the items disagree")
        from matplotlib.path import Path     # only when a polygon is uploaded (0.3 s to import)
        zones.append((command in INCLUSIONS, False, Path(np.array([(vx, vy) for _, _, vx, vy in run]))))
        k += count
    return Zones(zones)
