"""One vehicle over pymavlink, on asyncio: a non-blocking UDP socket, pymavlink's parser/encoder.

Nothing here blocks the event loop: datagrams arrive on a non-blocking socket, all that are waiting
at once (a controller that fell behind skips to the newest state), are decoded with ``MAVLink.parse_buffer`` and update the latest telemetry; commands wait for their
COMMAND_ACK on a future. Connection URLs (as MAVSDK / pymavlink spell them)::

    udpin:0.0.0.0:14540   udpin://0.0.0.0:14540   udp://:14540    listen; reply to the sender
    udpout:127.0.0.1:14580   udpout://127.0.0.1:14580            send to the vehicle first

Every frame in or out can be written to a ``.tlog`` (8-byte big-endian µs timestamp + the raw
frame, the format MAVProxy writes and pymavlink / MAVExplorer read).
"""

from __future__ import annotations

import asyncio
import math
import socket
import struct
import time
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from . import flavours
from .frames import GeodeticOrigin, enu_to_ned, global_position_int_to_enu

ACCELERATION_ONLY = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
                     | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
                     | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
                     | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
                     | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)  # = 3135 (MAVLINK.md)
# x/y acceleration with z position (altitude held by the autopilot's own loop) = 3387.
ACCELERATION_XY_POSITION_Z = (ACCELERATION_ONLY & ~mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
                              | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE)
# Brake: x/y velocity zero with the altitude as a z position (PX4) = 3555, or velocity only = 3527.
VELOCITY_ONLY = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
                 | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
                 | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
                 | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
