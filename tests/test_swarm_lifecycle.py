"""Day one of a swarm: it starts again at once on the same ports, and however it is stopped —
Ctrl-C with SIGINT ignored by the shell that started it, a dead target process, a launcher killed
while it starts — every process ends within seconds and a recorded flight keeps outcome.json and
flight.rrd up to the last step it reached (with signals, the signals flown).

Every wait is on an event (a log line, a step in a .tlog, a process gone), with a timeout."""

from __future__ import annotations

import os
import signal
import socket

import pytest

from maps.loader import load_map
from sitl.mavlink_io import ports_for
from sitl.swarm import _port_free, pick_base_port
from tests.conftest import (
    SwarmRun,
    batch_reference,
    live_step,
    long_flight_genome,
    processes_with,
    read_outcome,
    ready_pids,
    save_test_genome,
    swarm_marker,
    tlog_steps,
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


def _time_wait_on(port: int) -> None:
    """A TCP connection to ``port`` closed by its listening side first: that side's socket stays in
    TIME-WAIT on ``port`` for about a minute, as a router's does after a swarm ends."""
    lst = socket.socket()
    lst.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    lst.bind(("127.0.0.1", port))
    lst.listen(1)
    cli = socket.create_connection(("127.0.0.1", port), timeout=5)
    srv, _ = lst.accept()
    srv.close()  # the active close: TIME-WAIT is on this side, 127.0.0.1:port
    cli.recv(1)
    cli.close()
    lst.close()


def test_time_wait_is_not_in_use_but_a_listener_is():
    port = pick_base_port(1) + 9
    _time_wait_on(port)
    plain = socket.socket()
    with pytest.raises(OSError):  # the TIME-WAIT is there: a bind without SO_REUSEADDR fails
        plain.bind(("127.0.0.1", port))
    plain.close()
    assert _port_free(port, socket.SOCK_STREAM)
    other = socket.socket()
    other.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    other.bind(("127.0.0.1", port))
    other.listen(1)
    try:
        assert not _port_free(port, socket.SOCK_STREAM)  # a real conflict
    finally:
        other.close()


def test_two_swarms_back_to_back_on_the_same_ports(long_genome, tmp_path):
    base = pick_base_port(1)
    for n in range(2):
        run = SwarmRun(
            [
                "--count",
                "1",
                "--genome",
                str(long_genome),
                "--map",
                "downtown",
                "--base-port",
                str(base),
                "--max-steps",
                "5",
            ],
            tmp_path / f"swarm{n}.log",
        )
        try:
            rc, _ = run.wait(timeout=120)
        finally:
            run.kill()
        assert rc == 0, run.stderr()
        if n == 0:
            _time_wait_on(base + 9)  # whatever the first swarm left, the zenoh port is in TIME-WAIT now


def _interrupt_mid_flight(run: SwarmRun, rec, sig: int, *, group: bool) -> int:
    wait_for_line(run.log_path, "all ready", timeout=120, proc=run.proc)
    wait_until(lambda: tlog_steps(rec / "mav0.tlog") >= 8, "step 8 in mav0.tlog", timeout=60, proc=run.proc)
    if group:
        os.killpg(run.pgid, sig)  # what a terminal's Ctrl-C does
    else:
        os.kill(run.proc.pid, sig)  # the launcher alone (e.g. a job control or a supervisor)
    rc, _ = run.wait(timeout=30)
    return rc


def _check_interrupted_record(rec, by: str, min_step: int) -> dict:
    from rerun.chunk import RrdReader

    out = read_outcome(rec / "outcome.json")
    assert out["interrupted"]["by"] == by and out["interrupted"]["step"] == out["steps"] >= min_step
    assert all(m["end_step"] <= out["steps"] for m in out["mavs"])
    steps = set()
    for ch in RrdReader(rec / "flight.rrd").stream():
        if ch.entity_path == "/world/target" and not ch.is_static:
            steps.update(ch.to_record_batch().column("step").to_pylist())
    assert steps == set(range(out["steps"] + 1))  # every state up to the last one reached
    return out


@pytest.mark.parametrize("group", [True, False], ids=["ctrl-c-to-the-group", "sigint-to-the-launcher"])
def test_ctrl_c_with_sigint_ignored_ends_everything_and_keeps_the_record(long_genome, tmp_path, group):
    rec = tmp_path / "rec"
    run = SwarmRun(
        [
            "--count",
            "2",
            "--genome",
            str(long_genome),
            "--map",
            "downtown",
            "--base-port",
            "0",
            "--realtime",
            "--record",
            str(rec),
        ],
        tmp_path / "swarm.log",
        sigint_ignored=True,
    )
    marker = swarm_marker(run.proc.pid)
    try:
        rc = _interrupt_mid_flight(run, rec, signal.SIGINT, group=group)
        assert rc == 130, run.stderr()
        assert wait_no_processes(marker, timeout=10) == []
    finally:
        run.kill()
    assert "Traceback" not in run.stderr()
    for log in (rec / "logs").glob("*.log"):
        assert "Traceback" not in log.read_text(errors="replace"), log
    _check_interrupted_record(rec, "SIGINT", 8)


def test_dead_target_process_leaves_the_record_of_the_steps_it_published(long_genome, tmp_path):
    rec = tmp_path / "rec"
    run = SwarmRun(
        [
            "--count",
            "2",
            "--genome",
            str(long_genome),
            "--map",
            "downtown",
            "--base-port",
            "0",
            "--realtime",
            "--record",
            str(rec),
        ],
        tmp_path / "swarm.log",
    )
    marker = swarm_marker(run.proc.pid)
    try:
        pids = ready_pids(wait_for_line(run.log_path, "all ready", timeout=120, proc=run.proc))
        wait_until(
            lambda: tlog_steps(rec / "mav0.tlog") >= 8, "step 8 in mav0.tlog", timeout=60, proc=run.proc
        )
        arbiter = [
            p
            for p in processes_with(marker)
            if p not in pids.values() and b"sitl.arbiter" in open(f"/proc/{p}/cmdline", "rb").read()
        ]
        assert len(arbiter) == 1
        os.kill(arbiter[0], signal.SIGKILL)
        rc, _ = run.wait(timeout=30)
        assert rc == 1, run.stderr()
        assert wait_no_processes(marker, timeout=10) == []
    finally:
        run.kill()
    assert "target process exit -9" in run.stderr()
    out = _check_interrupted_record(rec, "target process lost (exit -9)", 8)
    # Built by the ground station from the trace rows: the scenario from the flags the launcher gave it.
    from sitl.settings import WorldSettings

    assert out["scenario"] == WorldSettings(map="downtown", team_size=2).to_record()  # --count 2


def test_launcher_killed_while_starting_takes_every_child(long_genome, tmp_path):
    """SIGKILL of mav-swarm as soon as its first child exists, long before any child has imported
    its libraries: the parent-death signal is set in the fork, so none survives."""
    run = SwarmRun(
        [
            "--count",
            "2",
            "--genome",
            str(long_genome),
            "--map",
            "downtown",
            "--base-port",
            "0",
            "--record",
            str(tmp_path / "rec"),
        ],
        tmp_path / "swarm.log",
    )
    marker = swarm_marker(run.proc.pid)
    try:
        wait_until(lambda: processes_with(marker), "the first child", timeout=60, proc=run.proc)
        os.kill(run.proc.pid, signal.SIGKILL)
        run.proc.wait(timeout=10)
        assert wait_no_processes(marker, timeout=15) == []
    finally:
        run.kill()


def test_children_start_with_sigint_at_its_default(long_genome, tmp_path):
    """Every child of a launcher started with SIGINT ignored has SIGINT back at its default when it
    execs (its Python then installs the KeyboardInterrupt handler): read from /proc. The vehicle and
    the autopilot are forked by their fork servers (the default): each its own PID in the
    launcher's process group, a child of its program's fork server, itself the launcher's child."""
    run = SwarmRun(
        ["--count", "1", "--genome", str(long_genome), "--map", "downtown", "--base-port", "0", "--realtime"],
        tmp_path / "swarm.log",
        sigint_ignored=True,
    )
    marker = swarm_marker(run.proc.pid)
    try:
        pids = ready_pids(wait_for_line(run.log_path, "all ready", timeout=120, proc=run.proc))
        children = processes_with(marker)
        assert len(children) == 5  # the target process, two fork servers, the vehicle, the autopilot
        status = {}
        for pid in children:
            status[pid] = dict(
                line.split(":\t", 1)
                for line in open(f"/proc/{pid}/status").read().splitlines()
                if ":\t" in line
            )
            assert not int(status[pid]["SigIgn"], 16) & (1 << (signal.SIGINT - 1)), pid
            assert os.getpgid(pid) == run.pgid, pid
        for name in ("vehicle0", "autopilot0"):
            pid = pids[name]
            assert pid in children and status[pid]["Name"].strip() == name
            server = int(status[pid]["PPid"])
            role = name.rstrip("0")
            assert (
                f"sitl.forkserver --role {role} "
                in open(f"/proc/{server}/cmdline", "rb").read().replace(b"\0", b" ").decode()
            )
            assert int(status[server]["PPid"]) == run.proc.pid
        os.killpg(run.pgid, signal.SIGINT)
        assert run.wait(timeout=30)[0] == 130
    finally:
        run.kill()


def test_dead_target_process_leaves_the_signals_it_published(tmp_path):
    """With signals, the trace rows carry what each MAV sent (``sitl.bus_messages.TraceRowMsg``): a
    lockstep flight (so the batch world's, step for step) whose target process is killed mid-flight
    leaves, rebuilt by the ground station from the rows, a flight.rrd whose ``signals/mav<i>/c0``
    are the signals the batch world's MAVs sent at every step the record covers (MAV 1 ends at step
    30, MAV 0 flies on) — the entities of the target process's own recording."""
    from tests.test_recording import Rrd

    genome = with_signal(long_flight_genome(DOWNTOWN), False, 15)
    ref, ref_tr = batch_reference(
        DOWNTOWN, genome, seed=0, cooperative=False, evader_divisor=None, signals=1, team_size=2
    )
    assert [m["end_step"] for m in ref["mavs"]] == [2336, 30]
    gpath = save_test_genome(tmp_path / "g.npz", genome, False, signals=1)
    rec = tmp_path / "rec"
    base = pick_base_port(2)
    tool = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tool.bind(("127.0.0.1", ports_for(base, 0).external))
    tool.setblocking(False)
    run = SwarmRun(
        ["--count", "2", "--genome", str(gpath), "--map", "downtown", "--base-port", str(base)]
        + ["--external", "--record", str(rec), "--command-timeout", "20", "--lost-timeout", "40"],
        tmp_path / "swarm.log",
    )
    marker = swarm_marker(run.proc.pid)
    try:
        pids = ready_pids(wait_for_line(run.log_path, "all ready", timeout=120, proc=run.proc))
        arbiter = [
            p
            for p in processes_with(marker)
            if p not in pids.values() and b"sitl.arbiter" in open(f"/proc/{p}/cmdline", "rb").read()
        ]
        seen = [0]
        wait_until(lambda: live_step(tool, seen) >= 60, "step 60 from vehicle 0", timeout=60, proc=run.proc)
        os.kill(arbiter[0], signal.SIGKILL)
        rc, _ = run.wait(timeout=30)
        assert rc == 1, run.stderr()
        assert wait_no_processes(marker, timeout=10) == []
    finally:
        run.kill()
        tool.close()
    out = _check_interrupted_record(rec, "target process lost (exit -9)", 60)
    assert out["steps"] < ref["steps"]
    rrd = Rrd(rec / "flight.rrd")
    for i, end in enumerate((out["steps"], 30)):
        got = [v[0] for v in rrd.sorted_by_step(f"signals/mav{i}/c0", "Scalars:scalars")]
        assert got == ref_tr.signal[0, :end, i, 0].tolist() and len(set(got)) > 3, i
