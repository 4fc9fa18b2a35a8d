"""One drone's controller: its own MAVLink vehicle, its own telemetry, what the link delivers.

Every control period (``dt`` of *vehicle* time, from GLOBAL_POSITION_INT's ``time_boot_ms``, so a
simulator at speedup K is flown at K times the wall rate) one decision runs, synchronously,
inside the telemetry callback — telemetry in → setpoint out without a scheduler hop:

1. own position/velocity in the shared ENU frame (``bridge.frames``);
2. neighbours: the newest link packet of each sender heard within ``neighbour_timeout_s``,
   extrapolated by the packet's age (``p + v·age``: time since it arrived plus the time the link
   held it beyond that sender's fastest delivery, ``Endpoint.neighbours``; no shared clock needed);
3. the policy's ``step`` — which builds the local state with ``consdecaf.observation``
   (CPU, batch of one, no gradients) — gives the horizontal acceleration and the next message;
4. SET_POSITION_TARGET_LOCAL_NED (``setpoint``; "auto", the default, is velocity on ArduPilot and
   acceleration on PX4): x/y acceleration from the policy; on PX4 with a
   z position setpoint at the formation altitude (type_mask 3387: the autopilot holds the height,
   robust to late decisions), elsewhere acceleration only (3135, what ArduCopter GUIDED follows)
   with z from a small altitude PD. Or, ``setpoint="velocity"``, the velocity that acceleration
   reaches: ``v + a·lead`` (PX4: lead ``dt``, the acceleration as feed-forward, z position, 3363;
   ArduPilot: velocity only, 3527, lead ``velocity_lead_s``). A setpoint that goes stale because
   the controller stalled then holds the drone's speed instead of adding to it, and the drone
   flies where its neighbours extrapolate it (``p + v·age``);
5. publish ``(id, position, velocity, message)`` on the link.

Before the policy takes over (and whenever the link is down) the same callback streams a
position-hold acceleration, which keeps OFFBOARD/GUIDED fed (> 2 Hz) and the vehicle in place.
Every other telemetry sample is answered too, by repeating the last setpoint with the new
sample's time stamp: a lockstep simulator (``sitl_sim.lockstep``) waits for exactly that.

Failsafes (docs/safety.md), checked on every sample:

* deadline: a decision that comes a whole period late (the transport hands over only the newest
  telemetry of a backlog, so a controller that falls behind skips periods instead of deciding on
  old states) is replaced by a brake (x/y velocity zero: a stale velocity setpoint stays safe,
  a stale acceleration keeps adding speed); ``failsafe_run`` of those in a row, or
  ``failsafe_misses`` within the last ``failsafe_window`` decisions, switch the vehicle to its
  hold mode and stop the controller, and the swarm re-forms without it;
* geofence (``bridge.fence``): a stopping point outside the fence brakes, holds and stops;
* the autopilot left OFFBOARD/GUIDED by itself (its own failsafe, a pilot): the controller stops.

Whatever stops a controller (these, a drop-out, the fleet declaring its drone lost), its last
setpoint is a brake.
"""

from __future__ import annotations

import asyncio
import collections
import math
import time
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .link import Endpoint
from .link.packet import Packet
from .vehicle import Refused, VehicleError

HOLD, POLICY, STOPPED = "hold", "policy", "stopped"
SETPOINTS = ("auto", "accel", "velocity")   #: what a decision is sent to the autopilot as


