"""``local`` link: every drone's endpoint in one process, packets passed by the event loop.

The hub knows each drone's position only from what that drone last published (as a radio
knows nothing else); a packet reaches drone j if j's last published position is in range of
the sender's, survives the loss draw, and arrives after the drawn latency — counted on the
receiver's vehicle clock (``Endpoint.hold``), so the latency stays what was asked for even when
the simulator falls behind its ``--speedup`` on a loaded machine.
"""

from __future__ import annotations

from . import Endpoint, Link
from .channel import ChannelModel
from .packet import Packet


class LocalEndpoint(Endpoint):
    def __init__(self, hub: "LocalLink", drone_id: int):
        super().__init__(drone_id)
        self.hub = hub
        self.position = None

    def publish(self, packet: Packet) -> None:
        self.position = packet.position
        self.sent += 1
        self.hub.broadcast(self, packet)

    async def close(self) -> None:
        self.hub.endpoints.pop(self.id, None)


class LocalLink(Link):
    def __init__(self, channel: ChannelModel):
        self.channel = channel
        self.endpoints: dict[int, LocalEndpoint] = {}

    def endpoint(self, drone_id: int) -> LocalEndpoint:
        ep = LocalEndpoint(self, drone_id)
        self.endpoints[drone_id] = ep
        return ep

    def broadcast(self, sender: LocalEndpoint, packet: Packet) -> None:
        for ep in list(self.endpoints.values()):
            if ep is sender or ep.position is None or not self.channel.in_range(packet.position, ep.position):
                continue
            delay = self.channel.vehicle_delay()
            if delay is None:
                continue
            # Even at zero latency a packet reaches a drone only after the instant it was sent
            # (its next sample): which of two drones deciding at the same vehicle time runs first
            # must not decide what the other hears.
            ep.hold(packet, max(delay, 0.0), not_before=packet.time_s)
