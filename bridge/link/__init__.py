"""The limited-range link between drones: one interface, two implementations.

* ``local`` (:class:`LocalLink`): in-process asyncio hub, no services needed (the default);
* ``mqtt`` (:class:`MqttLink`): aiomqtt clients through an MQTT broker, with a relay
  (``consdecaf link-relay``, :func:`bridge.link.relay.run_relay`) that forwards each packet only
  to drones within range.

Both apply the same :class:`ChannelModel` (range, loss, latency, jitter). A drone's endpoint::

    ep = link.endpoint(drone_id)
    await ep.start()
    ep.publish(Packet(...))                 # never blocks
    for pkt, age in ep.neighbours(max_age_s):   # newest packet per sender, fresher than max_age_s
        ...

No central party tells a drone who is alive: a sender that falls silent simply stops appearing
in ``neighbours`` once its last packet is older than ``max_age_s`` (receiver's vehicle clock).
"""

from __future__ import annotations

import time

from .channel import ChannelModel
from .packet import Packet, PacketError


class LinkError(Exception):
    """The link cannot work (broker unreachable, password refused): one line for the user."""


class Endpoint:
    """One drone's view of the link: what it publishes and the latest packet of each sender."""

    def __init__(self, drone_id: int):
        self.id = drone_id
        self.clock = time.monotonic           #: receiver's vehicle clock; the agent sets it
        self.connected = True                 #: False while the link is down (agent holds)
        self._latest: dict[int, tuple[Packet, float]] = {}
        self.received = 0
        self.sent = 0

    async def start(self) -> None:
        pass

    async def close(self) -> None:
        pass

    def publish(self, packet: Packet) -> None:
        raise NotImplementedError

    def deliver(self, packet: Packet) -> None:
        """Called by the link when a packet arrives at this drone."""
        if packet.sender == self.id:
            return
        old = self._latest.get(packet.sender)
        if old is not None and old[0].time_s > packet.time_s:
            return   # jitter reordered it: keep the newer one
        self._latest[packet.sender] = (packet, self.clock())
        self.received += 1

    def neighbours(self, max_age_s: float) -> list[tuple[Packet, float]]:
        """``(packet, age_s)``: newest packet of every sender heard within the last ``max_age_s``
        seconds of the receiver's clock, with how long ago it arrived."""
        now = self.clock()
        return [(p, now - t) for p, t in self._latest.values() if now - t <= max_age_s]


class Link:
    """A link implementation: hands out one :class:`Endpoint` per drone."""

    def endpoint(self, drone_id: int) -> Endpoint:
        raise NotImplementedError

    async def close(self) -> None:
        pass


def make_link(url: str | None, channel: ChannelModel, **mqtt_options) -> Link:
    """``None``/``"local"`` → :class:`LocalLink`; ``mqtt://`` / ``mqtts://`` → :class:`MqttLink`."""
    if url in (None, "", "local"):
        from .local import LocalLink
        return LocalLink(channel)
    if url.startswith(("mqtt://", "mqtts://")):
        from .mqtt import MqttLink
        return MqttLink(url, **mqtt_options)
    raise LinkError(f"unknown link {url!r}: use 'local' or mqtt://[USER:PASS@]HOST[:PORT][/PREFIX]")


__all__ = ["ChannelModel", "Packet", "PacketError", "Endpoint", "Link", "LinkError", "make_link"]
