"""MAVLink transports on asyncio: one small class per kind of connection URL, one interface.

A transport moves raw bytes between a vehicle link and the event loop and knows nothing of
MAVLink; the vehicle (``bridge.vehicle``) parses and encodes. Accepted URLs, as pymavlink /
MAVProxy spell them (MAVSDK's ``://`` forms are accepted too)::

    udpin:HOST:PORT    udp:HOST:PORT   listen on UDP, reply to whoever sent the vehicle's frames
    udpout:HOST:PORT                   send to the vehicle at HOST:PORT first
    tcp:HOST:PORT                      connect to a vehicle that listens (ArduPilot SITL: 5760+10·i);
                                       reconnects with backoff when the connection drops
    tcpin:HOST:PORT                    listen on TCP; the latest client is the vehicle
    DEVICE[,BAUD]   serial:DEVICE[:BAUD]   a serial port, e.g. /dev/ttyUSB0,57600 (default 57600)

Every transport calls methods of its *receiver*: ``data_received(data) -> bool`` with bytes
as they arrive (True when they carried a frame of the receiver's vehicle: a UDP listener then
replies to that sender; UDP passes ``rx``, the datagram's arrival on the ``perf_counter`` clock
from the kernel's time stamp where it has one, else None: the time it is read; UDP passes
``notify=False`` for each datagram of a drained socket and
then calls ``notify_position()`` once) and ``frame_boundary()`` wherever a partial MAVLink frame cannot go on —
after every UDP datagram (frames never span datagrams) and whenever a stream (re)connects — so
the receiver's parser never glues bytes of two connections into one frame.
"""

from __future__ import annotations

import asyncio
import errno
import os
import platform
import socket
import struct
import sys
import time
from dataclasses import dataclass

DEFAULT_BAUD = 57600
#: the kernel's receive time stamp of a datagram: Linux's SO_TIMESTAMPNS (``asm-generic/socket.h``;
#: Python's socket module does not name it), on the architectures that use that header; elsewhere
#: the time a datagram is read stands for its arrival
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", None) or (
    35 if sys.platform.startswith("linux") and platform.machine() in ("x86_64", "aarch64", "i686", "riscv64")
    else None)
_TIMESPEC = struct.Struct("@qq")   # struct timespec on 64-bit Linux
_STAMP_SPACE = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0
MAX_WRITE_BUFFER = 1 << 20   # bytes queued for a stream the vehicle does not read: drop beyond
ACCEPTED_FORMS = ("udpin:HOST:PORT (listen, e.g. udpin:0.0.0.0:14540), udpout:HOST:PORT, "
                  "tcp:HOST:PORT (connect, e.g. tcp:127.0.0.1:5760), tcpin:HOST:PORT (listen), "
                  "or a serial port DEVICE[,BAUD] (e.g. /dev/ttyUSB0,57600)")


class TransportError(Exception):
    """A URL or endpoint a person must fix: one line."""


