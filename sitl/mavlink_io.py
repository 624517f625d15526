"""MAVLink 2 on the swarm's UDP links: ports, simulated time, frame encoding, parsing and signing.

Shared by the vehicle (``sitl.vehicle``), its onboard autopilot (``autopilot.link``) and the
ground station (``ground_station.fly_cmd``). It imports pymavlink's message definitions (ids,
CRC extras, payload layouts) and nothing of the world model.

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

Ports: instance I of a swarm with base port P uses ``ports_for(P, I)``:
  P + 10·I      the vehicle's socket for the ground station and external tools
  P + 10·I + 1  its autopilot's socket (telemetry to the autopilot, commands from it)
  P + 10·I + 2  the ground station's socket for this vehicle (``mav-gs fly``)
  P + 10·I + 3  an optional external tool (MAVProxy, QGroundControl) when configured as a peer
  P + 10·I + 4  the vehicle's socket for its own autopilot's link, and nothing else: the
                autopilot's commands never queue behind a ground station's or a tool's traffic
and the swarm's zenoh router listens on P + 9 (no instance uses a port ending in 5..9 of its
decade, so P + 9 is free for every swarm size).

Simulated time: state k of an episode is at ``step_time_us(k)`` µs after boot; every MAVLink
time field carries simulated time, and a command names its step by ``time_boot_ms``.
"""

from __future__ import annotations

import binascii
import hashlib
import re
import struct
import time
from array import array
from dataclasses import dataclass, field
from typing import NamedTuple

import pymavlink.dialects.v20.common as mavdef

from sitl.params import MAX_TURN_RAD, STEP_S

DEFAULT_BASE_PORT = 14560
GCS_PORT = 14550  # the port ground-control stations listen on by default (mav-swarm up --gcs)
ZENOH_PORT_OFFSET = 9
GCS_SYSID = 255
GCS_COMPID = mavdef.MAV_COMP_ID_MISSIONPLANNER
VEHICLE_COMPID = mavdef.MAV_COMP_ID_AUTOPILOT1
AUTOPILOT_COMPID = mavdef.MAV_COMP_ID_ONBOARD_COMPUTER
MAX_DATAGRAM = 65535
PACK_LIMIT = 1400  # bytes of frames packed into one datagram
MAX_FRAME = 280  # bytes of the longest MAVLink 2 frame (255-byte payload, signed)
# Datagrams longer than this are refused unparsed. This project packs at most PACK_LIMIT bytes;
# pymavlink, MAVProxy and QGroundControl send one frame (<= MAX_FRAME) per datagram; the limit
# leaves room for a packer that fills a 1,500-byte Ethernet MTU, and caps a datagram's parse cost.
DATAGRAM_LIMIT = 2048


class Ports(NamedTuple):
    vehicle: int  # the vehicle's socket for the ground station and external tools
    autopilot: int  # the autopilot's own socket
    gs: int  # the ground station's socket
    external: int  # an external tool's socket (the tool binds it)
    vehicle_onboard: int  # the vehicle's socket for its autopilot's link only


def ports_for(base_port: int, instance: int) -> Ports:
    """The one place that maps (base port, instance) to ports: P + 10·I (+1, +2, +3, +4)."""
    p = int(base_port) + 10 * int(instance)
    return Ports(p, p + 1, p + 2, p + 3, p + 4)


def zenoh_port_for(base_port: int) -> int:
    return int(base_port) + ZENOH_PORT_OFFSET


def sysid_for(instance: int) -> int:
    return int(instance) + 1


def swarm_port_span(base_port: int, count: int, *, gs: bool = True) -> list[int]:
    """The ports a swarm of ``count`` vehicles at ``base_port`` binds (the external-tool port is
    the tool's to bind, so it is not among them)."""
    ports = [zenoh_port_for(base_port)]
    for i in range(count):
        p = ports_for(base_port, i)
        ports.extend(
            (p.vehicle, p.autopilot, p.gs, p.vehicle_onboard)
            if gs
            else (p.vehicle, p.autopilot, p.vehicle_onboard)
        )
    return ports


# ---------------------------------------------------------------- simulated time
STEP_US = STEP_S * 1e6


def step_time_us(k: int) -> int:
    """Simulated µs since boot of state k (rounded half up)."""
    return int(k * STEP_US + 0.5)


def step_time_ms(k: int) -> int:
    """Simulated ms since boot of state k: the ``time_boot_ms`` that names step k."""
    return int(k * STEP_US / 1000.0 + 0.5)


def step_of_time_ms(time_boot_ms: int) -> int:
    """Inverse of ``step_time_ms`` (steps are ~147 ms apart, so rounding is unambiguous)."""
    return int(time_boot_ms * 1000.0 / STEP_US + 0.5)


def steps_for_interval_us(interval_us: float) -> int:
    """A message interval (µs) as a whole number of steps, at least one step."""
    return max(1, int(interval_us / STEP_US + 0.5))


STEPS_PER_SECOND = steps_for_interval_us(1e6)  # 7: "1 Hz" in simulated time

