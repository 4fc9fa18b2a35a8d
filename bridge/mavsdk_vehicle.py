"""The MAVSDK backend (``--backend mavsdk``): the same vehicle interface over MAVSDK-Python 4.x.

Commands go through MAVSDK's Action and Offboard plugins; telemetry comes from MavlinkDirect
subscriptions to the raw HEARTBEAT, GLOBAL_POSITION_INT and EXTENDED_SYS_STATE messages, so the
controller sees exactly what the pymavlink backend sees (``time_boot_ms`` included).
MAVSDK-Python 4.1 has no MAVLink 2 signing: a signed vehicle must accept unsigned messages on
this link (``sitl_sim --allow-unsigned``). No ``.tlog`` is written by this backend.
"""

from __future__ import annotations

import asyncio
import json
import time
from types import SimpleNamespace

import numpy as np

from . import flavours
from .frames import enu_to_ned, global_position_int_to_enu
from .vehicle import Refused, Telemetry, VehicleError, parse_url


class MavsdkVehicle:
    backend = "mavsdk"

    def __init__(self, url: str, origin, tlog_path=None):
        self.url = url
        self.mavsdk_url = parse_url(url).mavsdk_url   # tcp: → tcpout://, /dev/ttyUSB0,57600 → serial://...
        self.origin = origin   #: None: positions wait until it is set (see :meth:`home`)
        self.first_fix: tuple | None = None
        self.telemetry = Telemetry()
        self.flavour = None
        self.sysid = None
        self.position_listeners: list = []
        self._tasks: list[asyncio.Task] = []
        self._mavsdk = None
        self._pending = None

    async def open(self) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

        if self._mavsdk is not None:
            return
        config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        self._mavsdk = Mavsdk(config)
        try:
            await self._mavsdk.add_any_connection(self.mavsdk_url)
        except Exception as exc:
            raise VehicleError(f"{self.url}: MAVSDK cannot open {self.mavsdk_url} ({exc})") from None

    async def wait_ready(self, timeout: float) -> None:
        await self.home(timeout)
        deadline = time.perf_counter() + timeout
        while self.telemetry.time_s != self.telemetry.time_s:
            if time.perf_counter() > deadline:
                raise VehicleError(f"{self.url}: no heartbeat/position through MAVSDK within {timeout:g} s")
            await asyncio.sleep(0.02)

    async def home(self, timeout: float) -> tuple:
        """``(lat°, lon°, alt m AMSL)`` of the home, from the first GLOBAL_POSITION_INT."""
        await self.open()
        if not self._tasks:
            await self._discover(timeout)
        deadline = time.perf_counter() + timeout
        while self.flavour is None or self.first_fix is None:
            if time.perf_counter() > deadline:
                raise VehicleError(f"{self.url}: no heartbeat/position through MAVSDK within {timeout:g} s")
            await asyncio.sleep(0.02)
        return self.first_fix

    async def _discover(self, timeout: float) -> None:
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync

        system = await self._mavsdk.first_autopilot(timeout_s=timeout)
        if system is None:
            raise VehicleError(f"{self.url}: no MAVLink heartbeat within {timeout:g} s; is the vehicle "
                               "running and sending to this port?")
        self.system = system
        self.action, self.offboard = ActionAsync(system), OffboardAsync(system)
        self.direct = MavlinkDirectAsync(system)
        for name in ("HEARTBEAT", "GLOBAL_POSITION_INT", "EXTENDED_SYS_STATE"):
            self._tasks.append(asyncio.create_task(self._listen(name)))

    async def _listen(self, name: str) -> None:
        async for m in self.direct.subscribe_message(name):
            rx = time.perf_counter()
            if m.component_id != 1 and name == "HEARTBEAT":
                continue
            f = SimpleNamespace(**json.loads(m.fields_json))
            tel = self.telemetry
            tel.last_wall = rx
            if name == "HEARTBEAT":
                if self.flavour is None:
                    self.sysid = m.system_id
                    try:
                        self.flavour = flavours.detect(f)
                    except ValueError:
                        continue
                tel.armed = bool(int(f.base_mode) & 128)
                tel.custom_mode = int(f.custom_mode)
            elif name == "GLOBAL_POSITION_INT":
                if f.lat == 0 and f.lon == 0:   # no position estimate yet
                    continue
                if self.first_fix is None:
                    self.first_fix = (f.lat * 1e-7, f.lon * 1e-7, (f.alt - f.relative_alt) * 1e-3)
                if self.origin is None:
                    continue
                tel.position, tel.velocity, tel.rel_alt = global_position_int_to_enu(f, self.origin)
                tel.time_s, tel.rx_wall = f.time_boot_ms * 1e-3, rx
                for cb in self.position_listeners:
                    cb(tel)
            else:
                tel.landed_state = int(f.landed_state)

    def send_acceleration(self, accel_enu, altitude: float | None = None) -> None:
        """Acceleration only (MAVSDK has no per-axis mixed setpoint); the altitude PD's z term holds height."""
        from mavsdk.asyncio.plugins.offboard import AccelerationNed

        a = enu_to_ned(accel_enu)
        if self._pending is not None and not self._pending.done():
            return   # the previous setpoint is still on its way: MAVSDK resends the last one itself
        self._pending = asyncio.ensure_future(self.offboard.set_acceleration_ned(
            AccelerationNed(float(a[0]), float(a[1]), float(a[2]))))

    def send_brake(self, altitude: float | None = None, gain: float = 1.5, limit: float = 0.5) -> None:
        """Stop: an acceleration against the velocity (MAVSDK's velocity setpoint needs a yaw)."""
        v = self.telemetry.velocity
        self.send_acceleration(tuple(float(x) for x in np.clip(-gain * v, -limit, limit)), altitude)

    async def _call(self, what: str, coro) -> None:
        try:
            await coro
        except Exception as exc:   # MAVSDK's ActionError/OffboardError: the vehicle's answer
            raise Refused(f"{self.url}: {what} failed ({exc})") from None

    async def arm(self) -> None:
        await self._call("arming", self.action.arm())

    async def disarm(self) -> bool:
        try:
            await self.action.disarm()
            return True
        except Exception:
            return False

    async def takeoff(self, altitude: float) -> None:
        await self._call("set takeoff altitude", self.action.set_takeoff_altitude(float(altitude)))
        await self._call("takeoff", self.action.takeoff())

    async def start_offboard(self) -> None:
        from mavsdk.asyncio.plugins.offboard import AccelerationNed

        if self._pending is None:   # MAVSDK refuses to start offboard before a first setpoint
            await self._call("offboard setpoint", self.offboard.set_acceleration_ned(AccelerationNed(0.0, 0.0, 0.0)))
        await self._call("offboard start", self.offboard.start())

    async def hold(self) -> None:
        await self._call("hold", self.action.hold())

    async def land(self) -> None:
        await self._call("landing", self.action.land())

    def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        if self._mavsdk is not None:
            try:
                self._mavsdk.destroy()
            except Exception:
                pass
            self._mavsdk = None
