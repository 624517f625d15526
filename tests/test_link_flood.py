"""No starvation on a MAVLink link, the links built directly (no processes): what one datagram,
one poll, one peer and one command can cost the vehicle, and who may steer it.

- ``parse_datagram``: a datagram over ``DATAGRAM_LIMIT`` is refused unparsed and counted; the
  rest costs work linear in its length (no byte CRC'd more than twice, however many magic bytes
  it holds), and finds exactly the frames a byte-by-byte scan with a full CRC at every magic
  byte finds.
- ``VehicleLink.poll``: the autopilot's command is taken at the first poll whatever waits on the
  tools' socket; each poll reads a bounded number of the tools' datagrams in bounded time.
- Answers are rate-limited per peer; another peer is still answered.
- Non-finite and out-of-range commands are refused and counted; the autopilot side never sends
  a non-finite or out-of-range yaw rate, even for a network whose sums overflow.
- With an autopilot key, a process that takes the dead autopilot's port cannot steer; the user's
  key still covers the tools' links, and the two keys are not interchangeable."""

from __future__ import annotations

import binascii
import math
import os
import random
import select
import socket
import struct
import time

import numpy as np
import pymavlink.dialects.v20.common as mavdef
import pytest

from autopilot.link import AutopilotLink
from autopilot.network import LAYOUT_INDIVIDUAL, Network
from maps.wire import turn_to_yaw_rate, yaw_rate_to_turn
from sitl.mavlink_io import (
    AUTOPILOT_COMPID,
    CRC_EXTRA,
    DATAGRAM_LIMIT,
    GCS_COMPID,
    GCS_SYSID,
    MAX_BODY_YAW_RATE_RAD_S,
    MAX_FRAME,
    MSGS_BY_ID,
    VEHICLE_COMPID,
    Encoder,
    ParseCounters,
    Signer,
    decode,
    parse_datagram,
    ports_for,
    step_time_ms,
    swarm_port_span,
    x25crc,
    zenoh_port_for,
)
from sitl.params import MAX_STEPS, MAX_TURN_RAD
from sitl.vehicle_link import TOOLS_POLL_DATAGRAMS, VehicleLink
from sitl.vehicle_peers import ANSWER_BURST_FRAMES, ANSWER_FRAMES_PER_S
from sitl.vehicle_telemetry import Snapshot

USER_KEY = bytes(range(32))
AUTOPILOT_KEY = bytes(range(100, 132))
STEER = dict(target_system=1, target_component=VEHICLE_COMPID, type_mask=195, q=[1.0, 0.0, 0.0, 0.0])
CAPABILITIES = dict(
    target_system=1, target_component=1, command=mavdef.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, param1=1.0
)


# ---------------------------------------------------------------- parsing
def _v1_frame(msgid: int, payload: bytes, seq: int = 0) -> bytes:
    body = bytes((0xFE, len(payload), seq, 1, 1, msgid)) + payload
    return body + struct.pack("<H", x25crc(body[1:] + bytes((CRC_EXTRA[msgid],))))


def _scan_reference(data: bytes) -> list[bytes]:
    """The rule, written the obvious (quadratic) way: at each byte, a frame if it fits, is of a
    known message with a payload no longer than the message's, and its full CRC is good."""
    out, i, n = [], 0, len(data)
    while i < n:
        total = None
        if data[i] == 0xFD and i + 12 <= n and not data[i + 2] & ~0x01:
            plen = data[i + 1]
            total = 12 + plen + (13 if data[i + 2] & 0x01 else 0)
            msgid, crc_at = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16), i + 10 + plen
        elif data[i] == 0xFE and i + 8 <= n:
            plen = data[i + 1]
            total, msgid, crc_at = 8 + plen, data[i + 5], i + 6 + plen
        if (
            total is not None
            and i + total <= n
            and msgid in CRC_EXTRA
            and plen <= MSGS_BY_ID[msgid].unpacker.size
            and x25crc(data[i + 1 : crc_at] + bytes((CRC_EXTRA[msgid],)))
            == data[crc_at] | (data[crc_at + 1] << 8)
        ):
            out.append(data[i : i + total])
            i += total
        else:
            i += 1
    return out


