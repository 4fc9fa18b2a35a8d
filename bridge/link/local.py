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

import numpy as np

from . import Endpoint, Link
from .auth import Gate
from .channel import ChannelModel
from .packet import Packet


KEPT = 4   #: distinct instants of its own positions each endpoint keeps (``LocalEndpoint._published``)


class LocalEndpoint(Endpoint):
    def __init__(self, hub: "LocalLink", drone_id: int):
        super().__init__(drone_id, hub.key)
        self.hub = hub
        #: (time, (x, y)) of the last ``KEPT`` distinct instants; a packet of instant t reaches this
        #: drone by where it was last before t, or by the oldest kept where t is older than all of
        #: them and older ones were dropped (``_forgot``; free-running), never before it published
        #: (``LocalLink.transmit`` asks this of every receiver at once)
        self._published = []
        self._forgot = False

    def publish(self, packet: Packet) -> None:
        xy = tuple(packet.position[:2].tolist())
        if self._published and self._published[-1][0] == packet.time_s:
            self._published[-1] = (packet.time_s, xy)
        else:
            self._published.append((packet.time_s, xy))
            if len(self._published) > KEPT:
                del self._published[0]
                self._forgot = True
        self.hub._record(self)
        self.sent += 1
        self.hub.transmit(self.id, self.sealer.seal(packet))

    async def close(self) -> None:
        self.hub._remove(self.id)


class LocalLink(Link):
    def __init__(self, channel: ChannelModel, key: bytes | None = None):
        self.channel, self.key = channel, key
        self.gate = Gate(key)   #: the hub's check, as the relay's on the MQTT link
        self.endpoints: dict[int, LocalEndpoint] = {}
        self._rngs: dict[tuple[int, int], random.Random] = {}   #: (sender, receiver) → its draws
        # Every endpoint's ``_published`` as arrays, one row each, so that a transmission finds the
        # drones in range with a few array operations instead of a Python loop over all of them.
        self._rows: list[LocalEndpoint | None] = []
        self._row: dict[int, int] = {}
        self._times = np.full((0, KEPT), np.inf)     #: +inf where nothing is kept
        self._xy = np.zeros((0, KEPT, 2))
        self._forgot = np.zeros(0, bool)

    def endpoint(self, drone_id: int) -> LocalEndpoint:
        self._remove(drone_id)
        ep = LocalEndpoint(self, drone_id)
        self.endpoints[drone_id] = ep
        self._row[drone_id] = len(self._rows)
        self._rows.append(ep)
        self._times = np.vstack([self._times, np.full((1, KEPT), np.inf)])
        self._xy = np.concatenate([self._xy, np.zeros((1, KEPT, 2))])
        self._forgot = np.append(self._forgot, False)
        return ep

    def _remove(self, drone_id: int) -> None:
        self.endpoints.pop(drone_id, None)
        row = self._row.pop(drone_id, None)
        if row is not None:
            self._rows[row] = None
            self._times[row] = np.inf
            self._forgot[row] = False

    def _record(self, ep: LocalEndpoint) -> None:
        row = self._row.get(ep.id)
        if row is None or self._rows[row] is not ep:
            return
        kept = ep._published
        self._times[row] = np.inf
        self._times[row, :len(kept)] = [w for w, _ in kept]
        self._xy[row, :len(kept)] = [xy for _, xy in kept]
        self._forgot[row] = ep._forgot

    def transmit(self, slot: int, data: bytes) -> None:
        """Bytes sent on sender ``slot``'s channel: checked, then passed to every drone in range."""
        packet = self.gate.open(data, slot)
        if packet is None:
            return
        if not self._rows:
            return
        t = packet.time_s
        # each receiver's position last before t: the newest kept instant before t, else (when older
        # ones were dropped) the oldest kept one
        before = self._times < t
        heard = before.any(axis=1)
        newest = np.where(before, self._times, -np.inf).argmax(axis=1)
        oldest = self._times.argmin(axis=1)
        use = np.where(heard, newest, oldest)
        usable = heard | (self._forgot & np.isfinite(self._times[:, 0]))
        where = self._xy[np.arange(len(self._rows)), use]
        hit = usable & self.channel.in_range_many(packet.position[:2], where)
        row = self._row.get(slot)
        if row is not None:
            hit[row] = False
        for j in np.flatnonzero(hit).tolist():
            ep = self._rows[j]
            delay = self.channel.vehicle_delay(self._rng(slot, ep.id))
            if delay is None:
                continue
            # Even at zero latency a packet reaches a drone only after the instant it was sent
            # (its next sample): which of two drones deciding at the same vehicle time runs first
            # must not decide what the other hears.
            ep.hold(data, slot, max(delay, 0.0), not_before=t, decoded=packet)

    def _rng(self, sender: int, receiver: int) -> random.Random:
        rng = self._rngs.get((sender, receiver))
        if rng is None:
            seed = self.channel.seed
            rng = self._rngs[(sender, receiver)] = random.Random(
                None if seed is None else f"{seed}/{sender}/{receiver}")
        return rng
