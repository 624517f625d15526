"""The swarm's MAVLink 2 layer (``sitl.mavlink_io``): frames byte-identical to pymavlink's,
signatures both ways, a parser that no datagram can crash or make lose a later valid frame,
the replay and lock-out rules of signing, ports and simulated time."""

from __future__ import annotations

import math
import os
import random

import pymavlink.dialects.v20.common as mavdef
import pytest

from sitl.mavlink_io import (
    MSGS,
    Encoder,
    ParseCounters,
    SignatureChecker,
    Signer,
    decode,
    pack_datagrams,
    parse_datagram,
    ports_for,
    step_of_time_ms,
    step_time_ms,
    x25crc,
    zenoh_port_for,
)
from sitl.vehicle_telemetry import SONAR_ORIENTATIONS, sensor_orientation

KEY = bytes(range(32))

# Field values of every message the swarm sends, as pymavlink's message classes take them.
SAMPLES = {
    "HEARTBEAT": dict(type=1, autopilot=0, base_mode=137, custom_mode=0, system_status=4, mavlink_version=3),
    "SYS_STATUS": dict(
        onboard_control_sensors_present=33554725,
        onboard_control_sensors_enabled=33554725,
        onboard_control_sensors_health=33554725,
        load=0,
        voltage_battery=12345,
        current_battery=-1,
        battery_remaining=87,
        drop_rate_comm=0,
        errors_comm=3,
        errors_count1=0,
        errors_count2=0,
        errors_count3=0,
        errors_count4=0,
    ),
    "BATTERY_STATUS": dict(
        id=0,
        battery_function=1,
        type=1,
        temperature=32767,
        voltages=[12345] + [65535] * 9,
        current_battery=-1,
        current_consumed=-1,
        energy_consumed=654,
        battery_remaining=87,
        time_remaining=300,
        charge_state=1,
    ),
    "SYSTEM_TIME": dict(time_unix_usec=1230768000_000_000 + 146618, time_boot_ms=147),
    "GPS_RAW_INT": dict(
        time_usec=146618,
        fix_type=3,
        lat=488566898,
        lon=23617573,
        alt=20000,
        eph=100,
        epv=100,
        vel=1528,
        cog=31700,
        satellites_visible=12,
    ),
    "GLOBAL_POSITION_INT": dict(
        time_boot_ms=147,
        lat=488566898,
        lon=-23617573,
        alt=20000,
        relative_alt=20000,
        vx=1117,
        vy=-1042,
        vz=0,
        hdg=31700,
    ),
    "ATTITUDE": dict(
        time_boot_ms=147, roll=0.25, pitch=0.0, yaw=-1.5, rollspeed=0.0, pitchspeed=0.0, yawspeed=2.38
    ),
    "VFR_HUD": dict(airspeed=15.277, groundspeed=15.277, heading=317, throttle=50, alt=20.0, climb=0.0),
    "DISTANCE_SENSOR": dict(
        time_boot_ms=147,
        min_distance=0,
        max_distance=3000,
        current_distance=1234,
        type=1,
        id=2,
        orientation=1,
        covariance=255,
        horizontal_fov=0.0,
        vertical_fov=0.0,
        quaternion=[0.0, 0.0, 0.0, 0.0],
        signal_quality=0,
    ),
    "STATUSTEXT": dict(severity=4, text=b"MAV 2: failsafe at step 12: autopilot silent", id=0, chunk_seq=0),
    "COMMAND_LONG": dict(
        target_system=3,
        target_component=1,
        command=185,
        confirmation=0,
        param1=1.0,
        param2=412.0,
        param3=0.0,
        param4=0.0,
        param5=0.0,
        param6=0.0,
        param7=0.0,
    ),
    "COMMAND_ACK": dict(
        command=185, result=0, progress=0, result_param2=412, target_system=3, target_component=191
    ),
    "SET_ATTITUDE_TARGET": dict(
        time_boot_ms=60407,
        target_system=3,
        target_component=1,
        type_mask=195,
        q=[1.0, 0.0, 0.0, 0.0],
        body_roll_rate=0.0,
        body_pitch_rate=0.0,
        body_yaw_rate=-1.9871234,
        thrust=0.0,
    ),
    "PARAM_VALUE": dict(
        param_id=b"SIM_STEP_S", param_value=0.1466, param_type=9, param_count=9, param_index=1
    ),
    "MISSION_COUNT": dict(target_system=255, target_component=190, count=0, mission_type=0),
}


def _pymavlink_frame(name: str, fields: dict, seq: int, signing_key: bytes | None = None) -> bytes:
    mav = mavdef.MAVLink(None, srcSystem=3, srcComponent=1)
    mav.seq = seq
    if signing_key is not None:
        mav.signing.secret_key = signing_key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 0
        mav.signing.timestamp = 1
    cls = mavdef.mavlink_map[MSGS[name].id]
    msg = cls(**fields)
    return msg.pack(mav)


@pytest.mark.parametrize("name", list(SAMPLES))
def test_frames_equal_pymavlink(name):
    fields = SAMPLES[name]
    enc = Encoder(3, 1)
    enc.seq = 77
    ours = enc.encode(name, **fields)
    assert ours == _pymavlink_frame(name, fields, 77)
    frames = parse_datagram(ours)
    assert len(frames) == 1 and frames[0].raw == ours
    got_name, got = decode(frames[0])
    assert got_name == name
    for k, v in fields.items():
        if isinstance(v, float):
            assert got[k] == pytest.approx(v, rel=1e-6)
        elif isinstance(v, list):
            assert got[k] == pytest.approx(v, rel=1e-6)
        else:
            assert got[k] == v, k


