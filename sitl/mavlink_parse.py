"""Incoming MAVLink 2 datagrams parsed into frames (``parse_datagram``, ``Frame``, ``decode``),
with the counts of what was refused (``ParseCounters``).

Why not pymavlink's ``MAVLink`` object for the links: its parser is a byte stream, so garbage
in one datagram can swallow the valid frame of the next, its pure-Python CRC costs more than a
world step, and it signs and checks signatures in ways this project has to control itself
(replays, per-stream timestamps, counting refusals). Here every datagram is parsed on its own:
a frame is accepted only whole, with a good CRC (and signature when signing is on), and the scan
resumes one byte after any magic byte that did not start a valid frame, so no datagram, however
mangled, can cost a later valid frame. Encoded frames are byte-identical to pymavlink's
(``tests/test_swarm_mavlink.py`` checks it).

What one datagram can cost is bounded (``parse_datagram``): a datagram over ``DATAGRAM_LIMIT``
bytes is refused unread, and the rest is parsed in one pass whose work is linear in its length,
however many magic bytes it holds: a candidate frame after garbage is checked in constant time
from prefix CRCs, never by a CRC of the bytes it claims, so no byte is CRC'd more than twice.
"""

from __future__ import annotations

import binascii
import re
from array import array
from dataclasses import dataclass
from typing import NamedTuple

from sitl.mavlink_frames import DATAGRAM_LIMIT
from sitl.mavlink_messages import CRC_EXTRA, EXTRA_BYTE, MSGS_BY_ID, REV8, rev16, unpack_payload, x25crc


class Frame(NamedTuple):
    msgid: int
    sysid: int
    compid: int
    seq: int
    payload: bytes  # as sent (MAVLink 2 payloads may be truncated)
    raw: bytes  # the whole frame, signature included
    signed: bool


@dataclass
class ParseCounters:
    frames: int = 0  # valid frames
    junk_bytes: int = 0  # bytes that began no valid frame
    bad_crc: int = 0  # magic + length that fit but failed the CRC
    unknown_msgid: int = 0  # frame of a message this dialect does not define (cannot be checked)
    bad_length: int = 0  # payload longer than its message's full length (no valid sender makes one)
    oversize: int = 0  # datagrams over DATAGRAM_LIMIT bytes, refused unparsed

    def as_dict(self) -> dict:
        return dict(self.__dict__)


_MAGIC = re.compile(b"[\xfd\xfe]")
_MAX_PAYLOAD = {d.id: d.unpacker.size for d in MSGS_BY_ID.values()}
_REV_EXTRA_BYTE = [bytes((REV8[b],)) for b in range(256)]


def parse_datagram(
    data: bytes, counters: ParseCounters | None = None, limit: int | None = DATAGRAM_LIMIT
) -> list[Frame]:
    """Every valid MAVLink 1 or 2 frame in one datagram, in order. Nothing carries over between
    datagrams; after a magic byte that begins no valid frame the scan resumes at the next byte.
    A datagram over ``limit`` bytes is refused whole (counted in ``oversize``); ``limit=None``
    parses any length (benchmarks, tests).

    Work is linear in len(data) whatever it holds. What valid senders send, frames back to back
    from the first byte, is read frame by frame with a direct CRC of each (disjoint spans). From
    the first byte that begins no frame on, ``_scan`` takes over: the magic bytes are found in one
    C-speed scan, each is checked in constant time (flags, known message, payload length, the
    frame fits), and the CRCs of all candidates come from one CRC pass over the rest of the
    datagram, so a datagram of nothing but magic bytes costs one check per byte, never a CRC of
    the bytes each candidate claims. In all, at most 2·len(data) + MAX_FRAME bytes are CRC'd."""
    c = counters if counters is not None else ParseCounters()
    n = len(data)
    if limit is not None and n > limit:
        c.oversize += 1
        return []
    out: list[Frame] = []
    at = taken = 0
    while at < n:
        cand = _candidate(data, at, n)
        if cand is None or not _accept(data, cand, c):
            break
        fr = _frame(data, cand)
        out.append(fr)
        at += len(fr.raw)
        taken += len(fr.raw)
    if at < n:  # the candidate at ``at`` (if any) was just refused and counted
        taken += _scan(data, at + 1, n, c, out)
    c.frames += len(out)
    c.junk_bytes += n - taken
    return out


def _candidate(data: bytes, j: int, n: int) -> tuple | None:
    """(j, msgid, extra or None, crc_at, total, plen) for a magic byte at j whose frame fits in
    the datagram and whose flags are known; None otherwise."""
    m = data[j]
    if m == 0xFD:
        if j + 12 > n:
            return None
        plen, iflags = data[j + 1], data[j + 2]
        if iflags & ~0x01:
            return None  # an incompatibility flag we do not know: the frame must be dropped
        total = 12 + plen + (13 if iflags & 0x01 else 0)
        msgid = data[j + 7] | (data[j + 8] << 8) | (data[j + 9] << 16)
        crc_at = j + 10 + plen
    elif m == 0xFE:  # MAVLink 1
        if j + 8 > n:
            return None
        plen = data[j + 1]
        total = 8 + plen
        msgid = data[j + 5]
        crc_at = j + 6 + plen
    else:
        return None
    if j + total > n:
        return None
    return j, msgid, CRC_EXTRA.get(msgid), crc_at, total, plen


