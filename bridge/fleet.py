"""Fleet orchestration: N controllers in one process, from the ground to the ground.

connect all → wait until every vehicle is ready → arm and take off to the formation altitude →
stream hold setpoints and enter OFFBOARD (PX4) / GUIDED (ArduPilot) → the policy flies the
formation to the destination (dropping one drone every ``drop_every`` control periods down to
``drop_floor``) → hold → land → disarm.

The fleet *observes* every vehicle's telemetry for the progress line and the summary, but tells
no controller anything during the flight: a drone that drops out (or whose telemetry stops for
``telemetry_timeout_s`` — "lost") just stops publishing, and its neighbours notice only because
its packets stop arriving. Cancelling :meth:`Fleet.run` (Ctrl-C) lands every drone still up.
"""

from __future__ import annotations

import asyncio
import math
import random
from dataclasses import dataclass

import numpy as np

from .agent import STOPPED, Agent
from .record import FlightRecord
from .vehicle import VehicleError


@dataclass
class MissionConfig:
    drop_every: int = 100          #: control periods between drop-outs (0 = none)
    drop_floor: int = 5            #: never drop below this many drones
    hold_s: float = 2.0            #: formed at the destination this long (vehicle s) → done
    max_time_s: float = 0.0        #: formation flight limit (vehicle s); 0 = drops + form_time_s
    form_time_s: float = 30.0      #: with max_time_s 0: vehicle s allowed beyond the drop-outs to form and hold
    formed_tol: float = 0.15       #: HD under this (m) counts as formed (training formed_tol)
    arrive_tol: float = 0.5        #: centroid this close to the destination counts as arrived
    delta_safe: float = 0.3        #: closer than this counts as a collision (m)
    spacing: float = 1.0           #: formation slot spacing (m)
    shape: str = "default"         #: formation shape (consdecaf.formations.SHAPES)
    recovery_hold_s: float = 1.0   #: re-formed after a drop-out = HD under formed_tol this long (vehicle s)
    connect_timeout: float = 10.0  #: wall s to wait for each vehicle's heartbeat and position
    takeoff_timeout: float = 30.0  #: wall s to reach the formation altitude
    land_timeout: float = 30.0     #: wall s to land
    seed: int = 0                  #: which drone drops out next
    settle_s: float = 1.0          #: hold this long (vehicle s) after take-off before the policy
    #: scheduled drop-outs ``(drone id, vehicle s after the hand-over)``, besides ``drop_every``
    #: (``consdecaf agent --drop-at``: a drone that leaves a swarm spread over processes)
    drops: tuple = ()


