"""``mqtt`` link: each drone is an aiomqtt client of an MQTT broker; a relay applies the range.

Topics (``PREFIX`` defaults to ``consdecaf``; all QoS 0 — a radio does not retransmit, and a
late formation packet is worth less than the next one; nothing is retained)::

    PREFIX/tx/<id>            drone <id> publishes its packet here (10 Hz vehicle time)
    PREFIX/rx/<id>/<sender>   drone <id> subscribes PREFIX/rx/<id>/+; the relay forwards only
                              senders within range, on the sender's own subtopic

Payload: :mod:`bridge.link.packet` (binary, 44 + 4·M bytes; + 24 when signed,
:mod:`bridge.link.auth`). The relay (:mod:`bridge.link.relay`, ``consdecaf link-relay``)
subscribes ``PREFIX/tx/+``, learns every drone's position from its own packets and applies the
:class:`ChannelModel`. The relay and every
drone check each packet (:mod:`bridge.link.auth`): the id in the topic must be the packet's
sender, and with a swarm key its MAC and stamp must be good.

Usernames: ``{id}`` in the username is replaced by the drone's id (``relay`` for the relay), so
one process playing every drone (``consdecaf fly``) logs each in as its own broker user, as the
shipped ACL ``examples/mosquitto.acl`` expects (drone K may write only ``tx/K``).

URL: ``mqtt://[USER[:PASSWORD]@]HOST[:PORT][/PREFIX]``; ``mqtts://`` uses TLS (port 8883 by
default) with the system CAs unless ``tls_ca`` names a CA file. If the broker goes away the
endpoint reports ``connected = False`` (the agent then holds its vehicle in place) and keeps
reconnecting.
"""

from __future__ import annotations

import asyncio
import logging
import os
import re
import select
import socket
import ssl
import uuid
import weakref
from dataclasses import dataclass
from urllib.parse import unquote, urlsplit

from . import Endpoint, Link, LinkError
from .packet import Packet

#: paho's own messages ("failed to receive on socket: Broken pipe" when the broker goes away) go
#: here, not to stderr through logging's last resort: a broker restart is an event in the flight
#: log (link_down / link_up), not a traceback on the console. Configure logging to see them.
LOGGER = logging.getLogger(__name__)
LOGGER.addHandler(logging.NullHandler())

# Small packets, sent one at a time: with Nagle's algorithm on, each waits for the broker's
# delayed ACK (tens of ms on Linux), which made packets arrive a control period late.
_NO_NAGLE = ((socket.IPPROTO_TCP, socket.TCP_NODELAY, 1),)


# Where aiomqtt has no public way to do what a flight needs, three workarounds below reach
# underneath it; pyproject.toml pins aiomqtt and paho-mqtt to the versions they were checked
# against and says why. Only ``_paho`` touches a private attribute (``Client._client``, the paho
# client aiomqtt drives); everything done with what it returns is paho's public API
# (``loop_read``, ``socket``, ``publish``). If a newer aiomqtt hides it, ``_paho`` returns None and
# the link falls back to aiomqtt's public, slower calls.
_QUIET_LOOPS: weakref.WeakSet = weakref.WeakSet()
_SCHEDULED_WATCH = re.compile(r"Exception in callback \w*EventLoop\.add_(reader|writer)\(")
_DRAINING: weakref.WeakSet = weakref.WeakSet()


def _paho(client):
    """The ``paho.mqtt.client.Client`` under an aiomqtt client, or None (see above)."""
    import paho.mqtt.client as paho_mqtt

    paho = getattr(client, "_client", None)
    return paho if isinstance(paho, paho_mqtt.Client) else None


def quiet_socket_race(loop: asyncio.AbstractEventLoop) -> None:
    """Filter one known aiomqtt 2.x race out of ``loop``'s exception handler (once per loop).

    When the broker drops the connection, paho may ask aiomqtt to watch the socket for writing
    just before closing it; aiomqtt schedules ``loop.add_writer(fd, ...)`` (``add_reader`` at
    socket open) with ``call_soon_threadsafe`` and it runs on the closed fd: "Exception in
    callback BaseSelectorEventLoop.add_writer(...)" with a traceback on stderr. The connection is
    already gone and the session loop reconnects, so that error is logged at debug level and
    dropped. It is recognised by asyncio's message alone (a scheduled ``add_reader`` or
    ``add_writer`` that failed on a bad fd; asyncio shortens the callback's name past
    recognition); every other error goes to the previous handler."""
    if loop in _QUIET_LOOPS:
        return
    previous = loop.get_exception_handler()

    def handler(lp, context):
        message, exc = str(context.get("message", "")), context.get("exception")
        if isinstance(exc, (OSError, ValueError, KeyError)) and _SCHEDULED_WATCH.match(message):
            LOGGER.debug("aiomqtt socket race after a disconnect: %s: %r", message, exc)
            return
        if previous is not None:
            previous(lp, context)
        else:
            lp.default_exception_handler(context)

    loop.set_exception_handler(handler)
    _QUIET_LOOPS.add(loop)


