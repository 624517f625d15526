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

Ports: instance I of a swarm with base port P uses ``ports_for(P, I)``:
  P + 10·I      the vehicle's MAVLink socket (it receives every link's traffic here)
  P + 10·I + 1  its autopilot's socket (telemetry to the autopilot, commands from it)
  P + 10·I + 2  the ground station's socket for this vehicle (``mav-gs fly``)
  P + 10·I + 3  an optional external tool (MAVProxy, QGroundControl) when configured as a peer
and the swarm's zenoh router listens on P + 9 (no instance uses a port ending in 4..9 of its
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
from dataclasses import dataclass, field
from typing import NamedTuple

import pymavlink.dialects.v20.common as mavdef

from sitl.params import STEP_S

DEFAULT_BASE_PORT = 14560
ZENOH_PORT_OFFSET = 9
GCS_SYSID = 255
GCS_COMPID = mavdef.MAV_COMP_ID_MISSIONPLANNER
VEHICLE_COMPID = mavdef.MAV_COMP_ID_AUTOPILOT1
AUTOPILOT_COMPID = mavdef.MAV_COMP_ID_ONBOARD_COMPUTER
MAX_DATAGRAM = 65535
PACK_LIMIT = 1400  # bytes of frames packed into one datagram


class Ports(NamedTuple):
    vehicle: int
    autopilot: int
    gs: int
    external: int


def ports_for(base_port: int, instance: int) -> Ports:
    """The one place that maps (base port, instance) to ports: P + 10·I (+1, +2, +3)."""
    p = int(base_port) + 10 * int(instance)
    return Ports(p, p + 1, p + 2, p + 3)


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
        ports.extend((p.vehicle, p.autopilot, p.gs) if gs else (p.vehicle, p.autopilot))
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
            out[name] = list(t[at:at + count])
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
        body = _HDR2.pack(0xFD, len(payload), flags, 0, self.seq, self.sysid, self.compid, d.id & 0xFFFF,
                          d.id >> 16) + payload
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

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def parse_datagram(data: bytes, counters: ParseCounters | None = None) -> list[Frame]:
    """Every valid MAVLink 1 or 2 frame in one datagram, in order. Nothing carries over between
    datagrams; after a magic byte that begins no valid frame the scan resumes at the next byte."""
    c = counters if counters is not None else ParseCounters()
    out = []
    n = len(data)
    i = 0
    while i < n:
        j2 = data.find(b"\xfd", i)
        j1 = data.find(b"\xfe", i)
        if j2 < 0 and j1 < 0:
            c.junk_bytes += n - i
            break
        j = j1 if j2 < 0 or (0 <= j1 < j2) else j2
        c.junk_bytes += j - i
        fr = _frame_at(data, j, n, c)
        if fr is None:
            c.junk_bytes += 1
            i = j + 1
            continue
        out.append(fr)
        c.frames += 1
        i = j + len(fr.raw)
    return out


def _frame_at(data: bytes, j: int, n: int, c: ParseCounters) -> Frame | None:
    if data[j] == 0xFD:
        if j + 12 > n:
            return None
        plen, iflags = data[j + 1], data[j + 2]
        if iflags & ~0x01:
            return None  # an incompatibility flag we do not know: the frame must be dropped
        total = 12 + plen + (13 if iflags & 0x01 else 0)
        if j + total > n:
            return None
        msgid = data[j + 7] | (data[j + 8] << 8) | (data[j + 9] << 16)
        extra = CRC_EXTRA.get(msgid)
        if extra is None:
            c.unknown_msgid += 1
            return None
        end = j + 10 + plen
        crc = data[end] | (data[end + 1] << 8)
        if x25crc(data[j + 1:end] + _EXTRA_BYTE[extra]) != crc:
            c.bad_crc += 1
            return None
        return Frame(msgid, data[j + 5], data[j + 6], data[j + 4], bytes(data[j + 10:end]),
                     bytes(data[j:j + total]), bool(iflags & 0x01))
    # MAVLink 1
    if j + 8 > n:
        return None
    plen = data[j + 1]
    total = 8 + plen
    if j + total > n:
        return None
    msgid = data[j + 5]
    extra = CRC_EXTRA.get(msgid)
    if extra is None:
        c.unknown_msgid += 1
        return None
    end = j + 6 + plen
    crc = data[end] | (data[end + 1] << 8)
    if x25crc(data[j + 1:end] + _EXTRA_BYTE[extra]) != crc:
        c.bad_crc += 1
        return None
    return Frame(msgid, data[j + 3], data[j + 4], data[j + 2], bytes(data[j + 6:end]),
                 bytes(data[j:j + total]), False)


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
