"""Snapshots of a recorded flight, read back from what ``consdecaf fly`` wrote in its folder.

``trajectory.npz`` gives the sampled positions, HD, distance and swarm size (one row per control
period, NaN for drones out of the swarm); ``summary.json`` the drop-outs and the mission
(destination, spacing, tolerances, link range); ``drone<i>.jsonl`` every decision's velocity,
state, latency and neighbour count, and the events that name the autopilot's mode.

The logs record how many neighbours each drone heard, not which: replay links each drone to that
many of its nearest drones in the swarm within the link's range (live, the page draws what the
endpoints really heard).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..flightlog import read_log
from .snapshot import snapshot

# mission values of flights logged before summary.json carried them (the training defaults)
DEFAULTS = {"destination": [0.0, 10.0], "spacing_m": 1.0, "shape": "default", "formed_tol_m": 0.15,
            "link_range_m": 3.0}


class NotAFlightLog(ValueError):
    """The folder is not one ``consdecaf fly`` wrote."""


class _DroneLog:
    """One drone's decisions as arrays, and its autopilot mode over time from its events."""

    def __init__(self, path: Path):
        lines = read_log(path) if path.exists() else []
        dec = [e for e in lines if e.get("kind") == "decision"]
        self.t = np.array([e["t"] for e in dec], float)
        self.vel = np.array([e["vel"][:2] for e in dec], float).reshape(-1, 2)
        self.state = [e["state"] for e in dec]
        self.latency = [e.get("latency_ms") for e in dec]
        self.neighbours = [e.get("neighbours") for e in dec]
        self.mode_t, self.mode = [], []
        for e in lines:
            if e.get("kind") != "event" or e.get("t") is None:
                continue
            name = {"offboard": e.get("mode"), "hold_mode": e.get("mode"), "land": "LAND",
                    "landed": "LANDED"}.get(e["event"])
            if name:
                self.mode_t.append(e["t"])
                self.mode.append(name)

    def at(self, t: float) -> dict:
        k = int(np.searchsorted(self.t, t + 1e-6)) - 1   # the newest decision at or before t
        m = int(np.searchsorted(self.mode_t, t + 1e-6)) - 1
        if k < 0:
            return {"v": [0.0, 0.0], "state": None, "latency_ms": None, "neighbours": None,
                    "mode": self.mode[m] if m >= 0 else None}
        return {"v": self.vel[k], "state": self.state[k], "latency_ms": self.latency[k],
                "neighbours": self.neighbours[k], "mode": self.mode[m] if m >= 0 else None}


def _links(positions: np.ndarray, alive: np.ndarray, counts: list, range_m: float) -> list[tuple[int, int]]:
    """Who heard whom, guessed from how many each heard: drone i heard its ``counts[i]`` nearest
    drones in the swarm within ``range_m`` (the channel's range); a pair is linked when either
    heard the other."""
    d = np.linalg.norm(positions[:, None, :2] - positions[None, :, :2], axis=-1)
    pairs = set()
    for i in np.nonzero(alive)[0]:
        others = [j for j in np.argsort(d[i]) if j != i and alive[j] and d[i, j] < range_m]
        for j in others[:counts[i] or 0]:
            pairs.add((int(min(i, j)), int(max(i, j))))
    return sorted(pairs)


def load_flight(folder) -> dict:
    """``{"meta": {...}, "frames": [snapshot, ...]}`` for a folder ``consdecaf fly`` wrote;
    :class:`NotAFlightLog` (one line, for people) when it is not one."""
    folder = Path(folder)
    if not folder.is_dir():
        raise NotAFlightLog(f"{folder} is not a folder (give a flight's log folder, e.g. runs/fly-<stamp>/)")
    missing = [f for f in ("trajectory.npz", "summary.json") if not (folder / f).exists()]
    if missing:
        raise NotAFlightLog(f"{folder} is not a flight log: no {' or '.join(missing)} "
                            "(`consdecaf fly` writes them at the end of every flight)")
    try:
        arr = np.load(folder / "trajectory.npz")
        t, pos, hd, dist = arr["t"], arr["positions"], arr["hd"], arr["distance"]
        summary = json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError, KeyError) as exc:
        raise NotAFlightLog(f"{folder}: cannot read its flight log ({exc})") from None
    if not len(t):
        raise NotAFlightLog(f"{folder}: the flight recorded no samples (it ended before the formation flight)")
    mission = {**DEFAULTS, **(summary.get("mission") or {})}
    n = pos.shape[1]
    logs = [_DroneLog(folder / f"drone{i}.jsonl") for i in range(n)]
    t0 = float(t[0])
    drops = [{"t": d["t"], "drone": d["drone"], "reason": d["reason"]} for d in summary.get("dropouts", [])]
    rng = float(mission["link_range_m"])
    last = pos[0].copy()
    frames = []
    for k in range(len(t)):
        alive = np.isfinite(pos[k, :, 0])
        last[alive] = pos[k, alive]
        tr = float(t[k] - t0)
        per = [log.at(float(t[k])) for log in logs]
        links = _links(last, alive, [p["neighbours"] for p in per], rng)
        frames.append(snapshot(
            tr, last, alive, destination=mission["destination"], spacing=mission["spacing_m"], shape=mission["shape"],
            formed_tol=mission["formed_tol_m"], hd=float(hd[k]), distance=float(dist[k]),
            drops=[x for x in drops if x["t"] <= tr + 1e-6],
            velocities=np.array([p["v"] for p in per], float),
            states=[p["state"] if alive[i] else "stopped" for i, p in enumerate(per)],
            modes=[p["mode"] for p in per],
            latency_ms=[p["latency_ms"] if alive[i] else None for i, p in enumerate(per)],
            neighbours=[p["neighbours"] if alive[i] else None for i, p in enumerate(per)], links=links))
    meta = {"source": "replay", "folder": str(folder), "n": n, "formed_tol_m": mission["formed_tol_m"],
            "link_range_m": rng, "dt": float(np.median(np.diff(t))) if len(t) > 1 else 0.1,
            "summary": {k: summary.get(k) for k in ("formed", "final_hd_m", "collisions", "drones_start",
                                                   "drones_end", "flight_time_s", "latency_p50_ms", "outcome")}}
    return {"meta": meta, "frames": frames}
