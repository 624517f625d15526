"""One ground-control port for the whole swarm (``mav-swarm up --gcs HOST:PORT``), as
QGroundControl and MAVProxy users expect on 14550: a single test socket bound to one port hears
every vehicle's telemetry, each under its own system id and from its own vehicle port, and can
talk to each vehicle at the address its frames came from. The extra peer changes no flight."""

from __future__ import annotations

import socket
import time

import pytest

from maps.loader import load_map
from sitl.mavlink_io import GCS_COMPID, GCS_SYSID, MSGS, Encoder, parse_datagram, ports_for, unpack_payload
from sitl.swarm import pick_base_port
from tests.conftest import (
    SwarmRun,
    batch_reference,
    long_flight_genome,
    read_outcome,
    save_test_genome,
    strip_swarm_extras,
    swarm_marker,
    wait_for_line,
    wait_no_processes,
)

pytestmark = pytest.mark.swarm

DOWNTOWN = load_map("downtown")
COUNT = 2
_PV = MSGS["PARAM_VALUE"]


def _free_udp_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)  # the whole flight's telemetry fits
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.05)
    return s


def test_one_gcs_port_hears_every_vehicle_by_system_id_and_reaches_each(tmp_path):
    genome = long_flight_genome(DOWNTOWN)
    ref, _ = batch_reference(
        DOWNTOWN, genome, seed=0, cooperative=False, evader_divisor=None, team_size=COUNT
    )
    gpath = save_test_genome(tmp_path / "g.npz", genome, False)
    base = pick_base_port(COUNT)
    gcs_sock = _free_udp_socket()
    gcs_port = gcs_sock.getsockname()[1]
    out_path = tmp_path / "outcome.json"
    run = SwarmRun(
        [
            "--count",
            str(COUNT),
            "--genome",
            str(gpath),
            "--map",
            "downtown",
            "--seed",
            "0",
            "--base-port",
            str(base),
            "--gcs",
            f"127.0.0.1:{gcs_port}",
            "--outcome",
            str(out_path),
        ],
        tmp_path / "swarm.log",
    )
    enc = Encoder(GCS_SYSID, GCS_COMPID)
    source_of: dict[int, set] = {}  # system id -> addresses its frames came from
    kinds: dict[int, set] = {}  # system id -> message names heard
    asked: set[int] = set()
    answered: set[int] = set()
    try:
        wait_for_line(tmp_path / "swarm.log", "all ready", timeout=90, proc=run.proc)
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline:
            try:
                data, addr = gcs_sock.recvfrom(65535)
            except TimeoutError:
                if run.proc.poll() is not None:
                    break
                continue
            for fr in parse_datagram(data):
                source_of.setdefault(fr.sysid, set()).add(addr)
                kinds.setdefault(fr.sysid, set()).add(MSGS_BY_ID.get(fr.msgid, fr.msgid))
                if fr.msgid == _PV.id and unpack_payload(_PV, fr.payload)["param_index"] == 0:
                    answered.add(fr.sysid)
                if fr.sysid not in asked:  # ask each vehicle, at its own address, for one parameter
                    asked.add(fr.sysid)
                    request = enc.encode(
                        "PARAM_REQUEST_READ",
                        target_system=fr.sysid,
                        target_component=1,
                        param_id=b"",
                        param_index=0,
                    )
                    gcs_sock.sendto(request, addr)
        rc, _ = run.wait(timeout=60)
    finally:
        run.kill()
        gcs_sock.close()
    assert rc == 0, run.stderr()
    assert wait_no_processes(swarm_marker(run.proc.pid)) == []
    assert set(source_of) == {1, 2}, source_of
    for i in range(COUNT):
        assert source_of[i + 1] == {("127.0.0.1", ports_for(base, i).vehicle)}, source_of
        assert {"HEARTBEAT", "GLOBAL_POSITION_INT"} <= kinds[i + 1], kinds
    assert answered == {1, 2}, (asked, answered)
    assert strip_swarm_extras(read_outcome(out_path)) == ref  # the extra peer steers nothing


MSGS_BY_ID = {m.id: name for name, m in MSGS.items()}
