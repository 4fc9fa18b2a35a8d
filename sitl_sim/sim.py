"""The simulator: physics + autopilots + one MAVLink endpoint per drone, paced against the clock.

    sim = Simulator(num_drones=4, speedup=10)
    sim.start()          # background thread; or sim.run_forever() in the foreground
    ...
    sim.stop()

Time: simulated time runs ``speedup`` times faster than the wall clock (``speedup=0``: as fast
as possible); every MAVLink timestamp is simulated time. The physics runs at ``physics_rate``
(240 Hz), the autopilot at ``control_rate`` (60 Hz, a divisor of it; the cascade behaves the same
as at 240 Hz for this airframe, see tests/test_sim_control.py) and the MAVLink I/O
(receive, mode supervision, telemetry) at ``io_rate`` (60 Hz), all in simulated time.
"""

from __future__ import annotations

import math
import select
import threading
import time
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .autopilot import Autopilot
from .lockstep import Lockstep
from .modes import TAKEOFF
from .frames import DEFAULT_ORIGIN, GeodeticOrigin
from .mavlink import Endpoint, PortInUseError, TcpEndpoint
from .mavlink.commands import CommandHandler
from .mavlink.telemetry import Streams
from .params import CF2X, QuadParams, ardupilot_defaults, px4_defaults
from .physics import PhysicsOptions, QuadPhysics


#: vehicle seconds after boot before the estimator has a position, per flavour (``ekf_delay_s``).
#: ArduCopter SITL (the 2025-07 fixture in ../shared/ardupilot-sitl) reports lat/lon 0 for about
#: 11 s and refuses to arm ("Arm: Need Position Estimate") until its EKF uses the GPS, about 39 s
#: after boot; 2 s here keeps that behaviour without making every flight wait. PX4's flavour
#: has its position at once.
EKF_DELAY_S = {"px4": 0.0, "ardupilot": 2.0}


