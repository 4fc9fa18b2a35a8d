"""Hand a flying fleet's telemetry to a ground station, read-only (``consdecaf fly --gcs URL``).

Every MAVLink frame a controller receives from its vehicle is sent on, unchanged, to one UDP
address — QGroundControl and MAVProxy listen on 14550 (``--gcs udpout:127.0.0.1:14550``) — so a
person can watch the swarm while the bridge flies it. Nothing goes the other way: what the
ground station sends (commands, parameter requests, its own heartbeat) is read and counted, never
passed to a vehicle. The vehicles keep their own system ids; several with the same id (ArduPilot
SITL instances all start as system 1) look like one vehicle to a ground station, which
the forwarder says once (``notice``).
"""

from __future__ import annotations

import asyncio

from .transport import TransportError, parse_url


class GcsForwardError(Exception):
    """A ``--gcs`` URL a person must fix: one line."""


class GcsForward(asyncio.DatagramProtocol):
    """One UDP socket that sends frames to the ground station and drops what comes back."""

    def __init__(self, url: str, notice=None):
        try:
            address = parse_url(url)
        except TransportError as exc:
            raise GcsForwardError(f"--gcs: {exc}") from None
        if address.kind != "udpout":
            raise GcsForwardError(f"--gcs {url!r}: the ground station is reached with udpout:HOST:PORT "
                                  "(e.g. udpout:127.0.0.1:14550)")
        self.url, self.address = url, (address.host, address.port)
        self.forwarded = 0   #: frames sent on
        self.ignored = 0     #: datagrams the ground station sent, not passed to any vehicle
        self.errors = 0      #: sends the operating system refused (no listener yet: ICMP refused)
        self._transport: asyncio.DatagramTransport | None = None
        self._notice = notice
        self._sysids: dict[int, int] = {}   # vehicle index -> the system id its frames carry

    async def open(self) -> "GcsForward":
        loop = asyncio.get_running_loop()
        try:
            self._transport, _ = await loop.create_datagram_endpoint(lambda: self, remote_addr=self.address)
        except OSError as exc:
            raise GcsForwardError(f"--gcs {self.url}: cannot send to {self.address[0]}:{self.address[1]} "
                                  f"({exc.strerror or exc})") from None
        return self

    def tap(self, vehicle: int):
        """``fn(frame)`` for vehicle number ``vehicle``'s ``MavlinkVehicle.frame_taps``."""
        def forward(frame: bytes) -> None:
            if vehicle not in self._sysids and len(frame) > 5:
                self._seen(vehicle, frame[5] if frame[0] == 0xFD else frame[3])   # MAVLink 2 / 1 header
            if self._transport is not None:
                self._transport.sendto(frame)
                self.forwarded += 1
        return forward

    def _seen(self, vehicle: int, sysid: int) -> None:
        self._sysids[vehicle] = sysid
        same = [k for k, s in self._sysids.items() if s == sysid]
        if len(same) == 2 and self._notice is not None:
            self._notice(f"--gcs: vehicles {same[0]} and {same[1]} both are system id {sysid}; a ground "
                         "station shows them as one (give each its own MAV_SYS_ID / MAV_SYSID)")

    # asyncio.DatagramProtocol
    def datagram_received(self, data: bytes, addr) -> None:
        self.ignored += 1

    def error_received(self, exc: Exception) -> None:
        self.errors += 1

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    def as_dict(self) -> dict:
        return {"url": self.url, "frames_forwarded": self.forwarded, "ignored_from_gcs": self.ignored}
