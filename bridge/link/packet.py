"""What a drone says on the link, and its wire encoding (shared by every link implementation).

Payload (little-endian, 44 + 4·M bytes)::

    offset  type        field
    0       4 bytes     magic b"CDAF"
    4       uint8       version (1)
    5       uint8       flags (0)
    6       uint16      sender id (0-based drone index)
    8       uint32      sequence number
    12      float64     sender's vehicle time, s
    20      3×float32   position, shared ENU frame, m
    32      3×float32   velocity, ENU, m/s
    44      M×float32   ConsMAC message m_i(t+1) (M = 0 for message-less policies)

With flags bit 0 set (``FLAG_SIGNED``, a swarm key is in use) a 24-byte trailer follows: a uint64
stamp and a 16-byte MAC (:mod:`bridge.link.auth` makes and checks them; :meth:`Packet.decode`
only skips them).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

MAGIC = b"CDAF"
VERSION = 1
FLAG_SIGNED = 0x01
SIGNED_TRAILER = 24   #: uint64 stamp + 16-byte MAC (bridge.link.auth)
MAC_BYTES = 16
_HEADER = struct.Struct("<4sBBHId3f3f")


class PacketError(ValueError):
    """Bytes that are not a link packet."""


@dataclass
class Packet:
    sender: int
    seq: int
    time_s: float
    position: np.ndarray          #: (3,) ENU
    velocity: np.ndarray          #: (3,) ENU
    message: np.ndarray | None    #: (M,) float32 or None

    def encode(self, flags: int = 0) -> bytes:
        head = _HEADER.pack(MAGIC, VERSION, flags, self.sender, self.seq & 0xFFFFFFFF, self.time_s,
                            *map(float, self.position[:3]), *map(float, self.velocity[:3]))
        if self.message is None:
            return head
        return head + np.asarray(self.message, "<f4").tobytes()

    @classmethod
    def decode(cls, data: bytes) -> "Packet":
        if len(data) < _HEADER.size:
            raise PacketError(f"link packet of {len(data)} bytes has the wrong size")
        magic, version, flags, sender, seq, t, *pv = _HEADER.unpack_from(data)
        if magic != MAGIC or version != VERSION:
            raise PacketError("not a consdecaf link packet (bad magic or version)")
        if flags & FLAG_SIGNED:
            data = data[:-SIGNED_TRAILER]
        if len(data) < _HEADER.size or (len(data) - _HEADER.size) % 4:
            raise PacketError(f"link packet of {len(data)} bytes has the wrong size")
        msg = np.frombuffer(data, "<f4", offset=_HEADER.size).copy() if len(data) > _HEADER.size else None
        # (every receiver decodes every packet it hears: math on 6 floats, not numpy)
        if not all(map(math.isfinite, pv)) or (msg is not None and not np.isfinite(msg).all()):
            raise PacketError("link packet with non-finite values")
        return cls(sender, seq, t, np.array(pv[:3]), np.array(pv[3:]), msg)


def signed_body(data: bytes) -> bytes | None:
    """Everything a signed packet's MAC covers (all but its last 16 bytes); None if ``data`` is
    not flagged as signed."""
    if len(data) < _HEADER.size + SIGNED_TRAILER or not data[5] & FLAG_SIGNED:
        return None
    return data[:-MAC_BYTES]
