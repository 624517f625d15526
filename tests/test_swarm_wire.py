"""Bad input on the wire, in a live lockstep flight. A test socket on vehicle 0's external-tool
port (a configured peer) floods it with random, truncated and mutated datagrams, each followed
by a valid PARAM_REQUEST_READ (alone, or in the same datagram behind the junk), and sends
steering and flight-termination frames for the current step with a foreign system id, with the
right ids from the wrong address, and from an unconfigured address. Every valid request must be
answered, the vehicle must not crash, and since no foreign frame may steer it the flight must
still equal the batch evaluator's exactly. Before the flood, the same link checks what a ground
station expects: parameters, AUTOPILOT_VERSION, an empty mission, COMMAND_ACK, and message
rates set per link (the autopilot's link keeps its own: the flight stays the batch's)."""

from __future__ import annotations

import random
import socket
import time

import pymavlink.dialects.v20.common as mavdef
import pytest

from maps.loader import load_map
from sitl.mavlink_io import (
    GCS_COMPID,
    GCS_SYSID,
    MSGS,
    Encoder,
    decode,
    parse_datagram,
    ports_for,
    step_of_time_ms,
    step_time_ms,
    unpack_payload,
)
from sitl.swarm import pick_base_port
from sitl.vehicle_peers import ANSWER_BURST_FRAMES
from tests.conftest import (
    SwarmRun,
    batch_reference,
    long_flight_genome,
    process_stats,
    read_outcome,
    save_test_genome,
    strip_swarm_extras,
    swarm_marker,
    wait_for_line,
    wait_no_processes,
)

pytestmark = pytest.mark.swarm

DOWNTOWN = load_map("downtown")
_PV = MSGS["PARAM_VALUE"]
_GPI = MSGS["GLOBAL_POSITION_INT"]
ROUNDS = 280  # 3 answer frames a round, plus ~15 for the connection's requests: inside the burst
assert 3 * ROUNDS + 40 < ANSWER_BURST_FRAMES