# The largest |SET_ATTITUDE_TARGET.body_yaw_rate| a valid autopilot sends (rad/s): the float32 of
# MAX_TURN_RAD / STEP_S, exactly what ``maps.wire.turn_to_yaw_rate`` makes of the largest turn
# (about 2.3808 rad/s, 136.4 deg/s). The vehicle refuses anything beyond it, and anything
# non-finite; the autopilot never sends either (``autopilot.link``).
MAX_BODY_YAW_RATE_RAD_S = float(struct.unpack("<f", struct.pack("<f", MAX_TURN_RAD / STEP_S))[0])


# ---------------------------------------------------------------- CRC-16/MCRF4XX
_REV8 = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))


def x25crc(data: bytes, crc: int = 0xFFFF) -> int:
    """MAVLink's CRC-16/MCRF4XX in C speed: the reflected CCITT CRC equals the bit-reversed
    non-reflected one (``binascii.crc_hqx``) over bit-reversed bytes."""
    r = binascii.crc_hqx(data.translate(_REV8), _rev16(crc))
    return _rev16(r)


def _rev16(v: int) -> int:
    return (_REV8[v & 0xFF] << 8) | _REV8[v >> 8]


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


def unpack_payload(d: MsgDef, payload: bytes) -> dict:
    """Fields of a (possibly truncated) MAVLink 2 payload; arrays as lists, chars as bytes
    without trailing NULs."""
    size = d.unpacker.size
    if len(payload) < size:
        payload = payload + bytes(size - len(payload))
    t = d.unpacker.unpack_from(payload)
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


# ---------------------------------------------------------------- signing
SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z, MAVLink 2's signing epoch
REPLAY_WINDOW_10US = 60 * 100_000  # a new stream may start at most a minute behind the newest


def load_signing_key(path) -> bytes:
    """A 32-byte MAVLink 2 secret key from a file: 32 raw bytes, 64 hex digits, or else a
    passphrase whose SHA-256 is the key (what MAVProxy's ``signing setup`` does)."""
    with open(path, "rb") as fh:
        data = fh.read()
    if len(data) == 32:
        return data
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (ValueError, UnicodeDecodeError):
            pass
    if not text:
        raise ValueError(f"{path}: empty signing key file")
    return hashlib.sha256(text).digest()


def _now_10us() -> int:
    return int((time.time() - SIGNING_EPOCH_UNIX_S) * 100_000)


class Signer:
    """Signs outgoing frames of one link (its own link id, a strictly increasing timestamp)."""

    def __init__(self, key: bytes, link_id: int):
        self.key = key
        self.link_id = link_id & 0xFF
        self.timestamp = _now_10us()

    def sign(self, frame_wo_sig: bytes) -> bytes:
        self.timestamp = max(self.timestamp + 1, _now_10us())
        tail = bytes((self.link_id,)) + self.timestamp.to_bytes(6, "little")
        sig = hashlib.sha256(self.key + frame_wo_sig + tail).digest()[:6]
        return frame_wo_sig + tail + sig


class SignatureChecker:
    """Checks incoming signed frames: a good signature, and a timestamp newer than the last one
    accepted on that (system, component, link) stream. Only accepted frames move a stream's
    timestamp, so a forged frame (bad signature) can never lock the legitimate sender out."""

    def __init__(self, key: bytes):
        self.key = key
        self.last: dict[tuple[int, int, int], int] = {}
        self.newest = 0

    def check(self, raw: bytes, sysid: int, compid: int) -> str:
        """'ok', 'unsigned', 'bad_signature' or 'replay' for one whole frame."""
        if raw[0] != 0xFD or not raw[2] & 0x01 or len(raw) < 25:
            return "unsigned"
        link_id = raw[-13]
        ts = int.from_bytes(raw[-12:-6], "little")
        if hashlib.sha256(self.key + raw[:-6]).digest()[:6] != raw[-6:]:
            return "bad_signature"
        stream = (sysid, compid, link_id)
        last = self.last.get(stream)
        if last is not None:
            if ts <= last:
                return "replay"
        elif ts + REPLAY_WINDOW_10US < self.newest:
            return "replay"
        self.last[stream] = ts
        if ts > self.newest:
            self.newest = ts
        return "ok"


# ---------------------------------------------------------------- encoding
_HDR2 = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_EXTRA_BYTE = [bytes((b,)) for b in range(256)]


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
        frame = body + _CRC.pack(x25crc(body[1:] + _EXTRA_BYTE[d.crc_extra]))
        if self.signer is not None:
            frame = self.signer.sign(frame)
        return frame

    def encode(self, name: str, **values) -> bytes:
        d = MSGS[name]
        return self.frame_payload(d, pack_payload(d, values))


# ---------------------------------------------------------------- parsing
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
_REV_EXTRA_BYTE = [bytes((_REV8[b],)) for b in range(256)]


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
    if x25crc(data[j + 1 : crc_at] + _EXTRA_BYTE[extra]) != data[crc_at] | (data[crc_at + 1] << 8):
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
        if binascii.crc_hqx(_REV_EXTRA_BYTE[extra], s) != _rev16(data[crc_at] | (data[crc_at + 1] << 8)):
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
    mv = memoryview(data[start:].translate(_REV8))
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


def parse_hostport(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


def is_loopback(host: str) -> bool:
    return host == "localhost" or host.startswith("127.")