@dataclass
class BrokerConfig:
    host: str
    port: int
    prefix: str = "consdecaf"
    username: str | None = None
    password: str | None = None
    tls: bool = False
    tls_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    tls_insecure: bool = False

    @classmethod
    def from_url(cls, url: str, username=None, password=None, tls_ca=None, tls_cert=None, tls_key=None,
                 tls_insecure=False) -> "BrokerConfig":
        parts = urlsplit(url)
        if parts.scheme not in ("mqtt", "mqtts") or not parts.hostname:
            raise LinkError(f"bad broker URL {url!r}: expected mqtt://[USER:PASS@]HOST[:PORT][/PREFIX]")
        tls = parts.scheme == "mqtts" or bool(tls_ca)
        try:
            port = parts.port or (8883 if tls else 1883)
        except ValueError:
            raise LinkError(f"bad port in broker URL {url!r}") from None
        prefix = parts.path.strip("/") or "consdecaf"
        if any(c in prefix for c in "+#"):
            raise LinkError(f"topic prefix {prefix!r} must not contain MQTT wildcards")
        return cls(parts.hostname, port, prefix,
                   username if username is not None else (unquote(parts.username) if parts.username else None),
                   password if password is not None else (unquote(parts.password) if parts.password else None),
                   tls, tls_ca, tls_cert, tls_key, tls_insecure)

    def describe(self) -> str:
        return f"{'mqtts' if self.tls else 'mqtt'}://{self.host}:{self.port}"

    def username_for(self, who) -> str | None:
        """The broker username of drone ``who`` (or ``"relay"``): ``{id}`` in it becomes ``who``."""
        return None if self.username is None else self.username.replace("{id}", str(who))

    def client(self, name: str, on_message=None, who="relay"):
        """An aiomqtt client, logged in as ``who`` (a drone id or ``"relay"``, see
        :meth:`username_for`). With ``on_message``, every message is handed to it as paho parses
        it (see :func:`direct_queue`); ``client.messages`` then only waits for a disconnect."""
        import aiomqtt

        tls_context = None
        if self.tls:
            tls_context = ssl.create_default_context(cafile=self.tls_ca)
            if self.tls_cert:
                tls_context.load_cert_chain(self.tls_cert, self.tls_key)
            if self.tls_insecure:
                tls_context.check_hostname = False
                tls_context.verify_mode = ssl.CERT_NONE
        return aiomqtt.Client(self.host, self.port, username=self.username_for(who), password=self.password,
                              identifier=f"{name}-{os.getpid()}-{uuid.uuid4().hex[:6]}",
                              tls_context=tls_context, tls_insecure=self.tls_insecure if self.tls else None,
                              keepalive=10, timeout=5, max_queued_outgoing_messages=1000, logger=LOGGER,
                              socket_options=_NO_NAGLE,
                              queue_type=None if on_message is None else direct_queue(on_message))


def direct_queue(handler):
    """An incoming-message "queue" class for aiomqtt that hands each message to ``handler`` at once.

    ``async for msg in client.messages`` costs a task and an ``asyncio.wait`` per message, several
    event-loop passes each; on the busy loop of a flight the relay, which hears every drone, fell
    behind and neighbours' packets arrived hundreds of ms late. ``handler`` runs inside paho's
    read (it must be quick and never raise; exceptions are counted on it as ``errors``).
    """
    class DirectQueue(asyncio.Queue):
        errors = 0

        def put_nowait(self, item) -> None:
            try:
                handler(item)
            except Exception:
                DirectQueue.errors += 1

    return DirectQueue


def refused(config: BrokerConfig, exc: Exception) -> LinkError:
    text = str(exc) or type(exc).__name__
    hint = ""
    low = text.lower()
    if "authori" in low or "password" in low or "user name" in low:
        hint = "; check the username/password (--mqtt-username, --mqtt-password)"
    elif "refused" in low or "errno" in low or "timed out" in low:
        hint = "; is the broker running there?"
    return LinkError(f"MQTT broker {config.describe()} refused the connection ({text}){hint}")


def read_all_pending(client) -> None:
    """Make each of ``client``'s socket reads take every MQTT packet already received.

    aiomqtt hands a readable socket to paho's ``loop_read``, which for QoS 0 reads one packet per
    call (its ``max_packets`` counts only QoS 1/2 messages in flight), so a client took one packet
    per event-loop pass. The relay, which hears every drone, then fell behind the control rate on
    a busy loop (8 drones, or a simulator sped up) and its backlog grew without bound. Reading
    until the socket is drained (at most 256 packets per pass, to stay fair to the rest of the
    loop) keeps packets as fresh as the broker sends them. The wrapper replaces ``loop_read`` on
    this one paho client, the method aiomqtt's reader calls.
    """
    paho = _paho(client)
    if paho is None or paho in _DRAINING:
        return
    read_one = paho.loop_read

    def loop_read(max_packets: int = 1):
        rc = read_one()
        for _ in range(255):
            sock = paho.socket()
            if rc != 0 or sock is None:
                break
            pending = getattr(sock, "pending", None)   # TLS: bytes decrypted, not yet read
            if not ((pending is not None and pending() > 0) or select.select([sock], [], [], 0)[0]):
                break
            rc = read_one()
        return rc

    paho.loop_read = loop_read
    _DRAINING.add(paho)


