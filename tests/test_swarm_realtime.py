"""Real-time mode: steps are paced by the wall clock (STEP_S / speedup each), late commands are
held and counted, and the outcome says so. Only lower bounds on time are asserted (pacing can
make a flight slower than the clock, never faster); when no step was late, the flight is the
lockstep one, so it must equal the batch evaluator's. A ground station (``mav-gs fly``) attached
by hand to the running swarm records the flight and the outcome. The team flies with one signal
channel (``autopilot.signals``): in real time too each autopilot hears its teammates' signals of the
step before, over the swarm's closed bus."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from maps.loader import load_map
from sitl.mavlink_io import step_of_time_ms
from sitl.params import STEP_S
from sitl.swarm import pick_base_port
from tests.conftest import (
    REPO,
    SwarmRun,
    batch_reference,
    homing_genome,
    process_stats,
    read_outcome,
    save_test_genome,
    strip_swarm_extras,
    tlog_messages,
    wait_until,
    with_signal,
)

pytestmark = pytest.mark.swarm

PLAIN = load_map("plain")


def test_realtime_paces_steps_and_counts_late_ones(tmp_path):
    base = homing_genome(False, noise=0.5, seed=1, diagonal_m=PLAIN.diagonal_m)
    genome = with_signal(base, False, 5)
    ref, trace = batch_reference(PLAIN, genome, seed=1, cooperative=False, evader_divisor=None, signals=1)
    deaf, _ = batch_reference(
        PLAIN,
        with_signal(base, False, 5, deaf=True),
        seed=1,
        cooperative=False,
        evader_divisor=None,
        signals=1,
    )
    assert deaf["mavs"] != ref["mavs"]  # the team steers by what it hears
    gpath = save_test_genome(tmp_path / "g.npz", genome, False, signals=1)
    speedup = 5.0
    out_path = tmp_path / "outcome.json"
    base = pick_base_port(4)
    run = SwarmRun(
        [
            "--count",
            "4",
            "--genome",
            str(gpath),
            "--map",
            "plain",
            "--seed",
            "1",
            "--base-port",
            str(base),
            "--realtime",
            "--speedup",
            str(speedup),
            "--outcome",
            str(out_path),
            "--log-dir",
            str(tmp_path / "logs"),
            "--export-credentials",
            str(tmp_path / "creds"),
        ],
        tmp_path / "swarm.log",
    )
    rec = tmp_path / "attached"
    gs = None
    try:
        # A ground station attached by hand: the exported credentials say where the swarm is. It
        # starts as soon as they exist (before the swarm is ready), so that its own start-up on a
        # loaded machine cannot outlast the flight; it joins no barrier, so the swarm does not
        # wait for it, and it records from whatever step its first message is.
        wait_until(
            lambda: (tmp_path / "creds" / "gs.json").is_file(), "the exported credentials", 90, run.proc
        )
        gs = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "ground_station.cli",
                "fly",
                "--credentials",
                str(tmp_path / "creds" / "gs.json"),
                "--record",
                str(rec),
                "--idle-timeout",
                "20",
            ],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        rc, _ = run.wait(timeout=150)
        _, gs_err = gs.communicate(timeout=120)
    finally:
        run.kill()
        if gs is not None and gs.poll() is None:
            os.killpg(gs.pid, signal.SIGKILL)
            gs.wait()
    assert gs.returncode == 0, gs_err
    assert read_outcome(rec / "outcome.json") == read_outcome(out_path)
    steps = sorted(
        step_of_time_ms(m.time_boot_ms) for m in tlog_messages(rec / "mav0.tlog", ["GLOBAL_POSITION_INT"])
    )
    assert steps and steps[-1] >= 1  # it joined a flight in progress and recorded it
    assert rc == 0, run.stderr()
    got = read_outcome(out_path)
    assert got["clock"] == "realtime"
    assert isinstance(got["late_steps"], int) and 0 <= got["late_steps"] <= got["steps"]
    assert got["wall_s"] >= 0.95 * (got["steps"] - 1) * STEP_S / speedup  # never faster than the clock
    assert "late steps" in run.stderr()
    # Parity up to the first late step (a late step holds the last command, as the real-time rule
    # says, so the flight may part from the batch world's there), and over the whole episode
    # unless a step was late.
    with np.load(tmp_path / "logs" / "trace.npz") as z:
        late = np.flatnonzero(z["late"][: got["steps"]])
        pos = z["pos_m"][: got["steps"] + 1]
        sent = z["signal"]
    assert got["late_steps"] == late.size
    k0 = int(late[0]) if late.size else got["steps"]
    assert np.array_equal(pos[: k0 + 1], trace.pos_m[0, : k0 + 1])
    assert late.size > 0 or strip_swarm_extras(got) == ref
    # The signals: what the arbiter heard is what the batch world's MAVs sent (up to the first late
    # step, and over the flight unless one was late), and no autopilot heard anything it refused
    # (the bus admits only the swarm's members: tests/test_swarm_bus_security.py).
    assert np.array_equal(sent[:k0], trace.signal[0, :k0]) and sent.any()  # k0 may be 0 (loaded machine)
    assert late.size > 0 or np.array_equal(sent[: got["steps"]], trace.signal[0, : got["steps"]])
    assert got["refused_bus_messages"] == 0
    for i in range(4):
        assert process_stats(tmp_path / "logs", f"autopilot{i}", "mav-autopilot stats ")["refused_bus"] == 0
    # The attached ground station's flight.rrd plots them (from the target process's trace).
    from tests.test_recording import Rrd

    rrd = Rrd(rec / "flight.rrd")
    for i, m in enumerate(got["mavs"]):
        rows = [v[0] for v in rrd.sorted_by_step(f"signals/mav{i}/c0", "Scalars:scalars")]
        assert rows == sent[: m["end_step"], i, 0].tolist() and rows
