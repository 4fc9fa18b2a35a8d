"""Record a swarm's mission without flying any of it (``consdecaf observe``).

A swarm spread over processes (``consdecaf agent`` per drone, docs/fleet.md) has no fleet that
sees every drone; the observer is that fleet's eyes alone. It reads, and never writes:

* MAVLink telemetry of every vehicle from read-only links (:class:`GcsStream`): the simulator's GCS
  stream (``consdecaf sim --gcs-port 14550``: every vehicle also sends to one UDP port), PX4's GCS
  link, a telemetry radio, ports forwarded by MAVProxy. The vehicle of system id K + 1 is drone K
  (sitl_sim and PX4 SITL number them so). Its parsers have no output at all: a write raises.
* the MQTT link, optionally (:class:`bridge.link.watch.LinkWatch`): what the drones publish and
  their roll call, checked with the swarm key.

From these it builds the same :class:`~bridge.record.FlightRecord` as ``consdecaf fly``'s fleet,
so the summary means the same (formed, HD, collisions, closest pair, drop-outs, recovery):

* **hand-over** — the instant every drone had announced itself in the roll call
  (:mod:`bridge.link.rollcall`), or, without the link, every drone was seen in OFFBOARD/GUIDED;
  plus the agents' settle time (1 s). The agents hand over at the same instant of their own.
* **leaving the swarm** — a drone that was in OFFBOARD/GUIDED and is then in another mode (LAND:
  ``dropped``, its controller landed it; any other: ``mode:NAME``, a failsafe), or whose telemetry
  falls 1.5 vehicle s behind the others' (``lost``). It left when its packets stopped on the link
  (its last packet + one control period), where the link shows that; else when the mode changed.
  Drones that all leave within ``end_window_s`` of each other end the mission: they are not
  drop-outs (every agent lands at the end of its ``--duration``).
* **samples** — once per control period of vehicle time, each drone's newest position carried to
  the instant along its velocity (as the fleet does), taken ``delay_s`` behind the newest
  telemetry: a mode change shows only in the next heartbeat (1 Hz), so the observer waits until
  it knows who was in the swarm at an instant before it records that instant.
"""

from __future__ import annotations

import asyncio
import collections
import math
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from . import flavours
from .agent import AgentConfig
from .fleet import MissionConfig
from .frames import global_position_int_to_enu
from .record import FlightRecord
from .transport import TransportError, make_transport
from .vehicle import Telemetry, VehicleError, parse_url

SIGNING_EPOCH = 1420070400   # MAVLink 2 signing timestamps: 10 µs units since 2015-01-01


class _Mute:
    """Where the observer's MAVLink parsers would write: nowhere. The observer never sends."""

    def write(self, buf) -> None:
        raise RuntimeError("the observer must not send MAVLink")


def _parser(signing_key: bytes | None):
    mav = mavlink.MAVLink(_Mute(), srcSystem=255, srcComponent=mavlink.MAV_COMP_ID_MISSIONPLANNER)
    mav.robust_parsing = True
    if signing_key is not None:   # check the vehicles' signatures; accept nothing unsigned
        sig = mav.signing
        sig.secret_key = bytes(signing_key)
        sig.allow_unsigned_callback = lambda m, msgid: False
        sig.timestamp = int((time.time() - SIGNING_EPOCH) * 1e5)
    return mav


@dataclass
class ObservedDrone:
    """What the observer knows of one vehicle from its telemetry."""

    index: int
    telemetry: Telemetry = field(default_factory=Telemetry)
    flavour: flavours.Flavour | None = None
    #: (vehicle t, position (3,), velocity (3,)), the last 20 s at 30 Hz
    history: collections.deque = field(default_factory=lambda: collections.deque(maxlen=600))
    modes: list = field(default_factory=list)   #: (vehicle t, mode name) at every change
    offboard: bool = False
    was_offboard: bool = False
    tlog: object = None

    def at(self, t: float) -> np.ndarray:
        """Position (3,) at vehicle time ``t``: the newest sample at or before it, carried along
        its velocity (the oldest one kept, before that)."""
        for tk, p, v in reversed(self.history):
            if tk <= t + 1e-6:
                return p + v * (t - tk)
        tk, p, v = self.history[0]
        return p


