"""One drone's MAVLink 2 link: a UDP socket, a pymavlink encoder/decoder, optional signing.

PX4 SITL convention: the vehicle binds its own port (``vehicle_base + i``), sends to the API
client at ``127.0.0.1:client_base + i`` and also answers whoever last sent it a valid message.
Outgoing messages are packed into as few datagrams as fit (PX4 batches the same way).
"""

from __future__ import annotations

import errno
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


class Endpoint:
    """MAVLink link of drone ``index`` (system id ``index + 1``, component 1)."""

    def __init__(self, index: int, vehicle_port: int, client: tuple, bind_host: str = "0.0.0.0",
                 gcs: tuple | None = None, signing_key: bytes | None = None,
                 allow_unsigned: bool = False):
        self.index = index
        self.sysid = index + 1
        self.port = vehicle_port
        self.client = client
        self.gcs = gcs
        self.last_sender: tuple | None = None
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((bind_host, vehicle_port))
        except OSError as exc:
            self.sock.close()
            if exc.errno in (errno.EADDRINUSE, errno.EACCES):
                raise PortInUseError(exc.errno, f"UDP port {vehicle_port} (drone {index}) is already in use; "
                                     "stop the program holding it or choose another base port") from None
            raise
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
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

    def fileno(self) -> int:
        return self.sock.fileno()

    # -- out ---------------------------------------------------------------------------------------
    def send(self, msg) -> None:
        """Queue one message; :meth:`flush` puts the queue on the wire."""
        if not self.silent:
            self.mav.send(msg)

    def destinations(self) -> list:
        dests = [self.client]
        if self.gcs is not None and self.gcs not in dests:
            dests.append(self.gcs)
        if self.last_sender is not None and self.last_sender not in dests:
            dests.append(self.last_sender)
        return dests

    def flush(self) -> None:
        frames = self.sink.frames
        if not frames:
            return
        self.sink.frames = []
        if self.silent:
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
            out.extend(self._parse(data, addr))
        return out

    def _parse(self, data: bytes, addr) -> list:
        mav = self.mav
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception:
            msgs = [None]
        # A MAVLink frame never spans UDP datagrams: drop any partial frame left in the parser.
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        good = []
        for m in msgs:
            if m is None or m.get_type() == "BAD_DATA":
                self.bad_frames += 1
                if m is not None and "signature" in str(getattr(m, "reason", "")).lower():
                    self.rejected_signature += 1
                continue
            tsys = getattr(m, "target_system", None)
            tcomp = getattr(m, "target_component", None)
            if (tsys is not None and tsys not in (0, self.sysid)) or (tcomp is not None and tcomp not in (0, 1)):
                self.ignored_other_target += 1
                continue
            self.received += 1
            self.last_sender = addr
            good.append(m)
        return good

    def close(self) -> None:
        self.sock.close()