def _worst_cases(n: int) -> dict[str, bytes]:
    """Datagrams of n bytes made of magic bytes: each byte a candidate, or every other byte a
    candidate that passes every check but the CRC (MAVLink 1 HEARTBEAT headers with plen 0), or
    MAVLink 2 FILE_TRANSFER_PROTOCOL headers (250-byte payload claimed) every 10 bytes."""
    ftp_header = bytes((0xFD, 250, 0, 0, 0, 1, 1, 110, 0, 0))
    return {
        "0xFE": b"\xfe" * n,
        "0xFD": b"\xfd" * n,
        "FE 00": (b"\xfe\x00" * n)[:n],
        "FTP headers": (ftp_header * n)[:n],
    }


def test_oversize_datagram_is_refused_unparsed_and_counted():
    c = ParseCounters()
    assert parse_datagram(b"\xfe" * 65507, c) == []
    assert c.oversize == 1 and c.junk_bytes == 0 and c.bad_crc == 0 and c.bad_length == 0
    frame = Encoder(1, 1).encode("HEARTBEAT", type=1)
    at_limit = bytes(DATAGRAM_LIMIT - len(frame)) + frame
    assert [f.raw for f in parse_datagram(at_limit, c)] == [frame]
    assert parse_datagram(b"\x00" + at_limit, c) == [] and c.oversize == 2


def test_parse_crc_work_is_linear_however_many_magic_bytes(monkeypatch):
    """The old parser CRC'd every candidate's claimed frame (65,507 candidates x ~260 bytes for
    a datagram of 0xFE, 532 ms); now the CRC work is one pass over the datagram, one byte per
    candidate and at most one refused frame read directly (MAX_FRAME), also behind valid frames."""
    real = binascii.crc_hqx
    crc_bytes = 0

    def counting(buf, value):
        nonlocal crc_bytes
        crc_bytes += len(buf)
        return real(buf, value)

    valid = Encoder(1, 1).encode("DISTANCE_SENSOR", current_distance=300, id=1) * 100  # 100 frames
    cases = {
        **_worst_cases(65507),
        "valid, then FTP headers": valid + _worst_cases(65507 - len(valid))["FTP headers"],
    }
    for name, data in cases.items():
        valid_bytes = len(valid) if name.startswith("valid") else 0
        parse_datagram(data, limit=None)  # makes the per-length tables, once per process
        crc_bytes = 0
        monkeypatch.setattr(binascii, "crc_hqx", counting)
        c = ParseCounters()
        frames = parse_datagram(data, c, limit=None)
        monkeypatch.setattr(binascii, "crc_hqx", real)
        candidates = data.count(0xFD) + data.count(0xFE)
        assert sum(len(f.raw) for f in frames) == valid_bytes == len(data) - c.junk_bytes, name
        assert crc_bytes <= len(data) + candidates + MAX_FRAME, (name, crc_bytes)


def test_worst_datagram_under_the_limit_parses_in_milliseconds():
    for name, data in _worst_cases(DATAGRAM_LIMIT).items():
        best = min(_timed(parse_datagram, data) for _ in range(5))
        assert best < 0.02, (name, best)  # measured ~1.7 ms; the 65,507-byte datagram took 532 ms


def _timed(fn, *args) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


def test_linear_parser_finds_exactly_what_the_byte_by_byte_scan_finds():
    rng = random.Random(11)
    plain = Encoder(1, 191)
    signed = Encoder(2, 1, Signer(USER_KEY, 4))
    valid = [
        plain.encode("SET_ATTITUDE_TARGET", time_boot_ms=147, body_yaw_rate=-1.25, **STEER),
        plain.encode("HEARTBEAT", type=1),
        plain.encode("DISTANCE_SENSOR", current_distance=1234, id=2),
        signed.encode("GLOBAL_POSITION_INT", lat=488566898, lon=-23617573, hdg=31700),
        signed.encode("COMMAND_ACK", command=185, result=0),
        _v1_frame(0, bytes(range(9))),
        _v1_frame(mavdef.MAVLINK_MSG_ID_DEBUG, bytes(9)),
    ]
    c = ParseCounters()
    found = 0
    for trial in range(4000):
        parts = []
        for _ in range(rng.randrange(1, 7)):
            kind = rng.randrange(5)
            if kind == 0:
                parts.append(bytes(rng.randrange(256) for _ in range(rng.randrange(0, 60))))
            elif kind == 1:
                parts.append(rng.choice(valid))
            elif kind == 2:
                m = bytearray(rng.choice(valid))
                m[rng.randrange(len(m))] ^= 1 << rng.randrange(8)
                parts.append(bytes(m))
            elif kind == 3:
                v = rng.choice(valid)
                parts.append(v[: rng.randrange(1, len(v))])
            else:
                parts.append(
                    bytes(
                        rng.choice([0xFD, 0xFE, 0x00, 0x01, 0x09, 0xFF]) for _ in range(rng.randrange(1, 40))
                    )
                )
        data = b"".join(parts)
        got = [f.raw for f in parse_datagram(data, c)]
        assert got == _scan_reference(data), (trial, data.hex())
        found += len(got)
    assert found > 3000 and c.bad_crc > 0 and c.unknown_msgid > 0 and c.bad_length > 0


