"""The vehicle's cheaper step changes no bit: its two fused kernels (``sitl.vehicle_kernels``) equal
the world model's functions called one by one, as the vehicle called them before; the hand-packed
telemetry frames (``sitl.vehicle_telemetry``) equal pymavlink's."""

from __future__ import annotations

import math

import numpy as np
import pymavlink.dialects.v20.common as mavdef
import pytest

from maps.loader import load_map
from maps.wire import heading_to_cdeg, metres_to_e7
from sitl.geometry import build_grid
from sitl.mavlink_io import MSGS, Encoder, pack_payload
from sitl.params import SONAR_RANGE_CM, SPEED_M_S
from sitl.scenario import default_starts
from sitl.sensors import compass_heading_rad, gps_fix_m, sonar_reading_cm
from sitl.settings import WorldSettings
from sitl.state import episode_state
from sitl.vehicle_kernels import fly, sense
from sitl.vehicle_telemetry import SONAR_ORIENTATIONS, Snapshot, telemetry_payloads
from sitl.world import fly_own, initial_state, sonar_ranges_cm


def _one_by_one_sense(grid, rules, seed, k, i, es, lat0, lon0):
    true_cm = sonar_ranges_cm(grid, es, i, rules.beam_cos, rules.beam_sin)
    ranges = [int(sonar_reading_cm(rules, seed, k, i, s, true_cm[s])) for s in range(3)]
    lat, lon = metres_to_e7(*gps_fix_m(rules, seed, k, i, es.x_m[i], es.y_m[i]), lat0, lon0)
    hdg = int(heading_to_cdeg(compass_heading_rad(rules, seed, k, i, es.heading_rad[i])))
    return (*ranges, int(lat), int(lon), hdg)


@pytest.mark.parametrize(
    "world",
    [
        {},
        {
            "gps_noise_m": 3.0,
            "gps_quantum_m": 0.5,
            "compass_noise_deg": 4.0,
            "sonar_noise_cm": 30.0,
            "sonar_dropout_p": 0.2,
            "sonar_beam_deg": 20.0,
        },
    ],
    ids=["default", "impaired"],
)
def test_fused_kernels_equal_the_world_functions_one_by_one(world):
    m = load_map("downtown")
    grid = build_grid(m)
    rules, seed, n = WorldSettings(**world).rules(), np.uint64(7), 4
    lat0, lon0 = grid.origin_lat_deg, grid.origin_lon_deg
    a, b = episode_state(n), episode_state(n)
    for es in (a, b):
        initial_state(es, default_starts(m, n), 300.0, 400.0)
    rng = np.random.default_rng(3)
    for k in range(150):
        for i in range(n):
            if a.reason[i] != 0:
                continue
            want = _one_by_one_sense(grid, rules, seed, k, i, a, lat0, lon0)
            got = tuple(int(v) for v in sense(grid, rules, seed, k, i, b, lat0, lon0, True))
            assert got == want, (k, i)
            turn = float(rng.uniform(-0.35, 0.35))
            fly_own(grid, k, i, a, turn)
            lat, lon = metres_to_e7(*gps_fix_m(rules, seed, k + 1, i, a.x_m[i], a.y_m[i]), lat0, lon0)
            assert tuple(int(v) for v in fly(grid, rules, seed, k, i, b, turn, lat0, lon0)) == (lat, lon)
            for f in a._fields:
                assert np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True), (k, i, f)
    ended = tuple(int(v) for v in sense(grid, rules, seed, 5, 0, b, lat0, lon0, False))
    assert (
        ended[:3] == (3001, 3001, 3001)
        and ended[3:] == _one_by_one_sense(grid, rules, seed, 5, 0, a, lat0, lon0)[3:]
    )


def _pymavlink_frame(name: str, fields: dict, seq: int) -> bytes:
    mav = mavdef.MAVLink(None, srcSystem=5, srcComponent=1)
    mav.seq = seq
    return mavdef.mavlink_map[MSGS[name].id](**fields).pack(mav)