def grid_homes(n: int, spacing: float = 1.0) -> np.ndarray:
    """Homes (n, 3) on a square grid centred at the origin, ``spacing`` metres apart, row by row
    from south-west to north-east (drone i at column i % cols, row i // cols)."""
    cols = int(math.ceil(math.sqrt(n)))
    rows = int(math.ceil(n / cols))
    idx = np.arange(n)
    x = (idx % cols - (cols - 1) / 2.0) * spacing
    y = (idx // cols - (rows - 1) / 2.0) * spacing
    return np.stack([x, y, np.zeros(n)], axis=1)


@dataclass
class Fault:
    drone: int
    time: float
    kind: str = "kill"


class Simulator:
    """N simulated quadcopters, each with its own autopilot and MAVLink endpoint.

    Args:
        num_drones: fleet size N; drone i has system id i+1.
        speedup: simulated seconds per wall second (0 = unpaced, as fast as possible).
        autopilot: ``"px4"`` or ``"ardupilot"`` (heartbeat, mode numbers, GUIDED semantics).
        vehicle_base, client_base: drone i binds UDP ``vehicle_base + i`` and sends to
            ``client_host:client_base + i`` (PX4 SITL: 14580 and 14540).
        gcs_port: also send telemetry to ``client_host:gcs_port`` (the command line's default is
            14550, as PX4 SITL; here None = off, so scripts and tests do not reach a ground station).
        tcp_base: serve drone i on TCP ``tcp_base + 10·i`` instead of UDP (ArduPilot SITL: 5760);
            None = UDP (vehicle_base / client_base / gcs_port).
        homes: (N, 2|3) ENU home positions in metres; default ``grid_homes(N, home_spacing)``.
        origin: (lat, lon, alt AMSL) of ENU (0, 0, 0); default PX4 SITL's Zürich home.
        signing_key: 32-byte MAVLink 2 signing secret (or hex string); unsigned/wrongly signed
            messages are rejected unless ``allow_unsigned``.
        battery_mah: battery capacity per drone; gps_noise: std-dev (m) added to GPS messages.
        kills: list of (drone, sim_time) faults; seed: for every random draw.
        lockstep: wait for the controllers' answers before advancing (``sitl_sim.lockstep``);
            lockstep_timeout: wall seconds after which a silent controller counts as lost.
    """

    def __init__(self, num_drones: int = 1, speedup: float = 1.0, autopilot: str = "px4",
                 vehicle_base: int = 14580, client_base: int = 14540, client_host: str = "127.0.0.1",
                 bind_host: str = "0.0.0.0", gcs_port: int | None = None, homes=None,
                 home_spacing: float = 1.0, origin=DEFAULT_ORIGIN, signing_key=None,
                 allow_unsigned: bool = False, battery_mah: float | None = None,
                 gps_noise: float = 0.0, kills=(), seed: int = 0, physics_rate: float = 240.0,
                 control_rate: float = 60.0, io_rate: float = 60.0,
                 physics_options: PhysicsOptions | None = None, quad: QuadParams = CF2X,
                 params: dict | None = None, tcp_base: int | None = None, lockstep: bool = False,
                 lockstep_timeout: float = 5.0, ekf_delay_s: float | None = None):
        if num_drones < 1:
            raise ValueError("num_drones must be at least 1")
        if speedup < 0 or not math.isfinite(speedup):
            raise ValueError("speedup must be a finite number >= 0 (0 = as fast as possible)")
        self.n = num_drones
        self.speedup = float(speedup)
        self.max_lag_s = 0.05  # wall seconds the paced loop may fall behind before it slows down
        self.flavour = autopilot
        self.params = (ardupilot_defaults() if autopilot == "ardupilot" else px4_defaults()) \
            if autopilot in ("px4", "ardupilot") else None
        if self.params is None:
            raise ValueError(f"unknown autopilot {autopilot!r}: use 'px4' or 'ardupilot'")
        if params:
            self.params.update(params)
        if battery_mah is not None:
            self.params["BAT_CAPACITY"] = float(battery_mah)
        homes = grid_homes(num_drones, home_spacing) if homes is None else np.asarray(homes, float)
        if homes.shape[1] == 2:
            homes = np.concatenate([homes, np.zeros((len(homes), 1))], axis=1)
        if homes.shape != (num_drones, 3):
            raise ValueError(f"homes must have one (x, y[, z]) row per drone, got shape {homes.shape}")
        self.homes = homes
        self.origin = GeodeticOrigin(*origin)
        self.rng = np.random.default_rng(seed)
        self.gps_noise = float(gps_noise)
        self.physics = QuadPhysics(homes, quad, physics_rate, physics_options)
        self.substeps = max(1, int(round(physics_rate / control_rate)))
        self.io_every = max(1, int(round(control_rate / io_rate)))
        if ekf_delay_s is None:
            ekf_delay_s = EKF_DELAY_S[autopilot]
        if not (math.isfinite(ekf_delay_s) and ekf_delay_s >= 0):
            raise ValueError(f"ekf_delay_s must be a finite number >= 0, got {ekf_delay_s}")
        self.autopilot = Autopilot(homes, quad, self.params, autopilot, self.physics.motor_pos,
                                   self.physics.spin, ekf_delay_s=ekf_delay_s)
        self.streams = Streams(self, num_drones)
        self.commands = CommandHandler(self)
        self.missions = self.commands.missions       # plans and transfers (sitl_sim.mavlink.mission)
        self.faults = sorted((Fault(int(d), float(t)) for d, t in kills), key=lambda f: f.time)
        for f in self.faults:
            if not 0 <= f.drone < num_drones:
                raise ValueError(f"kill: no drone {f.drone} (drones are 0..{num_drones - 1})")
        key = signing_key
        if isinstance(key, str):
            key = bytes.fromhex(key)
        if key is not None and len(key) != 32:
            raise ValueError("signing key must be 32 bytes (64 hex digits)")
        self.vehicle_base, self.client_base = vehicle_base, client_base
        self.endpoints: list[Endpoint] = []
        try:
            for i in range(num_drones):
                gcs = (client_host, gcs_port) if gcs_port else None
                self.endpoints.append(
                    TcpEndpoint(i, tcp_base + 10 * i, bind_host, key, allow_unsigned) if tcp_base is not None
                    else Endpoint(i, vehicle_base + i, (client_host, client_base + i), bind_host, gcs, key,
                                  allow_unsigned))
        except Exception:
            self.close()
            raise
        self._poller = select.epoll()
        self._by_fd = {}
        for i, e in enumerate(self.endpoints):
            self._poller.register(e.fileno(), select.EPOLLIN)
            self._by_fd[e.fileno()] = i
        self.lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ticks = 0
        self._io_ticks = 0
        # Mode transitions, land detector and battery at 20 Hz: commands act at once regardless.
        self.supervise_every = max(1, int(round(io_rate / 20.0)))
        self.wall_start = None
        self.lockstep = Lockstep(num_drones, lockstep_timeout) if lockstep else None

    # -- properties ---------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return self.physics.time

    def ports(self) -> list[tuple[int, int | None]]:
        """(vehicle port, client port) per drone; the client port is None on TCP (the client connects)."""
        return [(e.port, e.client[1] if e.client else None) for e in self.endpoints]

    def alive(self) -> np.ndarray:
        return np.array([not e.silent for e in self.endpoints])

    # -- Python API (thread-safe) -----------------------------------------------------------------
    def kill(self, drone: int) -> None:
        """Fault: motors stop now and the drone's link goes silent."""
        with self.lock:
            self.autopilot.kill(drone)
            self.endpoints[drone].silent = True

    def schedule_kill(self, drone: int, at: float) -> None:
        with self.lock:
            self.faults.append(Fault(drone, at))
            self.faults.sort(key=lambda f: f.time)

    def set_battery(self, drone: int, remaining: float) -> None:
        """Fault: set the remaining battery fraction of one drone (0..1)."""
        with self.lock:
            ap = self.autopilot
            ap.used_mah[drone] = (1.0 - float(np.clip(remaining, 0, 1))) * ap.capacity_mah[drone]

    def set_gps_noise(self, std_m: float) -> None:
        with self.lock:
            self.gps_noise = float(std_m)

    def set_param(self, name: str, value: float) -> None:
        with self.lock:
            self.params[name] = value
            self.autopilot.cascade.refresh()
            if name == "BAT_CAPACITY":
                self.autopilot.capacity_mah[:] = value

    def state(self) -> dict:
        """A snapshot of the fleet (ENU world frame) for status lines and tests."""
        with self.lock:
            ap, ph = self.autopilot, self.physics
            return {
                "time": self.time, "pos": ph.pos.copy(), "vel": ph.vel.copy(),
                "armed": ap.armed.copy(), "landed": ap.landed.copy(), "dead": ap.dead.copy(),
                "mode": [ap.modes.labels[m] for m in ap.mode], "battery": ap.battery_remaining(),
                "collisions_drone": ph.collisions_drone, "collisions_ground": ph.collisions_ground.copy(),
                "rejected_signature": [e.rejected_signature for e in self.endpoints],
                "bad_frames": [e.bad_frames for e in self.endpoints],
                "lockstep": None if self.lockstep is None else self.lockstep.stats(),
                "fence_breaches": ap.fence_breaches.tolist(),
            }

    # -- the loop ---------------------------------------------------------------------------------
    def step_control(self) -> None:
        """One control tick: autopilot → ``substeps`` physics steps; every ``io_every`` ticks the
        MAVLink I/O, supervision, faults and contact counting."""
        ph, ap = self.physics, self.autopilot
        dt = ph.dt * self.substeps
        ph.rpm_cmd = ap.control(dt, ph.pos, ph.vel, ph.rot, ph.omega_body)
        ph.step(self.substeps)
        self._ticks += 1
        if self._ticks % self.io_every == 0:
            self.io_tick()

    def io_tick(self) -> None:
        t = self.time
        ph, ap = self.physics, self.autopilot
        while self.faults and self.faults[0].time <= t:
            f = self.faults.pop(0)
            ap.kill(f.drone)
            self.endpoints[f.drone].silent = True
        self.receive()
        self.missions.tick()
        self._io_ticks += 1
        if self._io_ticks % self.supervise_every == 0:
            ap.supervise(t, ph.pos, ph.vel)
            self.report()
            ph.expect_ground = ap.landed | ap.dead | (ap.mode == TAKEOFF) | ap.landing
        ph.count_contacts()
        self.streams.tick(t, self.endpoints, self.alive())
        for e in self.endpoints:
            e.flush()

    def report(self) -> None:
        """Send what the autopilots have to tell every client: STATUSTEXT (mode changes, failsafes,
        fence breaches), MISSION_ITEM_REACHED and MISSION_CURRENT when it changes."""
        ap, nav = self.autopilot, self.autopilot.nav
        while ap.events:
            i, text, severity = ap.events.pop(0)
            self.streams.statustext(self.endpoints[i], text, severity)
        while nav.reached:
            i, seq = nav.reached.pop(0)
            self.endpoints[i].send(mavlink.MAVLink_mission_item_reached_message(seq))
        while nav.changed:
            self.missions.send_current(nav.changed.pop())

    def receive(self, timeout: float = 0.0) -> bool:
        """Handle what arrived (waiting up to ``timeout`` s for something); True if anything did."""
        events = self._poller.poll(timeout)
        if events and self.lockstep is not None and self.lockstep.first_heard is None:
            self.lockstep.first_heard = time.monotonic()
        for fd, _ in events:
            i = self._by_fd[fd]
            e = self.endpoints[i]
            for msg in e.poll():
                self.commands.handle(i, msg)
        if events:
            self.report()
            for e in self.endpoints:
                e.flush()
        return bool(events)

    def run_for(self, sim_seconds: float) -> None:
        """Advance unpaced by ``sim_seconds`` (tests, benchmarks) in the caller's thread."""
        ticks = int(round(sim_seconds / (self.physics.dt * self.substeps)))
        with self.lock:
            for _ in range(ticks):
                self.step_control()

    def run_forever(self, on_status=None, status_period: float = 1.0) -> None:
        """Run paced until :meth:`stop` (or Ctrl-C in the caller). ``on_status(sim)`` is called
        every ``status_period`` wall seconds."""
        self._stop.clear()
        wall0, sim0 = time.monotonic(), self.time
        self.wall_start = wall0
        next_status = wall0 + status_period
        while not self._stop.is_set():
            if self.lockstep is not None:
                self.await_answers()
            with self.lock:
                for _ in range(self.io_every):
                    self.step_control()
            now = time.monotonic()
            if self.speedup > 0:
                target = wall0 + (self.time - sim0) / self.speedup
                if target - now > 0.2:   # far ahead (e.g. after a pause): never sleep that long
                    wall0 -= target - now - 0.2
                    target = now + 0.2
                while target - now > 0.0005 and not self._stop.is_set():
                    if self._poller.poll(target - now):
                        with self.lock:
                            self.receive()
                    now = time.monotonic()
                if now - target > self.max_lag_s:
                    # Cannot keep up (a loaded machine): slow down instead of catching up in a
                    # burst. A burst would run seconds of vehicle time between two decisions of
                    # an external controller, with its last setpoint held all along.
                    wall0 += now - target - self.max_lag_s
            if on_status is not None and now >= next_status:
                next_status = now + status_period
                on_status(self)

    def _owing(self) -> np.ndarray:
        ap = self.autopilot
        return self.lockstep.owing(self.alive(), ap.armed & ~ap.dead, self.time)

    def await_start(self) -> None:
        """Lockstep: hold the clock until every vehicle has answered its first telemetry, sent
        again every 0.1 wall s meanwhile (a client that opens its port later still gets it), or
        until the timeout after the first client message (``sitl_sim.lockstep``)."""
        ls, resend = self.lockstep, 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            with self.lock:
                if ls.ready(now):
                    break
                if now >= resend:   # the same instant again: the schedule after it is unchanged
                    resend = now + 0.1
                    self.streams.next_due[:] = 0.0
                    self.streams.tick(self.time, self.endpoints, self.alive())
                    for e in self.endpoints:
                        e.flush()
            if self._poller.poll(0.01):
                with self.lock:
                    self.receive()
        ls.started = True

    def await_answers(self) -> None:
        """Lockstep: handle incoming messages until every gated vehicle has answered its newest
        telemetry; a vehicle still silent after the timeout takes its offboard-loss failsafe."""
        ls = self.lockstep
        if not ls.started:
            self.await_start()
        with self.lock:
            owing = self._owing()
        if not len(owing):
            return
        start = time.monotonic()
        ls.waits += 1
        while len(owing) and not self._stop.is_set():
            waited = time.monotonic() - start
            if waited > ls.timeout_s:
                with self.lock:
                    for i in owing:
                        ls.exclude(int(i))
                        self.autopilot.offboard_lost(int(i), self.physics.pos)
                        self.streams.statustext(self.endpoints[i], "Failsafe: no offboard setpoint for "
                                                f"{ls.timeout_s:g} s (lockstep)")
                break
            if self._poller.poll(min(0.01, ls.timeout_s - waited + 1e-4)):
                with self.lock:
                    self.receive()
            with self.lock:
                owing = self._owing()
        ls.wait_wall_s += time.monotonic() - start

    def start(self) -> "Simulator":
        """Run :meth:`run_forever` in a daemon thread."""
        if self._thread is not None:
            raise RuntimeError("simulator already started")
        self._thread = threading.Thread(target=self.run_forever, name="sitl_sim", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None
        self.close()

    def close(self) -> None:
        for e in self.endpoints:
            e.close()
        self.endpoints = []
        if getattr(self, "_poller", None) is not None:
            self._poller.close()
        if getattr(self, "physics", None) is not None:
            self.physics.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


__all__ = ["Simulator", "PortInUseError", "grid_homes"]
