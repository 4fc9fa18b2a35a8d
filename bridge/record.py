"""What the fleet observes of a flight (for logs and the summary, never for control).

The fleet samples every drone's telemetry once per control period; :class:`FlightRecord`
turns those samples into the summary: formed, time to form, final HD, collisions, minimum
separation, distance to the destination and the recovery time after each drop-out.

Recovery after a drop-out (``recovery_s``) is measured on the remaining swarm only: from the first
sample *after* the drop-out, the time until its HD goes under ``formed_tol`` and stays there for
``recovery_hold_s``; None if it does not before the next drop-out or the end of the flight. The
sample taken at the drop-out's own control period still shows the swarm before it (often formed),
and counting it made recoveries of 0.0 s out of swarms that in fact jumped to 0.6-0.9 m.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from consdecaf.formations import formation
from consdecaf.metrics import hausdorff


def formation_error(xy: np.ndarray, spacing: float = 1.0, shape: str = "default") -> float:
    """Hausdorff distance (m) between centroid-relative positions ``(n, 2)`` and ``formation(n)``."""
    n = len(xy)
    if n < 2:
        return math.nan
    rel = torch.as_tensor(xy - xy.mean(axis=0), dtype=torch.float32)
    return float(hausdorff(rel, formation(n, spacing, shape=shape)))


class FlightRecord:
    def __init__(self, n: int, destination, formed_tol: float, arrive_tol: float, delta_safe: float,
                 spacing: float = 1.0, recovery_hold_s: float = 1.0, shape: str = "default"):
        self.n = n
        self.recovery_hold_s = recovery_hold_s   #: vehicle s the HD must stay under formed_tol to count
        self.destination = np.asarray(destination, float)
        self.formed_tol, self.arrive_tol, self.delta_safe, self.spacing = formed_tol, arrive_tol, delta_safe, spacing
        self.shape = shape   #: formation shape (consdecaf.formations.SHAPES)
        self.t: list[float] = []
        self.positions: list[np.ndarray] = []   # (n, 3), NaN where not in the swarm
        self.hd: list[float] = []
        self.dist: list[float] = []
        self.alive: list[int] = []
        self.drops: list[dict] = []            # {"t", "drone", "reason"}
        self.collisions = 0
        self.min_separation = math.inf
        self.closest_pair: dict | None = None   #: {"drones": [a, b], "t": vehicle s} of min_separation
        self._close_pairs: set = set()
        self.start_positions: np.ndarray | None = None

    def sample(self, t: float, positions: np.ndarray, in_swarm: np.ndarray) -> dict:
        pos = np.where(in_swarm[:, None], positions, np.nan)
        live = positions[in_swarm]
        if self.start_positions is None:
            self.start_positions = live[:, :2].copy()
        hd = formation_error(live[:, :2], self.spacing, self.shape)
        dist = float(np.linalg.norm(live[:, :2].mean(axis=0) - self.destination)) if len(live) else math.nan
        idx = np.nonzero(in_swarm)[0]
        close = set()
        if len(live) >= 2:
            d = np.linalg.norm(live[:, None, :] - live[None, :, :], axis=-1)
            iu = np.triu_indices(len(live), 1)
            k = int(np.argmin(d[iu]))
            if d[iu][k] < self.min_separation:
                self.min_separation = float(d[iu][k])
                self.closest_pair = {"drones": [int(idx[iu[0][k]]), int(idx[iu[1][k]])], "t": t}
            for a, b in zip(*iu):
                if d[a, b] < self.delta_safe:
                    close.add((int(idx[a]), int(idx[b])))
        self.collisions += len(close - self._close_pairs)   # count each approach once
        self._close_pairs = close
        self.t.append(t)
        self.positions.append(pos)
        self.hd.append(hd)
        self.dist.append(dist)
        self.alive.append(int(in_swarm.sum()))
        return {"t": t, "alive": int(in_swarm.sum()), "hd": hd, "distance": dist}

    def drop(self, t: float, drone: int, reason: str) -> None:
        self.drops.append({"t": t, "drone": drone, "reason": reason})

    def _first_formed(self, start: float, end: float = math.inf):
        for t, hd in zip(self.t, self.hd):
            if start <= t < end and hd < self.formed_tol:
                return t
        return None

    def recovery(self, start: float, end: float = math.inf) -> float | None:
        """Vehicle s from ``start`` (a drop-out) until the HD, sampled strictly after it and before
        ``end``, is under ``formed_tol`` and stays so for ``recovery_hold_s``; None if it never does."""
        since = None   # time of the first sample of the current run under tolerance
        for t, hd in zip(self.t, self.hd):
            if t <= start:
                continue
            if t >= end:
                break
            if not hd < self.formed_tol:   # NaN (one drone left) is not formed either
                since = None
                continue
            if since is None:
                since = t
            if t - since >= self.recovery_hold_s - 1e-9:
                return since - start
        return None

    def summary(self) -> dict:
        hd = np.array(self.hd)
        t0 = self.t[0] if self.t else 0.0
        first = None
        formed_t = self._first_formed(t0, self.drops[0]["t"] if self.drops else math.inf)
        if formed_t is not None:
            first = formed_t - t0
        recovery = []
        for k, d in enumerate(self.drops):
            end = self.drops[k + 1]["t"] if k + 1 < len(self.drops) else math.inf
            back = self.recovery(d["t"], end)
            recovery.append({"t": round(d["t"] - t0, 2), "drone": d["drone"], "reason": d["reason"],
                             "alive_after": self.n - k - 1,
                             "recovery_s": None if back is None else round(back, 2)})
        final_hd = float(hd[-1]) if len(hd) else math.nan
        final_dist = self.dist[-1] if self.dist else math.nan
        return {
            "formed": bool(len(hd) and final_hd < self.formed_tol),
            "time_to_form_s": None if first is None else round(first, 2),
            "final_hd_m": round(final_hd, 3),
            "collisions": int(self.collisions),
            "min_separation_m": round(self.min_separation, 3) if math.isfinite(self.min_separation) else None,
            "closest_pair": None if self.closest_pair is None else
            {"drones": self.closest_pair["drones"], "t": round(self.closest_pair["t"] - t0, 2)},
            "distance_to_destination_m": round(final_dist, 3),
            "arrived": bool(final_dist < self.arrive_tol),
            "drones_start": self.n,
            "drones_end": self.alive[-1] if self.alive else 0,
            "flight_time_s": round(self.t[-1] - t0, 2) if self.t else 0.0,
            "dropouts": recovery,
        }

    def arrays(self) -> dict:
        return {"t": np.array(self.t), "positions": np.array(self.positions).reshape(-1, self.n, 3),
                "hd": np.array(self.hd), "distance": np.array(self.dist), "alive": np.array(self.alive)}
