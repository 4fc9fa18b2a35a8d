"""One drone's controller: its own MAVLink vehicle, its own telemetry, what the link delivers.

Every control period (``dt`` of *vehicle* time, from GLOBAL_POSITION_INT's ``time_boot_ms``, so a
simulator at speedup K is flown at K times the wall rate) one decision runs, synchronously,
inside the telemetry callback — telemetry in → setpoint out without a scheduler hop:

1. own position/velocity in the shared ENU frame (``bridge.frames``);
2. neighbours: the newest link packet of each sender heard within ``neighbour_timeout_s``,
   extrapolated by the packet's age (``p + v·age``: time since it arrived plus the time the link
   held it beyond that sender's fastest delivery, ``Endpoint.neighbours``; no shared clock needed);
3. the policy's ``step`` — which builds the local state with ``consdecaf.observation``
   (CPU, no gradients) — gives the horizontal acceleration and the next message; with a
   ``bridge.batch.DecisionBatch`` the forward is made with the other drones' of this loop turn,
   each row from its own drone's inputs alone, and steps 4-5 follow it (``_finish``);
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

In lockstep the whole flight is stepped, ground phase included: the controller answers from its
first sample to the disarm after landing, and every command (GUIDED, arm, take-off, OFFBOARD,
hold, land, disarm) goes out at a sample chosen from telemetry (``_hold_at``): that sample's
answer waits until the command is acknowledged, so the simulator, waiting for the answer, takes
the command at that instant. Against a free-running vehicle the ground phase is paced in wall
time, with retries, and streaming starts at the formation altitude.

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
    lockstep_timeout_s: float = 5.0     #: ... and give up on a silent controller after this (wall s)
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
                 log=None, batch=None):
        """``batch``: a :class:`bridge.batch.DecisionBatch` shared with the process's other
        controllers (their decisions of one loop turn in one forward), or None (decide alone)."""
        self.id = drone_id
        self.batch = batch
        self.vehicle, self.link, self.policy, self.config, self.log = vehicle, endpoint, policy, config, log
        self.state = HOLD
        self.streaming = config.lockstep   # lockstep: answer from the first sample (module docstring)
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
        self.airborne_t: float | None = None  # vehicle time the ground phase ended (OFFBOARD/GUIDED)
        self.stopped_t = math.nan             # vehicle time the controller stopped deciding
        self._first_t: float | None = None    # vehicle time of the first sample answered
        self._waiters: list = []              # (cond, future): samples to hold, first come first
        self._held = False                    # a sample is held: its answer waits (``_hold_at``)
        self._ground = None                   # lockstep: the sample the ground phase starts at
        self._land_sample = None              # lockstep: the sample the landing starts at
        endpoint.clock = lambda: self.vehicle.telemetry.time_s
        vehicle.position_listeners.append(self._on_position)

    # -- the decision ---------------------------------------------------------------------------------
    def _on_position(self, tel) -> None:
        self._held = False   # (a new sample while one was held: the vehicle did not wait for it)
        for k, (cond, fut) in enumerate(self._waiters):
            if fut.done():
                continue
            try:
                due = cond(tel)
            except Exception as exc:  # a condition must never kill the controller
                fut.set_exception(exc)
                continue
            if due:
                del self._waiters[k]
                fut.set_result(tel.time_s)
                self._held = True
                return
        self._waiters = [w for w in self._waiters if not w[1].done()]
        self._answer(tel)

    def _hold_at(self, cond) -> asyncio.Future:
        """Lockstep: the first sample at which ``cond(tel)`` holds is not answered; the future
        gets its vehicle time, and the answer waits until the coroutine awaiting it calls
        :meth:`_release` (or waits again). What it commands meanwhile reaches a lockstep
        simulator at that sample's instant: it waits for the answer. One sample is held at a time,
        the earliest registered waiter first."""
        fut = asyncio.get_running_loop().create_future()
        self._waiters.append((cond, fut))
        return fut

    def _release(self) -> None:
        """Answer the held sample (if one is): the vehicle may go on."""
        if self._held:
            self._held = False
            self._answer(self.vehicle.telemetry)

    def _answer(self, tel) -> None:
        if not self.streaming:
            return
        if self.state == STOPPED:
            # lockstep: keep answering (the brake, or the last hold) until the disarm; the
            # vehicle flies its own mode meanwhile (hold, land), which ignores the setpoint
            if self.config.lockstep and self._repeat is not None:
                self._repeat()
            return
        if self._first_t is None:
            self._first_t = tel.time_s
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
            if self.state == POLICY:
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
            at = self._hold_at(lambda t, after=tel.time_s: t.time_s > after) if self.config.lockstep else None
            asyncio.ensure_future(self._hold_mode(at))

    async def _hold_mode(self, at=None) -> None:
        fl = self.vehicle.flavour
        try:
            if at is not None:   # lockstep: at the next sample
                await at
            await self.vehicle.hold()
            self.event("hold_mode", mode=fl.mode_name(fl.custom_mode(fl.hold)))
        except VehicleError as exc:
            self.event("hold_mode_failed", error=str(exc))
        finally:
            self._release()

    def _decide(self, tel) -> None:
        cfg = self.config
        if cfg.decision_delay_s > 0 and self.state == POLICY:   # a slow machine, as the stress tests make one
            time.sleep(cfg.decision_delay_s)
        v = tel.velocity
        az = float(np.clip(cfg.alt_kp * (cfg.altitude - tel.rel_alt) - cfg.alt_kd * v[2],
                           -cfg.alt_acc_limit, cfg.alt_acc_limit))
        heard = self.link.neighbours(cfg.neighbour_timeout_s)
        up = bool(self.link.connected)
        if up != self.link_up:
            if self.link_up is not None:   # a broker restart: hold while down, fly again when up
                self.event("link_up" if up else "link_down")
            self.link_up = up
        if not (self.state == POLICY and up):
            self._command(tel, self._hold_accel(tel), az, None, len(heard), ())
            return
        inputs = self._policy_inputs(tel, heard)
        inputs["az"] = az
        if self.batch is not None and getattr(self.policy, "model", None) is not None:
            # decided with the other drones of this loop turn (bridge.batch; a policy object
            # that is not a consdecaf Policy decides alone)
            self.batch.submit(self, inputs)
            return
        accel, message = self.policy.step(inputs["own_position"], inputs["own_velocity"],
                                          inputs["neighbour_positions"], inputs["neighbour_velocities"],
                                          inputs["neighbour_messages"], inputs["destination"],
                                          agent_index=inputs["agent_index"])
        self._finish(inputs, accel, message)

    def _policy_inputs(self, tel, heard) -> dict:
        """What this drone's policy decides on: its own state and what its link delivered."""
        p, v = tel.position, tel.velocity
        if heard:   # each neighbour where its packet says it is now: position + velocity * age
            nbr_v = np.array([pk.velocity for pk, _ in heard])[:, :2].copy()
            nbr_p = np.array([pk.position for pk, _ in heard])[:, :2] + nbr_v * np.array([a for _, a in heard])[:, None]
        else:
            nbr_p = nbr_v = np.zeros((0, 2))
        ages = [tel.time_s - pk.time_s for pk, _ in heard]
        self.packet_ages.extend(ages)
        msgs = None
        if getattr(self.policy, "message_size", 0) and heard:
            size = self.policy.message_size
            msgs = np.stack([pk.message if pk.message is not None and len(pk.message) == size
                             else np.zeros(size, np.float32) for pk, _ in heard])
        slot = self.id if self.id < getattr(self.policy, "n_max", 0) else None  # agent_id policies
        return {"tel": tel, "ages": ages, "own_position": p[:2], "own_velocity": v[:2],
                "neighbour_positions": nbr_p, "neighbour_velocities": nbr_v, "neighbour_messages": msgs,
                "destination": self.config.destination, "agent_index": slot}

    def _finish(self, inputs: dict, accel, message) -> None:
        """The policy's decision on ``inputs``: clip, send, publish (now, or when the batch made it)."""
        cfg, tel = self.config, inputs["tel"]
        if self.state == STOPPED:   # stopped while the batch was pending: its brake answered the sample
            return
        if self.state != POLICY:    # held meanwhile (end of the mission): answer with the hold
            self._command(tel, self._hold_accel(tel), inputs["az"], None, len(inputs["ages"]), ())
            return
        v = tel.velocity
        axy = np.clip(np.asarray(accel, float), -cfg.accel_limit, cfg.accel_limit)
        speed = float(np.hypot(v[0], v[1]))
        if speed >= cfg.speed_limit and axy @ v[:2] > 0:   # the training env's speed clip
            axy = axy - (axy @ v[:2]) / speed ** 2 * v[:2]
        self.hold_xy = None
        self._command(tel, axy, inputs["az"], message, len(inputs["ages"]), inputs["ages"], flying=True)

    def _hold_accel(self, tel) -> np.ndarray:
        """Position hold where the drone was when the policy last stopped steering it."""
        cfg, p, v = self.config, tel.position, tel.velocity
        if self.hold_xy is None:
            self.hold_xy = p[:2].copy()
        return np.clip(cfg.hold_kp * (self.hold_xy - p[:2]) - cfg.hold_kd * v[:2], -cfg.accel_limit, cfg.accel_limit)

    def _command(self, tel, axy, az: float, message, heard: int, ages, flying: bool = False) -> None:
        """Send this sample's setpoint (and repeat it until the next decision), count the
        decision's latency, publish, log."""
        cfg = self.config
        send = self._sender(tel.velocity, (float(axy[0]), float(axy[1]), az))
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
                              tel.position, tel.velocity, axy, az, heard, latency, max(ages, default=None))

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

    def _publish(self, tel, message) -> None:
        self.link.publish(Packet(self.id, self.seq, tel.time_s, tel.position.copy(), tel.velocity.copy(), message))
        self.seq += 1

    # -- phases ---------------------------------------------------------------------------------------
    def lost(self) -> bool:
        tel = self.vehicle.telemetry
        cfg = self.config
        timeout = max(cfg.min_timeout_wall_s, cfg.telemetry_timeout_s / cfg.speedup)
        if cfg.lockstep:   # every vehicle pauses while the simulator waits on a slow controller
            timeout = max(timeout, cfg.lockstep_timeout_s + 1.0)
        return time.perf_counter() - tel.last_wall > timeout

    def event(self, name: str, at: float | None = None, **fields) -> None:
        """Log an event at vehicle time ``at`` (default: the newest sample's)."""
        if self.log is not None:
            self.log.event(self.vehicle.telemetry.time_s if at is None else at, name, **fields)

    async def connect(self, timeout: float) -> None:
        if self.config.lockstep:   # the ground phase starts at the first sample after the first answer
            self._ground = self._hold_at(lambda tel: self._first_t is not None and tel.time_s > self._first_t)
        await self.vehicle.open()
        await self.vehicle.wait_ready(timeout)
        self.event("connected", flavour=self.vehicle.flavour.name, sysid=self.vehicle.sysid,
                   backend=self.vehicle.backend)

    async def take_off(self, timeout: float) -> None:
        """Arm, climb to the formation altitude, stream hold setpoints, enter OFFBOARD/GUIDED.
        In lockstep every step at a sample (module docstring), streaming from the first."""
        v, fl, cfg = self.vehicle, self.vehicle.flavour, self.config
        deadline = time.perf_counter() + timeout
        try:
            if cfg.lockstep:
                await asyncio.wait_for(asyncio.shield(self._ground), timeout)
            if fl.guided_before_arm:
                await self._until_accepted(v.start_offboard, deadline)
            await self._until_accepted(v.arm, deadline)
            self.event("armed")
            await v.takeoff(cfg.altitude)
            self.event("takeoff")
            await self._wait(lambda: v.telemetry.rel_alt >= cfg.altitude - 0.15, timeout, "reach altitude")
            self.hold_xy = None   # hold where the climb ended
            if not cfg.lockstep:
                self.streaming = True   # hold setpoints first: PX4 accepts OFFBOARD only while they stream
                await asyncio.sleep(3 * cfg.dt / cfg.speedup + 0.05)
            if not fl.is_offboard(v.telemetry.custom_mode):
                # (refused while the setpoints have not reached it yet: a starved machine)
                await self._until_accepted(v.start_offboard, deadline)
            self.event("offboard", mode=fl.offboard_label)
            self.airborne_t = v.telemetry.time_s
        finally:
            self._release()

    async def _until_accepted(self, call, deadline: float) -> None:
        """``call()``, again every second while the vehicle refuses it, until ``deadline`` (wall):
        an autopilot just booted refuses GUIDED and arming until its estimator is ready (real
        ArduCopter SITL: about 30 s, "PreArm: Need Position Estimate"). The last refusal after.
        The second is the vehicle's in lockstep, the wall clock's otherwise."""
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
                if self.config.lockstep:
                    again = self.vehicle.telemetry.time_s + 1.0
                    await self._wait(lambda: self.vehicle.telemetry.time_s >= again,
                                     max(0.0, deadline - time.perf_counter()), "be accepted")
                else:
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
        on the last decision meanwhile. (In lockstep the brake answers the samples until the
        disarm.)"""
        if self.state != STOPPED:
            if self.streaming:
                self._repeat = lambda: self.vehicle.send_brake(self.config.altitude)
                self._repeat()
            self.state = STOPPED
            self.stop_reason = reason
            self.stopped_t = self.vehicle.telemetry.time_s
            self.event("stopped", reason=reason)

    def hold(self) -> None:
        self.engage_at = None
        if self.state == POLICY:
            self.state = HOLD
            self.hold_xy = None

    def schedule_land(self, after: float) -> None:
        """Lockstep: :meth:`land` starts at the first sample after vehicle time ``after`` (called
        at a sample, so the instant does not depend on when the landing coroutine runs)."""
        if self.config.lockstep and self._land_sample is None:
            self._land_sample = self._hold_at(lambda tel: tel.time_s > after)

    async def land(self, timeout: float) -> bool:
        """Land and disarm; True when the vehicle reported being on the ground. In lockstep
        from the sample :meth:`schedule_land` chose (or the next), answering until the disarm."""
        v = self.vehicle
        try:
            if self.config.lockstep:
                self.schedule_land(-math.inf)
                await asyncio.wait_for(asyncio.shield(self._land_sample), timeout)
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
            # stop answering first: a lockstep simulator lets the vehicle go at the disarm (so the
            # next sample may come before the acknowledgement), and an answer to a sample after
            # it would put it back in the gate
            self.streaming = False
            on_ground = v.telemetry.time_s
            if v.telemetry.armed:
                try:
                    await v.disarm()
                except VehicleError:
                    pass
            self.event("landed", at=on_ground)
            return True
        except asyncio.TimeoutError:
            return False
        finally:
            self._release()

    async def _wait(self, cond, timeout: float, what: str) -> None:
        """Until ``cond()`` holds; in lockstep at the first sample where it does, which is held
        (``_hold_at``) for what the caller commands next."""
        deadline = time.perf_counter() + timeout
        at = None
        if self.config.lockstep:
            self._release()
            at = self._hold_at(lambda tel: cond())
        try:
            while not (at.done() if at is not None else cond()):
                if self.lost():
                    raise VehicleError(f"drone {self.id}: telemetry lost while waiting to {what}")
                if time.perf_counter() > deadline:
                    raise VehicleError(f"drone {self.id}: did not {what} within {timeout:g} s")
                if at is not None:
                    await asyncio.wait([at], timeout=0.02)
                else:
                    await asyncio.sleep(0.02)
        finally:
            if at is not None and not at.done():
                at.cancel()

    def close(self) -> None:
        self.vehicle.close()
        if self.log is not None:
            self.log.close()