@dataclass(frozen=True)
class Address:
    """A parsed connection URL."""

    kind: str            #: udpin, udpout, tcp, tcpin or serial
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = DEFAULT_BAUD

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device},{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"

    @property
    def mavsdk_url(self) -> str:
        """The same endpoint in MAVSDK (v2+ C library) syntax."""
        if self.kind == "serial":
            return f"serial://{self.device}:{self.baud}"
        return f"{'tcpout' if self.kind == 'tcp' else self.kind}://{self.host}:{self.port}"


_NETWORK = {"udpin": "udpin", "udp": "udpin", "udpout": "udpout", "tcp": "tcp", "tcpout": "tcp", "tcpin": "tcpin"}


def parse_url(url: str) -> Address:
    """An :class:`Address` from ``url``; TransportError naming the accepted forms otherwise."""
    text = url.strip()
    scheme, sep, rest = text.partition(":")
    if sep and scheme.lower() in _NETWORK:
        rest = rest[2:] if rest.startswith("//") else rest
        host, sep, port = rest.rpartition(":")
        if sep and port.isdigit() and 0 < int(port) < 65536:
            kind = _NETWORK[scheme.lower()]
            if not host and kind in ("udpout", "tcp"):
                host = "127.0.0.1"
            return Address(kind, host or "0.0.0.0", int(port))
    elif scheme.lower() == "serial" and sep:   # MAVSDK: serial:///dev/ttyUSB0:57600
        rest = rest[2:] if rest.startswith("//") else rest
        device, sep, baud = rest.rpartition("," if "," in rest else ":")
        return _serial(url, *((device, baud) if sep and baud.isdigit() else (rest, "")))
    elif text.startswith("/") or text.upper().startswith("COM"):
        device, _, baud = text.partition(",")
        return _serial(url, device, baud)
    raise TransportError(f"bad connection URL {url!r}: expected {ACCEPTED_FORMS}")


def _serial(url: str, device: str, baud: str) -> Address:
    if not device or (baud and not (baud.isdigit() and int(baud) > 0)):
        raise TransportError(f"bad serial URL {url!r}: expected DEVICE[,BAUD], e.g. /dev/ttyUSB0,57600")
    return Address("serial", device=device, baud=int(baud) if baud else DEFAULT_BAUD)


def make_transport(address: Address, receiver) -> "Transport":
    return {"udpin": UdpTransport, "udpout": UdpTransport, "tcp": TcpClientTransport,
            "tcpin": TcpServerTransport, "serial": SerialTransport}[address.kind](address, receiver)


class Transport:
    """Bytes to and from one vehicle. ``problem`` says why nothing arrives, for error messages."""

    def __init__(self, address: Address, receiver):
        self.address, self.receiver = address, receiver
        self.problem = ""
        self.connections = 0      #: how many times a stream (re)connected

    async def open(self) -> None:
        """Bind / listen / start connecting; TransportError when that cannot work at all."""
        raise NotImplementedError

    def send(self, data: bytes) -> None:
        """Queue ``data`` (whole frames) for the vehicle; dropped while it is unreachable."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class UdpTransport(Transport):
    """``udpin`` listens and replies to the sender of the vehicle's frames; ``udpout`` sends first.

    A non-blocking socket on the event loop that hands over *every* datagram waiting in the kernel
    at once: a controller that fell behind then decides on the newest telemetry and skips the
    backlog (its skipped periods trip the deadline failsafe, docs/safety.md), instead of working
    through old states one datagram per loop turn as an ``asyncio.DatagramProtocol`` would."""

    def __init__(self, address: Address, receiver):
        super().__init__(address, receiver)
        self.remote = (address.host, address.port) if address.kind == "udpout" else None
        self.sock = None
        self.loop = None
        self.stamped = False   #: the kernel stamps each datagram's arrival (SO_TIMESTAMPNS)

    async def open(self) -> None:
        a = self.address
        local = (a.host, a.port) if a.kind == "udpin" else ("0.0.0.0", 0)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            sock.bind(local)
        except OSError as exc:
            sock.close()
            raise TransportError(f"cannot listen on UDP {local[0]}:{local[1]} ({exc.strerror}); "
                                 "is another client using that port?") from None
        if _SO_TIMESTAMPNS is not None:
            try:
                sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self.stamped = True
            except OSError:
                pass
        self.sock, self.loop = sock, asyncio.get_running_loop()
        self.loop.add_reader(sock.fileno(), self._readable)

    def _readable(self) -> None:
        # arrival times on the perf_counter clock: the kernel's stamp (wall clock) carried over,
        # so a datagram that waited in the socket while the loop was busy counts that wait
        offset = time.perf_counter() - time.time() if self.stamped else 0.0
        for _ in range(4096):
            rx = None
            try:
                if self.stamped:
                    data, ancillary, _, addr = self.sock.recvmsg(65535, _STAMP_SPACE)
                    for level, kind, raw in ancillary:
                        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(raw) >= 16:
                            sec, nsec = _TIMESPEC.unpack_from(raw)
                            rx = min(sec + 1e-9 * nsec + offset, time.perf_counter())
                else:
                    data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:   # ICMP port unreachable: the vehicle is not there (yet)
                self.problem = f"UDP error ({exc.strerror or exc})"
                break
            ours = self.receiver.data_received(data, notify=False, rx=rx)
            self.receiver.frame_boundary()   # a MAVLink frame never spans datagrams
            if ours and self.address.kind == "udpin":
                self.remote = addr
        self.receiver.notify_position()

    def send(self, data: bytes) -> None:
        if self.sock is not None and self.remote is not None:
            try:
                self.sock.sendto(data, self.remote)
            except (BlockingIOError, InterruptedError, OSError):
                pass   # a full buffer or an unreachable vehicle: MAVLink is lossy, the next one follows

    def close(self) -> None:
        if self.sock is not None:
            self.loop.remove_reader(self.sock.fileno())
            self.sock.close()
            self.sock = None


class _StreamProtocol(asyncio.Protocol):
    """One connection of a byte stream: bytes go to the receiver in the loop's own callback (no
    task hop between telemetry in and setpoint out); ``closed`` resolves when the connection ends.
    ``write_link``: where replies go when that is not the reading transport (serial)."""

    def __init__(self, owner: "_Stream", write_link=None):
        self.owner, self.write_link = owner, write_link
        self.transport = None
        self.closed = asyncio.get_running_loop().create_future()

    def connection_made(self, transport) -> None:
        self.transport = transport
        self.owner._connected(self.write_link or transport)

    def data_received(self, data: bytes) -> None:
        self.owner.receiver.data_received(data)

    def connection_lost(self, exc) -> None:
        self.owner._lost(self.write_link or self.transport, exc)
        if not self.closed.done():
            self.closed.set_result(None)


class _Stream(Transport):
    """A byte stream (TCP, serial): bytes in order, frames may span reads; one live connection."""

    def __init__(self, address: Address, receiver):
        super().__init__(address, receiver)
        self.link: asyncio.WriteTransport | None = None   #: the live connection's writing side
        self.task: asyncio.Task | None = None

    def _connected(self, link) -> None:
        if self.link is not None and self.link is not link:
            self.link.close()   # a newer connection replaces the old one
        self.link = link
        self.connections += 1
        self.problem = ""
        self.receiver.frame_boundary()

    def _lost(self, link, exc) -> None:
        if self.link is link:
            self.link = None
            self.problem = ("the connection was closed by the other end" if exc is None
                            else f"the connection failed ({getattr(exc, 'strerror', None) or exc})")
        link.close()

    def send(self, data: bytes) -> None:
        link = self.link
        if link is not None and not link.is_closing() and link.get_write_buffer_size() < MAX_WRITE_BUFFER:
            link.write(data)

    def close(self) -> None:
        if self.task is not None:
            self.task.cancel()
            self.task = None
        if self.link is not None:
            self.link.close()
            self.link = None


class _Reconnecting(_Stream):
    """A stream this side opens, reopened with backoff (0.1 s doubling to 2 s) whenever it drops."""

    min_backoff_s, max_backoff_s = 0.1, 2.0

    async def open(self) -> None:
        self.task = asyncio.ensure_future(self._run())

    async def _connect(self) -> _StreamProtocol:
        """Open one connection; OSError when that fails."""
        raise NotImplementedError

    protocol: _StreamProtocol | None = None

    async def _run(self) -> None:
        backoff = self.min_backoff_s
        while True:
            try:
                self.protocol = await self._connect()
            except OSError as exc:   # asyncio's message repeats the address: say the cause
                why = os.strerror(exc.errno) if (exc.errno or 0) > 0 else (exc.strerror or str(exc))
                self.problem = f"cannot connect ({why})"
            else:
                backoff = self.min_backoff_s
                await self.protocol.closed
            await asyncio.sleep(backoff)
            backoff = min(2 * backoff, self.max_backoff_s)

    def close(self) -> None:
        super().close()
        if self.protocol is not None and self.protocol.transport is not None:
            self.protocol.transport.close()   # the reading side, where it is not the link


def _no_delay(link) -> None:
    sock = link.get_extra_info("socket")
    if sock is not None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


class TcpClientTransport(_Reconnecting):
    """``tcp:HOST:PORT``: connect to a vehicle that listens, as MAVProxy does to ArduPilot SITL."""

    async def _connect(self):
        link, protocol = await asyncio.get_running_loop().create_connection(
            lambda: _StreamProtocol(self), self.address.host, self.address.port)
        _no_delay(link)
        return protocol


class TcpServerTransport(_Stream):
    """``tcpin:HOST:PORT``: listen; the newest client replaces the previous one."""

    def __init__(self, address: Address, receiver):
        super().__init__(address, receiver)
        self.server = None
        self.problem = "no vehicle has connected yet"

    async def open(self) -> None:
        a = self.address
        try:
            self.server = await asyncio.get_running_loop().create_server(lambda: _StreamProtocol(self),
                                                                         a.host, a.port)
        except OSError as exc:
            raise TransportError(f"cannot listen on TCP {a.host}:{a.port} ({exc.strerror}); "
                                 "is another program using that port?") from None

    def _connected(self, link) -> None:
        _no_delay(link)
        super()._connected(link)

    def close(self) -> None:
        super().close()
        if self.server is not None:
            self.server.close()
            self.server = None


class SerialTransport(_Reconnecting):
    """A serial port (a telemetry radio, a USB cable, a pseudo-terminal), opened with pyserial for
    its line settings, then read and written non-blocking by the loop's pipe transports (which
    take any character device); a port that vanishes (unplugged USB) is reopened with the same
    backoff as TCP."""

    _port = _serial = None

    async def open(self) -> None:
        self._port = self._open_port()   # a missing device or a bad baud rate: say so at once
        await super().open()

    def _open_port(self):
        import serial

        try:
            return serial.Serial(self.address.device, self.address.baud, timeout=0, exclusive=True)
        except (serial.SerialException, ValueError, OSError) as exc:
            raise TransportError(f"cannot open serial port {self.address.device} at {self.address.baud} "
                                 f"baud ({getattr(exc, 'strerror', None) or exc})") from None

    async def _connect(self):
        port, self._port = self._port, None
        if port is None:
            try:
                port = self._open_port()
            except TransportError as exc:
                raise OSError(errno.ENODEV, str(exc)) from None
        self._serial = port
        loop = asyncio.get_running_loop()
        # one pipe transport reads, one writes, each on its own duplicate of the port's descriptor
        fd = port.fileno()
        write_link, _ = await loop.connect_write_pipe(asyncio.Protocol, os.fdopen(os.dup(fd), "wb", buffering=0))
        protocol = _StreamProtocol(self, write_link)
        await loop.connect_read_pipe(lambda: protocol, os.fdopen(os.dup(fd), "rb", buffering=0))
        protocol.closed.add_done_callback(lambda _: port.close())
        return protocol

    def close(self) -> None:
        super().close()
        for port in (self._port, self._serial):
            if port is not None:
                port.close()
