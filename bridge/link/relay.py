"""The MQTT link's relay: forwards each drone's packet only to drones within range.

It subscribes ``PREFIX/tx/+``, learns each drone's position from that drone's own packets, and
for every other drone strictly within ``range_m`` (and heard from in the last ``stale_s`` wall
seconds) applies the channel's loss and latency draw, then publishes to ``PREFIX/rx/<id>``.
It holds no other state: restart it (or the broker) and drones re-appear as they publish.
"""

from __future__ import annotations

import asyncio
import time

from .channel import ChannelModel
from .mqtt import BrokerConfig, publish_now, quiet_socket_race, read_all_pending, refused
from .packet import Packet, PacketError


class Relay:
    def __init__(self, config: BrokerConfig, channel: ChannelModel, stale_s: float = 2.0):
        self.config, self.channel, self.stale_s = config, channel, stale_s
        self.positions: dict[int, tuple] = {}
        self.forwarded = self.dropped = self.bad = 0
        self.ready = asyncio.Event()

    async def run(self, once_error=True) -> None:
        """Serve until cancelled; reconnects when the broker goes away (the first failure raises
        :class:`LinkError` when ``once_error``)."""
        import aiomqtt

        quiet_socket_race(asyncio.get_running_loop())
        first, backoff = True, 0.2
        while True:
            try:
                holder = []
                async with self.config.client("consdecaf-relay",
                                              lambda m: self._on_packet(holder[0], bytes(m.payload))) as client:
                    holder.append(client)
                    read_all_pending(client)
                    await client.subscribe(f"{self.config.prefix}/tx/+", qos=0)
                    first, backoff = False, 0.2
                    self.ready.set()
                    async for _ in client.messages:   # handled by _on_packet; ends on disconnect
                        pass
            except aiomqtt.MqttError as exc:
                self.ready.clear()
                if first and once_error:
                    raise refused(self.config, exc) from None
            await asyncio.sleep(backoff)
            backoff = min(2.0, backoff * 2)

    def _on_packet(self, client, data: bytes) -> None:
        try:
            pkt = Packet.decode(data)
        except PacketError:
            self.bad += 1
            return
        now = time.monotonic()
        self.positions[pkt.sender] = (pkt.position, now)
        loop = asyncio.get_running_loop()
        for rid, (pos, seen) in list(self.positions.items()):
            if rid == pkt.sender:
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
            topic = f"{self.config.prefix}/rx/{rid}"
            if delay > 0:
                loop.call_later(delay, publish_now, client, topic, data)
            else:
                publish_now(client, topic, data)


async def start_relay(config: BrokerConfig, channel: ChannelModel) -> asyncio.Task:
    """Run a relay as a task of this event loop; returns once it is subscribed (a broker that
    refuses raises :class:`LinkError` here). End it with :func:`stop_relay`."""
    relay = Relay(config, channel)
    task = asyncio.create_task(relay.run())
    waiter = asyncio.create_task(relay.ready.wait())
    await asyncio.wait([task, waiter], return_when=asyncio.FIRST_COMPLETED)
    if task.done():
        waiter.cancel()
        task.result()   # raises the LinkError
    return task


async def stop_relay(task: asyncio.Task | None) -> None:
    if task is not None:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


async def run_relay(url: str, channel: ChannelModel, **broker_options) -> None:
    await Relay(BrokerConfig.from_url(url, **broker_options), channel).run()
