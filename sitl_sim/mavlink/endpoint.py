"""One drone's MAVLink 2 link: a UDP socket or a TCP server, a pymavlink encoder/decoder, signing.

:class:`Endpoint` (UDP) follows PX4 SITL: the vehicle binds its own port (``vehicle_base + i``),
sends to the API client at ``127.0.0.1:client_base + i`` and also answers whoever last sent it a
valid message. Outgoing messages are packed into as few datagrams as fit (PX4 batches the same way).
:class:`TcpEndpoint` follows ArduPilot SITL: the vehicle listens on TCP ``5760 + 10·i`` and talks
to the client connected there (a newer connection replaces an older one).
Both are polled by the simulator's loop through one file descriptor (``fileno``) each.
"""

from __future__ import annotations

import errno
import select
import socket
import time

from pymavlink.dialects.v20 import common as mavlink

MAX_DATAGRAM = 1400           # bytes; stays under a typical MTU
MAX_DATAGRAMS_PER_POLL = 256  # a flood cannot stall the simulation loop
SIGNING_EPOCH = 1420070400    # 2015-01-01 UTC


class PortInUseError(OSError):
    """A UDP port the simulator needs is already bound by another program."""


class _Sink:
    """File-like object pymavlink writes packed frames into."""

    def __init__(self):
        self.frames: list[bytes] = []

    def write(self, buf) -> None:
        self.frames.append(bytes(buf))


def _bind(kind: int, host: str, port: int, index: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, kind)
    name = "UDP" if kind == socket.SOCK_DGRAM else "TCP"
    try:
        if kind == socket.SOCK_STREAM:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)   # a restart finds its port
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        if exc.errno in (errno.EADDRINUSE, errno.EACCES):
            raise PortInUseError(exc.errno, f"{name} port {port} (drone {index}) is already in use; "
                                 "stop the program holding it or choose another base port") from None
        raise
    sock.setblocking(False)
    return sock


class _Link:
    """What every link of drone ``index`` shares (system id ``index + 1``, component 1): the
    encoder with its queue of packed frames, the decoder, signing and the counters."""

    port: int
    client: tuple | None = None

    def __init__(self, index: int, signing_key: bytes | None, allow_unsigned: bool):
        self.index = index
        self.sysid = index + 1
        self.sink = _Sink()
        self.mav = mavlink.MAVLink(self.sink, srcSystem=self.sysid, srcComponent=1)
        self.mav.robust_parsing = True
        self.bad_frames = 0
        self.rejected_signature = 0
        self.ignored_other_target = 0
        self.received = 0
        self.silent = False
        if signing_key is not None:
            sig = self.mav.signing
            sig.secret_key = bytes(signing_key)
            sig.sign_outgoing = True
            sig.link_id = 0
            sig.allow_unsigned_callback = lambda mav, msgid: allow_unsigned
            # Signing timestamps: 10 µs units since 2015-01-01, rising (wall clock, as pymavlink).
            sig.timestamp = int((max(time.time(), SIGNING_EPOCH) - SIGNING_EPOCH) * 1e5)

    def send(self, msg) -> None:
        """Queue one message; :meth:`flush` puts the queue on the wire."""
        if not self.silent:
            self.mav.send(msg)

    def _take_frames(self) -> list[bytes]:
        frames, self.sink.frames = self.sink.frames, []
        return [] if self.silent else frames

    def _parse(self, data: bytes, addr, datagram: bool) -> list:
        """Valid messages for this vehicle in ``data``; a datagram holds whole frames only, so the
        parser drops any partial frame after it (a stream's frames may span reads: it keeps them)."""
        mav = self.mav
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception:
            msgs = [None]
        if datagram:
            self._reset_parser()
        good = []
        for m in msgs:
            if m is None or m.get_type() == "BAD_DATA":
                self.bad_frames += 1
                if m is not None and "signature" in str(getattr(m, "reason", "")).lower():
                    self.rejected_signature += 1
                continue
            tsys = getattr(m, "target_system", getattr(m, "target", None))   # MANUAL_CONTROL: target
            tcomp = getattr(m, "target_component", None)
            if (tsys is not None and tsys not in (0, self.sysid)) or (tcomp is not None and tcomp not in (0, 1)):
                self.ignored_other_target += 1
                continue
            self.received += 1
            self.last_sender = addr
            good.append(m)
        return good

    def _reset_parser(self) -> None:
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2


