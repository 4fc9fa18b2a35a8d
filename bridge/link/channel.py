"""The radio channel every link implementation applies: range, packet loss, latency and jitter.

One model for ``local`` and ``mqtt`` so both links behave alike. Times are *vehicle* seconds;
``time_scale`` (the simulator's speedup) turns them into wall seconds for the event loop.
Range is strict, like the observation builder: a receiver at ``range_m`` or farther never hears
the sender (2-D, the formation plane).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

import numpy as np


@dataclass
class ChannelModel:
    """Which packets get through, and when."""

    range_m: float = 3.0        #: delta_obs: receivers strictly closer than this hear the sender
    loss: float = 0.0           #: probability that one packet to one receiver is lost
    latency_s: float = 0.0      #: mean one-way delay, vehicle seconds
    jitter_s: float = 0.0       #: std-dev of the delay (normal, clipped at zero), vehicle seconds
    time_scale: float = 1.0     #: vehicle seconds per wall second (the simulator's speedup)
    seed: int | None = None
    rng: random.Random = field(init=False, repr=False)

    def __post_init__(self):
        if not (self.range_m > 0 and math.isfinite(self.range_m)):
            raise ValueError(f"link range must be a positive number of metres, got {self.range_m!r}")
        if not 0.0 <= self.loss <= 1.0:
            raise ValueError(f"link loss must be a probability in [0, 1], got {self.loss!r}")
        if self.latency_s < 0 or self.jitter_s < 0:
            raise ValueError("link latency and jitter must be >= 0 seconds")
        if not self.time_scale > 0:
            raise ValueError(f"time_scale must be > 0, got {self.time_scale!r}")
        self.rng = random.Random(self.seed)

    def in_range(self, sender_xy, receiver_xy) -> bool:
        dx, dy = sender_xy[0] - receiver_xy[0], sender_xy[1] - receiver_xy[1]
        return dx * dx + dy * dy < self.range_m * self.range_m

    def in_range_many(self, sender_xy, receivers_xy: np.ndarray) -> np.ndarray:
        """:meth:`in_range` of one sender and ``(N, 2)`` receivers at once, the same arithmetic."""
        dx = sender_xy[0] - receivers_xy[:, 0]
        dy = sender_xy[1] - receivers_xy[:, 1]
        return dx * dx + dy * dy < self.range_m * self.range_m

    def vehicle_delay(self, rng: random.Random | None = None) -> float | None:
        """Vehicle seconds until one packet arrives at one receiver, or None if it is lost
        (drawn from ``rng``, default the channel's own)."""
        rng = rng or self.rng
        if self.loss and rng.random() < self.loss:
            return None
        d = self.latency_s
        if self.jitter_s:
            d = max(0.0, rng.gauss(d, self.jitter_s))
        return d

    def delay(self) -> float | None:
        """Wall-clock seconds until one packet arrives at one receiver, or None if it is lost."""
        d = self.vehicle_delay()
        return None if d is None else d / self.time_scale
