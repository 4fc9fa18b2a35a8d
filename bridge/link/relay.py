"""The MQTT link's relay: forwards each drone's packet only to drones within range.

It subscribes ``PREFIX/tx/+``, checks every packet with its :class:`~bridge.link.auth.Gate` (the
topic's id must be the packet's sender; with a swarm key, MAC and stamp must be good), learns each
drone's position from that drone's own packets, and for every other drone strictly within
``range_m`` (and heard from in the last ``stale_s`` wall seconds) applies the channel's loss and
latency draw, then publishes to ``PREFIX/rx/<receiver>/<sender>``. It holds no other state:
restart it (or the broker) and drones re-appear as they publish.

Rejections are counted per reason (``relay.gate.rejected``); with ``log``, the first of each
reason from each topic id is one line at once (``MAX_TOLD`` such lines), and the counts so far are one line at most every
``log_every_s`` wall seconds while new ones come.
"""

from __future__ import annotations

import asyncio
import time

from .auth import Gate
from .channel import ChannelModel
from .mqtt import BrokerConfig, publish_now, serve, topic_id, wait_connected

WHY = {"malformed": "not a link packet", "unsigned": "no signature, and the swarm has a link key",
       "bad_mac": "bad MAC (wrong link key, or bytes changed)",
       "topic": "topic names another drone than the packet's sender",
       "replayed": "replayed (a stamp already heard)", "old": "old stamp (a stale replay, or a sender's clock behind)"}


MAX_TOLD = 32   #: first-rejection lines at most (a flood of made-up topic ids then shows only in the counts)


class Relay:
    def __init__(self, config: BrokerConfig, channel: ChannelModel, stale_s: float = 2.0,
                 key: bytes | None = None, log=None, log_every_s: float = 10.0):
        self.config, self.channel, self.stale_s = config, channel, stale_s
        self.positions: dict[int, tuple] = {}
        self.forwarded = self.dropped = 0
        self.log, self.log_every_s = log, log_every_s
        self.gate = Gate(key, on_reject=self._on_reject if log else None)
        self._told: set = set()
        self._counts_logged_at, self._counts_logged = 0.0, 0
        self.ready = asyncio.Event()
        self._client = None

    @property
    def bad(self) -> int:
        return self.gate.total

    def _on_reject(self, reason: str, via, sender) -> None:
        if (reason, via) not in self._told and len(self._told) < MAX_TOLD:
            self._told.add((reason, via))
            claim = f" claiming sender {sender}" if sender is not None and sender != via else ""
            self.log(f"link-relay: rejected a packet on {self.config.prefix}/tx/{via}{claim}: {WHY[reason]}")
        now = time.monotonic()
        if now - self._counts_logged_at >= self.log_every_s:
            self.log_counts()
            self._counts_logged_at = now

    def log_counts(self) -> None:
        """One line with the rejections so far (only if there are new ones since the last line)."""
        if self.log is not None and self.gate.total != self._counts_logged:
            self._counts_logged = self.gate.total
            counts = ", ".join(f"{k} {v}" for k, v in self.gate.rejected.items() if v)
            self.log(f"link-relay: rejected {self.gate.total} packets ({counts}); forwarded {self.forwarded}")

    async def run(self) -> None:
        """Serve until cancelled; reconnects when the broker goes away (the first failure raises
        :class:`LinkError`)."""
        def connected(client):
            self._client = client
            self.ready.set()

        try:
            await serve(self.config, "consdecaf-relay", "relay", [f"{self.config.prefix}/tx/+"],
                        lambda m: self._on_packet(self._client, m.topic.value, bytes(m.payload)),
                        on_connect=connected, on_disconnect=self.ready.clear)
        finally:
            self.log_counts()

    def _on_packet(self, client, topic: str, data: bytes) -> None:
        via = topic_id(topic)
        pkt = self.gate.open(data, via)
        if pkt is None:
            return
        now = time.monotonic()
        self.positions[via] = (pkt.position, now)
        loop = asyncio.get_running_loop()
        for rid, (pos, seen) in list(self.positions.items()):
            if rid == via:
                continue
            if now - seen > self.stale_s:
                del self.positions[rid]
                continue
            if not self.channel.in_range(pkt.position, pos):
                continue
            delay = self.channel.delay()
            if delay is None:
                self.dropped += 1
                continue
            self.forwarded += 1
            topic = f"{self.config.prefix}/rx/{rid}/{via}"
            if delay > 0:
                loop.call_later(delay, publish_now, client, topic, data)
            else:
                publish_now(client, topic, data)


async def start_relay(config: BrokerConfig, channel: ChannelModel, key: bytes | None = None, log=None) -> Relay:
    """Run a relay as a task of this event loop; returns it once it is subscribed (a broker that
    refuses raises :class:`LinkError` here). End it with :func:`stop_relay`."""
    relay = Relay(config, channel, key=key, log=log)
    relay.task = asyncio.create_task(relay.run())
    await wait_connected(relay.task, relay.ready)
    return relay


async def stop_relay(relay: Relay | None) -> None:
    if relay is not None:
        relay.task.cancel()
        await asyncio.gather(relay.task, return_exceptions=True)


async def run_relay(url: str, channel: ChannelModel, key: bytes | None = None, log=None, **broker_options) -> None:
    await Relay(BrokerConfig.from_url(url, **broker_options), channel, key=key, log=log).run()
