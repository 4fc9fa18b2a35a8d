"""``local`` link: every drone's endpoint in one process, packets passed by the event loop.

The hub knows each drone's position only from what that drone published (as a radio knows
nothing else); a packet reaches drone j if the position j published last *before* the packet's
instant is in range of the sender's, survives the loss draw, and arrives after the drawn latency
— counted on the receiver's vehicle clock (``Endpoint.hold``), so the latency stays what was asked
for even when the simulator falls behind its ``--speedup`` on a loaded machine. Which of two
drones deciding at the same instant publishes first therefore changes nothing: not the range,
not the arrival, not the loss and jitter draws (one random stream per sender and receiver).

Packets travel as the same bytes as on the MQTT link, and the hub checks them with a
:class:`~bridge.link.auth.Gate` as the relay does (the sender's slot plays the ``tx/<id>`` topic),
then every receiver with its own: both links accept and reject alike. :meth:`LocalLink.transmit`
is the radio: whoever calls it with a slot speaks on that slot.
"""

from __future__ import annotations

import random

from . import Endpoint, Link
from .auth import Gate
from .channel import ChannelModel
from .packet import Packet


class LocalEndpoint(Endpoint):
    def __init__(self, hub: "LocalLink", drone_id: int):
        super().__init__(drone_id, hub.key)
        self.hub = hub
        self.position = None            #: the newest published position
        self._published = []            #: (time, position) of the last few distinct instants
        self._forgot = False            #: older instants than those were dropped

    def position_before(self, t: float):
        """The ``(x, y)`` this drone published last before vehicle time ``t``: None if it published
        nothing before; the oldest kept if ``t`` is older than every one kept (free-running)."""
        for when, pos in reversed(self._published):
            if when < t:
                return pos
        return self._published[0][1] if self._forgot else None

    def publish(self, packet: Packet) -> None:
        self.position = packet.position
        xy = tuple(packet.position[:2].tolist())   # Python floats: the hub's range test runs on them
        if self._published and self._published[-1][0] == packet.time_s:
            self._published[-1] = (packet.time_s, xy)
        else:
            self._published.append((packet.time_s, xy))
            if len(self._published) > 4:
                del self._published[0]
                self._forgot = True
        self.sent += 1
        self.hub.transmit(self.id, self.sealer.seal(packet))

    async def close(self) -> None:
        self.hub.endpoints.pop(self.id, None)


class LocalLink(Link):
    def __init__(self, channel: ChannelModel, key: bytes | None = None):
        self.channel, self.key = channel, key
        self.gate = Gate(key)   #: the hub's check, as the relay's on the MQTT link
        self.endpoints: dict[int, LocalEndpoint] = {}
        self._rngs: dict[tuple[int, int], random.Random] = {}   #: (sender, receiver) → its draws

    def endpoint(self, drone_id: int) -> LocalEndpoint:
        ep = LocalEndpoint(self, drone_id)
        self.endpoints[drone_id] = ep
        return ep

    def transmit(self, slot: int, data: bytes) -> None:
        """Bytes sent on sender ``slot``'s channel: checked, then passed to every drone in range."""
        packet = self.gate.open(data, slot)
        if packet is None:
            return
        sender_xy = packet.position[:2].tolist()
        for ep in list(self.endpoints.values()):
            if ep.id == slot:
                continue
            where = ep.position_before(packet.time_s)
            if where is None or not self.channel.in_range(sender_xy, where):
                continue
            delay = self.channel.vehicle_delay(self._rng(slot, ep.id))
            if delay is None:
                continue
            # Even at zero latency a packet reaches a drone only after the instant it was sent
            # (its next sample): which of two drones deciding at the same vehicle time runs first
            # must not decide what the other hears.
            ep.hold(data, slot, max(delay, 0.0), not_before=packet.time_s, decoded=packet)

    def _rng(self, sender: int, receiver: int) -> random.Random:
        rng = self._rngs.get((sender, receiver))
        if rng is None:
            seed = self.channel.seed
            rng = self._rngs[(sender, receiver)] = random.Random(
                None if seed is None else f"{seed}/{sender}/{receiver}")
        return rng
