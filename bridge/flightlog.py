"""Per-drone flight logs: one JSON object per line, one file per drone (``drone<i>.jsonl``).

Two kinds of line, both with the vehicle time ``t`` (s)::

    {"t": 12.3, "kind": "decision", "state": "policy", "pos": [x, y, z], "vel": [...],
     "acc": [ax, ay, az], "neighbours": 3, "latency_ms": 0.61, "age_ms": 96.0}
    {"t": 10.0, "kind": "event", "event": "armed", ...}

Positions and accelerations are in the shared ENU frame (m, m/s, m/s²). ``age_ms`` is the oldest
neighbour packet the policy used (decision time minus the packet's vehicle time stamp; ``null``
when it used none).
"""

from __future__ import annotations

import json
from pathlib import Path


class FlightLog:
    def __init__(self, path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "w", buffering=1)   # line by line: a reader follows the flight live

    def _write(self, obj: dict) -> None:
        if self._f is not None:
            self._f.write(json.dumps(obj, separators=(",", ":")) + "\n")

    def decision(self, t, state, pos, vel, axy, az, neighbours: int, latency_s: float,
                 age_s: float | None = None) -> None:
        self._write({"t": round(float(t), 3), "kind": "decision", "state": state,
                     "pos": [round(float(x), 3) for x in pos], "vel": [round(float(x), 3) for x in vel],
                     "acc": [round(float(axy[0]), 4), round(float(axy[1]), 4), round(float(az), 4)],
                     "neighbours": int(neighbours), "latency_ms": round(latency_s * 1e3, 3),
                     "age_ms": None if age_s is None else round(age_s * 1e3, 1)})

    def event(self, t, name: str, **fields) -> None:
        self._write({"t": None if t != t else round(float(t), 3), "kind": "event", "event": name, **fields})

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


def read_log(path) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]
