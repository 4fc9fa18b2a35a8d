"""The live view's one data format: a *snapshot* of the swarm at one sample, as JSON-ready dicts.

The bridge builds them from its own state during ``fly`` (:func:`live_snapshot`); a reader of the
flight's logs builds the same ones for replay (:mod:`bridge.view.replay`). The page draws nothing
it cannot find in a snapshot, so a live flight and its replay look the same::

    {"t": 3.1,                          # vehicle s since the policy took over
     "drones": [{"id": 0, "p": [x, y, z], "v": [vx, vy], "alive": true,
                 "state": "policy", "mode": "OFFBOARD", "latency_ms": 0.6, "neighbours": 4}, ...],
     "links": [[0, 1], ...],            # pairs that heard each other recently (either way)
     "targets": [[x, y], ...],          # formation(alive, spacing) at the swarm's centroid
     "centroid": [x, y], "destination": [x, y],
     "hd": 0.42, "distance": 7.9, "alive": 5,
     "drops": [{"t": 4.0, "drone": 3, "reason": "dropped"}, ...],   # every drop-out so far
     "status": "re-forming", "since_drop_s": 0.7}

Positions are ENU metres in the shared frame (``bridge.frames``). A drone out of the swarm keeps
its last known position, ``"alive": false`` (the page greys it out).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np


@lru_cache(maxsize=None)
def _shape(n: int, spacing: float, shape: str = "default") -> np.ndarray:
    from consdecaf.formations import formation

    return formation(n, spacing, shape=shape).double().numpy()


def _num(x, digits: int = 3):
    """A float rounded for the page, or None (JSON has no NaN)."""
    x = float(x)
    return round(x, digits) if math.isfinite(x) else None


def status_words(hd: float, formed_tol: float, drops: list, t: float) -> tuple[str, float | None]:
    """``("formed" | "re-forming" | "forming", seconds since the last drop-out or None)``."""
    since = t - drops[-1]["t"] if drops else None
    if math.isfinite(hd) and hd < formed_tol:
        return "formed", since
    return ("re-forming" if drops else "forming"), since


def snapshot(t: float, positions: np.ndarray, alive: np.ndarray, *, destination, spacing: float,
             formed_tol: float, hd: float, distance: float, drops: list, velocities=None,
             states=None, modes=None, latency_ms=None, neighbours=None, links=(), shape: str = "default") -> dict:
    """One snapshot (see the module docstring).

    ``positions``: ``(n, 3)``, the last known position of every drone; ``alive``: ``(n,)`` bool,
    in the swarm; ``velocities``: ``(n, 2|3)`` or None (zero); ``states``/``modes``/
    ``latency_ms``/``neighbours``: per-drone lists or None (unknown); ``drops``: dicts with ``t``
    in the same time base as ``t``."""
    positions = np.asarray(positions, float)
    alive = np.asarray(alive, bool)
    n = len(positions)
    vel = np.zeros((n, 2)) if velocities is None else np.asarray(velocities, float)[:, :2]
    live = positions[alive & np.isfinite(positions[:, 0])]
    centroid = live[:, :2].mean(axis=0) if len(live) else np.full(2, np.nan)
    targets = (_shape(len(live), float(spacing), shape) + centroid).round(3).tolist() if len(live) >= 2 else []
    drones = []
    for i in range(n):
        drones.append({"id": i, "p": [_num(x, 3) for x in positions[i]], "v": [_num(x, 3) for x in vel[i]],
                       "alive": bool(alive[i]),
                       "state": None if states is None else states[i],
                       "mode": None if modes is None else modes[i],
                       "latency_ms": None if latency_ms is None or latency_ms[i] is None else _num(latency_ms[i], 3),
                       "neighbours": None if neighbours is None else neighbours[i]})
    status, since = status_words(hd, formed_tol, drops, t)
    return {"t": round(float(t), 3), "drones": drones, "links": [list(map(int, p)) for p in links],
            "targets": targets, "centroid": [_num(x) for x in centroid],
            "destination": [_num(x) for x in destination], "hd": _num(hd), "distance": _num(distance),
            "alive": int(alive.sum()), "drops": drops, "status": status,
            "since_drop_s": None if since is None else round(since, 2)}


def _pairs(heard: list[set]) -> list[tuple[int, int]]:
    """Undirected pairs from ``heard[i]`` = the senders drone i heard."""
    return sorted({(min(i, j), max(i, j)) for i, hs in enumerate(heard) for j in hs if j != i})


def live_snapshot(fleet, status: dict) -> dict:
    """A snapshot of a flying :class:`bridge.fleet.Fleet` at the sample ``status`` (what
    ``FlightRecord.sample`` returned, with ``t_rel``). Reads only what the bridge already holds:
    telemetry, controller state, and what each endpoint heard within its neighbour timeout."""
    rec, t0 = fleet.record, fleet.t0
    agents = fleet.agents
    alive = np.asarray(fleet.in_swarm, bool)
    positions = np.array([a.vehicle.telemetry.position for a in agents], float)
    velocities = np.array([a.vehicle.telemetry.velocity for a in agents], float)
    heard = []
    for k, a in enumerate(agents):
        if alive[k]:
            heard.append({int(pk.sender) for pk, _ in a.link.neighbours(a.config.neighbour_timeout_s)})
        else:
            heard.append(set())
    ids = {a.id: k for k, a in enumerate(agents)}   # link sender ids → positions in the list
    heard = [{ids[s] for s in hs if s in ids and alive[ids[s]]} for hs in heard]
    modes = []
    for a in agents:
        fl = a.vehicle.flavour
        modes.append(fl.mode_name(a.vehicle.telemetry.custom_mode) if fl is not None else None)
    drops = [{"t": round(d["t"] - t0, 2), "drone": d["drone"], "reason": d["reason"]} for d in rec.drops]
    return snapshot(status["t_rel"], positions, alive, destination=rec.destination, spacing=rec.spacing,
                    shape=rec.shape, formed_tol=rec.formed_tol, hd=status["hd"], distance=status["distance"], drops=drops,
                    velocities=velocities, states=[a.state for a in agents], modes=modes,
                    latency_ms=[1e3 * a.latencies[-1] if a.latencies and alive[k] else None
                                for k, a in enumerate(agents)],
                    neighbours=[len(h) if alive[k] else None for k, h in enumerate(heard)],
                    links=_pairs(heard))


def record_history(fleet, max_frames: int = 600):
    """Snapshots of the samples recorded so far (positions, HD, distance, swarm size; no links or
    modes), at most ``max_frames`` of them, one at a time (a generator: the server yields to the
    control loop between a few): what a page that connects mid-flight draws first."""
    rec, t0 = fleet.record, fleet.t0
    count = len(rec.t)
    if not count:
        return
    pos = np.array(rec.positions[:count], float)
    step = max(1, math.ceil(count / max_frames))
    last = pos[0].copy()
    for k in range(count):
        alive = np.isfinite(pos[k, :, 0])
        last[alive] = pos[k, alive]
        if k % step and k != count - 1:
            continue
        drops = [{"t": round(d["t"] - t0, 2), "drone": d["drone"], "reason": d["reason"]}
                 for d in rec.drops if d["t"] <= rec.t[k]]
        yield snapshot(rec.t[k] - t0, last, alive, destination=rec.destination, spacing=rec.spacing,
                       shape=rec.shape, formed_tol=rec.formed_tol, hd=rec.hd[k], distance=rec.dist[k], drops=drops)
