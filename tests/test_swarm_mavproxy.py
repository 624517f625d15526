"""A real client: MAVProxy (``pip install --no-deps mavproxy pyserial``), started
non-interactively on vehicle 0's external-tool port of a running real-time swarm, detects the
vehicle, fetches its parameters and logs its heartbeat and position. Skipped when MAVProxy is
not installed."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import pytest

from maps.loader import load_map
from sitl.mavlink_io import ports_for
from sitl.swarm import pick_base_port
from tests.conftest import (
    SwarmRun,
    homing_genome,
    save_test_genome,
    swarm_marker,
    tlog_messages,
    wait_for_line,
    wait_no_processes,
)

pytestmark = pytest.mark.swarm

MAVPROXY = shutil.which("mavproxy.py")


@pytest.mark.skipif(
    MAVPROXY is None, reason="MAVProxy is not installed (pip install --no-deps mavproxy pyserial)"
)
def test_mavproxy_sees_heartbeat_position_and_parameters(tmp_path):
    plain = load_map("plain")
    gpath = save_test_genome(
        tmp_path / "g.npz", homing_genome(False, noise=0.5, seed=1, diagonal_m=plain.diagonal_m), False
    )
    base = pick_base_port(1)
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
            "--realtime",
        ],
        tmp_path / "swarm.log",
    )
    mp_log = tmp_path / "mavproxy.tlog"
    try:
        wait_for_line(tmp_path / "swarm.log", "all ready", timeout=90, proc=run.proc)
        mp = subprocess.Popen(
            [
                sys.executable,
                MAVPROXY,
                f"--master=udpin:127.0.0.1:{ports_for(base, 0).external}",
                "--non-interactive",
                f"--state-basedir={tmp_path}",
                f"--logfile={mp_log}",
            ],
            cwd=tmp_path,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.extend(mp.stdout), daemon=True)
        reader.start()
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and not any("Received 9 parameters" in ln for ln in list(lines)):
            time.sleep(0.2)
        os.killpg(mp.pid, signal.SIGINT)
        try:
            mp.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(mp.pid, signal.SIGKILL)
            mp.wait()
        reader.join(timeout=5)
        out = "".join(lines)
        os.killpg(run.pgid, signal.SIGINT)
        run.wait(timeout=30)
    finally:
        run.kill()
    assert wait_no_processes(swarm_marker(run.proc.pid)) == []
    assert "Detected vehicle 1:1" in out, out
    assert "Received 9 parameters" in out, out
    hb = tlog_messages(mp_log, ["HEARTBEAT"])
    pos = tlog_messages(mp_log, ["GLOBAL_POSITION_INT"])
    assert any(m.get_srcSystem() == 1 for m in hb) and len(pos) >= 5