# ---------------------------------------------------------------- the vehicle's link
def _udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    return s


class Rig:
    """A VehicleLink on ephemeral ports with an autopilot, an external tool and a ground station
    (test sockets) as its peers."""

    def __init__(self, signing_key: bytes | None = None, autopilot_key: bytes | None = None):
        self.ap, self.tool, self.gs = _udp(), _udp(), _udp()
        self.link = VehicleLink(
            0,
            0,
            [
                ("autopilot", self.ap.getsockname()),
                ("peer0", self.tool.getsockname()),
                ("gs", self.gs.getsockname()),
            ],
            signing_key,
            2.0,
            autopilot_bind_port=0,
            autopilot_key=autopilot_key,
        )
        self.tools_addr = self.link.sock.getsockname()
        self.autopilot_addr = self.link.autopilot_sock.getsockname()

    def close(self):
        self.link.close()
        for s in (self.ap, self.tool, self.gs):
            s.close()

    def arrived(self, sock: socket.socket, timeout: float = 5.0) -> None:
        """Wait until ``sock`` (one of the vehicle's) has a datagram to read."""
        ready, _, _ = select.select([sock], [], [], timeout)
        assert ready, "nothing arrived"

    def poll_until_idle(self, snap=None) -> list:
        """Poll until a poll finds both sockets empty; everything the polls returned."""
        out = []
        while True:
            stops = self.link.counters.poll_budget_stops
            out.extend(self.link.poll(snap))
            if (
                self.link.counters.poll_budget_stops == stops
                and not select.select(self.link.sockets, [], [], 0)[0]
            ):
                return out

    @staticmethod
    def received(sock: socket.socket, timeout: float = 0.2) -> list[tuple[str, dict]]:
        """Every message waiting on a test socket, decoded (waits ``timeout`` for the first)."""
        got = []
        sock.settimeout(timeout)
        try:
            while True:
                data = sock.recv(65535)
                got.extend(decode(fr) for fr in parse_datagram(data))
                sock.settimeout(0.05)
        except TimeoutError:
            return got


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def _snap() -> Snapshot:
    return Snapshot(
        k=3,
        time_boot_ms=step_time_ms(3),
        time_usec=0,
        lat_e7=0,
        lon_e7=0,
        hdg_cdeg=0,
        heading_rad=0.0,
        yaw_rate_rad_s=0.0,
        energy=5000.0,
        ranges_cm=(3001, 3001, 3001),
        system_status=4,
        errors_comm=0,
    )


def test_ports_give_the_autopilot_link_its_own_socket():
    for base in (14560, 20000):
        for count in (1, 4, 40):
            span = swarm_port_span(base, count)
            assert len(span) == len(set(span)) == 1 + 4 * count
            assert all(ports_for(base, i).vehicle_onboard in span for i in range(count))
            assert not {ports_for(base, i).external for i in range(count)} & set(span)
            assert zenoh_port_for(base) == span[0]
    assert ports_for(14560, 2).vehicle_onboard == 14584


