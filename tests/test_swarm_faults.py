"""Faults in a running swarm, and the launcher's promise to leave nothing behind.

One lockstep flight (downtown, a genome whose team flies ~2,000 steps): mid-flight the test
kills vehicle 1's process (SIGKILL) and vehicle 2's autopilot. Vehicle 1 must be reported
``lost`` at a definite step while the others fly on; vehicle 2's documented failsafe must engage
(STATUSTEXT, HEARTBEAT MAV_STATE_CRITICAL, a loiter at the maximum turn rate) and it must keep
flying; the records must stay valid. Timeouts are configured short and only ever asserted with
slack. Then: SIGINT to a running ``mav-swarm`` leaves no process of it behind."""

from __future__ import annotations

import os
import signal
import socket

import numpy as np
import pymavlink.dialects.v20.common as mavdef
import pytest

from autopilot.genome_file import load_genome
from maps.loader import load_map
from sitl.mavlink_io import MSGS, parse_datagram, ports_for, step_of_time_ms, unpack_payload
from sitl.params import MAX_TURN_RAD, STEP_S
from sitl.swarm import pick_base_port
from tests.conftest import (
    SwarmRun,
    batch_reference,
    is_loopback_address,
    long_flight_genome,
    processes_with,
    read_outcome,
    ready_pids,
    save_test_genome,
    socket_addresses,
    swarm_marker,
    tlog_messages,
    wait_for_line,
    wait_no_processes,
    wait_until,
)

pytestmark = pytest.mark.swarm

DOWNTOWN = load_map("downtown")
_GPI = MSGS["GLOBAL_POSITION_INT"]


@pytest.fixture(scope="module")
def long_genome(tmp_path_factory):
    path = tmp_path_factory.mktemp("genome") / "long.npz"
    return save_test_genome(path, long_flight_genome(DOWNTOWN), False)


def _long(path) -> np.ndarray:
    return load_genome(path).genome


def _live_step(tool: socket.socket, seen: list[int]) -> int:
    """The latest step vehicle 1 has reported on its external link (its GLOBAL_POSITION_INT):
    reads what is queued now (non-blocking, so a stream of one datagram a step cannot hold it)."""
    for _ in range(100_000):
        try:
            data = tool.recv(65535)
        except BlockingIOError:
            break
        for fr in parse_datagram(data):
            if fr.msgid == _GPI.id:
                seen[0] = max(seen[0], step_of_time_ms(unpack_payload(_GPI, fr.payload)["time_boot_ms"]))
    return seen[0]


