"""Who may speak on the link: per-swarm packet authentication and a replay window.

In the spirit of MAVLink 2 message signing. Without a key the link works as it always did (and
is *unauthenticated*: anyone who can reach the broker or the hub can speak as any drone). With a
swarm key (``--link-key``), every packet is *sealed*: flag bit 0 (``FLAG_SIGNED``) is set in its
header and a trailer follows the plain packet of :mod:`bridge.link.packet`::

    offset   type       field
    N        uint64     stamp: µs since the Unix epoch, strictly increasing per sender
    N + 8    16 bytes   HMAC-SHA256(key, bytes 0 .. N+8)[:16]

The MAC covers the whole packet, header flags and stamp included, so no byte can change and the
signature cannot be stripped. Every receiver — the MQTT relay, the local hub and each drone —
passes what it hears through its own :class:`Gate`, which drops and counts, per reason:

* ``malformed`` — not a link packet at all;
* ``unsigned``  — a key is configured and the packet carries no signature;
* ``bad_mac``   — wrong key, or a byte changed on the way;
* ``topic``     — the channel it came on (MQTT topic ``tx/<id>``, the hub's sender slot) names
  another drone than the packet's own sender id;
* ``replayed``  — a stamp this receiver already accepted from that sender;
* ``old``       — a stamp more than ``reorder_s`` behind the sender's newest, or, from a sender
  not heard before, more than ``first_s`` behind this receiver's wall clock (as MAVLink accepts
  a new stream only within a minute of its own time).

Stamps are only ever compared with the same sender's earlier stamps, except for that first
packet, so the swarm needs clocks agreeing within ``first_s``, not a shared clock. A sender that
restarts continues from its wall clock, which has moved on.
"""

from __future__ import annotations

import collections
import hmac
import struct
import time
from pathlib import Path

from .packet import FLAG_SIGNED, MAC_BYTES, SIGNED_TRAILER, Packet, PacketError, signed_body

KEY_BYTES = 32          #: a swarm key is 32 random bytes (64 hex digits), as MAVLink's signing secret
STAMP = struct.Struct("<Q")
assert SIGNED_TRAILER == STAMP.size + MAC_BYTES   # MAC truncated to 128 bits
REASONS = ("malformed", "unsigned", "bad_mac", "topic", "replayed", "old")


def parse_link_key(hex_text: str | None = None, path: str | None = None) -> bytes | None:
    """The swarm key from ``--link-key HEX`` or ``--link-key-file FILE`` (the file holds the hex
    digits; whitespace ignored); None for neither. ValueError with one line for a bad one."""
    if hex_text is not None and path is not None:
        raise ValueError("give the link key once: --link-key or --link-key-file, not both")
    if path is not None:
        try:
            hex_text = Path(path).read_text()
        except OSError as exc:
            raise ValueError(f"cannot read --link-key-file {path}: {exc.strerror or exc}") from None
        what = f"--link-key-file {path}"
    else:
        what = "--link-key"
    if hex_text is None:
        return None
    try:
        key = bytes.fromhex("".join(hex_text.split()))
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES:
        raise ValueError(f"{what} must hold {2 * KEY_BYTES} hex digits (a {KEY_BYTES}-byte secret; "
                         f"make one with: python -c 'import secrets; print(secrets.token_hex({KEY_BYTES}))')")
    return key


def _mac(key: bytes, data: bytes) -> bytes:
    return hmac.digest(key, data, "sha256")[:MAC_BYTES]


class Sealer:
    """One sender's side: encodes its packets, sealed when the swarm has a key."""

    def __init__(self, key: bytes | None, clock=time.time):
        self.key, self.clock, self.last = key, clock, 0

    def seal(self, packet: Packet) -> bytes:
        if self.key is None:
            return packet.encode()
        self.last = max(self.last + 1, int(self.clock() * 1e6))
        data = packet.encode(FLAG_SIGNED) + STAMP.pack(self.last)
        return data + _mac(self.key, data)


MAX_SEEN = 4096   #: stamps remembered per sender (10 Hz x speedup 400 within the 1 s window)


class _Window:
    """One sender's replay window: the stamps accepted within ``reorder_s`` of its newest."""

    __slots__ = ("newest", "floor", "seen", "order")

    def __init__(self):
        self.newest = self.floor = 0   #: floor: the newest stamp forgotten early (see MAX_SEEN)
        self.seen: set[int] = set()
        self.order: collections.deque[int] = collections.deque()


class Gate:
    """One receiver's check of everything it hears; ``rejected`` counts the drops per reason.

    ``on_reject(reason, via, sender)`` (optional) is called once per rejected packet, for a log."""

    def __init__(self, key: bytes | None, reorder_s: float = 1.0, first_s: float = 60.0,
                 clock=time.time, on_reject=None):
        self.key = key
        self.reorder_us, self.first_us = int(reorder_s * 1e6), int(first_s * 1e6)
        self.clock, self.on_reject = clock, on_reject
        self.rejected = dict.fromkeys(REASONS, 0)
        self._window: dict[int, _Window] = {}

    def _reject(self, reason: str, via, sender=None) -> None:
        self.rejected[reason] += 1
        if self.on_reject is not None:
            self.on_reject(reason, via, sender)

    def open(self, data: bytes, via: int | None, decoded: Packet | None = None) -> Packet | None:
        """The packet in ``data`` if it passes, else None (counted). ``via``: the sender id the
        channel it came on names (None where the channel names none). ``decoded``: what
        ``Packet.decode(data)`` gave a check of the same bytes before (the in-process hub decodes
        each transmission once for all its receivers); every other check runs as without it."""
        try:
            packet = Packet.decode(data) if decoded is None else decoded
        except PacketError:
            self._reject("malformed", via)
            return None
        if via is not None and via != packet.sender:
            self._reject("topic", via, packet.sender)
            return None
        if self.key is None:
            return packet
        body = signed_body(data)
        if body is None:
            self._reject("unsigned", via, packet.sender)
            return None
        if not hmac.compare_digest(_mac(self.key, body), data[len(body):]):
            self._reject("bad_mac", via, packet.sender)
            return None
        reason = self._fresh(packet.sender, STAMP.unpack_from(body, len(body) - STAMP.size)[0])
        if reason is not None:
            self._reject(reason, via, packet.sender)
            return None
        return packet

    def _fresh(self, sender: int, stamp: int) -> str | None:
        """None and remember ``stamp`` if it is new, else why not (``replayed`` or ``old``)."""
        w = self._window.get(sender)
        if w is None:
            if stamp < self.clock() * 1e6 - self.first_us:
                return "old"
            self._window[sender] = w = _Window()
        elif stamp in w.seen:
            return "replayed"
        elif stamp <= max(w.floor, w.newest - self.reorder_us):
            return "old"
        w.seen.add(stamp)
        w.order.append(stamp)
        w.newest = max(w.newest, stamp)
        # forget what the "old" test now covers, and past MAX_SEEN stamps raise the floor instead,
        # so a flood of valid packets costs bounded memory and time and opens no replay
        while w.order and (w.order[0] <= w.newest - self.reorder_us or len(w.order) > MAX_SEEN):
            gone = w.order.popleft()
            w.seen.discard(gone)
            if gone > w.newest - self.reorder_us:
                w.floor = max(w.floor, gone)
        return None

    @property
    def total(self) -> int:
        return sum(self.rejected.values())


def merge_counts(gates) -> dict:
    """Rejections per reason summed over several gates (every drone of a flight)."""
    out = dict.fromkeys(REASONS, 0)
    for g in gates:
        for k, v in g.rejected.items():
            out[k] += v
    return out
