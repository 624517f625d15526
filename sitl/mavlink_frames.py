"""Outgoing MAVLink 2 frames: the ``Encoder`` of one link (its system and component ids, sequence
numbers and optional signer; frames byte-identical to pymavlink's), frames packed into as few
UDP datagrams as fit (``pack_datagrams``), and the datagram and frame sizes the links keep to.
"""

from __future__ import annotations

import struct

from sitl.mavlink_messages import EXTRA_BYTE, MSGS, MsgDef, pack_payload, x25crc
from sitl.mavlink_signing import Signer

MAX_DATAGRAM = 65535
PACK_LIMIT = 1400  # bytes of frames packed into one datagram
MAX_FRAME = 280  # bytes of the longest MAVLink 2 frame (255-byte payload, signed)
# Datagrams longer than this are refused unparsed. This project packs at most PACK_LIMIT bytes;
# pymavlink, MAVProxy and QGroundControl send one frame (<= MAX_FRAME) per datagram; the limit
# leaves room for a packer that fills a 1,500-byte Ethernet MTU, and caps a datagram's parse cost.
DATAGRAM_LIMIT = 2048

_HDR2 = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")


class Encoder:
    """Outgoing frames of one link: own system/component id, sequence number, optional signing."""

    def __init__(self, sysid: int, compid: int, signer: Signer | None = None):
        self.sysid = sysid
        self.compid = compid
        self.signer = signer
        self.seq = 0

    def frame_payload(self, d: MsgDef, payload: bytes) -> bytes:
        payload = payload.rstrip(b"\0") or payload[:1]  # MAVLink 2 truncation keeps at least one byte
        flags = 0x01 if self.signer is not None else 0
        body = (
            _HDR2.pack(
                0xFD, len(payload), flags, 0, self.seq, self.sysid, self.compid, d.id & 0xFFFF, d.id >> 16
            )
            + payload
        )
        self.seq = (self.seq + 1) & 0xFF
        frame = body + _CRC.pack(x25crc(body[1:] + EXTRA_BYTE[d.crc_extra]))
        if self.signer is not None:
            frame = self.signer.sign(frame)
        return frame

    def encode(self, name: str, **values) -> bytes:
        d = MSGS[name]
        return self.frame_payload(d, pack_payload(d, values))


def pack_datagrams(frames: list[bytes], limit: int = PACK_LIMIT) -> list[bytes]:
    """Frames joined into as few datagrams as fit ``limit`` bytes each (MAVLink over UDP allows
    several frames per datagram; pymavlink and MAVProxy read them all)."""
    out, cur, size = [], [], 0
    for f in frames:
        if cur and size + len(f) > limit:
            out.append(b"".join(cur))
            cur, size = [], 0
        cur.append(f)
        size += len(f)
    if cur:
        out.append(b"".join(cur))
    return out
