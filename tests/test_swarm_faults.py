"""Faults in a running swarm, and the launcher's promise to leave nothing behind.

One lockstep flight (downtown, a genome whose team flies ~2,000 steps): mid-flight the test
kills vehicle 1's process (SIGKILL) and vehicle 2's autopilot. Vehicle 1 must be reported
``lost`` at a definite step while the others fly on; vehicle 2's documented failsafe must engage
(STATUSTEXT, HEARTBEAT MAV_STATE_CRITICAL, a loiter at the maximum turn rate) and it must keep
flying; the records must stay valid. Timeouts are configured short and only ever asserted with
slack. The same faults with signals on: what the intact MAVs hear follows docs/signals.md
"Faults". Then: SIGINT to a running ``mav-swarm`` leaves no process of it behind."""

from __future__ import annotations

import math
import os
import signal
import socket

import numpy as np
import pymavlink.dialects.v20.common as mavdef
import pytest

from autopilot.controller import Policy
from autopilot.genome_file import load_genome
from autopilot.inputs import N_INPUTS_INDIVIDUAL, encode_inputs
from autopilot.network import decide
from autopilot.signals import heard_signals
from maps.loader import load_map
from maps.wire import cdeg_to_heading, e7_to_metres, heading_to_cdeg, metres_to_e7, turn_roundtrip_rad
from sitl.mavlink_io import ports_for, step_of_time_ms
from sitl.params import FLYING, MAX_TURN_RAD, STEP_S, TAGGED
from sitl.sensors import compass_heading_rad, gps_fix_m
from sitl.settings import WorldSettings
from sitl.swarm import pick_base_port
from tests.conftest import (
    SwarmRun,
    batch_reference,
    is_loopback_address,
    live_step,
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
    with_signal,
)

pytestmark = pytest.mark.swarm

DOWNTOWN = load_map("downtown")


@pytest.fixture(scope="module")
def long_genome(tmp_path_factory):
    path = tmp_path_factory.mktemp("genome") / "long.npz"
    return save_test_genome(path, long_flight_genome(DOWNTOWN), False)


def _long(path) -> np.ndarray:
    return load_genome(path).genome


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
        wait_until(lambda: live_step(tool, seen) >= 20, "step 20 from vehicle 1", timeout=60, proc=run.proc)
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


def _turn_as_decided(policy: Policy, tr, t: int, i: int, heard_from: np.ndarray) -> float:
    """The turn MAV i's autopilot applies at step t of the swarm's trace ``tr`` (trace.npz of an
    individual-mode flight on downtown without impairments), had it heard, by the signal rule, the
    step-(t - 1) signals of the MAVs ``heard_from`` (N,) bool: its inputs rebuilt from the trace at
    wire precision as the vehicle and the arbiter send them, then its controller."""
    lat0, lon0 = DOWNTOWN.origin_lat_deg, DOWNTOWN.origin_lon_deg
    rules = WorldSettings().rules()
    seed = np.uint64(0)
    xw, yw = e7_to_metres(
        *(int(v) for v in metres_to_e7(*gps_fix_m(rules, seed, t, i, *tr["pos_m"][t, i]), lat0, lon0)),
        lat0,
        lon0,
    )
    hdg = cdeg_to_heading(heading_to_cdeg(compass_heading_rad(rules, seed, t, i, tr["heading_rad"][t, i])))
    txw, tyw = e7_to_metres(*(int(v) for v in metres_to_e7(*tr["target_m"][t], lat0, lon0)), lat0, lon0)
    inp = np.zeros(N_INPUTS_INDIVIDUAL + 1)
    diagonal_m = math.sqrt(DOWNTOWN.width_m**2 + DOWNTOWN.height_m**2)
    encode_inputs(
        xw,
        yw,
        hdg,
        math.sin(hdg),
        math.cos(hdg),
        txw,
        tyw,
        *tr["ranges_cm"][t, i],
        diagonal_m,
        False,
        tr["target_state"][t] == TAGGED,
        False,
        inp,
    )
    n = heard_from.shape[0]
    heard_signals(i, tr["signal"][t - 1], heard_from, np.zeros(n), np.zeros(n), 0.0, inp, N_INPUTS_INDIVIDUAL)
    turn, _ = decide(*policy.outputs(inp))
    return float(turn_roundtrip_rad(turn))