def test_crc_matches_pymavlink():
    from pymavlink.generator.mavcrc import x25crc_slow

    rng = random.Random(1)
    for _ in range(300):
        b = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 300)))
        assert x25crc(b) == x25crc_slow(b).crc


def test_our_signatures_verify_in_pymavlink_and_theirs_in_ours():
    enc = Encoder(3, 1, Signer(KEY, 5))
    frame = enc.encode("GLOBAL_POSITION_INT", **SAMPLES["GLOBAL_POSITION_INT"])
    mav = mavdef.MAVLink(None)
    mav.signing.secret_key = KEY
    msg = mav.parse_char(frame)
    assert msg is not None and msg.get_type() == "GLOBAL_POSITION_INT" and msg.get_signed()
    theirs = _pymavlink_frame("COMMAND_LONG", SAMPLES["COMMAND_LONG"], 3, signing_key=KEY)
    fr = parse_datagram(theirs)[0]
    assert SignatureChecker(KEY).check(fr.raw, fr.sysid, fr.compid) == "ok"


def test_signing_refuses_unsigned_wrong_key_and_replay_and_cannot_be_locked_out():
    checker = SignatureChecker(KEY)
    good = Encoder(3, 191, Signer(KEY, 0))
    forger = Encoder(3, 191, Signer(os.urandom(32), 0))
    plain = Encoder(3, 191)
    f1 = good.encode("HEARTBEAT", **SAMPLES["HEARTBEAT"])
    assert checker.check(f1, 3, 191) == "ok"
    assert checker.check(f1, 3, 191) == "replay"  # the same frame again
    assert checker.check(plain.encode("HEARTBEAT", **SAMPLES["HEARTBEAT"]), 3, 191) == "unsigned"
    # A forged frame claiming a far-future timestamp on the legitimate stream...
    forger.signer.timestamp += 10**12
    assert checker.check(forger.encode("HEARTBEAT", **SAMPLES["HEARTBEAT"]), 3, 191) == "bad_signature"
    # ...does not move the stream's timestamp: the legitimate sender's next frame is accepted.
    assert checker.check(good.encode("HEARTBEAT", **SAMPLES["HEARTBEAT"]), 3, 191) == "ok"
    # A tampered payload breaks the signature (the CRC is recomputed, so only the signature notices).
    f3 = bytearray(good.encode("HEARTBEAT", **SAMPLES["HEARTBEAT"]))
    f3[12] ^= 0x40
    assert checker.check(bytes(f3), 3, 191) == "bad_signature"


def test_no_datagram_crashes_the_parser_or_costs_a_later_valid_frame():
    rng = random.Random(7)
    enc = Encoder(1, 191)
    valid = enc.encode("SET_ATTITUDE_TARGET", **SAMPLES["SET_ATTITUDE_TARGET"])
    c = ParseCounters()
    for trial in range(3000):
        kind = trial % 4
        if kind == 0:
            junk = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 80)))
        elif kind == 1:
            junk = valid[: rng.randrange(1, len(valid))]  # truncated
        elif kind == 2:
            m = bytearray(valid)
            m[rng.randrange(len(m))] ^= 1 << rng.randrange(8)  # one flipped bit
            junk = bytes(m)
        else:
            junk = bytes(rng.choice([0xFD, 0xFE, 0x00, 0xFF]) for _ in range(rng.randrange(1, 40)))
        alone = parse_datagram(junk, c)
        assert all(f.raw != valid for f in alone) or junk == valid
        got = parse_datagram(junk + valid, c)  # a valid frame right after the junk, same datagram
        assert got and got[-1].raw == valid, (trial, junk.hex())
    assert c.bad_crc > 0 and c.junk_bytes > 0


def test_several_frames_per_datagram():
    enc = Encoder(2, 1)
    frames = [enc.encode("DISTANCE_SENSOR", **{**SAMPLES["DISTANCE_SENSOR"], "id": i}) for i in range(3)] * 40
    dgs = pack_datagrams(frames)
    assert len(dgs) > 1 and all(len(d) <= 1400 for d in dgs)
    assert [f.raw for d in dgs for f in parse_datagram(d)] == frames


def test_ports_and_simulated_time():
    assert ports_for(14560, 0) == (14560, 14561, 14562, 14563, 14564)
    assert ports_for(14560, 3).vehicle == 14590
    assert zenoh_port_for(14560) == 14569
    for k in range(0, 2400):
        assert step_of_time_ms(step_time_ms(k)) == k


def test_sonar_orientations():
    assert [o for o, _ in SONAR_ORIENTATIONS] == [
        mavdef.MAV_SENSOR_ROTATION_YAW_315,
        mavdef.MAV_SENSOR_ROTATION_NONE,
        mavdef.MAV_SENSOR_ROTATION_YAW_45,
    ]
    orient, q = sensor_orientation(math.radians(30.0))
    assert orient == mavdef.MAV_SENSOR_ROTATION_CUSTOM
    assert q == pytest.approx([math.cos(math.radians(15)), 0.0, 0.0, math.sin(math.radians(15))])