def test_autopilot_command_is_taken_first_whatever_waits_on_the_tools_socket(rig):
    """The old poll read one socket until it was empty: a steady stream of requests kept the
    vehicle inside it, and the autopilot's command queued behind the stream."""
    gcs = Encoder(GCS_SYSID, GCS_COMPID)
    for _ in range(1000):
        rig.tool.sendto(gcs.encode("COMMAND_LONG", **CAPABILITIES), rig.tools_addr)
    rig.ap.sendto(
        Encoder(1, AUTOPILOT_COMPID).encode(
            "SET_ATTITUDE_TARGET", time_boot_ms=step_time_ms(3), body_yaw_rate=0.5, **STEER
        ),
        rig.autopilot_addr,
    )
    rig.arrived(rig.link.autopilot_sock)
    rig.arrived(rig.link.sock)
    got = rig.link.poll(_snap())
    assert [name for name, _, _ in got] == ["SET_ATTITUDE_TARGET"] and got[0][1]["body_yaw_rate"] == 0.5
    assert rig.link.parse.frames <= 1 + TOOLS_POLL_DATAGRAMS  # the steering frame and at most one budget
    assert rig.link.counters.poll_budget_stops == 1
    rig.poll_until_idle(_snap())
    handled = rig.link.parse.frames - 1
    assert handled > TOOLS_POLL_DATAGRAMS  # the rest was read by later polls
    assert (
        rig.link.counters.rate_limited
        + len([n for n, _ in rig.received(rig.tool) if n == "AUTOPILOT_VERSION"])
        == handled
    )


def test_each_poll_is_bounded_in_datagrams_and_time_by_costly_datagrams(rig):
    worst = _worst_cases(DATAGRAM_LIMIT)["FE 00"]
    for i in range(100):
        rig.tool.sendto(worst, rig.tools_addr)
        if i % 12 == 0:
            rig.tool.sendto(b"\xfe" * 65507, rig.tools_addr)  # 9 in all
    rig.arrived(rig.link.sock)
    durations = []  # CPU s of each poll (wall time would also count this process being descheduled)
    while True:
        before = rig.link.parse.bad_crc + rig.link.parse.oversize
        t0 = time.thread_time()
        rig.link.poll(None)
        durations.append(time.thread_time() - t0)
        if rig.link.parse.bad_crc + rig.link.parse.oversize == before:
            break
    assert rig.link.parse.oversize == 9
    alone = ParseCounters()
    parse_datagram(worst, alone)
    assert (
        alone.bad_crc > 1000 and rig.link.parse.bad_crc == 100 * alone.bad_crc
    )  # every datagram parsed whole
    assert max(durations) < 0.05, durations  # 2 ms budget + one datagram (~2 ms)


def test_answers_are_rate_limited_per_peer_and_another_peer_is_still_answered(rig):
    gcs = Encoder(GCS_SYSID, GCS_COMPID)
    sent = 0
    answers = []
    t0 = time.monotonic()
    for _ in range(5):  # batches that fit the socket buffers, each read to the end
        for _ in range(500):
            rig.tool.sendto(gcs.encode("COMMAND_LONG", **CAPABILITIES), rig.tools_addr)
        sent += 500
        rig.arrived(rig.link.sock)
        rig.poll_until_idle(_snap())
        answers += rig.received(rig.tool)
    elapsed = time.monotonic() - t0
    acks = [f for n, f in answers if n == "COMMAND_ACK"]
    allowed = ANSWER_BURST_FRAMES + ANSWER_FRAMES_PER_S * elapsed
    assert rig.link.parse.frames == sent and rig.link.counters.rate_limited + len(acks) == sent
    assert len(answers) <= allowed + 2  # (an answer is never cut short: one may overdraw by its 2 frames)
    assert rig.link.counters.rate_limited >= sent - allowed / 2
    # The ground station's link has its own budget.
    rig.gs.sendto(
        gcs.encode("PARAM_REQUEST_READ", target_system=1, target_component=1, param_id=b"", param_index=4),
        rig.tools_addr,
    )
    rig.arrived(rig.link.sock)
    rig.poll_until_idle(_snap())
    assert [f["param_index"] for n, f in rig.received(rig.gs) if n == "PARAM_VALUE"] == [4]


def _float32_after(v: float) -> float:
    bits = struct.unpack("<I", struct.pack("<f", v))[0]
    return struct.unpack("<f", struct.pack("<I", bits + 1))[0]


def test_yaw_rate_bound_is_what_a_valid_autopilot_sends_at_most():
    assert MAX_BODY_YAW_RATE_RAD_S == float(turn_to_yaw_rate(MAX_TURN_RAD))
    assert MAX_BODY_YAW_RATE_RAD_S == -float(turn_to_yaw_rate(-MAX_TURN_RAD))
    assert abs(yaw_rate_to_turn(MAX_BODY_YAW_RATE_RAD_S)) <= MAX_TURN_RAD


