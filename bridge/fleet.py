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
    max_time_s: float = 0.0        #: formation flight limit (vehicle s); 0 = drops + 30 s
    formed_tol: float = 0.15       #: HD under this (m) counts as formed (training formed_tol)
    arrive_tol: float = 0.5        #: centroid this close to the destination counts as arrived
    delta_safe: float = 0.3        #: closer than this counts as a collision (m)
    spacing: float = 1.0           #: formation slot spacing (m)
    recovery_hold_s: float = 1.0   #: re-formed after a drop-out = HD under formed_tol this long (vehicle s)
    connect_timeout: float = 10.0  #: wall s to wait for each vehicle's heartbeat and position
    takeoff_timeout: float = 30.0  #: wall s to reach the formation altitude
    land_timeout: float = 30.0     #: wall s to land
    seed: int = 0                  #: which drone drops out next


class Fleet:
    def __init__(self, agents: list[Agent], mission: MissionConfig, progress=None):
        self.agents, self.mission, self.progress = agents, mission, progress
        cfg = agents[0].config
        self.dt, self.speedup = cfg.dt, cfg.speedup
        self.record = FlightRecord(len(agents), cfg.destination, mission.formed_tol, mission.arrive_tol,
                                   mission.delta_safe, mission.spacing, mission.recovery_hold_s)
        self.rng = random.Random(mission.seed)
        self.in_swarm = np.zeros(len(agents), bool)
        self.airborne: set[int] = set()
        self.outcome = "not started"
        self._landing: dict[int, asyncio.Task] = {}

    async def run(self) -> dict:
        try:
            await self._connect()
            await self._take_off()
            await self._fly()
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

    def _positions(self) -> np.ndarray:
        return np.array([a.vehicle.telemetry.position for a in self.agents])

    def _now(self) -> float:
        times = [a.vehicle.telemetry.time_s for a, up in zip(self.agents, self.in_swarm) if up]
        return max(times) if times else math.nan

    def _remove(self, k: int, t: float, reason: str) -> None:
        agent = self.agents[k]
        agent.release(reason)
        self.in_swarm[k] = False
        self.record.drop(t, k, reason)
        if reason == "dropped":
            self._landing[k] = asyncio.ensure_future(self._land_one(agent))
        # A lost drone stays in ``airborne``: if its telemetry comes back (a reboot, a radio
        # outage), it is landed then (see ``_land_returned``) instead of being left hovering.

    async def _fly(self) -> None:
        m = self.mission
        self.in_swarm[:] = True
        for a in self.agents:
            a.engage()
        t0 = self._now()
        drops_possible = max(0, len(self.agents) - m.drop_floor) if m.drop_every else 0
        max_time = m.max_time_s or (drops_possible * m.drop_every * self.dt + 30.0)
        next_drop = m.drop_every if drops_possible else None
        held_since = None
        last_t = -math.inf
        while True:
            await asyncio.sleep(0.5 * self.dt / self.speedup)
            for k, a in enumerate(self.agents):
                if self.in_swarm[k] and a.lost():
                    self._remove(k, self._now() if self.in_swarm.sum() > 1 else last_t, "lost")
            self._land_returned()
            if self.in_swarm.sum() == 0:
                raise VehicleError("every drone was lost")
            t = self._now()
            if t - last_t < self.dt - 1e-6:
                continue
            last_t = t
            status = self.record.sample(t, self._positions(), self.in_swarm)
            step = int(round((t - t0) / self.dt))
            status.update(step=step, t_rel=t - t0)
            if self.progress is not None:
                self.progress(status)
            if next_drop is not None and step >= next_drop and self.in_swarm.sum() > m.drop_floor:
                victim = self.rng.choice([k for k in range(len(self.agents)) if self.in_swarm[k]])
                self._remove(victim, t, "dropped")
                next_drop = step + m.drop_every if self.in_swarm.sum() > m.drop_floor else None
                held_since = None
                continue
            done_dropping = next_drop is None
            good = status["hd"] < m.formed_tol and status["distance"] < m.arrive_tol
            held_since = (held_since if held_since is not None else t) if good else None
            if done_dropping and held_since is not None and t - held_since >= m.hold_s:
                return
            if t - t0 >= max_time:
                return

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
