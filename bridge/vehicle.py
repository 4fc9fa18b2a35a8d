"""One vehicle over pymavlink, on asyncio: a transport (``bridge.transport``), pymavlink's parser/encoder.

Nothing here blocks the event loop: bytes arrive from the transport (UDP, TCP or serial — this
module does not know which), are decoded with ``MAVLink.parse_buffer`` and update the latest
telemetry; commands wait for their COMMAND_ACK on a future. Connection URLs: see
``bridge.transport`` (``udpin:0.0.0.0:14540``, ``tcp:127.0.0.1:5760``, ``/dev/ttyUSB0,57600``, ...).

Some autopilots stream only what a client asks for (ArduCopter's stream rates default to 0), so
once a heartbeat names the vehicle, :meth:`MavlinkVehicle.wait_ready` watches for a second and
requests whatever of GLOBAL_POSITION_INT and EXTENDED_SYS_STATE does not come by itself fast
enough, with SET_MESSAGE_INTERVAL, falling back to REQUEST_DATA_STREAM.

Every frame in or out can be written to a ``.tlog`` (8-byte big-endian µs timestamp + the raw
frame, the format MAVProxy writes and pymavlink / MAVExplorer read).
"""

from __future__ import annotations

import asyncio
import math
import struct
import time
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from . import flavours
from .frames import GeodeticOrigin, enu_to_ned, global_position_int_to_enu
from .transport import Address, TransportError, make_transport
from .transport import parse_url as _parse_url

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
# Velocity setpoint: x/y velocity with the x/y acceleration as feed-forward and the altitude as a
# z position (PX4) = 3363; elsewhere velocity only (3527, see send_velocity).
VELOCITY_ACCELERATION_XY_POSITION_Z = (VELOCITY_XY_POSITION_Z & ~mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
                                       & ~mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE)
GCS_SYSTEM, GCS_COMPONENT = 255, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
#: what the controller reads of its vehicle (``MavlinkVehicle._handle``); ``trim_streams`` turns
#: every other stream off
USED_MESSAGES = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                           mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, mavlink.MAVLINK_MSG_ID_COMMAND_ACK,
                           mavlink.MAVLINK_MSG_ID_STATUSTEXT})


class VehicleError(Exception):
    """Something a person must fix (no heartbeat, command refused, port in use): one line."""


class Refused(VehicleError):
    """The vehicle answered a command with a refusal (its reason, where it gave one, in the text)."""


def parse_url(url: str) -> Address:
    """The :class:`~bridge.transport.Address` of a connection URL; VehicleError for a bad one."""
    try:
        return _parse_url(url)
    except TransportError as exc:
        raise VehicleError(str(exc)) from None


def result_name(result: int | None) -> str:
    """``MAV_RESULT_ACCEPTED`` for 0, ..., "unanswered" for None."""
    if result is None:
        return "unanswered"
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT {result}"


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