def test_killed_vehicle_is_lost_and_dead_autopilot_engages_failsafe(long_genome, tmp_path):
    rec = tmp_path / "rec"
    log = tmp_path / "swarm.log"
    # Vehicle 1 must be killed before it ends on its own (step 1,754 in the batch world): the
    # step it is killed after is read live from vehicle 1's own telemetry, whatever is queued at
    # each poll (the ground station's .tlog is written in buffered chunks and lagged the flight
    # by over 1,700 steps on a loaded machine).
    ref, _ = batch_reference(DOWNTOWN, _long(long_genome), seed=0, cooperative=False, evader_divisor=None)
    own_end = {m["id"]: m["end_step"] for m in ref["mavs"]}[1]
    assert own_end >= 1000, own_end
    base = pick_base_port(4)
    tool = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tool.bind(("127.0.0.1", ports_for(base, 1).external))
    tool.setblocking(False)
    run = SwarmRun(
        [
            "--count",
            "4",
            "--genome",
            str(long_genome),
            "--map",
            "downtown",
            "--seed",
            "0",
            "--base-port",
            str(base),
            "--external",
            "--record",
            str(rec),
            "--lost-timeout",
            "1.0",
            "--command-timeout",
            "0.5",
        ],
        log,
    )
    try:
        line = wait_for_line(log, "all ready", timeout=90, proc=run.proc)
        pids = ready_pids(line)
        # Really separate: one OS process per vehicle and per autopilot, none of them the launcher.
        assert len(set(pids.values())) == 8 and run.proc.pid not in pids.values()
        seen = [0]
        wait_until(lambda: _live_step(tool, seen) >= 20, "step 20 from vehicle 1", timeout=60, proc=run.proc)
        os.kill(pids["vehicle1"], signal.SIGKILL)  # mid-flight
        os.kill(pids["autopilot2"], signal.SIGKILL)
        killed_after = seen[0]
        rc, _ = run.wait(timeout=150)
    finally:
        run.kill()
        tool.close()
    assert killed_after < own_end
    assert rc == 0, run.stderr()
    assert wait_no_processes(swarm_marker(run.proc.pid)) == []
    out = read_outcome(rec / "outcome.json")
    by_id = {m["id"]: m for m in out["mavs"]}
    assert by_id[1]["end_reason"] == "lost"
    lost_step = by_id[1]["end_step"]
    assert out["lost"] == [{"id": 1, "step": lost_step}] and 0 < lost_step < out["steps"]
    assert all(by_id[i]["end_reason"] != "lost" for i in (0, 2, 3))
    assert max(by_id[i]["end_step"] for i in (0, 2, 3)) > lost_step  # the others flew on
    fs = {f["id"]: f["step"] for f in out["failsafe"]}
    assert set(fs) == {2}
    assert by_id[2]["end_step"] > fs[2]

    # Records stay valid: pymavlink reads every .tlog; the lost vehicle's stops where it was lost.
    pos1 = tlog_messages(rec / "mav1.tlog", ["GLOBAL_POSITION_INT"])
    assert pos1 and max(step_of_time_ms(m.time_boot_ms) for m in pos1) <= lost_step
    texts = [m.text for m in tlog_messages(rec / "mav2.tlog", ["STATUSTEXT"])]
    assert any("failsafe" in t for t in texts), texts
    hb = [
        m
        for m in tlog_messages(rec / "mav2.tlog", ["HEARTBEAT"])
        if m.system_status == mavdef.MAV_STATE_CRITICAL
    ]
    assert hb, "no HEARTBEAT with MAV_STATE_CRITICAL after the failsafe"
    # The loiter: every state after the failsafe step was reached by a turn of MAX_TURN_RAD.
    att = [
        m for m in tlog_messages(rec / "mav2.tlog", ["ATTITUDE"]) if step_of_time_ms(m.time_boot_ms) > fs[2]
    ]
    assert att and all(abs(m.yawspeed * STEP_S - MAX_TURN_RAD) < 1e-4 for m in att[:50])
    assert (rec / "flight.rrd").is_file()


def _cmdline(pid: int) -> bytes:
    with open(f"/proc/{pid}/cmdline", "rb") as fh:
        return fh.read()


def test_ctrl_c_leaves_no_process(long_genome, tmp_path):
    log = tmp_path / "swarm.log"
    run = SwarmRun(
        ["--count", "2", "--genome", str(long_genome), "--map", "downtown", "--base-port", "0", "--realtime"],
        log,
    )
    marker = swarm_marker(run.proc.pid)
    try:
        wait_for_line(log, "all ready", timeout=90, proc=run.proc)
        children = processes_with(marker)
        assert len(children) == 7  # arbiter, 2 fork servers, 2 vehicles, 2 autopilots
        # Loopback only: every socket of every swarm process, listening or connected.
        for pid in children:
            for proto, local, remote in socket_addresses(pid):
                assert is_loopback_address(local) and is_loopback_address(remote), (pid, proto, local, remote)
            forked = open(f"/proc/{pid}/comm").read().startswith(("vehicle", "autopilot"))
            if (
                b"sitl.forkserver" in _cmdline(pid) and not forked
            ):  # a fork server (its children: their names)
                assert socket_addresses(pid) == []  # a fork server opens neither zenoh nor MAVLink
            else:
                assert any(p == "tcp" for p, _, _ in socket_addresses(pid))  # zenoh over tcp/127.0.0.1
        os.killpg(run.pgid, signal.SIGINT)  # what a terminal's Ctrl-C does
        rc, _ = run.wait(timeout=30)
        assert rc == 130, run.stderr()
        assert "Traceback" not in run.stderr()
        assert wait_no_processes(marker, timeout=10) == []
    finally:
        run.kill()


def test_launcher_killed_takes_its_children(long_genome, tmp_path):
    """SIGKILL of mav-swarm itself (no chance to clean up): the kernel's parent-death signal
    stops every child."""
    log = tmp_path / "swarm.log"
    run = SwarmRun(
        ["--count", "1", "--genome", str(long_genome), "--map", "downtown", "--base-port", "0", "--realtime"],
        log,
    )
    marker = swarm_marker(run.proc.pid)
    try:
        wait_for_line(log, "all ready", timeout=90, proc=run.proc)
        os.kill(run.proc.pid, signal.SIGKILL)
        run.proc.wait(timeout=10)
        assert wait_no_processes(marker, timeout=15) == []
    finally:
        run.kill()
