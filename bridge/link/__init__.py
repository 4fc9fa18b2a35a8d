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

With a swarm key (``make_link(..., key=KEY)``, ``--link-key``) every packet is sealed with a
keyed MAC and every receiver checks it (:mod:`bridge.link.auth`); the drops are counted per
reason in ``ep.gate.rejected``. Without one, the link is unauthenticated (anyone on the broker
can speak as any drone) — as it was before keys existed.

No central party tells a drone who is alive: a sender that falls silent simply stops appearing
in ``neighbours`` once its last packet is older than ``max_age_s`` (receiver's vehicle clock).
"""

from __future__ import annotations

import heapq
import itertools
import math
import time

from .auth import Gate, Sealer
from .channel import ChannelModel
from .packet import Packet, PacketError


FLOOR_DRIFT = 1e-3   # s/s: how fast a sender's delivery floor may rise (clock drift up to 1000 ppm)


class LinkError(Exception):
    """The link cannot work (broker unreachable, password refused): one line for the user."""


class Endpoint:
    """One drone's view of the link: what it publishes and the latest packet of each sender."""

    def __init__(self, drone_id: int, key: bytes | None = None):
        self.id = drone_id
        self.sealer = Sealer(key)             #: how this drone's packets go on the air
        self.gate = Gate(key)                 #: what this drone lets through (counts the rest)
        self.clock = time.monotonic           #: receiver's vehicle clock; the agent sets it
        self.connected = True                 #: False while the link is down (agent holds)
        self._latest: dict[int, tuple[Packet, float]] = {}
        #: per sender, the smallest ``arrival - stamp`` seen (clock offset + the fastest delivery),
        #: and when it was last lowered; see ``neighbours``
        self._floor: dict[int, tuple[float, float]] = {}
        #: packets in flight to this drone: (due on its clock, tie-break, bytes, via, decoded); see ``hold``
        self._held: list[tuple[float, int, bytes, int | None, Packet | None]] = []
        self._order = itertools.count()
        self.received = 0
        self.sent = 0

    async def start(self) -> None:
        pass

    async def close(self) -> None:
        pass

    def publish(self, packet: Packet) -> None:
        raise NotImplementedError

    def hold(self, data: bytes, via: int | None, delay_s: float, not_before: float = -math.inf,
             decoded: Packet | None = None) -> None:
        """A packet that arrives ``delay_s`` seconds of this drone's clock from now (a link's
        latency in vehicle time): it is received, and appears in ``neighbours``, from then on,
        and strictly after ``not_before`` on this drone's clock. ``decoded``: see ``receive``."""
        # from the later of now and the send instant: in lockstep a receiver that has not taken
        # the sender's sample yet is one sample behind, and the arrival must not depend on that
        due = max(max(self.clock(), not_before) + delay_s, math.nextafter(not_before, math.inf))
        heapq.heappush(self._held, (due, next(self._order), data, via, decoded))

    def receive(self, data: bytes, via: int | None, at: float | None = None, decoded: Packet | None = None) -> None:
        """Called by the link with the bytes that arrived on the channel of sender ``via``: what
        passes this drone's :class:`Gate` is delivered, the rest counted in ``gate.rejected``.
        ``decoded``: the packet these bytes decoded to (``Gate.open``); receivers share it and
        none changes it."""
        packet = self.gate.open(data, via, decoded)
        if packet is not None:
            self.deliver(packet, at)

    def deliver(self, packet: Packet, at: float | None = None) -> None:
        """A checked packet arrives at this drone (``at``: when, on its clock)."""
        if packet.sender == self.id:
            return
        old = self._latest.get(packet.sender)
        if old is not None and old[0].time_s > packet.time_s:
            return   # jitter reordered it: keep the newer one
        now = self.clock() if at is None else at
        self._latest[packet.sender] = (packet, now)
        delay = now - packet.time_s
        floor = self._floor.get(packet.sender)
        if floor is not None:   # let the floor rise slowly, so clock drift cannot freeze it
            floor = (floor[0] + FLOOR_DRIFT * max(0.0, now - floor[1]), now)
        if floor is None or delay <= floor[0]:
            floor = (delay, now)
        self._floor[packet.sender] = floor
        self.received += 1

    def neighbours(self, max_age_s: float) -> list[tuple[Packet, float]]:
        """``(packet, age_s)``: newest packet of every sender heard within the last ``max_age_s``
        seconds of the receiver's clock, with how old its content is, by sender id (so the order
        does not depend on which packet came first).

        The age is the time since the packet arrived plus how much later than the sender's
        fastest packet it was delivered: ``(now - arrival) + (arrival - stamp) - floor``, where
        ``floor`` is the smallest ``arrival - stamp`` seen from that sender. The sender's clock
        offset cancels, so no shared clock is needed, and a packet held up in a queue (a broker
        backlog) is extrapolated over the whole time it was held, not only since it arrived. The
        floor rises by ``FLOOR_DRIFT`` s per second so that clock drift cannot pin it."""
        now = self.clock()
        while self._held and self._held[0][0] <= now:   # packets whose latency is over
            due, _, data, via, decoded = heapq.heappop(self._held)
            self.receive(data, via, at=due, decoded=decoded)
        out = []
        for sender, (p, t) in sorted(self._latest.items(), key=lambda item: item[0]):
            if now - t > max_age_s:
                continue
            held = max(0.0, (t - p.time_s) - self._floor[sender][0])   # set by deliver with _latest
            out.append((p, now - t + held))
        return out


class Link:
    """A link implementation: hands out one :class:`Endpoint` per drone."""

    key: bytes | None = None

    def endpoint(self, drone_id: int) -> Endpoint:
        raise NotImplementedError

    async def close(self) -> None:
        pass


def make_link(url: str | None, channel: ChannelModel, key: bytes | None = None, **mqtt_options) -> Link:
    """``None``/``"local"`` → :class:`LocalLink`; ``mqtt://`` / ``mqtts://`` → :class:`MqttLink`.
    ``key``: the swarm's link key (32 bytes, :func:`bridge.link.auth.parse_link_key`), or None
    for an unauthenticated link."""
    if url in (None, "", "local"):
        from .local import LocalLink
        return LocalLink(channel, key)
    if url.startswith(("mqtt://", "mqtts://")):
        from .mqtt import MqttLink
        return MqttLink(url, key=key, **mqtt_options)
    raise LinkError(f"unknown link {url!r}: use 'local' or mqtt://[USER:PASS@]HOST[:PORT][/PREFIX]")


__all__ = ["ChannelModel", "Packet", "PacketError", "Endpoint", "Gate", "Link", "LinkError", "Sealer", "make_link"]
