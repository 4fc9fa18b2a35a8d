"""Lockstep with external controllers, over MAVLink only (as PX4 SITL with its simulator).

A vehicle is *gated* from its controller's first SET_POSITION_TARGET_LOCAL_NED until it disarms,
while it is alive, in every mode: on the ground before arming, climbing, flying, landing. The
simulator does not advance past the time of the newest GLOBAL_POSITION_INT it sent to a gated
vehicle until a setpoint whose ``time_boot_ms`` is at or past that telemetry's has come back.
So the answer to the state at time T is applied at T however long the controller took, and so is
every command the controller sends before that answer (arm, take-off, a mode, land): a busy
machine slows the flight down instead of changing it. A disarmed vehicle leaves the gate (its
controller may stop answering); a setpoint stamped after the disarm brings it back.

The clock starts only when every vehicle has answered its first telemetry (sent again every
0.1 wall s until then, so a controller that opens its port later still gets it), or
``timeout_s`` wall seconds after the first message from any client: a controller that streams
from its first sample is then gated from the first instant, and its whole flight is a function
of what it sends.

A controller that stays silent for ``timeout_s`` wall seconds is treated as lost: the vehicle
takes its offboard-loss failsafe (PX4 Hold, ArduCopter stop in GUIDED) and leaves the gate until
a mode is commanded again, so one stuck controller cannot freeze the others.

Clients that do not stamp their setpoints with the telemetry's ``time_boot_ms`` (the bridge of
this project does) cannot be flown in lockstep: they would time out on every period.
"""

from __future__ import annotations

import numpy as np

RESOLUTION_S = 2.5e-3   #: ``time_boot_ms`` is whole milliseconds, I/O ticks 16.7 ms apart


class Lockstep:
    """Who owes an answer; the simulator asks :meth:`owing` before every I/O tick."""

    def __init__(self, n: int, timeout_s: float = 1.0):
        if not timeout_s > 0:
            raise ValueError(f"lockstep timeout must be > 0 wall seconds, got {timeout_s}")
        self.timeout_s = float(timeout_s)
        self.answered = np.full(n, -np.inf)   #: newest telemetry time (s) answered by a setpoint
        self.sent = np.full(n, -np.inf)       #: time of the newest GLOBAL_POSITION_INT sent
        self.excluded = np.zeros(n, bool)     #: timed out; back in the gate on the next mode entry
        self.armed = np.zeros(n, bool)        #: armed at the last :meth:`owing`
        self.disarmed_at = np.full(n, -np.inf)   #: simulated time of each vehicle's last disarm
        self.timeouts = np.zeros(n, int)      #: how often each vehicle timed out
        self.waits = 0                        #: I/O ticks that had to wait for an answer
        self.wait_wall_s = 0.0                #: wall seconds spent waiting
        self.started = False                  #: the clock runs (see the module docstring)
        self.first_heard: float | None = None   #: wall time (monotonic) of the first client message

    def on_setpoint(self, i: int, stamp_s: float, now: float) -> None:
        """A valid setpoint of vehicle i stamped with ``stamp_s`` (its time_boot_ms) arrived at
        simulated time ``now``; a stamp from the future, or of the instant it disarmed, answers
        nothing."""
        if stamp_s <= now + 1e-3 and stamp_s > self.disarmed_at[i] + RESOLUTION_S:
            self.answered[i] = max(self.answered[i], stamp_s)

    def on_mode(self, i: int) -> None:
        """Vehicle i entered a mode by command: a timed-out controller is back in the gate."""
        self.excluded[i] = False

    def ready(self, now_wall: float) -> bool:
        """May the clock start: every vehicle answered once, or the start waited long enough."""
        if np.isfinite(self.answered).all():
            return True
        return self.first_heard is not None and now_wall - self.first_heard > self.timeout_s

    def gated(self, alive, armed, now: float) -> np.ndarray:
        fell = self.armed & ~armed            # disarmed since the last look: out of the gate
        self.answered[fell] = -np.inf
        self.disarmed_at[fell] = now
        self.armed = np.asarray(armed, bool).copy()
        return alive & np.isfinite(self.answered) & ~self.excluded

    def owing(self, alive, armed, now: float) -> np.ndarray:
        """Indices of gated vehicles whose newest telemetry is not answered yet (within
        ``RESOLUTION_S``)."""
        late = self.gated(alive, armed, now) & (self.answered < self.sent - RESOLUTION_S)
        return np.nonzero(late)[0]

    def exclude(self, i: int) -> None:
        self.excluded[i] = True
        self.timeouts[i] += 1

    def stats(self) -> dict:
        return {"waits": int(self.waits), "wait_wall_s": round(self.wait_wall_s, 3),
                "timeouts": self.timeouts.tolist()}
