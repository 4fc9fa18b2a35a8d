"""A read-only view of the MQTT link, for ``consdecaf observe``: it listens, it never publishes.

It subscribes what the range relay hears, ``PREFIX/tx/+`` (every drone's packets), and the roll
call, ``PREFIX/ready/+`` (:mod:`bridge.link.rollcall`), and checks every packet with its own
:class:`~bridge.link.auth.Gate`, as the relay does: with the swarm key, a forged or replayed packet
is counted in ``rejected``, not believed. It logs in as broker user ``observer`` where the username
has ``{id}`` in it; ``examples/mosquitto.acl`` gives that user read rights only.
"""

from __future__ import annotations

import asyncio
import time

from .auth import Gate
from .mqtt import BrokerConfig, serve, topic_id, wait_connected
from .packet import Packet
from .rollcall import ready_topic


class LinkWatch:
    def __init__(self, config: BrokerConfig, key: bytes | None = None):
        self.config = config
        self.gate, self.ready_gate = Gate(key), Gate(key)
        self.heard: dict[int, int] = {}          #: packets per sender on tx/<id>
        self.last: dict[int, Packet] = {}        #: newest packet per sender
        self.ready: dict[int, float] = {}        #: sender → wall time (perf_counter) of its first announcement
        self.connected = False
        self.on_ready = None                     #: f(sender) at a drone's first announcement
        self._tx = f"{config.prefix}/tx/"
        self._task: asyncio.Task | None = None
        self._up = asyncio.Event()

    @property
    def rejected(self) -> dict:
        """Packets this watch dropped, per reason (tx and roll call together)."""
        return {k: self.gate.rejected[k] + self.ready_gate.rejected[k] for k in self.gate.rejected}

    async def start(self) -> None:
        def connected(client) -> None:
            self.connected = True
            self._up.set()

        def disconnected() -> None:
            self.connected = False

        self._task = asyncio.create_task(serve(self.config, "consdecaf-observer", "observer",
                                               [f"{self._tx}+", ready_topic(self.config)], self._on_message,
                                               on_connect=connected, on_disconnect=disconnected))
        try:
            await wait_connected(self._task, self._up)
        except BaseException:
            await self.close()
            raise

    def _on_message(self, msg) -> None:
        topic = msg.topic.value
        via = topic_id(topic)
        if topic.startswith(self._tx):
            pkt = self.gate.open(bytes(msg.payload), via)
            if pkt is None:
                return
            old = self.last.get(via)
            if old is None or pkt.time_s >= old.time_s:
                self.last[via] = pkt
            self.heard[via] = self.heard.get(via, 0) + 1
        else:
            pkt = self.ready_gate.open(bytes(msg.payload), via)
            if pkt is not None and via not in self.ready:
                self.ready[via] = time.perf_counter()
                if self.on_ready is not None:
                    self.on_ready(via)

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
            self._task = None
        self.connected = False