class Endpoint(_Link):
    """UDP link of drone ``index``, PX4 SITL style (see the module docstring)."""

    def __init__(self, index: int, vehicle_port: int, client: tuple, bind_host: str = "0.0.0.0",
                 gcs: tuple | None = None, signing_key: bytes | None = None,
                 allow_unsigned: bool = False):
        super().__init__(index, signing_key, allow_unsigned)
        self.port = vehicle_port
        self.client = client
        self.gcs = gcs
        self.last_sender: tuple | None = None
        self.sock = _bind(socket.SOCK_DGRAM, bind_host, vehicle_port, index)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)

    def fileno(self) -> int:
        return self.sock.fileno()

    # -- out ---------------------------------------------------------------------------------------

    def destinations(self) -> list:
        dests = [self.client]
        if self.gcs is not None and self.gcs not in dests:
            dests.append(self.gcs)
        if self.last_sender is not None and self.last_sender not in dests:
            dests.append(self.last_sender)
        return dests

    def flush(self) -> None:
        frames = self._take_frames()
        if not frames:
            return
        datagrams, cur, size = [], [], 0
        for f in frames:
            if size + len(f) > MAX_DATAGRAM and cur:
                datagrams.append(b"".join(cur))
                cur, size = [], 0
            cur.append(f)
            size += len(f)
        datagrams.append(b"".join(cur))
        for dest in self.destinations():
            for d in datagrams:
                try:
                    self.sock.sendto(d, dest)
                except OSError:
                    pass   # nobody listening there (ICMP refused) or buffer full: UDP drops

    # -- in ----------------------------------------------------------------------------------------
    def poll(self) -> list:
        """Valid messages for this vehicle received since the last poll."""
        out = []
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data, addr = self.sock.recvfrom(65535)
            except BlockingIOError:
                break
            except OSError:
                continue   # ICMP error from an earlier send; the socket stays usable
            if self.silent:
                continue
            out.extend(self._parse(data, addr, datagram=True))
        return out

    def close(self) -> None:
        self.sock.close()


class TcpEndpoint(_Link):
    """TCP server of drone ``index``, ArduPilot SITL style: one client at a time, the newest wins.

    The listening socket and the client's sit in an epoll of their own, whose descriptor is
    :meth:`fileno`, so the simulator polls this endpoint like a UDP one. Bytes the client does not
    take at once wait in a buffer of at most ``MAX_TCP_BACKLOG``; beyond it telemetry is dropped
    (a stalled client must not stall the simulation)."""

    MAX_TCP_BACKLOG = 1 << 20

    def __init__(self, index: int, port: int, bind_host: str = "0.0.0.0", signing_key: bytes | None = None,
                 allow_unsigned: bool = False):
        super().__init__(index, signing_key, allow_unsigned)
        self.port = port
        self.listener = _bind(socket.SOCK_STREAM, bind_host, port, index)
        self.listener.listen(4)
        self.conn: socket.socket | None = None
        self.last_sender = None
        self.pending = b""
        self.connections = 0
        self._poll = select.epoll()
        self._poll.register(self.listener.fileno(), select.EPOLLIN)

    def fileno(self) -> int:
        return self._poll.fileno()

    def _accept(self) -> None:
        try:
            conn, addr = self.listener.accept()
        except OSError:
            return
        self._drop()
        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.conn, self.last_sender = conn, addr
        self._poll.register(conn.fileno(), select.EPOLLIN)
        self.connections += 1
        self._reset_parser()

    def _drop(self) -> None:
        if self.conn is not None:
            self._poll.unregister(self.conn.fileno())
            self.conn.close()
            self.conn, self.pending = None, b""

    def flush(self) -> None:
        frames = self._take_frames()
        if self.conn is None:
            return
        if len(self.pending) < self.MAX_TCP_BACKLOG:
            self.pending += b"".join(frames)
        try:
            sent = self.conn.send(self.pending) if self.pending else 0
        except BlockingIOError:
            return
        except OSError:
            self._drop()
            return
        self.pending = self.pending[sent:]

    def poll(self) -> list:
        out = []
        for fd, _ in self._poll.poll(0):
            if fd == self.listener.fileno():
                self._accept()
                continue
            if self.conn is None or fd != self.conn.fileno():
                continue
            try:
                data = self.conn.recv(65536)
            except BlockingIOError:
                continue
            except OSError:
                data = b""
            if not data:          # the client went away: wait for the next one
                self._drop()
                continue
            if not self.silent:
                out.extend(self._parse(data, self.last_sender, datagram=False))
        return out

    def close(self) -> None:
        self._drop()
        self.listener.close()
        self._poll.close()
