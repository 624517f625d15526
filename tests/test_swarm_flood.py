"""No starvation in a running swarm (lockstep, one MAV on the plain map, short timeouts).

- A flood on the vehicle's tools port, one round per step the tool sees for FLOOD_ROUNDS steps:
  65,507-byte datagrams of 0xFE (532 ms each to parse before; at 10 a second the vehicle was
  lost at step 35), datagrams of DATAGRAM_LIMIT bytes crafted to cost the parser most, a burst of
  COMMAND_LONG requests each answered by two frames, and foreign NaN steering. The flight must
  end exactly as the batch evaluator's (nobody lost, no failsafe, with --command-timeout 1 and
  --lost-timeout 3), the vehicle must count what it refused, and the tool's answers must stay
  within the per-peer budget.
- A genome of 1e308 weights (its network's sums overflow: NaN steering) flies: its autopilot
  sends yaw rate 0 instead, so it flies exactly as the all-zero genome (turn 0, no tag) does in
  the batch evaluator, and the vehicle refuses nothing."""

from __future__ import annotations

import socket
import time

import numpy as np
import pymavlink.dialects.v20.common as mavdef
import pytest

from autopilot.network import layout_for
from maps.loader import load_map
from sitl.mavlink_io import (
    DATAGRAM_LIMIT,
    GCS_COMPID,
    GCS_SYSID,
    MSGS,
    Encoder,
    parse_datagram,
    ports_for,
    step_of_time_ms,
    step_time_ms,
    unpack_payload,
)
from sitl.swarm import pick_base_port
from sitl.vehicle_peers import ANSWER_BURST_FRAMES, ANSWER_FRAMES_PER_S
from tests.conftest import (
    SwarmRun,
    batch_reference,
    homing_genome,
    process_stats,
    read_outcome,
    save_test_genome,
    strip_swarm_extras,
    wait_for_line,
)

pytestmark = pytest.mark.swarm

PLAIN = load_map("plain")
FLOOD_ROUNDS = 60
OVERSIZE_PER_ROUND = 10  # 5.3 s of parsing a round for the old parser
COSTLY_PER_ROUND = 4
REQUESTS_PER_ROUND = 100
_GPI = MSGS["GLOBAL_POSITION_INT"]
_ACK = MSGS["COMMAND_ACK"]


