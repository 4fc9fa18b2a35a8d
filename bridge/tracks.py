"""What the vehicles reported, read back from a flight's MAVLink logs (``drone*.tlog``).

The summary's collisions and separation come from the fleet's samples, once a control period
and only while a drone is in the swarm. A drone that was held, landed or flew on a stale setpoint
meanwhile is not in them; every GLOBAL_POSITION_INT its vehicle sent is in its ``.tlog``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pymavlink import mavutil

from .frames import GeodeticOrigin, global_position_int_to_enu


def track(tlog: Path, origin: GeodeticOrigin) -> dict[int, np.ndarray]:
    """``{time_boot_ms: ENU position (3,)}`` of every GLOBAL_POSITION_INT in one ``.tlog``."""
    log = mavutil.mavlink_connection(str(tlog))
    points = {}
    try:
        while (m := log.recv_match(type="GLOBAL_POSITION_INT")) is not None:
            if m.lat or m.lon:
                points[m.time_boot_ms] = global_position_int_to_enu(m, origin)[0]
    finally:
        log.close()
    return points


def longest_silence(tlog: Path) -> tuple[float, float]:
    """``(start s, length s)`` of the longest vehicle-time gap between two consecutive
    SET_POSITION_TARGET_LOCAL_NED the controller sent (each stamped with the telemetry time it
    answers): how long its vehicle flew on one stale setpoint. ``(nan, 0)`` for fewer than two."""
    log = mavutil.mavlink_connection(str(tlog))
    stamps = []
    try:
        while (m := log.recv_match(type="SET_POSITION_TARGET_LOCAL_NED")) is not None:
            stamps.append(m.time_boot_ms * 1e-3)
    finally:
        log.close()
    if len(stamps) < 2:
        return float("nan"), 0.0
    gaps = np.diff(stamps)
    k = int(np.argmax(gaps))
    return stamps[k], float(gaps[k])


def tracks(out: Path, origin: GeodeticOrigin) -> list[dict[int, np.ndarray]]:
    """The track of every ``drone*.tlog`` in a flight's folder, in file-name order."""
    return [track(p, origin) for p in sorted(Path(out).glob("drone*.tlog"))]


def closest_pair(all_tracks: list[dict], above: float = -np.inf) -> tuple[float, float | None, tuple | None]:
    """``(distance m, vehicle time s, (i, j))`` of the closest two drones at one vehicle time,
    over every position both reported at that time, both higher than ``above`` (ENU z, m; e.g.
    0.5 leaves out a drone landing beside one on the ground). Only meaningful where the vehicles
    share one clock (one simulator); ``(inf, None, None)`` when no two reported at the same time."""
    best = (np.inf, None, None)
    for i in range(len(all_tracks)):
        for j in range(i + 1, len(all_tracks)):
            common = sorted(all_tracks[i].keys() & all_tracks[j].keys())
            if not common:
                continue
            a = np.array([all_tracks[i][t] for t in common])
            b = np.array([all_tracks[j][t] for t in common])
            d = np.where((a[:, 2] > above) & (b[:, 2] > above), np.linalg.norm(a - b, axis=1), np.inf)
            k = int(np.argmin(d))
            if d[k] < best[0]:
                best = (float(d[k]), common[k] * 1e-3, (i, j))
    return best


def closest_to(all_tracks: list[dict], k: int, since_s: float = -np.inf, above: float = -np.inf) -> float:
    """The closest any other drone came (m) to drone ``k`` from vehicle time ``since_s`` on, both
    higher than ``above`` (as in :func:`closest_pair`)."""
    best = np.inf
    for j, other in enumerate(all_tracks):
        if j != k:
            for t in all_tracks[k].keys() & other.keys():
                a, b = all_tracks[k][t], other[t]
                if t * 1e-3 >= since_s and a[2] > above and b[2] > above:
                    best = min(best, float(np.linalg.norm(a - b)))
    return best


def beyond_fence(all_tracks: list[dict], fence: dict) -> float:
    """How far (m) the farthest drone ever got beyond the fence's circle (negative: inside);
    ``fence`` as in ``summary.json``."""
    c, r = np.array(fence["centre"]), fence["radius_m"]
    worst = -np.inf
    for tr in all_tracks:
        if tr:
            xy = np.array(list(tr.values()))[:, :2]
            worst = max(worst, float(np.hypot(*(xy - c).T).max() - r))
    return worst