class MavlinkVehicle:
    """The pymavlink backend: what one companion computer knows of its own vehicle."""

    backend = "pymavlink"

    def __init__(self, url: str, origin: GeodeticOrigin | None, signing_key: bytes | None = None,
                 tlog_path=None, link_id: int = 0, position_rate_hz: float = 30.0, trim_streams: bool = True):
        self.url = url
        self.address = parse_url(url)
        self.origin = origin   #: None: positions wait until it is set (see :meth:`home`)
        self.position_rate_hz = float(position_rate_hz)   #: GLOBAL_POSITION_INT rate to request
        self.telemetry = Telemetry()
        self.flavour: flavours.Flavour | None = None
        self.sysid: int | None = None
        self.compid = 1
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
        self.transport = make_transport(self.address, self)
        self._opened = False
        self.bad_frames = 0
        # f(telemetry) on every GLOBAL_POSITION_INT — on the newest only, where one read brings several
        # (a stream read after a stall): deciding on the older ones would only be overwritten
        self.position_listeners: list = []
        self.frame_taps: list = []   #: ``fn(frame_bytes)`` for every frame of this vehicle (``bridge.gcs``)
        self._new_position = False
        self._gpi = None                      # (message, arrival) of the newest GLOBAL_POSITION_INT
        self._acks: dict[int, asyncio.Future] = {}
        self._heartbeat = asyncio.Event()
        self._position = asyncio.Event()
        self._fix = asyncio.Event()
        self.first_fix: tuple | None = None   #: (lat°, lon°, home alt m AMSL) of the first valid fix
        self.null_fixes = 0                   #: GLOBAL_POSITION_INT at lat = lon = 0 (no fix yet)
        self._streams: asyncio.Task | None = None
        self.stream_request = ""              #: how the streams were requested, for error messages
        self.stream_watch_s = 1.0             #: wall s to watch what streams by itself before asking
        self._gpi_seen = [0, math.nan, math.nan]   # GLOBAL_POSITION_INT: count, first and last time_boot_ms (s)
        self._ess_seen = 0
        #: turn off the streams the controller does not read (``request_streams``), unless a
        #: ground station gets the frames (``frame_taps``)
        self.trim_streams = bool(trim_streams)
        self._seen_ids: set[int] = set()
        self.streams_off: list[str] = []      #: the messages turned off (``trim_streams``)
        self._tlog = open(tlog_path, "ab") if tlog_path else None
        self.statustext: list[str] = []
        self._flavour_error = ""

    # -- lifecycle ----------------------------------------------------------------------------------
    async def open(self) -> None:
        """Open the transport (once; a second call does nothing)."""
        if self._opened:
            return
        try:
            await self.transport.open()
        except TransportError as exc:
            raise VehicleError(f"{self.url}: {exc}") from None
        self._opened = True
        # announce ourselves (a udpout vehicle learns where to send; elsewhere harmless)
        self.mav.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                        mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))

    def close(self) -> None:
        self.transport.close()
        self._opened = False
        if self._streams is not None:
            self._streams.cancel()
        for fut in self._acks.values():
            if not fut.done():
                fut.cancel()
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None

    async def wait_ready(self, timeout: float) -> None:
        """Wait for a heartbeat (flavour detection), request the streams, wait for a first position."""
        await self.home(timeout)
        if self.origin is None:
            raise VehicleError(f"{self.url}: no geodetic origin set for the shared ENU frame")
        try:
            await asyncio.wait_for(self._position.wait(), timeout)
        except asyncio.TimeoutError:
            raise VehicleError(f"{self.url}: {self._position_missing(timeout)}") from None

    async def home(self, timeout: float) -> tuple:
        """``(lat°, lon°, alt m AMSL)`` of the vehicle's home, from its first GLOBAL_POSITION_INT
        (its position less ``relative_alt``); waits for the heartbeat and requests the streams."""
        await self.open()
        try:
            await asyncio.wait_for(self._heartbeat.wait(), timeout)
        except asyncio.TimeoutError:
            why = f" ({self.transport.problem})" if self.transport.problem else ""
            raise VehicleError(f"{self.url}: no MAVLink heartbeat within {timeout:g} s{why}; is the vehicle "
                               "running and sending to this port?") from None
        if self.flavour is None:
            raise VehicleError(f"{self.url}: {self._flavour_error}")
        if self._streams is None:
            self._streams = asyncio.ensure_future(self.request_streams())
        try:
            await asyncio.wait_for(self._fix.wait(), timeout)
        except asyncio.TimeoutError:
            raise VehicleError(f"{self.url}: {self._position_missing(timeout)}") from None
        return self.first_fix

    def _position_missing(self, timeout: float) -> str:
        if self.null_fixes:
            return (f"GLOBAL_POSITION_INT arrives but at lat/lon 0 ({self.null_fixes} times in {timeout:g} s): "
                    "the vehicle has no position estimate yet; check the GPS fix / EKF origin")
        request = self.stream_request or "before the stream request was answered"
        return (f"heartbeat but no GLOBAL_POSITION_INT within {timeout:g} s after requesting it at "
                f"{self.position_rate_hz:g} Hz ({request}); check SRx_POSITION / the GPS fix")

    def _position_rate_hz(self) -> float:
        """GLOBAL_POSITION_INT per vehicle second so far (0 before two of them)."""
        n, first, last = self._gpi_seen
        return (n - 1) / (last - first) if n >= 2 and last > first else 0.0

    async def request_streams(self) -> None:
        """After watching ``stream_watch_s``, ask for what is missing: GLOBAL_POSITION_INT at
        ``position_rate_hz`` unless it comes at 80 % of that already, EXTENDED_SYS_STATE at 2 Hz
        unless it comes at all (HEARTBEAT comes anyway). PX4 and sitl_sim stream both by default
        and keep their own rates; ArduCopter sends neither until asked. By SET_MESSAGE_INTERVAL;
        where that is refused or unanswered, also REQUEST_DATA_STREAM (ArduPilot's SRn_ streams:
        POSITION carries GLOBAL_POSITION_INT, EXTRA3 / EXTENDED_STATUS the rest). Then, with
        ``trim_streams``, :meth:`stop_unused_streams`."""
        await asyncio.sleep(self.stream_watch_s)
        await self._request_used_streams()
        if self.trim_streams and not self.frame_taps:
            await self.stop_unused_streams()

    async def stop_unused_streams(self) -> None:
        """SET_MESSAGE_INTERVAL -1 (off) for every message seen streaming that the controller does
        not read (not in ``USED_MESSAGES``): PX4 and ArduPilot take it per link, so a ground
        station's link keeps its streams. With many vehicles in one process, most of the decoding
        is otherwise of messages nobody reads (sitl_sim: ATTITUDE and LOCAL_POSITION_NED at
        30 Hz besides GLOBAL_POSITION_INT). A refusal leaves that stream as it was."""
        for msgid in sorted(self._seen_ids - USED_MESSAGES):
            try:
                result = await self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (msgid, -1))
            except VehicleError:
                continue
            if result == mavlink.MAV_RESULT_ACCEPTED:
                entry = mavlink.mavlink_map.get(msgid)
                self.streams_off.append(entry.msgname if entry is not None else str(msgid))

    async def _request_used_streams(self) -> None:
        wanted = []
        if self._position_rate_hz() < 0.8 * self.position_rate_hz:
            wanted.append((mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, self.position_rate_hz))
        if not self._ess_seen:
            wanted.append((mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 2.0))
        if not wanted:
            self.stream_request = "not needed: it streamed by itself"
            return
        results = []
        for msgid, hz in wanted:
            try:
                results.append(await self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (msgid, 1e6 / hz), retries=2))
            except VehicleError:
                results.append(None)
        self.stream_request = f"SET_MESSAGE_INTERVAL answered {result_name(results[0])}"
        if all(r == mavlink.MAV_RESULT_ACCEPTED for r in results):
            return
        for stream, hz in ((mavlink.MAV_DATA_STREAM_POSITION, self.position_rate_hz),
                           (mavlink.MAV_DATA_STREAM_EXTRA3, 2.0), (mavlink.MAV_DATA_STREAM_EXTENDED_STATUS, 2.0)):
            self.mav.send(mavlink.MAVLink_request_data_stream_message(self.sysid, self.compid, stream,
                                                                      max(1, round(hz)), 1))
        self.stream_request += ", then REQUEST_DATA_STREAM sent"

    # -- receive ------------------------------------------------------------------------------------
    def data_received(self, data: bytes, notify: bool = True, rx: float | None = None) -> bool:
        """Bytes from the transport (a datagram, or a piece of a stream); True when they carried a
        frame of this vehicle. ``notify=False``: more follow at once (a drained socket), the
        position listeners run in :meth:`notify_position`, once, on the newest position. ``rx``:
        when they arrived (``perf_counter``; the kernel's stamp of a datagram), default now."""
        rx = time.perf_counter() if rx is None else rx
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:
            msgs = []
            self.bad_frames += 1
        ours = False
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.bad_frames += 1
                continue
            if self.sysid is not None and m.get_srcSystem() != self.sysid:
                continue
            ours = True
            self._seen_ids.add(m.get_msgId())
            frame = m.get_msgbuf()
            self._log_frame(frame)
            for tap in self.frame_taps:
                tap(frame)
            try:
                self._handle(m, rx)
            except (AttributeError, TypeError, ValueError, OverflowError):
                self.bad_frames += 1   # garbage in a well-formed frame: ignore it, keep flying
        if notify:
            self.notify_position()
        return ours

    def notify_position(self) -> None:
        """Take the newest GLOBAL_POSITION_INT since the last call into the telemetry (shared ENU
        frame) and run the position listeners on it."""
        if not self._new_position:
            return
        self._new_position = False
        m, rx = self._gpi
        pos, vel, rel_alt = global_position_int_to_enu(m, self.origin)
        if not all(map(math.isfinite, (*pos, *vel))):
            return
        tel = self.telemetry
        tel.time_s, tel.position, tel.velocity, tel.rel_alt = m.time_boot_ms * 1e-3, pos, vel, rel_alt
        tel.rx_wall = rx
        tel.last_wall = max(tel.last_wall, rx)
        self._position.set()
        for f in self.position_listeners:
            f(tel)

    def frame_boundary(self) -> None:
        """No partial frame goes on (a datagram ended, a stream reconnected): drop what the parser holds."""
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2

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
            seen = self._gpi_seen
            seen[0] += 1
            seen[1] = m.time_boot_ms * 1e-3 if seen[0] == 1 else seen[1]
            seen[2] = m.time_boot_ms * 1e-3
            if m.lat == 0 and m.lon == 0:   # what ArduPilot sends before it has a position
                self.null_fixes += 1
                return
            if self.first_fix is None:
                self.first_fix = (m.lat * 1e-7, m.lon * 1e-7, (m.alt - m.relative_alt) * 1e-3)
                self._fix.set()
            if self.origin is None:
                return
            # converted in notify_position: of a drained backlog only the newest is used
            self._gpi = (m, rx)
            self._new_position = True
        elif kind == "EXTENDED_SYS_STATE":
            self._ess_seen += 1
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
        if not self._opened:
            return
        self._log_frame(buf)
        self.transport.send(buf)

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

    def send_velocity(self, velocity_enu, accel_enu, altitude: float | None = None) -> None:
        """SET_POSITION_TARGET_LOCAL_NED, ENU → NED, a velocity target: a stale one holds speed.
        On PX4 with ``altitude``: x/y velocity, x/y acceleration as feed-forward, z position (3363;
        PX4's position controller adds the feed-forward to its velocity loop, held, not integrated).
        Elsewhere velocity only on all three axes (3527): ArduCopter GUIDED takes velocity with
        acceleration too, but integrates that acceleration into its velocity target every loop
        (``AC_PosControl::input_vel_accel_NE_m``), so a stale one would keep adding speed."""
        v = enu_to_ned(velocity_enu)
        if altitude is not None and self.flavour is not None and self.flavour.velocity_feedforward:
            self._setpoint(VELOCITY_ACCELERATION_XY_POSITION_Z, z=-float(altitude), vel=(v[0], v[1], 0.0),
                           acc=enu_to_ned(accel_enu))
        else:
            self._setpoint(VELOCITY_ONLY, vel=v)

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
        said = len(self.statustext)
        result = await self.command(command, params)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            await asyncio.sleep(0.3)   # the reason, where the autopilot gives one, follows as STATUSTEXT
            reason = "; ".join(self.statustext[said:][-3:])
            raise Refused(f"{self.url}: {what} refused by the vehicle ({result_name(result)}"
                               + (f": {reason!r})" if reason else ")"))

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