def test_faults_with_signals_follow_the_documented_hearing_rule(tmp_path):
    """Signals on (one channel, a team that steers by them), mid-flight vehicle 1 killed (lost at
    step L) and autopilot 2 killed (its vehicle's failsafe at step F). docs/signals.md "Faults":
    the trace holds no signal of a step a MAV did not fly (MAV 1 from L, MAV 2 none heard from F);
    a dead autopilot's silence reads 0 (its trace's 0, as the batch world's rule reads the trace);
    a lost MAV is heard once more at the step it is lost at (broadcast L still showed it flying:
    no one knows yet that its vehicle will fall silent in step L), never after. Checked on every
    decision of MAVs 0 and 3: each applied turn is the one of what that rule says they heard.
    Before the kill the flight is the batch world's, signals included."""
    genome = with_signal(long_flight_genome(DOWNTOWN), False, 15)
    ref, ref_tr = batch_reference(DOWNTOWN, genome, seed=0, cooperative=False, evader_divisor=None, signals=1)
    assert min(m["end_step"] for m in ref["mavs"]) >= 300, ref["mavs"]
    gpath = save_test_genome(tmp_path / "g.npz", genome, False, signals=1)
    rec = tmp_path / "rec"
    base = pick_base_port(4)
    tool = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tool.bind(("127.0.0.1", ports_for(base, 1).external))
    tool.setblocking(False)
    run = SwarmRun(
        ["--count", "4", "--genome", str(gpath), "--map", "downtown", "--seed", "0", "--base-port", str(base)]
        + ["--external", "--record", str(rec), "--max-steps", "300"]
        # The teammates wait SIGNAL_WAIT_S (1 s) once for the dead autopilot: their vehicles'
        # command timeout must be longer, or they too would take the failsafe.
        + ["--lost-timeout", "3.0", "--command-timeout", "1.5"],
        tmp_path / "swarm.log",
    )
    try:
        pids = ready_pids(wait_for_line(tmp_path / "swarm.log", "all ready", timeout=90, proc=run.proc))
        seen = [0]
        wait_until(lambda: live_step(tool, seen) >= 20, "step 20 from vehicle 1", timeout=60, proc=run.proc)
        os.kill(pids["vehicle1"], signal.SIGKILL)
        os.kill(pids["autopilot2"], signal.SIGKILL)
        rc, _ = run.wait(timeout=150)
    finally:
        run.kill()
        tool.close()
    assert rc == 0, run.stderr()
    out = read_outcome(rec / "outcome.json")
    lost = out["lost"][0]["step"]
    fs = {f["id"]: f["step"] for f in out["failsafe"]}
    assert [m["id"] for m in out["lost"]] == [1] and set(fs) == {2} and out["steps"] > max(lost, fs[2]) + 5
    with np.load(rec / "logs" / "trace.npz") as z:
        tr = {f: z[f] for f in z.files}
    steps = out["steps"]
    assert np.array_equal(tr["signal"][:20], ref_tr.signal[0, :20])  # as flown, before the faults
    assert not tr["signal"][lost:, 1].any() and not tr["signal"][fs[2] :, 2].any()
    policy = Policy(load_genome(gpath).make_controller(), genome)
    checked = told = steered = 0
    for t in range(1, steps):
        flying = tr["reason"][t] == FLYING
        heard_from = flying.copy()
        heard_from[1] |= t == lost  # the documented rule: heard at the step it is lost at
        for i in (0, 3):
            if flying[i]:
                want = _turn_as_decided(policy, tr, t, i, heard_from)
                assert tr["turn_rad"][t, i] == want, (t, i)
                checked += 1
                told += want != _turn_as_decided(policy, tr, t, i, flying)
                steered += want != _turn_as_decided(policy, tr, t, i, np.zeros_like(flying))
    assert checked > 400 and steered > checked // 10  # the check sees what they heard: deaf, other turns
    print(
        f"decisions checked {checked}, {steered} steered by signals; {told} where the lost MAV's last one mattered"
    )