def publish_now(client, topic: str, data: bytes) -> bool:
    """Send one QoS-0 packet without awaiting anything; False if the client cannot take it
    (disconnected, or its outgoing queue is full): the packet is lost, as on a radio.

    ``await client.publish`` costs a task, an event and a wait per packet; the relay forwards
    every packet to up to seven receivers, and that overhead (about 0.15 ms a forward) queued
    neighbours' packets by 10 ms and more per control period. paho's own ``publish`` only puts
    the bytes on the client's outgoing queue, which aiomqtt writes out on the next loop pass.
    """
    paho = _paho(client)
    if paho is None:   # an aiomqtt that hides its paho client: the slow, public way
        task = asyncio.get_running_loop().create_task(client.publish(topic, data, qos=0))
        task.add_done_callback(lambda t: t.cancelled() or t.exception())
        return True
    try:
        return paho.publish(topic, data, qos=0).rc == 0
    except (ValueError, OSError):
        return False


async def serve(config: BrokerConfig, name: str, who, topics: list[str], on_message, on_connect=None,
                on_disconnect=None) -> None:
    """One MQTT client's life, until cancelled: log in as ``who`` (:meth:`BrokerConfig.client`),
    subscribe ``topics`` (QoS 0), hand every message to ``on_message(msg)`` as paho parses it
    (:func:`direct_queue`); when the broker goes away, log in again with back-off (0.2 s doubling
    to 2 s). ``on_connect(client)`` once subscribed, ``on_disconnect()`` when that session ends.
    The first login's failure raises :class:`LinkError` (:func:`refused`); later ones retry."""
    import aiomqtt

    quiet_socket_race(asyncio.get_running_loop())
    first, backoff = True, 0.2
    while True:
        try:
            async with config.client(name, on_message, who) as client:
                read_all_pending(client)
                for topic in topics:
                    await client.subscribe(topic, qos=0)
                first, backoff = False, 0.2
                if on_connect is not None:
                    on_connect(client)
                try:
                    async for _ in client.messages:   # delivered by on_message; ends on disconnect
                        pass
                finally:
                    if on_disconnect is not None:
                        on_disconnect()
        except aiomqtt.MqttError as exc:
            if first:
                raise refused(config, exc) from None
        await asyncio.sleep(backoff)
        backoff = min(2.0, backoff * 2)


async def wait_connected(task: asyncio.Task, up: asyncio.Event) -> None:
    """Wait until the session ``task`` (:func:`serve`) is subscribed (``up`` set by its
    ``on_connect``); its first failure is raised here."""
    waiter = asyncio.create_task(up.wait())
    await asyncio.wait([task, waiter], return_when=asyncio.FIRST_COMPLETED)
    if task.done():
        waiter.cancel()
        task.result()   # raises the LinkError


class MqttEndpoint(Endpoint):
    def __init__(self, config: BrokerConfig, drone_id: int, key: bytes | None = None):
        super().__init__(drone_id, key)
        self.config = config
        self.connected = False
        self.reconnects = 0
        self._topic = f"{config.prefix}/tx/{drone_id}"
        self._client = None                     #: the connected aiomqtt client, else None
        self._task: asyncio.Task | None = None
        self._up = asyncio.Event()

    async def start(self) -> None:
        self._task = asyncio.create_task(serve(
            self.config, f"consdecaf-drone{self.id}", self.id, [f"{self.config.prefix}/rx/{self.id}/+"],
            self._on_message, on_connect=self._connected, on_disconnect=self._disconnected))
        try:
            await wait_connected(self._task, self._up)
        except LinkError:
            await self.close()
            raise

    def _connected(self, client) -> None:
        self._client, self.connected = client, True
        self._up.set()

    def _disconnected(self) -> None:
        self.connected, self._client = False, None
        self.reconnects += 1

    def _on_message(self, msg) -> None:
        self.receive(bytes(msg.payload), topic_id(msg.topic.value))

    def publish(self, packet: Packet) -> None:
        client = self._client
        if not self.connected or client is None:
            return
        if publish_now(client, self._topic, self.sealer.seal(packet)):
            self.sent += 1

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except (asyncio.CancelledError, Exception):
                pass
            self._task = None
        self.connected = False


def topic_id(topic: str) -> int:
    """The sender id a topic names (its last level: ``tx/<id>``, ``rx/<receiver>/<id>``); -1 if
    that is not a drone id, which no packet's sender matches."""
    last = topic.rsplit("/", 1)[-1]
    return int(last) if last.isascii() and last.isdigit() and len(last) < 6 else -1


class MqttLink(Link):
    def __init__(self, url: str, key: bytes | None = None, **options):
        self.config = BrokerConfig.from_url(url, **options)
        self.key = key

    def endpoint(self, drone_id: int) -> MqttEndpoint:
        return MqttEndpoint(self.config, drone_id, self.key)