@dataclass
class AgentConfig:
    """What one controller needs to know; defaults match the training environment."""

    altitude: float = 2.0               #: formation altitude above home (m)
    destination: tuple = (0.0, 10.0)    #: ENU (m)
    dt: float = 0.1                     #: control period, vehicle seconds (training dt)
    speedup: float = 1.0                #: vehicle seconds per wall second (for the deadline)
    neighbour_timeout_s: float = 0.5    #: forget a sender not heard for this long (vehicle s)
    obstacle_memory_s: float = 10.0     #: ... but keep it in the separation guard this long (vehicle s)
    obstacle_brake: float = 1.0         #: m/s² a silent drone's autopilot brakes at, at least (as bridge.fence)
    leaving_clear_s: float = 1.0        #: a leaving drone is kept this long after it has braked (vehicle s)
    telemetry_timeout_s: float = 1.5    #: no telemetry for this long (vehicle s) → drone lost
    min_timeout_wall_s: float = 0.5     #: ... but never less than this many wall seconds
    alt_kp: float = 2.0                 #: altitude PD, (m/s²)/m
    alt_kd: float = 2.5                 #: altitude PD, (m/s²)/(m/s)
    alt_acc_limit: float = 1.5          #: |z acceleration| limit (m/s²)
    hold_kp: float = 1.0                #: position hold, (m/s²)/m
    hold_kd: float = 1.5
    accel_limit: float = 0.5            #: horizontal limit of every command (training: 0.5)
    speed_limit: float = 2.0            #: no acceleration along v beyond this speed (training: 2)
    lockstep: bool = False              #: the vehicles wait for our answers (our simulator, --lockstep)
    lockstep_timeout_s: float = 1.0     #: ... and give up on a silent controller after this (wall s)
    failsafe_run: int = 3               #: late decisions in a row → hold mode, controller stops
    failsafe_misses: int = 5            #: ... or late decisions within ...
    failsafe_window: int = 10           #: ... this many decisions
    fence: object = None                #: bridge.fence.Fence, or None (off)
    decision_delay_s: float = 0.0       #: test hook: block this long (wall) in every policy decision
    #: "accel", "velocity" (v + a·lead) or "auto": the flavour's (``Flavour.auto_setpoint``:
    #: velocity on ArduPilot, acceleration on PX4; docs/safety.md)
    setpoint: str = "auto"
    #: lead of a velocity setpoint without feed-forward (ArduPilot): ArduCopter's shaping asks for
    #: ``v_err / (WPNAV_ACCEL / PSC_JERK_XY)``, 0.5 s at its defaults, so 0.5 asks for about the
    #: policy's acceleration and 0.3 for about 0.6 of it, which formed where 0.5 did not
    #: (docs/autopilots.md)
    velocity_lead_s: float = 0.3

    def __post_init__(self):
        if self.setpoint not in SETPOINTS:
            raise ValueError(f"setpoint must be one of {', '.join(SETPOINTS)}, got {self.setpoint!r}")