def test_nonfinite_and_out_of_range_commands_are_refused_and_counted(rig):
    ap = Encoder(1, AUTOPILOT_COMPID)
    gcs = Encoder(GCS_SYSID, GCS_COMPID)
    beyond = _float32_after(MAX_BODY_YAW_RATE_RAD_S)
    bad_rates = [math.nan, math.inf, -math.inf, beyond, -beyond, 1e30]
    good_rates = [MAX_BODY_YAW_RATE_RAD_S, -MAX_BODY_YAW_RATE_RAD_S, 0.0]
    for k, rate in enumerate(bad_rates + good_rates):
        rig.ap.sendto(
            ap.encode("SET_ATTITUDE_TARGET", time_boot_ms=step_time_ms(k), body_yaw_rate=rate, **STEER),
            rig.autopilot_addr,
        )
    bad_steps = [math.nan, math.inf, -1.0, MAX_STEPS + 1.0]
    for step in bad_steps + [5.0]:
        rig.ap.sendto(
            ap.encode(
                "COMMAND_LONG",
                target_system=1,
                target_component=1,
                command=mavdef.MAV_CMD_DO_FLIGHTTERMINATION,
                param1=1.0,
                param2=step,
            ),
            rig.autopilot_addr,
        )
    nan = math.nan
    bad_tool_commands = [
        (mavdef.MAV_CMD_SET_MESSAGE_INTERVAL, dict(param1=nan, param2=1e6)),
        (mavdef.MAV_CMD_SET_MESSAGE_INTERVAL, dict(param1=33.0, param2=math.inf)),
        (mavdef.MAV_CMD_GET_MESSAGE_INTERVAL, dict(param1=nan)),
        (mavdef.MAV_CMD_REQUEST_MESSAGE, dict(param1=-math.inf)),
    ]
    for cmd, params in bad_tool_commands:
        rig.tool.sendto(
            gcs.encode("COMMAND_LONG", target_system=1, target_component=1, command=cmd, **params),
            rig.tools_addr,
        )
    # NaN in params the command does not read is MAVLink's "unset": answered as usual.
    rig.tool.sendto(
        gcs.encode("COMMAND_LONG", **{**CAPABILITIES, **{f"param{i}": nan for i in range(2, 8)}}),
        rig.tools_addr,
    )
    rig.arrived(rig.link.sock)
    got = rig.poll_until_idle(_snap())
    steer = [f["body_yaw_rate"] for n, f, _ in got if n == "SET_ATTITUDE_TARGET"]
    tags = [f["param2"] for n, f, _ in got if n == "COMMAND_LONG"]
    assert steer == good_rates and tags == [5.0]
    assert rig.link.counters.bad_commands == len(bad_rates) + len(bad_steps) + len(bad_tool_commands)
    denied = [f["command"] for n, f in rig.received(rig.ap) if n == "COMMAND_ACK"]
    assert denied == [mavdef.MAV_CMD_DO_FLIGHTTERMINATION] * len(bad_steps)
    answers = rig.received(rig.tool)
    assert [(f["command"], f["result"]) for n, f in answers if n == "COMMAND_ACK"] == (
        [(cmd, mavdef.MAV_RESULT_DENIED) for cmd, _ in bad_tool_commands]
        + [(mavdef.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mavdef.MAV_RESULT_ACCEPTED)]
    )
    assert rig.link.stats()["bad_commands"] == rig.link.counters.bad_commands


def test_autopilot_never_sends_a_nonfinite_or_out_of_range_yaw_rate():
    vehicle = _udp()
    link = AutopilotLink(0, 0, vehicle.getsockname(), None)
    try:
        # Where a non-finite turn comes from: sums that overflow (inf / (1 + inf) in the activation).
        turn, _ = Network(np.full(LAYOUT_INDIVIDUAL.genome_length, 1e308), LAYOUT_INDIVIDUAL).decide(
            np.array([0.3, 1.0, 0.0, 1.0, 0.5, 0.0, 0.2])
        )
        assert math.isnan(turn)
        finite = [float(turn_to_yaw_rate(t)) for t in np.linspace(-MAX_TURN_RAD, MAX_TURN_RAD, 41)]
        sent = [float(turn_to_yaw_rate(turn)), math.inf, -math.inf, 1e30, -3.0] + finite
        for k, rate in enumerate(sent):
            link.steer(k, rate)
        got = [f["body_yaw_rate"] for n, f in Rig.received(vehicle) if n == "SET_ATTITUDE_TARGET"]
        m = MAX_BODY_YAW_RATE_RAD_S
        assert got == [0.0, 0.0, 0.0, m, -m] + finite  # a finite network's rates unchanged, bit for bit
        assert link.counters.nonfinite_yaw_rate == 3 and link.counters.clipped_yaw_rate == 2
    finally:
        link.close()
        vehicle.close()