class _Reader:
    """The receiver of one transport: its own parser (a stream's frames may span reads)."""

    def __init__(self, stream: "GcsStream", url: str):
        self.stream, self.url = stream, url
        self.mav = _parser(stream.signing_key)
        self.transport = make_transport(parse_url(url), self)

    def data_received(self, data: bytes, notify: bool = True, rx: float | None = None) -> bool:
        rx = time.perf_counter() if rx is None else rx
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:   # a bad signature or CRC: pymavlink raises for the whole buffer
            msgs = []
            self.stream.bad_frames += 1
        ours = False
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.stream.bad_frames += 1
                continue
            try:
                ours |= self.stream.handle(m, rx)
            except (AttributeError, TypeError, ValueError, OverflowError):
                self.stream.bad_frames += 1
        if notify:
            self.stream.notify()
        return ours

    def notify_position(self) -> None:
        self.stream.notify()

    def frame_boundary(self) -> None:
        if self.mav.buf_len():   # a partial frame cannot go on: start a fresh parser
            self.mav = _parser(self.stream.signing_key)


class GcsStream:
    """Telemetry of ``n`` vehicles from read-only MAVLink links (see the module docstring)."""

    def __init__(self, urls: list[str], n: int, origin, signing_key: bytes | None = None, tlog_dir=None):
        self.n, self.origin, self.signing_key = n, origin, signing_key
        self.drones = [ObservedDrone(k) for k in range(n)]
        self.readers = [_Reader(self, u) for u in urls]
        self.listeners: list = []        #: f() after every read that brought a new position
        self.bad_frames = 0
        self.frames = 0
        self.other_systems: set[int] = set()   #: system ids heard that are no drone 0..n-1
        self._new = False
        self.tlog_dir = None if tlog_dir is None else Path(tlog_dir)   #: drone<K>.tlog from its first frame on

    async def open(self) -> None:
        for r in self.readers:
            try:
                await r.transport.open()
            except TransportError as exc:
                self.close()
                raise VehicleError(f"{r.url}: {exc}") from None

    def close(self) -> None:
        for r in self.readers:
            r.transport.close()
        self.tlog_dir = None   # closed: nothing more is written
        for d in self.drones:
            if d.tlog is not None:
                d.tlog.close()
                d.tlog = None

    def notify(self) -> None:
        if self._new:
            self._new = False
            for f in self.listeners:
                f()

    def handle(self, m, rx: float) -> bool:
        k = m.get_srcSystem() - 1
        if not 0 <= k < self.n:
            self.other_systems.add(m.get_srcSystem())
            return False
        d, kind = self.drones[k], m.get_type()
        tel = d.telemetry
        self.frames += 1
        if self.tlog_dir is not None:   # the format MAVProxy writes: 8-byte big-endian µs, the frame
            if d.tlog is None:
                d.tlog = open(self.tlog_dir / f"drone{k}.tlog", "ab")
            d.tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(m.get_msgbuf()))
        if kind == "HEARTBEAT":
            if m.get_srcComponent() != 1 or m.type in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
                return True
            if d.flavour is None:
                try:
                    d.flavour = flavours.detect(m)
                except ValueError:
                    return True
            tel.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            tel.last_wall = rx
            mode = int(m.custom_mode)
            if mode != tel.custom_mode or not d.modes:
                tel.custom_mode = mode
                d.modes.append((tel.time_s, d.flavour.mode_name(mode)))
            d.offboard = d.flavour.is_offboard(mode)
            d.was_offboard |= d.offboard
        elif kind == "GLOBAL_POSITION_INT":
            if m.lat == 0 and m.lon == 0:   # no position estimate yet
                return True
            pos, vel, rel_alt = global_position_int_to_enu(m, self.origin)
            if not (np.isfinite(pos).all() and np.isfinite(vel).all()):
                return True
            tel.time_s, tel.position, tel.velocity, tel.rel_alt = m.time_boot_ms * 1e-3, pos, vel, rel_alt
            tel.rx_wall = tel.last_wall = rx
            d.history.append((tel.time_s, pos, vel))
            self._new = True
        elif kind == "EXTENDED_SYS_STATE":
            tel.landed_state = int(m.landed_state)
            tel.last_wall = rx
        return True


