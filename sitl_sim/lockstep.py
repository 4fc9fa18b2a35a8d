"""Lockstep with external controllers, over MAVLink only (as PX4 SITL with its simulator).

A vehicle is *gated* once its controller has sent a setpoint, while it is alive, armed and in any
mode but take-off and landing (the hold before OFFBOARD/GUIDED too: a controller that streamed
its hold setpoints late would otherwise lose OFFBOARD to PX4's COM_OF_LOSS_T before flying). The simulator does not advance past the time of
the newest GLOBAL_POSITION_INT it sent to a gated vehicle until a SET_POSITION_TARGET_LOCAL_NED
whose ``time_boot_ms`` is at or past that telemetry's has come back. So the answer to the state
at time T is applied at T however long the controller took: a busy machine slows the flight down
instead of changing it.

A controller that stays silent for ``timeout_s`` wall seconds is treated as lost: the vehicle
takes its offboard-loss failsafe (PX4 Hold, ArduCopter stop in GUIDED) and leaves the gate until
a mode is commanded again, so one stuck controller cannot freeze the others.

Clients that do not stamp their setpoints with the telemetry's ``time_boot_ms`` (the bridge of
this project does) cannot be flown in lockstep: they would time out on every period.
"""

from __future__ import annotations

import numpy as np


class Lockstep:
    """Who owes an answer; the simulator asks :meth:`owing` before every I/O tick."""

    def __init__(self, n: int, timeout_s: float = 1.0):
        if not timeout_s > 0:
            raise ValueError(f"lockstep timeout must be > 0 wall seconds, got {timeout_s}")
        self.timeout_s = float(timeout_s)
        self.answered = np.full(n, -np.inf)   #: newest telemetry time (s) answered by a setpoint
        self.sent = np.full(n, -np.inf)       #: time of the newest GLOBAL_POSITION_INT sent
        self.excluded = np.zeros(n, bool)     #: timed out; back in the gate on the next mode entry
        self.timeouts = np.zeros(n, int)      #: how often each vehicle timed out
        self.waits = 0                        #: I/O ticks that had to wait for an answer
        self.wait_wall_s = 0.0                #: wall seconds spent waiting

    def on_setpoint(self, i: int, stamp_s: float, now: float) -> None:
        """A valid setpoint of vehicle i stamped with ``stamp_s`` (its time_boot_ms) arrived at
        simulated time ``now``; a stamp from the future answers nothing."""
        if stamp_s <= now + 1e-3:
            self.answered[i] = max(self.answered[i], stamp_s)

    def on_mode(self, i: int) -> None:
        """Vehicle i entered a mode by command: a timed-out controller is back in the gate."""
        self.excluded[i] = False

    def gated(self, alive, armed, flying) -> np.ndarray:
        return alive & armed & flying & np.isfinite(self.answered) & ~self.excluded

    def owing(self, alive, armed, flying) -> np.ndarray:
        """Indices of gated vehicles whose newest telemetry is not answered yet (within 2.5 ms:
        ``time_boot_ms`` is whole milliseconds, and I/O ticks are 16.7 ms apart)."""
        late = self.gated(alive, armed, flying) & (self.answered < self.sent - 2.5e-3)
        return np.nonzero(late)[0]

    def exclude(self, i: int) -> None:
        self.excluded[i] = True
        self.timeouts[i] += 1

    def stats(self) -> dict:
        return {"waits": int(self.waits), "wait_wall_s": round(self.wait_wall_s, 3),
                "timeouts": self.timeouts.tolist()}