def test_garbage_and_foreign_frames_neither_crash_nor_steer_nor_cost_valid_frames(tmp_path):
    genome = long_flight_genome(DOWNTOWN)
    ref, _ = batch_reference(DOWNTOWN, genome, seed=0, cooperative=False, evader_divisor=None)
    gpath = save_test_genome(tmp_path / "g.npz", genome, False)
    base = pick_base_port(4)
    pt = ports_for(base, 0)
    tool = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tool.bind(("127.0.0.1", pt.external))
    tool.settimeout(0.01)
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind(("127.0.0.1", 0))
    vehicle = ("127.0.0.1", pt.vehicle)
    logs = tmp_path / "logs"
    out_path = tmp_path / "outcome.json"
    run = SwarmRun(
        [
            "--count",
            "4",
            "--genome",
            str(gpath),
            "--map",
            "downtown",
            "--seed",
            "0",
            "--base-port",
            str(base),
            "--external",
            "--log-dir",
            str(logs),
            "--outcome",
            str(out_path),
            "--command-timeout",
            "20",
            "--lost-timeout",
            "40",
        ],
        tmp_path / "swarm.log",
    )
    rng = random.Random(3)
    gcs = Encoder(GCS_SYSID, GCS_COMPID)
    foreign = Encoder(42, mavdef.MAV_COMP_ID_ONBOARD_COMPUTER)
    spoof = Encoder(1, mavdef.MAV_COMP_ID_ONBOARD_COMPUTER)  # the autopilot's ids, not its address
    rounds = answered = 0
    unanswered = []
    step = 0
    try:
        wait_for_line(tmp_path / "swarm.log", "all ready", timeout=90, proc=run.proc)

        def drain_until_param(index: int, timeout: float) -> bool:
            nonlocal step
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                try:
                    data, _ = tool.recvfrom(65535)
                except TimeoutError:
                    continue
                for fr in parse_datagram(data):
                    if fr.msgid == _GPI.id:
                        step = max(step, step_of_time_ms(unpack_payload(_GPI, fr.payload)["time_boot_ms"]))
                    elif fr.msgid == _PV.id and unpack_payload(_PV, fr.payload)["param_index"] == index:
                        return True
            return False

        def ask(frame: bytes, want, timeout: float = 3.0) -> list:
            """Send one request; the decoded messages (name, fields) that arrive until ``want``
            (a predicate on them) is met, or AssertionError."""
            tool.sendto(frame, vehicle)
            got = []
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                try:
                    data, _ = tool.recvfrom(65535)
                except TimeoutError:
                    continue
                got.extend(decode(fr) for fr in parse_datagram(data))
                if want(got):
                    return got
            raise AssertionError(f"no answer to {frame.hex()}: {[n for n, _ in got][-20:]}")

        def acked(cmd, result):
            return lambda got: any(
                n == "COMMAND_ACK" and f["command"] == cmd and f["result"] == result for n, f in got
            )

        # The answers a ground station expects, on this (external) link only.
        ask(
            gcs.encode("PARAM_REQUEST_LIST", target_system=1, target_component=1),
            lambda got: sum(n == "PARAM_VALUE" for n, _ in got) == 9,
        )
        got = ask(
            gcs.encode(
                "COMMAND_LONG",
                target_system=1,
                target_component=1,
                command=mavdef.MAV_CMD_REQUEST_MESSAGE,
                param1=float(MSGS["AUTOPILOT_VERSION"].id),
            ),
            lambda got: any(n == "AUTOPILOT_VERSION" for n, _ in got),
        )
        assert any(
            n == "AUTOPILOT_VERSION" and f["capabilities"] & mavdef.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            for n, f in got
        )
        ask(
            gcs.encode("MISSION_REQUEST_LIST", target_system=1, target_component=1),
            lambda got: any(n == "MISSION_COUNT" and f["count"] == 0 for n, f in got),
        )
        ask(
            gcs.encode("COMMAND_LONG", target_system=1, target_component=1, command=31999),
            acked(31999, mavdef.MAV_RESULT_UNSUPPORTED),
        )
        # Rates per link: GLOBAL_POSITION_INT once a (simulated) second, ATTITUDE off, on this link.
        ask(
            gcs.encode(
                "COMMAND_LONG",
                target_system=1,
                target_component=1,
                command=mavdef.MAV_CMD_SET_MESSAGE_INTERVAL,
                param1=float(_GPI.id),
                param2=1e6,
            ),
            acked(mavdef.MAV_CMD_SET_MESSAGE_INTERVAL, 0),
        )
        tool.sendto(
            gcs.encode(
                "REQUEST_DATA_STREAM",
                target_system=1,
                target_component=1,
                req_stream_id=mavdef.MAV_DATA_STREAM_EXTRA1,
                req_message_rate=0,
                start_stop=0,
            ),
            vehicle,
        )
        got = ask(
            gcs.encode("HEARTBEAT", type=6, autopilot=8),
            lambda got: sum(n == "GLOBAL_POSITION_INT" for n, _ in got) >= 4,
            timeout=20,
        )
        gpi_steps = [step_of_time_ms(f["time_boot_ms"]) for n, f in got if n == "GLOBAL_POSITION_INT"]
        assert all(b - a == 7 for a, b in zip(gpi_steps[1:], gpi_steps[2:])), gpi_steps
        tail = got[[i for i, (n, _) in enumerate(got) if n == "GLOBAL_POSITION_INT"][1] :]
        assert not any(n == "ATTITUDE" for n, _ in tail)

        # ROUNDS stays inside the vehicle's answer burst (3 answer frames a round: the PARAM_VALUE
        # and two COMMAND_ACK DENIED), so no request is rate-limited however fast the rounds go.
        while run.proc.poll() is None and rounds < ROUNDS:
            valid = gcs.encode(
                "PARAM_REQUEST_READ",
                target_system=1,
                target_component=1,
                param_id=b"",
                param_index=rounds % 9,
            )
            junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 90)))
            mutated = bytearray(valid)
            mutated[rng.randrange(len(mutated))] ^= 1 << rng.randrange(8)
            for dg in (
                junk,
                valid[: rng.randrange(1, len(valid))],
                bytes(mutated),
                b"\xfd" * rng.randrange(1, 30),
            ):
                tool.sendto(dg, vehicle)
            steer = dict(
                time_boot_ms=step_time_ms(step + 1),
                target_system=1,
                target_component=1,
                type_mask=195,
                q=[1.0, 0.0, 0.0, 0.0],
                body_yaw_rate=3.0,
            )
            terminate = dict(
                target_system=1,
                target_component=1,
                command=mavdef.MAV_CMD_DO_FLIGHTTERMINATION,
                param1=1.0,
                param2=float(step + 1),
            )
            for enc in (foreign, spoof):
                tool.sendto(
                    enc.encode("SET_ATTITUDE_TARGET", **steer) + enc.encode("COMMAND_LONG", **terminate),
                    vehicle,
                )
            stranger.sendto(spoof.encode("SET_ATTITUDE_TARGET", **steer), vehicle)
            # The valid request: alone after the junk datagrams, or inside one datagram behind junk.
            tool.sendto(junk + valid if rounds % 2 else valid, vehicle)
            if drain_until_param(rounds % 9, timeout=3.0):
                answered += 1
            elif run.proc.poll() is None:
                unanswered.append(rounds)
            rounds += 1
        rc, _ = run.wait(timeout=150)
        stranger.settimeout(0.2)
        try:  # telemetry only to configured peers: whoever else writes to the vehicle hears nothing
            heard = stranger.recv(65535)
        except TimeoutError:
            heard = b""
    finally:
        run.kill()
        tool.close()
        stranger.close()
    assert heard == b"", heard[:40]
    assert rc == 0, run.stderr()
    assert wait_no_processes(swarm_marker(run.proc.pid)) == []
    assert rounds >= 30 and answered >= 30, (rounds, answered)
    assert unanswered == [] or unanswered == [rounds - 1], unanswered  # the last may race the end
    stats = process_stats(logs, "vehicle0", "mav-sitl stats ")
    assert stats["bad_crc"] > 0 and stats["junk_bytes"] > 0
    assert stats["rate_limited"] == 0, stats
    assert stats["foreign_commands"] >= 2 * answered and stats["unknown_peer"] >= answered
    got = read_outcome(out_path)
    assert strip_swarm_extras(got) == ref  # nothing foreign steered or terminated any vehicle
