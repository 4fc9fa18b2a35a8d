"""``local`` link: every drone's endpoint in one process, packets passed by the event loop.

The hub knows each drone's position only from what that drone last published (as a radio
knows nothing else); a packet reaches drone j if j's last published position is in range of
the sender's, survives the loss draw, and arrives after the drawn latency — counted on the
receiver's vehicle clock (``Endpoint.hold``), so the latency stays what was asked for even when
the simulator falls behind its ``--speedup`` on a loaded machine.

Packets travel as the same bytes as on the MQTT link, and the hub checks them with a
:class:`~bridge.link.auth.Gate` as the relay does (the sender's slot plays the ``tx/<id>`` topic),
then every receiver with its own: both links accept and reject alike. :meth:`LocalLink.transmit`
is the radio: whoever calls it with a slot speaks on that slot.
"""

from __future__ import annotations

from . import Endpoint, Link
from .auth import Gate
from .channel import ChannelModel
from .packet import Packet


class LocalEndpoint(Endpoint):
    def __init__(self, hub: "LocalLink", drone_id: int):
        super().__init__(drone_id, hub.key)
        self.hub = hub
        self.position = None

    def publish(self, packet: Packet) -> None:
        self.position = packet.position
        self.sent += 1
        self.hub.transmit(self.id, self.sealer.seal(packet))

    async def close(self) -> None:
        self.hub.endpoints.pop(self.id, None)


class LocalLink(Link):
    def __init__(self, channel: ChannelModel, key: bytes | None = None):
        self.channel, self.key = channel, key
        self.gate = Gate(key)   #: the hub's check, as the relay's on the MQTT link
        self.endpoints: dict[int, LocalEndpoint] = {}

    def endpoint(self, drone_id: int) -> LocalEndpoint:
        ep = LocalEndpoint(self, drone_id)
        self.endpoints[drone_id] = ep
        return ep

    def transmit(self, slot: int, data: bytes) -> None:
        """Bytes sent on sender ``slot``'s channel: checked, then passed to every drone in range."""
        packet = self.gate.open(data, slot)
        if packet is None:
            return
        for ep in list(self.endpoints.values()):
            if ep.id == slot or ep.position is None or not self.channel.in_range(packet.position, ep.position):
                continue
            delay = self.channel.vehicle_delay()
            if delay is None:
                continue
            # Even at zero latency a packet reaches a drone only after the instant it was sent
            # (its next sample): which of two drones deciding at the same vehicle time runs first
            # must not decide what the other hears.
            ep.hold(data, slot, max(delay, 0.0), not_before=packet.time_s)