class Fleet:
    def __init__(self, agents: list[Agent], mission: MissionConfig, progress=None, notice=None, fence=None,
                 roll_call=None):
        """``notice(text)``: one line for the person watching (failsafes); ``fence``: a
        :class:`bridge.fence.Fence`, a function ``(start_xy, destination) → Fence`` evaluated at
        the hand-over, or None (no bridge fence); ``roll_call``: a coroutine function awaited
        after take-off, before the hand-over, while the drones hold (a swarm spread over
        processes waits there for its other drones, :mod:`bridge.link.rollcall`)."""
        self.agents, self.mission, self.progress, self.notice = agents, mission, progress, notice
        self.roll_call = roll_call
        self.fence_spec, self.fence = fence, None
        self._pending_drop: int | None = None
        cfg = agents[0].config
        self.dt, self.speedup = cfg.dt, cfg.speedup
        self.record = FlightRecord(len(agents), cfg.destination, mission.formed_tol, mission.arrive_tol,
                                   mission.delta_safe, mission.spacing, mission.recovery_hold_s, mission.shape)
        self.rng = random.Random(mission.seed)
        self.in_swarm = np.zeros(len(agents), bool)
        self.airborne: set[int] = set()
        self.outcome = "not started"
        self._landing: dict[int, asyncio.Task] = {}
        #: ``fn(fleet, status)`` after every recorded sample (the live view); must return quickly
        self.observers: list = []
        # In lockstep (and with every drone here) the hand-over is decided at a sample as well
        # (``_on_ground_sample``): a flight is then a function of its seed, ground phase included.
        self._lockstep = cfg.lockstep
        self._stepped = cfg.lockstep and roll_call is None
        self._flying = False
        self._sample_due = False   # an _on_sample is scheduled for the end of this loop turn
        self._handed_over = asyncio.Event()
        self._done = asyncio.Event()
        self._error: BaseException | None = None

    async def run(self) -> dict:
        listeners = [(a.vehicle.position_listeners, lambda tel: self._on_telemetry()) for a in self.agents]
        for lst, f in listeners:   # after each controller's own: a vehicle's sample is answered first
            lst.append(f)
        try:
            await self._connect()
            await self._take_off()
            if self.roll_call is not None:
                await self.roll_call()
            await self._fly()
            if self.outcome != "failsafe":
                self.outcome = "completed"
        except asyncio.CancelledError:
            self.outcome = "interrupted"
            await asyncio.shield(self._land_all())
            raise
        except BaseException:
            self.outcome = "failed"
            await self._land_all()
            raise
        else:
            await self._land_all()
        finally:
            for lst, f in listeners:
                lst.remove(f)
            for a in self.agents:
                a.release("end")
                a.close()
        return self.record.summary()

    async def _connect(self) -> None:
        results = await asyncio.gather(*(a.connect(self.mission.connect_timeout) for a in self.agents),
                                       return_exceptions=True)
        errors = [r for r in results if isinstance(r, BaseException)]
        if errors:
            raise errors[0]
        flavours = {a.vehicle.flavour.name for a in self.agents}
        self.flavour = "/".join(sorted(flavours))

    async def _take_off(self) -> None:
        async def one(a: Agent):
            self.airborne.add(a.id)
            await a.take_off(self.mission.takeoff_timeout)

        results = await asyncio.gather(*(one(a) for a in self.agents), return_exceptions=True)
        errors = [r for r in results if isinstance(r, BaseException)]
        if errors:
            raise errors[0]

    def _positions(self, t: float | None = None) -> np.ndarray:
        """Every drone's latest position; with ``t``, carried to that vehicle time along its
        velocity (free-running, the drones' latest samples are of different instants)."""
        tels = [a.vehicle.telemetry for a in self.agents]
        pos = np.array([tel.position for tel in tels])
        if t is not None:
            lag = np.array([t - tel.time_s if np.isfinite(tel.time_s) else 0.0 for tel in tels])
            pos = pos + np.array([tel.velocity for tel in tels]) * lag[:, None]
        return pos

    def _now(self) -> float:
        times = [a.vehicle.telemetry.time_s for a, up in zip(self.agents, self.in_swarm) if up]
        return max(times) if times else math.nan

    def _remove(self, k: int, t: float, reason: str) -> None:
        agent = self.agents[k]
        agent.release(reason)
        self.in_swarm[k] = False
        self.record.drop(t, k, reason)
        if self._pending_drop == k:
            self._pending_drop = None
        if reason == "dropped" or reason.startswith("failsafe"):
            # a drone that stopped publishing is invisible to the others: take it out of their way
            agent.schedule_land(agent.stopped_t)
            self._landing[k] = asyncio.ensure_future(self._land_one(agent))
        # A lost drone stays in ``airborne``: if its telemetry comes back (a reboot, a radio
        # outage), it is landed then (see ``_land_returned``) instead of being left hovering.

    def _on_telemetry(self) -> None:
        """After every drone's telemetry sample: the hand-over, then the formation flight. In
        free-running flight the check runs once per turn of the event loop, after every sample
        (and batched decision, ``bridge.batch``) of that turn: it looks at every drone, so once
        per sample it would cost the square of the fleet size per period. In lockstep it runs on
        every sample, so that what it records does not depend on which samples share a turn."""
        if self._flying and self._lockstep:
            self._checked(self._on_sample)
        elif self._flying:
            if not self._sample_due:
                self._sample_due = True
                asyncio.get_running_loop().call_soon(self._end_of_turn)
        elif self._stepped:
            self._checked(self._on_ground_sample)

    def _end_of_turn(self) -> None:
        self._sample_due = False
        self._checked(self._on_sample)

    def _checked(self, step) -> None:
        try:
            step()
        except Exception as exc:   # surfaces in _fly, not in a datagram callback
            self._error = exc
            self._done.set()

    def _on_ground_sample(self) -> None:
        """Lockstep: hand over at the first sample every drone has reported after the last of
        them entered OFFBOARD/GUIDED (its controller's ``airborne_t``, set while that sample
        was held, so before any later sample came), with every position of that instant."""
        ready = [a.airborne_t for a in self.agents]
        if any(r is None for r in ready):
            return
        times = {a.vehicle.telemetry.time_s for a in self.agents}
        if len(times) == 1 and (t := times.pop()) > max(ready):
            self._hand_over(t)

    def _hand_over(self, t: float) -> None:
        """Every controller flies the policy from ``t + settle_s``; sampling starts there."""
        m = self.mission
        self.in_swarm[:] = True
        # one hand-over instant for every controller, after a second of hold to settle the climb
        self.t0 = round(t + m.settle_s, 3)
        positions = self._positions()
        self.fence = self.fence_spec(positions[:, :2], self.agents[0].config.destination) \
            if callable(self.fence_spec) else self.fence_spec
        for a in self.agents:
            a.config.fence = self.fence
            a.engage(self.t0)
        slots = {a.id: a for a in self.agents}
        for drone, after in m.drops:
            if drone in slots:
                slots[drone].schedule_release(self.t0 + after, "dropped")
        drops_possible = max(0, len(self.agents) - m.drop_floor) if m.drop_every else 0
        self._max_time = m.max_time_s or (drops_possible * m.drop_every * self.dt + m.form_time_s)
        self._next_drop = m.drop_every if drops_possible else None
        self._next_sample = self.t0
        self._held_since = None
        self._flying = True
        self._handed_over.set()

    async def _fly(self) -> None:
        """Formation flight. The hand-over, sampling, drop-outs and the end are decided on
        telemetry, at vehicle times (``_on_ground_sample``, ``_on_sample``), so a flight in
        lockstep is the same however busy the machine is; this loop only watches for drones
        whose telemetry stopped in wall time."""
        if self._stepped:
            while not self._handed_over.is_set():
                try:
                    await asyncio.wait_for(self._handed_over.wait(), 0.5)
                except asyncio.TimeoutError:
                    pass
                if self._error is not None:
                    raise self._error
                if any(a.lost() for a in self.agents):
                    raise VehicleError("telemetry lost before the hand-over")
        else:
            self.in_swarm[:] = True
            self._hand_over(self._now())
        while not self._done.is_set():
            try:
                await asyncio.wait_for(self._done.wait(), 0.5 * self.dt / self.speedup)
            except asyncio.TimeoutError:
                pass
            if self._error is not None:
                raise self._error
            for k, a in enumerate(self.agents):
                if self.in_swarm[k] and a.lost():
                    self._remove(k, self._now() if self.in_swarm.sum() > 1 else self._next_sample, "lost")
            self._land_returned()
            if self.in_swarm.sum() == 0:
                if any(a.failsafe for a in self.agents):
                    self.outcome = "failsafe"
                    return   # every drone is held (and landed): the flight ends, safely
                if all(a.stop_reason == "dropped" for a in self.agents):
                    return   # every drone left as scheduled (an agent process's own drone)
                raise VehicleError("every drone was lost")

    def _on_sample(self) -> None:
        """Called on every drone's telemetry: once all drones in the swarm have reported the next
        sample time, record it, take out stopped drones, schedule the next drop-out, end."""
        if self._done.is_set():
            return
        m, dt = self.mission, self.dt
        swarm = np.nonzero(self.in_swarm)[0]
        if not len(swarm):
            return
        times = np.array([self.agents[k].vehicle.telemetry.time_s for k in swarm])
        newest = float(np.nanmax(times)) if np.isfinite(times).any() else math.nan
        for k, t_k in zip(swarm, times):   # a drone the others have left behind in vehicle time
            if not newest - t_k <= self.agents[k].config.telemetry_timeout_s:
                self._remove(int(k), newest, "lost")
        for k in np.nonzero(self.in_swarm)[0]:   # stopped by themselves: drop-out or a failsafe
            a = self.agents[k]
            if a.state == STOPPED:
                at = a.failsafe["t"] if a.failsafe else (a.release_at[0] if a.release_at else newest)
                self._remove(int(k), at, a.stop_reason or "stopped")
                if a.failsafe and self.notice is not None:
                    self.notice(f"drone {k}: failsafe ({a.failsafe['reason']}) at t={at - self.t0:.1f}s, "
                                "switched to hold; the swarm goes on without it")
        swarm = np.nonzero(self.in_swarm)[0]
        if not len(swarm):
            return
        t = float(min(self.agents[k].vehicle.telemetry.time_s for k in swarm))
        if t < self._next_sample - 0.25 * dt:
            return
        self._next_sample = max(self._next_sample + dt, t + 0.75 * dt)
        status = self.record.sample(t, self._positions(t), self.in_swarm)
        step = int(round((t - self.t0) / dt))
        status.update(step=step, t_rel=t - self.t0)
        if self.progress is not None:
            self.progress(status)
        if self._next_drop is not None and len(swarm) <= m.drop_floor:
            self._next_drop = None   # failsafes or losses took the swarm to the floor already
        for observe in self.observers:
            observe(self, status)
        if self._next_drop is not None and step + 1 >= self._next_drop and self._pending_drop is None:
            # chosen one period ahead, so the victim stops at the drop-out instant itself
            victim = self.rng.choice([int(k) for k in swarm])
            self.agents[victim].schedule_release(self.t0 + self._next_drop * dt, "dropped")
            self._pending_drop = victim
            more = len(swarm) - 1 > m.drop_floor
            self._next_drop = self._next_drop + m.drop_every if more else None
        done_dropping = self._next_drop is None and self._pending_drop is None
        good = status["hd"] < m.formed_tol and status["distance"] < m.arrive_tol
        self._held_since = (self._held_since if self._held_since is not None else t) if good else None
        if (done_dropping and self._held_since is not None and t - self._held_since >= m.hold_s) \
                or t - self.t0 >= self._max_time:
            for k in swarm:   # hold now, land at the next sample (lockstep: that very instant)
                self.agents[k].hold()
                self.agents[k].schedule_land(t)
            self._done.set()

    def _land_returned(self) -> None:
        """Land every lost drone whose telemetry is back: it is out of the swarm (no one flies it,
        its autopilot holds after the setpoints stopped), so it must not stay up among the others."""
        for k, a in enumerate(self.agents):
            if (not self.in_swarm[k] and k in self.airborne and k not in self._landing
                    and a.stop_reason == "lost" and not a.lost()):
                a.event("telemetry_back")
                self._landing[k] = asyncio.ensure_future(self._land_one(a))

    async def _land_one(self, agent: Agent) -> None:
        try:
            await agent.land(self.mission.land_timeout)
        except Exception:
            pass
        self.airborne.discard(agent.id)

    async def _land_all(self) -> None:
        up = [a for a in self.agents if a.id in self.airborne and a.id not in self._landing and not a.lost()]
        for a in up:
            a.hold()
        tasks = [self._land_one(a) for a in up] + list(self._landing.values())
        await asyncio.gather(*tasks, return_exceptions=True)