class Observer:
    """Samples a swarm it does not fly into a :class:`FlightRecord` (see the module docstring)."""

    def __init__(self, stream: GcsStream, mission: MissionConfig, destination, dt: float, watch=None,
                 progress=None, delay_s: float = 2.5, end_window_s: float = 1.0, silence_s: float = 5.0):
        self.stream, self.mission, self.dt, self.watch, self.progress = stream, mission, dt, watch, progress
        self.n = stream.n
        self.delay_s, self.end_window_s, self.silence_s = delay_s, end_window_s, silence_s
        self.lost_after_s = AgentConfig().telemetry_timeout_s
        self.record = FlightRecord(self.n, destination, mission.formed_tol, mission.arrive_tol,
                                   mission.delta_safe, mission.spacing, mission.recovery_hold_s)
        self.in_swarm = np.zeros(self.n, bool)
        self.left: dict[int, tuple[float, str]] = {}   # drone → (vehicle t it left, reason)
        self.handover: str | None = None               # "roll call" or "offboard"
        self.t0: float | None = None
        self.outcome = "not started"
        self._next = math.nan
        self._error: BaseException | None = None
        self._done: asyncio.Event | None = None
        self._t_ready: float | None = None             # vehicle s the roll call was complete
        if watch is not None:
            watch.on_ready = self._on_ready

    def _on_ready(self, sender: int) -> None:
        """A drone's first roll-call announcement: the hand-over is the instant the last one comes
        (the agents hand over when they hear it, within a broker round trip)."""
        now = self._now()
        if self._t_ready is None and math.isfinite(now) and all(k in self.watch.ready for k in range(self.n)):
            self._t_ready = now

    def _now(self) -> float:
        times = [d.telemetry.time_s for d in self.stream.drones if math.isfinite(d.telemetry.time_s)]
        return max(times) if times else math.nan

    async def run(self, wait_s: float) -> dict:
        """Wait (at most ``wait_s`` wall s) for every vehicle and the hand-over, then record until
        the mission ends, ``mission.max_time_s`` after the hand-over, or cancellation."""
        await self.stream.open()
        try:
            await self._wait_for(lambda: all(d.flavour is not None and d.history for d in self.stream.drones),
                                 wait_s, self._missing)
            await self._wait_for(self._handed_over, wait_s, lambda: "the swarm did not hand over (no roll call "
                                 "of every drone on the link, and not every vehicle in OFFBOARD/GUIDED)")
            self.t0 = round(self._t_handover + self.mission.settle_s, 3)
            self._next = self.t0
            self.in_swarm[:] = True
            self.outcome = "recording"
            await self._record()
        except asyncio.CancelledError:
            self.outcome = "interrupted"
            self._flush()
            raise
        finally:
            self.stream.close()
        return self.summary()

    def _missing(self) -> str:
        quiet = [d.index for d in self.stream.drones if d.flavour is None or not d.history]
        heard = ", ".join(str(s) for s in sorted(self.stream.other_systems))
        return (f"no heartbeat and position from drone(s) {', '.join(map(str, quiet))} (system id = drone + 1) on "
                f"{', '.join(r.url for r in self.stream.readers)}" + (f"; heard system ids {heard}" if heard else ""))

    async def _wait_for(self, ready, wait_s: float, why) -> None:
        deadline = time.perf_counter() + wait_s
        while not ready():
            if time.perf_counter() > deadline:
                raise VehicleError(f"{why()} within {wait_s:g} s (--wait)")
            await asyncio.sleep(0.02)

    def _handed_over(self) -> bool:
        """Every drone announced in the roll call (the agents' own hand-over), or, without it,
        every vehicle in OFFBOARD/GUIDED; sets ``_t_handover`` (vehicle s)."""
        if self._t_ready is not None:
            self.handover, self._t_handover = "roll call", self._t_ready
        elif all(d.offboard for d in self.stream.drones):
            # the vehicle time of the last switch into OFFBOARD/GUIDED (each drone's newest mode
            # entry), not of when this poll noticed it: a busy machine polls late
            entered = [d.modes[-1][0] for d in self.stream.drones]
            self.handover = "offboard"
            self._t_handover = max(entered) if all(map(math.isfinite, entered)) else self._now()
        else:
            return False
        return True

    async def _record(self) -> None:
        self._done = asyncio.Event()
        self.stream.listeners.append(self._advance_safely)
        try:
            while not self._done.is_set():
                try:
                    await asyncio.wait_for(self._done.wait(), 0.2)
                except asyncio.TimeoutError:
                    pass
                if self._error is not None:
                    raise self._error
                last = max(d.telemetry.last_wall for d in self.stream.drones)
                if not self._done.is_set() and time.perf_counter() - last > self.silence_s:
                    self.outcome = "lost"   # no vehicle speaks any more: record what is known
                    self._flush()
                    return
        finally:
            self.stream.listeners.remove(self._advance_safely)

    def _advance_safely(self) -> None:
        try:
            self._advance(self._now() - self.delay_s)
        except Exception as exc:   # surfaces in _record, not in a datagram callback
            self._error = exc
            self._done.set()

    def _flush(self) -> None:
        """Record what is known up to the newest telemetry (the end: no later heartbeat comes)."""
        if self.t0 is not None and self._done is not None and not self._done.is_set():
            self._advance(self._now())

    def _cut(self, k: int, t: float) -> float:
        """When drone ``k`` left, noticed at vehicle time ``t``: where the link shows its packets
        stopping shortly before, one control period after its last one."""
        last = self.watch.last.get(k) if self.watch is not None else None
        if last is not None and t - 2 * self.delay_s <= last.time_s + self.dt <= t:
            t = last.time_s + self.dt
        return max(t, self.t0)

    def _leaving(self, now: float) -> None:
        for k in np.nonzero(self.in_swarm)[0]:
            k = int(k)
            if k in self.left:
                continue
            d = self.stream.drones[k]
            if now - d.telemetry.time_s > self.lost_after_s:
                self.left[k] = (self._cut(k, d.telemetry.time_s), "lost")
            elif d.was_offboard and not d.offboard:
                t, name = d.modes[-1]
                land = d.flavour.mode_name(d.flavour.custom_mode(d.flavour.land_mode))
                self.left[k] = (self._cut(k, t), "dropped" if name == land else f"mode:{name}")

    def _advance(self, until: float) -> None:
        """Record every sample instant up to vehicle time ``until``."""
        if self._done.is_set():
            return
        self._leaving(self._now())
        m = self.mission
        while self._next <= until + 1e-9:
            s = self._next
            swarm = np.nonzero(self.in_swarm)[0]
            leaving = sorted((self.left[k][0], int(k)) for k in swarm if k in self.left)
            gone = [(t, k) for t, k in leaving if t <= s + 1e-9]
            if gone and len(leaving) == len(swarm) and leaving[-1][0] - leaving[0][0] <= self.end_window_s:
                reasons = {self.left[k][1] for _, k in leaving}
                self.outcome = "lost" if reasons == {"lost"} else "completed"   # the mission's end
                self._done.set()
                return
            for t, k in gone:
                self.in_swarm[k] = False
                self.record.drop(t, k, self.left[k][1])
            if not self.in_swarm.any():
                self.outcome = "completed"
                self._done.set()
                return
            positions = np.array([d.at(s) for d in self.stream.drones])
            status = self.record.sample(s, positions, self.in_swarm)
            status.update(step=int(round((s - self.t0) / self.dt)), t_rel=s - self.t0)
            if self.progress is not None:
                self.progress(status)
            self._next = round(s + self.dt, 6)
            if m.max_time_s and s - self.t0 >= m.max_time_s - 1e-9:
                self.outcome = "completed"
                self._done.set()
                return

    def summary(self) -> dict:
        """The record's summary and what only the observer knows."""
        out = self.record.summary()
        flavour = {d.flavour.name for d in self.stream.drones if d.flavour is not None}
        out.update(observer=True, outcome=self.outcome, handover=self.handover, flavour="/".join(sorted(flavour)),
                   mavlink=[r.url for r in self.stream.readers], frames=self.stream.frames,
                   bad_frames=self.stream.bad_frames, other_systems=sorted(self.stream.other_systems))
        if self.watch is not None:
            out["link_heard"] = {str(k): v for k, v in sorted(self.watch.heard.items())}
            out["link_rejected"] = {"observer": dict(self.watch.rejected)}
        return out
