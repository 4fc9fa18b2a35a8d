"""The mission's geofence, checked by every controller on every telemetry sample.

A circle on the ground (shared ENU frame) and a ceiling above home. The check is predictive: a
drone breaches when the point where it would stop — braking at ``brake_decel`` from its current
velocity — lies outside, so the autopilot's hold, which the controller switches to on a breach,
stops it inside the fence instead of a stopping distance beyond it (PX4's GF_PREDICT).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Fence:
    centre: tuple            #: (x, y) ENU, m
    radius: float            #: m
    ceiling: float           #: m above home
    brake_decel: float = 1.0  #: m/s² a hold achieves at least (our simulator's: > 3)

    def __post_init__(self):
        if not (self.radius > 0 and self.ceiling > 0 and self.brake_decel > 0
                and all(math.isfinite(c) for c in self.centre)):
            raise ValueError(f"fence needs a finite centre, radius > 0 and ceiling > 0 (got centre "
                             f"{self.centre}, radius {self.radius}, ceiling {self.ceiling})")

    @classmethod
    def around(cls, points, margin: float, ceiling: float) -> "Fence":
        """The smallest circle centred between the points' extremes that holds them all, plus
        ``margin`` metres (the mission default: every start and the destination)."""
        pts = np.asarray(points, float).reshape(-1, 2)
        centre = (pts.min(axis=0) + pts.max(axis=0)) / 2
        radius = float(np.hypot(*(pts - centre).T).max()) + margin
        return cls((float(centre[0]), float(centre[1])), radius, ceiling)

    def breach(self, position, velocity, rel_alt: float) -> str | None:
        """``"horizontal"``/``"ceiling"`` when the drone's stopping point is outside, else None."""
        p, v = np.asarray(position, float)[:2], np.asarray(velocity, float)[:2]
        speed = float(np.hypot(*v))
        ahead = p + v * (speed / (2 * self.brake_decel)) if speed > 0 else p   # p + v̂ · v²/(2a)
        if math.hypot(ahead[0] - self.centre[0], ahead[1] - self.centre[1]) > self.radius:
            return "horizontal"
        climb = max(0.0, float(velocity[2]))
        if rel_alt + climb ** 2 / (2 * self.brake_decel) > self.ceiling:
            return "ceiling"
        return None

    def describe(self) -> str:
        return (f"circle r {self.radius:.1f} m around ({self.centre[0]:.1f}, {self.centre[1]:.1f}), "
                f"ceiling {self.ceiling:.1f} m")

    def as_dict(self) -> dict:
        return {"centre": [round(c, 3) for c in self.centre], "radius_m": round(self.radius, 3),
                "ceiling_m": round(self.ceiling, 3)}
