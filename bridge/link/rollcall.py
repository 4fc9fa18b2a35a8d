"""The roll call of a swarm spread over processes: every drone hands over once all are up.

``consdecaf agent`` flies one drone; N of them, started one after another (on different machines,
each loading its policy), finish their take-offs seconds apart. A drone that handed over to the
policy at once would fly the formation alone, out of range of drones still on the ground. So with
``--swarm N`` each agent, once it holds at the formation altitude, announces itself on
``PREFIX/ready/<id>`` and hands over when it has heard N drones there (itself included). The
announcements go through the broker only, not the range relay: every drone must count every other.

Each announcement is a link packet (:mod:`bridge.link.packet`: id, vehicle time, position,
velocity, no message), sealed with the swarm key and checked by a :class:`~bridge.link.auth.Gate`
like every packet of the link. An agent announces every ``every_s`` wall seconds, and at once when
it hears an id new to it, so the last drone up hears every other within one broker round trip, and
all hand over within milliseconds of each other. No one starts the flight: the swarm does when it
is complete, as a formation of hand-held radios would.

Topics (with ``examples/mosquitto.acl``: drone K writes ``PREFIX/ready/K``, everyone of the
swarm, the observer included, reads ``PREFIX/ready/+``)::

    PREFIX/ready/<id>    drone <id> is up and holding; it waits for the others
"""

from __future__ import annotations

import asyncio

from . import LinkError
from .auth import Gate, Sealer
from .mqtt import BrokerConfig, publish_now, serve, topic_id, wait_connected


def ready_topic(config: BrokerConfig, drone="+") -> str:
    return f"{config.prefix}/ready/{drone}"


async def roll_call(config: BrokerConfig, me: int, n: int, state, key: bytes | None = None,
                    timeout_s: float = 60.0, every_s: float = 0.5, linger_s: float = 0.5) -> set[int]:
    """Announce drone ``me`` until ``n`` drones (``me`` included) have; returns the ids heard.

    ``state()`` gives the :class:`~bridge.link.packet.Packet` to announce (the drone's own, now).
    :class:`LinkError` when the broker refuses, or when fewer than ``n`` drones announced
    themselves within ``timeout_s`` wall seconds (the caller lands its drone)."""
    loop = asyncio.get_running_loop()
    sealer, gate = Sealer(key), Gate(key)
    heard = {me}
    news, up = asyncio.Event(), asyncio.Event()
    client = None
    topic = ready_topic(config, me)

    def announce() -> None:
        if client is not None:
            publish_now(client, topic, sealer.seal(state()))

    def on_message(msg) -> None:
        pkt = gate.open(bytes(msg.payload), topic_id(msg.topic.value))
        if pkt is None or pkt.sender in heard:
            return
        heard.add(pkt.sender)
        announce()   # at once: the drone just heard hears us without waiting for our next period
        news.set()

    def connected(c) -> None:
        nonlocal client
        client = c
        up.set()
        announce()

    def disconnected() -> None:
        nonlocal client
        client = None

    task = asyncio.create_task(serve(config, f"consdecaf-rollcall{me}", me, [ready_topic(config)], on_message,
                                     on_connect=connected, on_disconnect=disconnected))
    complete = False
    try:
        await wait_connected(task, up)
        deadline = loop.time() + timeout_s
        while len(heard) < n:
            left = deadline - loop.time()
            if left <= 0:
                raise LinkError(f"roll call: {len(heard)} of {n} drones ready on {ready_topic(config)} within "
                                f"{timeout_s:g} s (heard {', '.join(map(str, sorted(heard)))}); "
                                "start the other agents, or check their --swarm, --link and --link-key")
            news.clear()
            try:
                await asyncio.wait_for(news.wait(), min(every_s, left))
            except asyncio.TimeoutError:
                announce()
        announce()
        complete = True
        return heard   # at once: the caller hands over now; the session ends a moment later
    finally:
        if complete:   # let the last announcement leave before the session closes
            loop.call_later(linger_s, task.cancel)
        else:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