def test_hand_packed_telemetry_equals_pymavlink():
    """GLOBAL_POSITION_INT and DISTANCE_SENSOR, packed positionally, are byte for byte what
    pymavlink makes of the same fields (headings all round, negative velocities, no echo, zeros
    that MAVLink 2 truncates)."""
    enc = Encoder(5, 1)
    for n, heading in enumerate(np.linspace(0.0, 2 * math.pi, 13)):
        s = Snapshot(
            k=n,
            time_boot_ms=147 * n,
            time_usec=146600 * n,
            lat_e7=-338_000_000 + 12345 * n,
            lon_e7=1_512_000_000 - 999 * n,
            hdg_cdeg=int(n * 2999) % 36000,
            heading_rad=float(heading),
            yaw_rate_rad_s=0.0,
            energy=100.0,
            ranges_cm=(0 if n == 0 else 37 * n, 3001, 2999),
            system_status=4,
            errors_comm=0,
        )
        v_cm = SPEED_M_S * 100.0
        gpi = dict(
            time_boot_ms=s.time_boot_ms,
            lat=s.lat_e7,
            lon=s.lon_e7,
            alt=20000,
            relative_alt=20000,
            vx=int(round(v_cm * math.cos(s.heading_rad))),
            vy=int(round(v_cm * math.sin(s.heading_rad))),
            vz=0,
            hdg=s.hdg_cdeg,
        )
        want = [("GLOBAL_POSITION_INT", gpi)] + [
            (
                "DISTANCE_SENSOR",
                dict(
                    time_boot_ms=s.time_boot_ms,
                    min_distance=0,
                    max_distance=SONAR_RANGE_CM,
                    current_distance=r,
                    type=1,
                    id=sid,
                    orientation=orient,
                    covariance=255,
                    horizontal_fov=0.0,
                    vertical_fov=0.0,
                    quaternion=quat,
                    signal_quality=0,
                ),
            )
            for sid, ((orient, quat), r) in enumerate(zip(SONAR_ORIENTATIONS, s.ranges_cm))
        ]
        got = telemetry_payloads("GLOBAL_POSITION_INT", s) + telemetry_payloads("DISTANCE_SENSOR", s)
        assert len(got) == 4
        for pl, (name, fields) in zip(got, want):
            assert pl == pack_payload(MSGS[name], fields)
            enc.seq = seq = (7 * n) % 256
            assert enc.frame_payload(MSGS[name], pl) == _pymavlink_frame(name, fields, seq), (n, name)


def test_autopilot_link_reads_and_steers_positionally_as_the_dict_forms():
    """The autopilot's positional reads of GLOBAL_POSITION_INT and DISTANCE_SENSOR (truncated
    payloads included) take what the vehicle sent, and its SET_ATTITUDE_TARGET is byte for byte
    the dict form's frame (itself pymavlink's, tests/test_swarm_mavlink.py)."""
    import socket

    from autopilot.link import STEER_TYPE_MASK, AutopilotLink
    from sitl.mavlink_io import AUTOPILOT_COMPID, VEHICLE_COMPID, parse_datagram, step_time_ms

    veh = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    veh.bind(("127.0.0.1", 0))
    veh.settimeout(5.0)
    link = AutopilotLink(2, 0, veh.getsockname(), None)
    try:
        venc = Encoder(3, VEHICLE_COMPID)
        for k, ranges in ((4, (0, 3001, 17)), (5, (2999, 0, 0))):
            s = Snapshot(k, step_time_ms(k), 0, -5, 1_234_567_890, 35999 - k, 1.0, 0.0, 1.0, ranges, 4, 0)
            frames = [
                venc.frame_payload(MSGS[n], pl)
                for n in ("GLOBAL_POSITION_INT", "DISTANCE_SENSOR")
                for pl in telemetry_payloads(n, s)
            ]
            veh.sendto(b"".join(frames), link.sock.getsockname())
            link.wait(5.0)
            t = link.steps[k]
            assert (t.lat_e7, t.lon_e7, t.hdg_cdeg, t.copies) == (-5, 1_234_567_890, 35999 - k, 1)
            assert t.ranges_cm == dict(enumerate(ranges)) and t.complete()
        aenc = Encoder(3, AUTOPILOT_COMPID)
        for k, rate in ((3, 0.0), (7, -2.25), (8, 1e-3)):
            aenc.seq = link.enc.seq
            link.steer(k, rate)
            data, _ = veh.recvfrom(4096)
            want = aenc.encode(
                "SET_ATTITUDE_TARGET",
                time_boot_ms=step_time_ms(k),
                target_system=3,
                target_component=VEHICLE_COMPID,
                type_mask=STEER_TYPE_MASK,
                q=[1.0, 0.0, 0.0, 0.0],
                body_yaw_rate=rate,
            )
            assert parse_datagram(data)[0].raw == want, k
    finally:
        link.close()
        veh.close()