def _accept(data: bytes, cand: tuple, c: ParseCounters) -> bool:
    """Whether candidate ``cand`` is a valid frame, by a direct CRC; a refusal is counted."""
    j, msgid, extra, crc_at, _, plen = cand
    if extra is None:
        c.unknown_msgid += 1
        return False
    if plen > _MAX_PAYLOAD[msgid]:
        c.bad_length += 1
        return False
    if x25crc(data[j + 1 : crc_at] + EXTRA_BYTE[extra]) != data[crc_at] | (data[crc_at + 1] << 8):
        c.bad_crc += 1
        return False
    return True


def _frame(data: bytes, cand: tuple) -> Frame:
    j, msgid, _, crc_at, total, _ = cand
    if data[j] == 0xFD:
        return Frame(
            msgid,
            data[j + 5],
            data[j + 6],
            data[j + 4],
            bytes(data[j + 10 : crc_at]),
            bytes(data[j : j + total]),
            bool(data[j + 2] & 0x01),
        )
    return Frame(
        msgid,
        data[j + 3],
        data[j + 4],
        data[j + 2],
        bytes(data[j + 6 : crc_at]),
        bytes(data[j : j + total]),
        False,
    )


def _scan(data: bytes, start: int, n: int, c: ParseCounters, out: list[Frame]) -> int:
    """Frames of data[start:] appended to ``out`` (bytes taken returned), in two passes: every
    candidate first (independent of which frames end up accepted), then, in order and skipping
    candidates inside an accepted frame, the checks of ``_accept`` with each CRC from
    ``_prefix_crcs`` (both passes are written out: they run once per magic byte)."""
    cands = []
    need = []
    max_payload = _MAX_PAYLOAD
    for m in _MAGIC.finditer(data, start):
        j = m.start()  # _candidate, inline
        if data[j] == 0xFD:
            if j + 12 > n or data[j + 2] & ~0x01:
                continue
            plen = data[j + 1]
            total = 12 + plen + (13 if data[j + 2] & 0x01 else 0)
            msgid = data[j + 7] | (data[j + 8] << 8) | (data[j + 9] << 16)
            crc_at = j + 10 + plen
        else:
            if j + 8 > n:
                continue
            plen = data[j + 1]
            total = 8 + plen
            msgid = data[j + 5]
            crc_at = j + 6 + plen
        if j + total > n:
            continue
        limit = max_payload.get(msgid)
        if limit is None or plen > limit:
            cands.append((j, msgid, None if limit is None else CRC_EXTRA[msgid], crc_at, total, plen))
            continue  # refused and counted in the second pass, unless inside an accepted frame
        cands.append((j, msgid, CRC_EXTRA[msgid], crc_at, total, plen))
        need.append(j + 1)
        need.append(crc_at)
    if not cands:
        return 0
    prefix = _prefix_crcs(data, start, need)
    at = taken = 0  # end of the last accepted frame; bytes in accepted frames
    for cand in cands:
        j, msgid, extra, crc_at, total, plen = cand
        if j < at:
            continue
        if extra is None:
            c.unknown_msgid += 1
            continue
        if plen > _MAX_PAYLOAD[msgid]:
            c.bad_length += 1
            continue
        # CRC of data[j+1:crc_at] + extra, in crc_hqx's (bit-reversed) domain, from the prefixes.
        s = prefix[crc_at] ^ _zeros_crc(crc_at - j - 1, prefix[j + 1] ^ 0xFFFF)
        if binascii.crc_hqx(_REV_EXTRA_BYTE[extra], s) != rev16(data[crc_at] | (data[crc_at + 1] << 8)):
            c.bad_crc += 1
            continue
        out.append(_frame(data, cand))
        taken += total
        at = j + total
    return taken


def _prefix_crcs(data: bytes, start: int, positions: list[int]) -> dict[int, int]:
    """{x: crc_hqx(bit-reversed data[start:x], 0)} for each x in ``positions`` (all >= start):
    one CRC pass over data[start:], split at the sorted positions (MAVLink's CRC is crc_hqx over
    bit-reversed bytes, see ``x25crc``). Only differences of these matter (``_zeros_crc``), so
    the pass may begin anywhere before the first candidate."""
    mv = memoryview(data[start:].translate(REV8))
    out = {}
    state = 0
    at = start
    for x in sorted(set(positions)):
        state = binascii.crc_hqx(mv[at - start : x - start], state)
        out[x] = state
        at = x
    return out


_ZEROS_TABLES: dict[int, tuple[array, array]] = {}  # <= 265 lengths x 1 KiB


def _zeros_crc(k: int, v: int) -> int:
    """crc_hqx(bytes(k), v) in constant time. CRCs are linear over GF(2), so the CRC of a span
    starting from state I is the prefix difference plus this term: crc(T[a:b], I) =
    P[b] ^ crc(zeros(b - a), P[a] ^ I) with P[x] = crc(T[:x], 0). Tables per span length k
    (at most 265 lengths) are made on first use from 16 basis states."""
    t = _ZEROS_TABLES.get(k)
    if t is None:
        zeros = bytes(k)
        t = (array("H", bytes(512)), array("H", bytes(512)))
        for half, shift in ((0, 0), (1, 8)):
            basis = [binascii.crc_hqx(zeros, 1 << (b + shift)) for b in range(8)]
            tab = t[half]
            for x in range(1, 256):
                low = x & -x
                tab[x] = tab[x ^ low] ^ basis[low.bit_length() - 1]
        _ZEROS_TABLES[k] = t
    return t[0][v & 0xFF] ^ t[1][v >> 8]


def decode(frame: Frame) -> tuple[str, dict]:
    """(message name, fields) of a valid frame."""
    d = MSGS_BY_ID[frame.msgid]
    return d.name, unpack_payload(d, frame.payload)