def test_autopilot_key_refuses_a_squatter_on_the_dead_autopilots_port():
    """Without a key the autopilot's source port was its only credential: a process that bound
    it 6 ms after the autopilot died flew 61 of 82 steps on its yaw."""
    rig = Rig(signing_key=USER_KEY, autopilot_key=AUTOPILOT_KEY)
    ap_port = rig.ap.getsockname()[1]
    rig.ap.close()  # the link is built by AutopilotLink on this port instead
    autopilot = AutopilotLink(0, ap_port, rig.autopilot_addr, USER_KEY, autopilot_key=AUTOPILOT_KEY)
    try:
        # The vehicle's telemetry reaches the autopilot, signed with the autopilot key.
        snap = _snap()
        rig.link.telemetry(snap, flying=True, only=rig.link.peers[0])
        select.select([autopilot.sock], [], [], 5.0)
        autopilot.poll()
        assert autopilot.steps[3].complete() and autopilot.counters.bad_signature == 0
        autopilot.steer(3, 0.25)
        rig.arrived(rig.link.autopilot_sock)
        got = rig.link.poll(snap)
        assert [(n, f["body_yaw_rate"]) for n, f, _ in got] == [("SET_ATTITUDE_TARGET", 0.25)]

        legit = Encoder(1, AUTOPILOT_COMPID, Signer(AUTOPILOT_KEY, 1))
        captured = legit.encode(
            "SET_ATTITUDE_TARGET", time_boot_ms=step_time_ms(4), body_yaw_rate=2.0, **STEER
        )
        autopilot.sock.sendto(captured, rig.autopilot_addr)  # the autopilot's last command, seen by all
        rig.arrived(rig.link.autopilot_sock)
        assert [f["body_yaw_rate"] for n, f, _ in rig.link.poll(snap)] == [2.0]

        # The autopilot dies; another process takes its port at once.
        autopilot.close()
        squatter = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        squatter.bind(("127.0.0.1", ap_port))
        rig.ap = squatter
        for enc in (
            Encoder(1, AUTOPILOT_COMPID),
            Encoder(1, AUTOPILOT_COMPID, Signer(USER_KEY, 0)),
            Encoder(1, AUTOPILOT_COMPID, Signer(os.urandom(32), 0)),
        ):
            squatter.sendto(
                enc.encode("SET_ATTITUDE_TARGET", time_boot_ms=step_time_ms(4), body_yaw_rate=-2.0, **STEER),
                rig.autopilot_addr,
            )
        squatter.sendto(captured, rig.autopilot_addr)  # replayed
        squatter.sendto(
            Encoder(1, AUTOPILOT_COMPID).encode(
                "COMMAND_LONG",
                target_system=1,
                target_component=1,
                command=mavdef.MAV_CMD_DO_FLIGHTTERMINATION,
                param1=1.0,
                param2=4.0,
            ),
            rig.autopilot_addr,
        )
        rig.arrived(rig.link.autopilot_sock)
        assert rig.poll_until_idle(snap) == []
        c = rig.link.counters
        assert (c.unsigned, c.bad_signature, c.replay, c.autopilot_link_refused) == (2, 2, 1, 5)

        # The user's key still covers the tools' links, and only it does.
        for enc, expect in (
            (Encoder(GCS_SYSID, GCS_COMPID, Signer(USER_KEY, 3)), [2]),
            (Encoder(GCS_SYSID, GCS_COMPID, Signer(AUTOPILOT_KEY, 3)), []),
        ):
            rig.tool.sendto(
                enc.encode(
                    "PARAM_REQUEST_READ", target_system=1, target_component=1, param_id=b"", param_index=2
                ),
                rig.tools_addr,
            )
            rig.arrived(rig.link.sock)
            rig.poll_until_idle(snap)
            assert [f["param_index"] for n, f in rig.received(rig.tool) if n == "PARAM_VALUE"] == expect
        assert c.bad_signature == 3 and c.autopilot_link_refused == 5
    finally:
        autopilot.close()
        rig.close()
