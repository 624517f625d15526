"""MAVLink 2 messages as bytes: each message's layout from pymavlink's dialect (``MsgDef``,
``MSGS``, ``MSGS_BY_ID``, ``CRC_EXTRA``), payloads packed and unpacked (``pack_payload``,
``unpack_payload``; positionally for the hot few, ``positional``, ``unpack_flat``), and MAVLink's CRC-16/MCRF4XX at C speed (``x25crc``) with the byte tables
its fast forms use (``sitl.mavlink_parse``'s prefix CRCs read them too).
"""

from __future__ import annotations

import binascii
import re
import struct
from dataclasses import dataclass, field

import pymavlink.dialects.v20.common as mavdef

# ---------------------------------------------------------------- CRC-16/MCRF4XX
REV8 = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))


def x25crc(data: bytes, crc: int = 0xFFFF) -> int:
    """MAVLink's CRC-16/MCRF4XX in C speed: the reflected CCITT CRC equals the bit-reversed
    non-reflected one (``binascii.crc_hqx``) over bit-reversed bytes."""
    r = binascii.crc_hqx(data.translate(REV8), rev16(crc))
    return rev16(r)


def rev16(v: int) -> int:
    return (REV8[v & 0xFF] << 8) | REV8[v >> 8]


# One-byte strings of every value: a message's CRC extra byte, appended before its CRC.
EXTRA_BYTE = [bytes((b,)) for b in range(256)]


# ---------------------------------------------------------------- message layouts
_TOKEN = re.compile(r"(\d*)([a-zA-Z?])")


@dataclass(frozen=True)
class MsgDef:
    """One message type: pymavlink's layout, flattened for struct packing."""

    name: str
    id: int
    crc_extra: int
    unpacker: struct.Struct
    fields: tuple  # (name, count, is_char) in wire order; count 0 = scalar
    defaults: dict = field(default_factory=dict)


def _msgdef(cls) -> MsgDef:
    tokens = _TOKEN.findall(cls.unpacker.format.lstrip("<"))
    if len(tokens) != len(cls.ordered_fieldnames):
        raise RuntimeError(f"unexpected layout of {cls.msgname}")
    fields = []
    for name, (_count, code), alen in zip(cls.ordered_fieldnames, tokens, cls.array_lengths):
        is_char = code == "s"
        fields.append((name, 0 if is_char else int(alen), is_char))
    return MsgDef(cls.msgname, cls.id, cls.crc_extra, cls.unpacker, tuple(fields))


MSGS: dict[str, MsgDef] = {}
MSGS_BY_ID: dict[int, MsgDef] = {}
for _cls in mavdef.mavlink_map.values():
    _d = _msgdef(_cls)
    MSGS[_d.name] = _d
    MSGS_BY_ID[_d.id] = _d
CRC_EXTRA = {d.id: d.crc_extra for d in MSGS_BY_ID.values()}


def pack_payload(d: MsgDef, values: dict) -> bytes:
    """The full (untruncated) payload of message ``d``; missing fields are zero."""
    flat = []
    for name, count, is_char in d.fields:
        v = values.get(name)
        if is_char:
            if v is None:
                v = b""
            flat.append(v.encode() if isinstance(v, str) else bytes(v))
        elif count:
            v = list(v) if v is not None else []
            flat.extend(v[:count] + [0] * (count - len(v)))
        else:
            flat.append(0 if v is None else v)
    return d.unpacker.pack(*flat)


def positional(name: str, order: tuple[str, ...]) -> struct.Struct:
    """The struct of message ``name`` for packing and unpacking its fields positionally, in
    ``order`` (the wire order; an array field's values one after another), for the few messages
    sent or read every step, where a walk over a dict of fields costs several times the packing.
    Checked here, once: a dialect that lays the message out otherwise stops the program at import
    instead of scrambling its fields."""
    d = MSGS[name]
    if tuple(f[0] for f in d.fields) != tuple(order):
        raise RuntimeError(f"pymavlink's {name} is not laid out as {', '.join(order)}")
    return d.unpacker


def unpack_flat(d: MsgDef, payload: bytes) -> tuple:
    """The values of a (possibly truncated) payload of ``d`` in wire order, arrays flattened: what
    ``positional``'s struct reads (MAVLink 2 drops trailing zeros; they are put back)."""
    size = d.unpacker.size
    if len(payload) < size:
        payload = payload + bytes(size - len(payload))
    return d.unpacker.unpack_from(payload)


def unpack_payload(d: MsgDef, payload: bytes) -> dict:
    """Fields of a (possibly truncated) MAVLink 2 payload; arrays as lists, chars as bytes
    without trailing NULs."""
    t = unpack_flat(d, payload)
    out = {}
    at = 0
    for name, count, is_char in d.fields:
        if count:
            out[name] = list(t[at : at + count])
            at += count
        else:
            v = t[at]
            out[name] = v.rstrip(b"\x00") if is_char else v
            at += 1
    return out