VELOCITY_XY_POSITION_Z = (VELOCITY_ONLY & ~mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
                          | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
GCS_SYSTEM, GCS_COMPONENT = 255, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER


class VehicleError(Exception):
    """Something a person must fix (no heartbeat, command refused, port in use): one line."""


def parse_url(url: str) -> tuple[str, str, int]:
    """``(kind 'in'|'out', host, port)`` from a connection URL."""
    text = url.strip()
    for prefix, kind in (("udpin://", "in"), ("udpin:", "in"), ("udp://", "in"), ("udpout://", "out"),
                         ("udpout:", "out")):
        if text.startswith(prefix):
            rest = text[len(prefix):]
            host, sep, port = rest.rpartition(":")
            if sep and port.isdigit() and 0 < int(port) < 65536:
                return kind, host or "0.0.0.0", int(port)
            break
    raise VehicleError(f"bad connection URL {url!r}: expected udpin:HOST:PORT (listen, e.g. "
                       "udpin:0.0.0.0:14540) or udpout:HOST:PORT")


@dataclass
class Telemetry:
    """Latest state of one vehicle in the shared ENU frame."""

    time_s: float = math.nan          #: vehicle time (time_boot_ms of GLOBAL_POSITION_INT)
    position: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rel_alt: float = math.nan         #: metres above the vehicle's home
    rx_wall: float = 0.0              #: perf_counter() when the datagram carrying it arrived
    armed: bool = False
    custom_mode: int = 0
    landed_state: int = mavlink.MAV_LANDED_STATE_UNDEFINED
    last_wall: float = 0.0            #: perf_counter() of the last valid message of any kind


class _Sink:
    def __init__(self, vehicle: "MavlinkVehicle"):
        self.vehicle = vehicle

    def write(self, buf) -> None:
        self.vehicle._send_raw(bytes(buf))


class _Datagrams:
    """A non-blocking UDP socket on the event loop that hands over *every* datagram waiting
    in the kernel at once (``receive(batch)``): a controller that fell behind then decides on
    the newest telemetry and skips the backlog, instead of working through old states."""

    def __init__(self, sock, receive):
        self.sock, self.receive = sock, receive
        self.loop = asyncio.get_running_loop()
        self.loop.add_reader(sock.fileno(), self._readable)

    def _readable(self) -> None:
        batch = []
        while len(batch) < 4096:
            try:
                batch.append(self.sock.recvfrom(65535))
            except (BlockingIOError, InterruptedError):
                break
            except OSError:   # ICMP port unreachable: the vehicle is not there (yet)
                break
        if batch:
            self.receive(batch)

    def sendto(self, data: bytes, addr) -> None:
        try:
            self.sock.sendto(data, addr)
        except (BlockingIOError, InterruptedError, OSError):
            pass   # a full buffer or an unreachable vehicle: MAVLink is lossy, the next one follows

    def close(self) -> None:
        if self.sock is not None:
            self.loop.remove_reader(self.sock.fileno())
            self.sock.close()
            self.sock = None


class MavlinkVehicle:
    """The pymavlink backend: what one companion computer knows of its own vehicle."""

    backend = "pymavlink"

    def __init__(self, url: str, origin: GeodeticOrigin, signing_key: bytes | None = None,
                 tlog_path=None, link_id: int = 0):
        self.url = url
        self.kind, self.host, self.port = parse_url(url)
        self.origin = origin
        self.telemetry = Telemetry()
        self.flavour: flavours.Flavour | None = None
        self.sysid: int | None = None
        self.compid = 1
        self.remote: tuple | None = None if self.kind == "in" else (self.host, self.port)
        self.mav = mavlink.MAVLink(_Sink(self), srcSystem=GCS_SYSTEM, srcComponent=GCS_COMPONENT)
        self.mav.robust_parsing = True
        if signing_key is not None:   # the raw MAVLink object has no setup_signing(): set its fields
            sig = self.mav.signing
            sig.secret_key = bytes(signing_key)
            sig.sign_outgoing = True
            sig.link_id = link_id & 0xFF
            sig.allow_unsigned_callback = lambda m, msgid: False
            # 10 µs units since 2015-01-01 (MAVLink 2 signing), rising per link.
            sig.timestamp = int((time.time() - 1420070400) * 1e5)
        self.transport = None
        self.bad_frames = 0
        self.position_listeners: list = []   # f(telemetry) on the newest GLOBAL_POSITION_INT
        self._fresh_position = False
        self._acks: dict[int, asyncio.Future] = {}
        self._heartbeat = asyncio.Event()
        self._position = asyncio.Event()
        self._tlog = open(tlog_path, "ab") if tlog_path else None
        self.statustext: list[str] = []
        self._flavour_error = ""

    # -- lifecycle ----------------------------------------------------------------------------------
    async def open(self) -> None:
        local = (self.host, self.port) if self.kind == "in" else ("0.0.0.0", 0)
        try:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.setblocking(False)
                sock.bind(local)
            except OSError:
                sock.close()
                raise
            self.transport = _Datagrams(sock, self._on_datagrams)
        except OSError as exc:
            raise VehicleError(f"{self.url}: cannot listen on UDP {local[0]}:{local[1]} ({exc.strerror}); "
                               "is another client using that port?") from None
        if self.kind == "out":  # announce ourselves so the vehicle learns where to send
            self.mav.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                            mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None
        for fut in self._acks.values():
            if not fut.done():
                fut.cancel()
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None

    async def wait_ready(self, timeout: float) -> None:
        """Wait for a heartbeat (flavour detection) and a first position."""
        try:
            await asyncio.wait_for(self._heartbeat.wait(), timeout)
        except asyncio.TimeoutError:
            raise VehicleError(f"{self.url}: no MAVLink heartbeat within {timeout:g} s; is the vehicle "
                               "running and sending to this port?") from None
        if self.flavour is None:
            raise VehicleError(f"{self.url}: {self._flavour_error}")
        try:
            await asyncio.wait_for(self._position.wait(), timeout)
        except asyncio.TimeoutError:
            raise VehicleError(f"{self.url}: heartbeat but no GLOBAL_POSITION_INT within {timeout:g} s "
                               "(no GPS fix?)") from None

    # -- receive ------------------------------------------------------------------------------------
    def _on_datagrams(self, batch) -> None:
        """Everything that was waiting; the position listeners run once, on the newest position."""
        self._fresh_position = False
        for data, addr in batch:
            self._on_datagram(data, addr)
        if self._fresh_position:
            for f in self.position_listeners:
                f(self.telemetry)

    def _on_datagram(self, data: bytes, addr) -> None:
        rx = time.perf_counter()
        mav = self.mav
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception:
            msgs = []
            self.bad_frames += 1
        # A MAVLink frame never spans datagrams: drop whatever partial frame is left.
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.bad_frames += 1
                continue
            if self.sysid is not None and m.get_srcSystem() != self.sysid:
                continue
            if self.kind == "in":
                self.remote = addr
            self._log_frame(m.get_msgbuf())
            try:
                self._handle(m, rx)
            except (AttributeError, TypeError, ValueError, OverflowError):
                self.bad_frames += 1   # garbage in a well-formed frame: ignore it, keep flying

    def _handle(self, m, rx: float) -> None:
        kind = m.get_type()
        tel = self.telemetry
        if kind == "HEARTBEAT":
            if m.get_srcComponent() != 1 or m.type in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
                return
            if self.sysid is None:
                self.sysid = m.get_srcSystem()
                try:
                    self.flavour = flavours.detect(m)
                except ValueError as exc:
                    self._flavour_error = str(exc)
            tel.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            tel.custom_mode = int(m.custom_mode)
            tel.last_wall = rx
            self._heartbeat.set()
        elif self.sysid is None:
            return
        elif kind == "GLOBAL_POSITION_INT":
            pos, vel, rel_alt = global_position_int_to_enu(m, self.origin)
            if not (np.isfinite(pos).all() and np.isfinite(vel).all()):
                return
            tel.time_s, tel.position, tel.velocity, tel.rel_alt = m.time_boot_ms * 1e-3, pos, vel, rel_alt
            tel.rx_wall = tel.last_wall = rx
            self._position.set()
            self._fresh_position = True
        elif kind == "EXTENDED_SYS_STATE":
            tel.landed_state = int(m.landed_state)
            tel.last_wall = rx
        elif kind == "COMMAND_ACK":
            fut = self._acks.get(m.command)
            if fut is not None and not fut.done():
                fut.set_result(int(m.result))
        elif kind == "STATUSTEXT":
            self.statustext.append(str(m.text))

    # -- send ---------------------------------------------------------------------------------------
    def _send_raw(self, buf: bytes) -> None:
        if self.transport is None or self.remote is None:
            return
        self._log_frame(buf)
        self.transport.sendto(buf, self.remote)

    def _log_frame(self, buf: bytes) -> None:
        if self._tlog is not None:
            self._tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(buf))

    def send_acceleration(self, accel_enu, altitude: float | None = None) -> None:
        """SET_POSITION_TARGET_LOCAL_NED, ENU → NED: acceleration only (type_mask 3135), or, on PX4
        with ``altitude`` (m above home) given, x/y acceleration with a z position (3387), so the
        autopilot's own loop holds the altitude however late the next decision comes (PX4 takes
        per-axis position/acceleration setpoints; ArduCopter GUIDED does not, so it gets 3135)."""
        a = enu_to_ned(accel_enu)
        mask, z = ACCELERATION_ONLY, 0.0
        if altitude is not None and self._px4():
            mask, z = ACCELERATION_XY_POSITION_Z, -float(altitude)  # local NED: origin at home
        self._setpoint(mask, z=z, acc=a)

    def send_brake(self, altitude: float | None = None) -> None:
        """Stop: x/y velocity zero (the autopilot's own velocity loop brakes), with the altitude as
        a z position on PX4 (3555), or a zero z velocity elsewhere (3527)."""
        if altitude is not None and self._px4():
            self._setpoint(VELOCITY_XY_POSITION_Z, z=-float(altitude))
        else:
            self._setpoint(VELOCITY_ONLY)

    def _px4(self) -> bool:
        return self.flavour is not None and self.flavour.name == "px4"

    def _setpoint(self, mask: int, z: float = 0.0, vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0)) -> None:
        """SET_POSITION_TARGET_LOCAL_NED stamped with the time_boot_ms of the telemetry it answers
        (what a lockstep simulator waits for, ``sitl_sim.lockstep``)."""
        t_ms = round(self.telemetry.time_s * 1000) if math.isfinite(self.telemetry.time_s) else 0
        self.mav.send(mavlink.MAVLink_set_position_target_local_ned_message(
            t_ms & 0xFFFFFFFF, self.sysid or 0, self.compid, mavlink.MAV_FRAME_LOCAL_NED, mask,
            0.0, 0.0, z, *map(float, vel), *map(float, acc), 0.0, 0.0))

    async def command(self, command: int, params=(0, 0, 0, 0, 0, 0, 0), retries: int = 4,
                      timeout: float = 0.5) -> int:
        """COMMAND_LONG, resent up to ``retries`` times until its COMMAND_ACK; the MAV_RESULT."""
        p = list(params) + [0.0] * (7 - len(params))
        loop = asyncio.get_running_loop()
        for attempt in range(retries):
            fut = loop.create_future()
            self._acks[command] = fut
            self.mav.send(mavlink.MAVLink_command_long_message(self.sysid or 0, self.compid, command, attempt,
                                                               *[float(x) for x in p]))
            try:
                return await asyncio.wait_for(fut, timeout)
            except asyncio.TimeoutError:
                continue
            finally:
                self._acks.pop(command, None)
        raise VehicleError(f"{self.url}: no COMMAND_ACK for command {command} after {retries} tries")

    async def _expect(self, what: str, command: int, params) -> None:
        result = await self.command(command, params)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise VehicleError(f"{self.url}: {what} refused by the vehicle (MAV_RESULT {result})")

    # -- mission primitives (the same on every backend) ---------------------------------------------
    async def set_mode(self, pair: tuple) -> None:
        await self._expect(f"mode {self.flavour.mode_name(self.flavour.custom_mode(pair))}",
                           mavlink.MAV_CMD_DO_SET_MODE,
                           (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, pair[0], pair[1]))

    async def arm(self) -> None:
        await self._expect("arming", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,))

    async def disarm(self) -> bool:
        return await self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (0,)) == mavlink.MAV_RESULT_ACCEPTED

    async def takeoff(self, altitude: float) -> None:
        """Climb to ``altitude`` metres above home."""
        tel = self.telemetry
        param7 = altitude
        if self.flavour.takeoff_amsl:
            home_amsl = tel.position[2] + self.origin.alt - tel.rel_alt
            param7 = home_amsl + altitude
        await self._expect("takeoff", mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, math.nan, math.nan, math.nan, param7))

    async def start_offboard(self) -> None:
        await self.set_mode(self.flavour.offboard)

    async def hold(self) -> None:
        await self.set_mode(self.flavour.hold)

    async def land(self) -> None:
        await self._expect("landing", mavlink.MAV_CMD_NAV_LAND, ())