class Agent:
    """The controller of drone ``drone_id``; see the module docstring."""

    def __init__(self, drone_id: int, vehicle, endpoint: Endpoint, policy, config: AgentConfig,
                 log=None):
        self.id = drone_id
        self.vehicle, self.link, self.policy, self.config, self.log = vehicle, endpoint, policy, config, log
        self.state = HOLD
        self.streaming = False
        self.next_t = -math.inf
        self.seq = 0
        self.hold_xy = None
        self.latencies: list[float] = []   # seconds, telemetry datagram in → setpoint sent
        # vehicle seconds from a neighbour's decision (its packet's time stamp) to this decision
        # using it, for every packet the policy used; one clock only when the vehicles share one
        # (one simulator, or GPS-synchronised autopilots)
        self.packet_ages: list[float] = []
        self.decisions = 0
        self.missed = 0
        self.last_accel = np.zeros(2)
        self.stop_reason: str | None = None
        self.errors = 0
        self.link_up: bool | None = None   # link state at the last decision (events on change)
        self.late = 0                      # decisions replaced by a brake
        self.recent: collections.deque = collections.deque(maxlen=config.failsafe_window)
        self.engage_at: float | None = None   # vehicle time the policy takes over
        self.release_at: tuple | None = None  # (vehicle time, reason) the controller stops
        self.failsafe: dict | None = None     # {"t", "reason", ...} when a failsafe stopped it
        self.was_offboard = False
        self.engaged_t = math.nan
        self._repeat = None                   # the last setpoint, to answer samples in between
        self.last_message = None              # the last message sent (repeated while braking)
        endpoint.clock = lambda: self.vehicle.telemetry.time_s
        vehicle.position_listeners.append(self._on_position)

    # -- the decision ---------------------------------------------------------------------------------
    def _on_position(self, tel) -> None:
        if not self.streaming or self.state == STOPPED:
            return
        dt = self.config.dt
        try:
            if self._supervise(tel):
                return
        except Exception as exc:  # a check must never kill the controller
            self._error(tel, exc)
        if tel.time_s < self.next_t - 0.25 * dt:
            if self._repeat is not None:
                self._repeat()
            return
        skipped = 0
        if math.isfinite(self.next_t) and tel.time_s - self.next_t >= dt:
            skipped = int((tel.time_s - self.next_t) // dt)     # skipped whole periods
            self.missed += skipped
        self.next_t = (self.next_t + dt) if tel.time_s - self.next_t < dt else tel.time_s + dt
        late = self.state == POLICY and skipped > 0
        if self.state == POLICY:
            self.recent.append(late)
        try:
            if late:
                self._brake(tel, skipped=skipped)
            else:
                self._decide(tel)
        except Exception as exc:  # one bad sample must not kill the controller
            self._error(tel, exc)

    def _error(self, tel, exc) -> None:
        self.errors += 1
        if self.log is not None:
            self.log.event(tel.time_s, "error", error=f"{type(exc).__name__}: {exc}")

    def _supervise(self, tel) -> bool:
        """Scheduled hand-over and stop, the autopilot's own mode, the fence and the run of late
        decisions; True when the controller stopped."""
        cfg, fl = self.config, self.vehicle.flavour
        if self.release_at is not None and tel.time_s >= self.release_at[0] - 0.25 * cfg.dt:
            self.release(self.release_at[1])
            return True
        if self.engage_at is not None and tel.time_s >= self.engage_at - 0.25 * cfg.dt:
            self.engage_at = None
            self.policy.reset()
            self.state = POLICY
            self.next_t = -math.inf
            self.engaged_t = tel.time_s
            self.event("policy")
        if self.state != POLICY:
            return False
        offboard = fl is not None and fl.is_offboard(tel.custom_mode)
        # (the mode comes with the 1 Hz heartbeat: a grace period after the hand-over)
        if not offboard and (self.was_offboard or tel.time_s - self.engaged_t > 1.5):
            self._stop_failsafe(tel, "mode", command_hold=False, mode=fl.mode_name(tel.custom_mode))
            return True
        self.was_offboard |= offboard
        if cfg.fence is not None:
            where = cfg.fence.breach(tel.position, tel.velocity, tel.rel_alt)
            if where is not None:
                self._stop_failsafe(tel, "fence", breach=where)
                return True
        run = 0
        for late in reversed(self.recent):
            if not late:
                break
            run += 1
        if run >= cfg.failsafe_run or sum(self.recent) >= cfg.failsafe_misses:
            self._stop_failsafe(tel, "deadline", late=int(sum(self.recent)), window=len(self.recent), run=run)
            return True
        return False

    def _brake(self, tel, **fields) -> None:
        """A late decision: brake instead (a stale velocity setpoint of zero stays safe)."""
        self.late += 1
        send = lambda: self.vehicle.send_brake(self.config.altitude)   # noqa: E731
        send()
        self._repeat = send
        self.last_accel = np.zeros(2)
        # keep telling the neighbours where it is (with its last message), so their policies and
        # guards keep seeing a braking drone instead of losing it
        self._publish(tel, self.last_message)
        if self.log is not None:
            self.log.event(tel.time_s, "brake", **{k: round(v, 4) if isinstance(v, float) else v
                                                  for k, v in fields.items()})

    def _stop_failsafe(self, tel, reason: str, command_hold: bool = True, **fields) -> None:
        """Brake, ask the autopilot to hold (unless it already left OFFBOARD itself), stop."""
        self.failsafe = {"t": round(tel.time_s, 3), "reason": reason,
                         "position": [round(float(x), 2) for x in tel.position], **fields}
        self.event("failsafe", reason=reason, **fields)
        self.release(f"failsafe:{reason}")
        if command_hold:
            asyncio.ensure_future(self._hold_mode())

    async def _hold_mode(self) -> None:
        fl = self.vehicle.flavour
        try:
            await self.vehicle.hold()
            self.event("hold_mode", mode=fl.mode_name(fl.custom_mode(fl.hold)))
        except VehicleError as exc:
            self.event("hold_mode_failed", error=str(exc))

    def _decide(self, tel) -> None:
        cfg = self.config
        if cfg.decision_delay_s > 0 and self.state == POLICY:   # a slow machine, as the stress tests make one
            time.sleep(cfg.decision_delay_s)
        p, v = tel.position, tel.velocity
        az = float(np.clip(cfg.alt_kp * (cfg.altitude - tel.rel_alt) - cfg.alt_kd * v[2],
                           -cfg.alt_acc_limit, cfg.alt_acc_limit))
        heard, obstacles = self._neighbours()
        message = None
        up = bool(self.link.connected)
        if up != self.link_up:
            if self.link_up is not None:   # a broker restart: hold while down, fly again when up
                self.event("link_up" if up else "link_down")
            self.link_up = up
        flying = self.state == POLICY and up
        ages = []
        if flying:
            nbr_p = np.array([pk.position[:2] + pk.velocity[:2] * age for pk, age in heard]).reshape(-1, 2)
            nbr_v = np.array([pk.velocity[:2] for pk, _ in heard]).reshape(-1, 2)
            ages = [tel.time_s - pk.time_s for pk, _ in heard]
            self.packet_ages.extend(ages)
            msgs = None
            if getattr(self.policy, "message_size", 0) and heard:
                size = self.policy.message_size
                msgs = np.stack([pk.message if pk.message is not None and len(pk.message) == size
                                 else np.zeros(size, np.float32) for pk, _ in heard])
            slot = self.id if self.id < getattr(self.policy, "n_max", 0) else None  # agent_id policies
            accel, message = self.policy.step(p[:2], v[:2], nbr_p, nbr_v, msgs, cfg.destination, agent_index=slot,
                                              obstacles=obstacles)
            axy = np.clip(np.asarray(accel, float), -cfg.accel_limit, cfg.accel_limit)
            speed = float(np.hypot(v[0], v[1]))
            if speed >= cfg.speed_limit and axy @ v[:2] > 0:   # the training env's speed clip
                axy = axy - (axy @ v[:2]) / speed ** 2 * v[:2]
            self.hold_xy = None
        else:
            if self.hold_xy is None:
                self.hold_xy = p[:2].copy()
            axy = np.clip(cfg.hold_kp * (self.hold_xy - p[:2]) - cfg.hold_kd * v[:2],
                          -cfg.accel_limit, cfg.accel_limit)
        send = self._sender(v, (float(axy[0]), float(axy[1]), az))
        send()
        self._repeat = send
        latency = time.perf_counter() - tel.rx_wall
        self.last_accel = axy
        if self.state == POLICY:
            self.decisions += 1
            self.latencies.append(latency)
            if latency > cfg.dt / cfg.speedup and not cfg.lockstep:   # in lockstep the vehicle waited
                self.missed += 1
        self.last_message = None if message is None else message.detach().numpy().astype(np.float32)
        self._publish(tel, self.last_message)
        if self.log is not None:
            self.log.decision(tel.time_s, self.state if flying or self.state != POLICY else HOLD,
                              p, v, axy, az, len(heard), latency, max(ages, default=None))

    @property
    def setpoint(self) -> str:
        """What decisions are sent as: ``config.setpoint``, or for "auto" the vehicle flavour's
        choice (acceleration where the backend cannot send velocity setpoints, MAVSDK's)."""
        kind = self.config.setpoint
        if kind == "auto":
            fl = self.vehicle.flavour
            kind = fl.auto_setpoint if fl is not None else "accel"
            if getattr(self.vehicle, "send_velocity", None) is None:
                kind = "accel"
        return kind

    def _neighbours(self):
        """``(heard, obstacles)``: the ``(packet, age)`` of every neighbour the policy counts (heard
        within ``neighbour_timeout_s``, not leaving), and ``(positions, velocities)`` of those only
        the separation guard keeps clear of: heard within ``obstacle_memory_s`` but silent since,
        or leaving. A silent drone is still in the air: its vehicle flies on its last setpoint until
        the autopilot's own timeout (``Flavour.setpoint_timeout_s``), then stops, braking at
        ``obstacle_brake`` at least. It is placed where its last packet puts it moved on by its
        velocity for that long at most (``p + v·min(age, timeout + |v| / 2b)``), and is at rest
        after that. A leaving drone braked when it left and is being landed: it is kept until it
        has stopped (``|v| / 2b``) and ``leaving_clear_s`` more, not for the whole memory, so that
        it does not hold the swarm off the place it left."""
        cfg = self.config
        heard = self.link.neighbours(cfg.neighbour_timeout_s)
        counted = {pk.sender for pk, _ in heard if not pk.leaving}
        ghosts = [(pk, age) for pk, age in self.link.neighbours(max(cfg.obstacle_memory_s, cfg.neighbour_timeout_s))
                  if pk.sender not in counted]
        if not ghosts:
            return heard, None
        heard = [(pk, age) for pk, age in heard if pk.sender in counted]
        fl = self.vehicle.flavour
        coast = fl.setpoint_timeout_s if fl is not None else 1.0
        ps, vs = [], []
        for pk, age in ghosts:
            v = pk.velocity[:2]
            # p + v·stop: where it comes to rest. A leaving drone braked at once and is landing:
            # kept only until it has stopped and begun to descend (leaving_clear_s more)
            stop = (0.0 if pk.leaving else coast) + float(np.hypot(*v)) / (2 * cfg.obstacle_brake)
            if pk.leaving and age > stop + cfg.leaving_clear_s:
                continue
            ps.append(pk.position[:2] + v * min(age, stop))
            vs.append(v if age < stop else np.zeros(2))
        return heard, ((np.array(ps), np.array(vs)) if ps else None)

    def _sender(self, v, accel):
        """The function that sends this decision's command, now and repeated until the next: the
        acceleration, or (``setpoint`` "velocity") the velocity it reaches after the lead."""
        cfg, vehicle = self.config, self.vehicle
        if self.setpoint == "accel":
            return lambda: vehicle.send_acceleration(accel, altitude=cfg.altitude)
        fl = vehicle.flavour
        lead = cfg.dt if fl is not None and fl.velocity_feedforward else cfg.velocity_lead_s
        target = tuple(float(x) for x in np.asarray(v, float) + lead * np.asarray(accel))
        return lambda: vehicle.send_velocity(target, accel, altitude=cfg.altitude)

    def _publish(self, tel, message, leaving: bool = False) -> None:
        self.link.publish(Packet(self.id, self.seq, tel.time_s, tel.position.copy(), tel.velocity.copy(), message,
                                 leaving=leaving))
        self.seq += 1

    # -- phases ---------------------------------------------------------------------------------------
    def lost(self) -> bool:
        tel = self.vehicle.telemetry
        cfg = self.config
        timeout = max(cfg.min_timeout_wall_s, cfg.telemetry_timeout_s / cfg.speedup)
        if cfg.lockstep:   # every vehicle pauses while the simulator waits on a slow controller
            timeout = max(timeout, cfg.lockstep_timeout_s + 1.0)
        return time.perf_counter() - tel.last_wall > timeout

    def event(self, name: str, **fields) -> None:
        if self.log is not None:
            self.log.event(self.vehicle.telemetry.time_s, name, **fields)

    async def connect(self, timeout: float) -> None:
        await self.vehicle.open()
        await self.vehicle.wait_ready(timeout)
        self.event("connected", flavour=self.vehicle.flavour.name, sysid=self.vehicle.sysid,
                   backend=self.vehicle.backend)

    async def take_off(self, timeout: float) -> None:
        """Arm, climb to the formation altitude, stream hold setpoints, enter OFFBOARD/GUIDED."""
        v, fl = self.vehicle, self.vehicle.flavour
        deadline = time.perf_counter() + timeout
        if fl.guided_before_arm:
            await self._until_accepted(v.start_offboard, deadline)
        await self._until_accepted(v.arm, deadline)
        self.event("armed")
        await v.takeoff(self.config.altitude)
        self.event("takeoff")
        await self._wait(lambda: v.telemetry.rel_alt >= self.config.altitude - 0.15, timeout, "reach altitude")
        self.streaming = True   # hold setpoints first: PX4 accepts OFFBOARD only while they stream
        await asyncio.sleep(3 * self.config.dt / self.config.speedup + 0.05)
        if not fl.is_offboard(v.telemetry.custom_mode):
            # PX4 refuses OFFBOARD until its setpoints have streamed a while, which on a loaded
            # machine can take longer than the wait above: ask again
            await self._until_accepted(v.start_offboard, deadline)
        self.event("offboard", mode=fl.offboard_label)

    async def _until_accepted(self, call, deadline: float) -> None:
        """``call()``, again every wall second while the vehicle refuses it, until ``deadline``:
        an autopilot just booted refuses GUIDED and arming until its estimator is ready (real
        ArduCopter SITL: about 30 s, "PreArm: Need Position Estimate"). The last refusal after."""
        waiting = False
        while True:
            try:
                return await call()
            except Refused as exc:
                if time.perf_counter() >= deadline:
                    raise
                if not waiting:
                    self.event("waiting", reason=str(exc))
                    waiting = True
                await asyncio.sleep(1.0)

    def engage(self, at: float | None = None) -> None:
        """The policy takes over at vehicle time ``at`` (default: the next sample). One time for
        the whole fleet gives every controller the same decision instants."""
        self.engage_at = -math.inf if at is None else at

    def schedule_release(self, at: float, reason: str) -> None:
        """Stop deciding at vehicle time ``at`` (a scheduled drop-out)."""
        self.release_at = (at, reason)

    def release(self, reason: str) -> None:
        """Stop deciding (drop-out, lost, a failsafe, end of mission). A controller that was
        streaming setpoints ends with a brake: whatever comes next (a landing, the autopilot's
        offboard-loss failsafe for a drone whose telemetry was lost), the vehicle must not fly
        on the last decision meanwhile."""
        if self.state != STOPPED:
            if self.streaming:
                self.vehicle.send_brake(self.config.altitude)
            if self.state == POLICY and self.vehicle.telemetry is not None:
                # the neighbours stop counting it at once; their guards keep clear of it a while
                self._publish(self.vehicle.telemetry, None, leaving=True)
            self.state = STOPPED
            self.stop_reason = reason
            self.event("stopped", reason=reason)

    def hold(self) -> None:
        self.engage_at = None
        if self.state == POLICY:
            self.state = HOLD
            self.hold_xy = None

    async def land(self, timeout: float) -> bool:
        """Land and disarm; True when the vehicle reported being on the ground."""
        v = self.vehicle
        self.state = STOPPED
        try:
            await v.land()
        except VehicleError:
            return False
        self.event("land")
        try:
            await self._wait(lambda: v.telemetry.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
                             or not v.telemetry.armed, timeout, "land")
        except VehicleError:
            return False
        if v.telemetry.armed:
            try:
                await v.disarm()
            except VehicleError:
                pass
        self.event("landed")
        return True

    async def _wait(self, cond, timeout: float, what: str) -> None:
        deadline = time.perf_counter() + timeout
        while not cond():
            if self.lost():
                raise VehicleError(f"drone {self.id}: telemetry lost while waiting to {what}")
            if time.perf_counter() > deadline:
                raise VehicleError(f"drone {self.id}: did not {what} within {timeout:g} s")
            await asyncio.sleep(0.02)

    def close(self) -> None:
        self.vehicle.close()
        if self.log is not None:
            self.log.close()