def test_costly_datagram_and_request_flood_costs_no_step(tmp_path):
    genome = homing_genome(False, noise=0.5, seed=1, diagonal_m=PLAIN.diagonal_m)
    ref, _ = batch_reference(PLAIN, genome, seed=1, cooperative=False, evader_divisor=None, team_size=1)
    gpath = save_test_genome(tmp_path / "g.npz", genome, False)
    base = pick_base_port(1)
    pt = ports_for(base, 0)
    tool = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tool.bind(("127.0.0.1", pt.external))
    tool.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    tool.settimeout(0.05)
    vehicle = ("127.0.0.1", pt.vehicle)
    logs = tmp_path / "logs"
    out_path = tmp_path / "outcome.json"
    run = SwarmRun(
        [
            "--count",
            "1",
            "--genome",
            str(gpath),
            "--map",
            "plain",
            "--seed",
            "1",
            "--base-port",
            str(base),
            "--external",
            "--log-dir",
            str(logs),
            "--outcome",
            str(out_path),
            "--command-timeout",
            "1",
            "--lost-timeout",
            "3",
        ],
        tmp_path / "swarm.log",
    )
    gcs = Encoder(GCS_SYSID, GCS_COMPID)
    oversize = b"\xfe" * 65507
    costly = (b"\xfe\x00" * DATAGRAM_LIMIT)[:DATAGRAM_LIMIT]  # a MAVLink 1 candidate at every other byte
    request = gcs.encode(
        "COMMAND_LONG",
        target_system=1,
        target_component=1,
        command=mavdef.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
        param1=1.0,
    )
    rounds = acks = 0
    last_step = -1
    t_first = None

    def receive() -> None:
        nonlocal acks, last_step
        try:
            data = tool.recv(65535)
        except TimeoutError:
            return
        for fr in parse_datagram(data):
            if fr.msgid == _GPI.id:
                last_step = max(last_step, step_of_time_ms(unpack_payload(_GPI, fr.payload)["time_boot_ms"]))
            elif fr.msgid == _ACK.id:
                acks += 1

    try:
        wait_for_line(tmp_path / "swarm.log", "all ready", timeout=90, proc=run.proc)
        flooded_step = -1
        while run.proc.poll() is None:
            receive()
            if rounds < FLOOD_ROUNDS and last_step > flooded_step:  # one round per step seen
                flooded_step = last_step
                t_first = t_first or time.monotonic()
                for _ in range(REQUESTS_PER_ROUND):
                    tool.sendto(request, vehicle)
                tool.sendto(
                    gcs.encode(
                        "SET_ATTITUDE_TARGET",
                        time_boot_ms=step_time_ms(last_step + 1),
                        target_system=1,
                        body_yaw_rate=float("nan"),
                    ),
                    vehicle,
                )
                for _ in range(COSTLY_PER_ROUND):
                    tool.sendto(costly, vehicle)
                for _ in range(
                    OVERSIZE_PER_ROUND
                ):  # last: once they fill its buffer, the kernel drops the rest
                    tool.sendto(oversize, vehicle)
                rounds += 1
        rc, _ = run.wait(timeout=60)
        t_last = time.monotonic()
        for _ in range(20):  # answers still queued on the tool's socket
            receive()
    finally:
        run.kill()
        tool.close()
    assert rc == 0, run.stderr()
    assert rounds == FLOOD_ROUNDS
    got = read_outcome(out_path)
    assert got["lost"] == [] and got["failsafe"] == []
    assert strip_swarm_extras(got) == ref
    stats = process_stats(logs, "vehicle0", "mav-sitl stats ")
    assert stats["oversize"] > 0 and stats["bad_crc"] > 0 and stats["poll_budget_stops"] > 0
    assert stats["rate_limited"] > 0 and stats["foreign_commands"] > 0 and stats["bad_commands"] == 0
    assert 0 < 2 * acks <= ANSWER_BURST_FRAMES + ANSWER_FRAMES_PER_S * (t_last - t_first) + 2


def test_genome_with_overflowing_weights_flies(tmp_path):
    lay = layout_for(False)
    ref, _ = batch_reference(
        PLAIN, np.zeros(lay.genome_length), seed=1, cooperative=False, evader_divisor=None, team_size=1
    )
    assert ref["mavs"][0]["end_reason"] == "edge"  # straight on from its start pose, untagged
    gpath = save_test_genome(tmp_path / "g.npz", np.full(lay.genome_length, 1e308), False)
    logs = tmp_path / "logs"
    out_path = tmp_path / "outcome.json"
    run = SwarmRun(
        [
            "--count",
            "1",
            "--genome",
            str(gpath),
            "--map",
            "plain",
            "--seed",
            "1",
            "--base-port",
            "0",
            "--log-dir",
            str(logs),
            "--outcome",
            str(out_path),
            "--command-timeout",
            "1",
            "--lost-timeout",
            "3",
        ],
        tmp_path / "swarm.log",
    )
    try:
        rc, _ = run.wait(timeout=120)
    finally:
        run.kill()
    assert rc == 0, run.stderr()
    got = read_outcome(out_path)
    assert strip_swarm_extras(got) == ref and got["failsafe"] == [] and got["lost"] == []
    vehicle = process_stats(logs, "vehicle0", "mav-sitl stats ")
    autopilot = process_stats(logs, "autopilot0", "mav-autopilot stats ")
    assert vehicle["bad_commands"] == 0
    assert autopilot["steps"] == ref["mavs"][0]["end_step"]
    assert autopilot["nonfinite_yaw_rate"] == autopilot["steps"] + autopilot["repeats"]
