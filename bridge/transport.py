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

Every transport calls two methods of its *receiver*: ``data_received(data) -> bool`` with bytes
as they arrive (True when they carried a frame of the receiver's vehicle: a UDP listener then
replies to that sender) and ``frame_boundary()`` wherever a partial MAVLink frame cannot go on —
after every UDP datagram (frames never span datagrams) and whenever a stream (re)connects — so
the receiver's parser never glues bytes of two connections into one frame.
"""

from __future__ import annotations

import asyncio
import errno
import os
import socket
from dataclasses import dataclass

DEFAULT_BAUD = 57600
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


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, transport: "UdpTransport"):
        self.owner = transport

    def datagram_received(self, data, addr):
        self.owner._datagram(data, addr)

    def error_received(self, exc):   # ICMP port unreachable: the vehicle is not there (yet)
        self.owner.problem = f"UDP error ({exc.strerror or exc})"


class UdpTransport(Transport):
    """``udpin`` listens and replies to the sender of the vehicle's frames; ``udpout`` sends first."""

    def __init__(self, address: Address, receiver):
        super().__init__(address, receiver)
        self.remote = (address.host, address.port) if address.kind == "udpout" else None
        self.sock = None

    async def open(self) -> None:
        a = self.address
        local = (a.host, a.port) if a.kind == "udpin" else ("0.0.0.0", 0)
        try:
            self.sock, _ = await asyncio.get_running_loop().create_datagram_endpoint(
                lambda: _Datagrams(self), local_addr=local)
        except OSError as exc:
            raise TransportError(f"cannot listen on UDP {local[0]}:{local[1]} ({exc.strerror}); "
                                 "is another client using that port?") from None

    def _datagram(self, data: bytes, addr) -> None:
        ours = self.receiver.data_received(data)
        self.receiver.frame_boundary()
        if ours and self.address.kind == "udpin":
            self.remote = addr

    def send(self, data: bytes) -> None:
        if self.sock is not None and self.remote is not None:
            self.sock.sendto(data, self.remote)

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


class _Stream(Transport):
    """A byte stream (TCP, serial): bytes in order, frames may span reads."""

    def __init__(self, address: Address, receiver):
        super().__init__(address, receiver)
        self.writer: asyncio.StreamWriter | None = None
        self.task: asyncio.Task | None = None

    async def _pump(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """Feed one connection's bytes to the receiver until it ends."""
        self.connections += 1
        self.problem = ""
        self.receiver.frame_boundary()
        self.writer = writer
        try:
            while data := await reader.read(65536):
                self.receiver.data_received(data)
            self.problem = "the connection was closed by the other end"
        except OSError as exc:
            self.problem = f"the connection failed ({exc.strerror or exc})"
        finally:
            if self.writer is writer:
                self.writer = None
            writer.close()

    def send(self, data: bytes) -> None:
        w = self.writer
        if w is not None and not w.is_closing() and w.transport.get_write_buffer_size() < MAX_WRITE_BUFFER:
            w.write(data)

    def close(self) -> None:
        if self.task is not None:
            self.task.cancel()
            self.task = None
        if self.writer is not None:
            self.writer.close()
            self.writer = None


class _Reconnecting(_Stream):
    """A stream this side opens, reopened with backoff (0.1 s doubling to 2 s) whenever it drops."""

    min_backoff_s, max_backoff_s = 0.1, 2.0

    async def open(self) -> None:
        self.task = asyncio.ensure_future(self._run())

    async def _connect(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        raise NotImplementedError

    async def _run(self) -> None:
        backoff = self.min_backoff_s
        while True:
            try:
                reader, writer = await self._connect()
            except OSError as exc:
                self.problem = f"cannot connect ({exc.strerror or exc})"
            else:
                backoff = self.min_backoff_s
                await self._pump(reader, writer)
            await asyncio.sleep(backoff)
            backoff = min(2 * backoff, self.max_backoff_s)


class TcpClientTransport(_Reconnecting):
    """``tcp:HOST:PORT``: connect to a vehicle that listens, as MAVProxy does to ArduPilot SITL."""

    async def _connect(self):
        reader, writer = await asyncio.open_connection(self.address.host, self.address.port)
        writer.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return reader, writer


class TcpServerTransport(_Stream):
    """``tcpin:HOST:PORT``: listen; the newest client replaces the previous one."""

    def __init__(self, address: Address, receiver):
        super().__init__(address, receiver)
        self.server = None
        self.problem = "no vehicle has connected yet"

    async def open(self) -> None:
        a = self.address
        try:
            self.server = await asyncio.start_server(self._client, a.host, a.port)
        except OSError as exc:
            raise TransportError(f"cannot listen on TCP {a.host}:{a.port} ({exc.strerror}); "
                                 "is another program using that port?") from None

    async def _client(self, reader, writer) -> None:
        if self.writer is not None:
            self.writer.close()
        writer.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        await self._pump(reader, writer)

    def close(self) -> None:
        super().close()
        if self.server is not None:
            self.server.close()
            self.server = None


class SerialTransport(_Reconnecting):
    """A serial port (a telemetry radio, a USB cable, a pseudo-terminal), opened with pyserial for
    its line settings, then read and written non-blocking through the loop (``add_reader``); a port
    that vanishes (unplugged USB) is reopened with the same backoff as TCP."""

    _port = _serial = _read_side = None

    async def open(self) -> None:
        await self._connect_once()   # a missing device or a bad baud rate: say so at once
        await super().open()

    async def _connect_once(self):
        import serial

        try:
            port = serial.Serial(self.address.device, self.address.baud, timeout=0, exclusive=True)
        except (serial.SerialException, ValueError, OSError) as exc:
            raise TransportError(f"cannot open serial port {self.address.device} at {self.address.baud} "
                                 f"baud ({getattr(exc, 'strerror', None) or exc})") from None
        self._port = port

    async def _connect(self):
        port, self._port = self._port, None
        if port is None:
            try:
                await self._connect_once()
            except TransportError as exc:
                raise OSError(errno.ENODEV, str(exc)) from None
            port, self._port = self._port, None
        loop = asyncio.get_running_loop()
        fd = port.fileno()
        reader = asyncio.StreamReader()
        # The loop's pipe transports take any non-blocking character device: one reads, one
        # writes, each on its own duplicate of the port's fd; closing them and the port ends it.
        rfile, wfile = os.fdopen(os.dup(fd), "rb", buffering=0), os.fdopen(os.dup(fd), "wb", buffering=0)
        self._read_side, _ = await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader), rfile)
        wtransport, wprotocol = await loop.connect_write_pipe(asyncio.streams.FlowControlMixin, wfile)
        self._serial = port
        return reader, asyncio.StreamWriter(wtransport, wprotocol, reader, loop)

    async def _pump(self, reader, writer) -> None:
        try:
            await super()._pump(reader, writer)
        finally:
            self._read_side.close()
            self._serial.close()

    def close(self) -> None:
        super().close()
        for port in (self._port, self._serial):
            if port is not None:
                port.close()
