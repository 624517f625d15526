"""MAVLink 2 signing on every link (``--signing-key``): the signed swarm still flies exactly as
the batch evaluator, the ground station records the (signed) telemetry, and a vehicle refuses
and counts unsigned, wrongly signed and replayed frames while a correctly signed request from
a configured peer is answered."""

from __future__ import annotations

import os
import socket
import time

import pytest

from maps.loader import load_map
from sitl.mavlink_io import (
    GCS_COMPID,
    GCS_SYSID,
    MSGS,
    Encoder,
    SignatureChecker,
    Signer,
    parse_datagram,
    ports_for,
    unpack_payload,
)
from sitl.swarm import pick_base_port
from tests.conftest import (
    SwarmRun,
    batch_reference,
    long_flight_genome,
    process_stats,
    read_outcome,
    save_test_genome,
    strip_swarm_extras,
    tlog_messages,
    wait_for_line,
)

pytestmark = pytest.mark.swarm

DOWNTOWN = load_map("downtown")
_PV = MSGS["PARAM_VALUE"]


def test_signed_swarm_refuses_unsigned_forged_and_replayed_frames(tmp_path):
    key = os.urandom(32)
    key_file = tmp_path / "key.bin"
    key_file.write_bytes(key)
    genome = long_flight_genome(DOWNTOWN)
    ref, _ = batch_reference(DOWNTOWN, genome, seed=0, cooperative=False, evader_divisor=None)
    gpath = save_test_genome(tmp_path / "g.npz", genome, False)
    base = pick_base_port(4)
    pt = ports_for(base, 0)
    tool = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tool.bind(("127.0.0.1", pt.external))
    tool.settimeout(0.05)
    rec = tmp_path / "rec"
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
            "--signing-key",
            str(key_file),
            "--record",
            str(rec),
            "--command-timeout",
            "20",
            "--lost-timeout",
            "40",
        ],
        tmp_path / "swarm.log",
    )
    good = Encoder(GCS_SYSID, GCS_COMPID, Signer(key, 3))
    forged = Encoder(GCS_SYSID, GCS_COMPID, Signer(os.urandom(32), 3))
    plain = Encoder(GCS_SYSID, GCS_COMPID)
    checker = SignatureChecker(key)
    telemetry_signed = telemetry_total = 0

    def ask(enc: Encoder, index: int, raw: bytes | None = None, wait_s: float = 5.0) -> tuple[bytes, bool]:
        nonlocal telemetry_signed, telemetry_total
        frame = (
            raw
            if raw is not None
            else enc.encode(
                "PARAM_REQUEST_READ", target_system=1, target_component=1, param_id=b"", param_index=index
            )
        )
        tool.sendto(frame, ("127.0.0.1", pt.vehicle))
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            try:
                data, _ = tool.recvfrom(65535)
            except TimeoutError:
                continue
            for fr in parse_datagram(data):
                telemetry_total += 1
                telemetry_signed += checker.check(fr.raw, fr.sysid, fr.compid) == "ok"
                if fr.msgid == _PV.id and unpack_payload(_PV, fr.payload)["param_index"] == index:
                    return frame, True
        return frame, False

    try:
        wait_for_line(tmp_path / "swarm.log", "all ready", timeout=90, proc=run.proc)
        results = {}
        first, results["signed"] = ask(good, 1)
        _, results["unsigned"] = ask(plain, 2, wait_s=1.0)  # refusals: no answer within a second
        _, results["forged"] = ask(forged, 3, wait_s=1.0)
        _, results["replayed"] = ask(good, 1, raw=first, wait_s=1.0)
        _, results["signed again"] = ask(good, 4)
        rc, _ = run.wait(timeout=150)
    finally:
        run.kill()
        tool.close()
    assert rc == 0, run.stderr()
    assert results == {
        "signed": True,
        "unsigned": False,
        "forged": False,
        "replayed": False,
        "signed again": True,
    }
    assert (
        telemetry_total > 0 and telemetry_signed == telemetry_total
    )  # every frame from the vehicle is signed
    stats = process_stats(rec / "logs", "vehicle0", "mav-sitl stats ")
    assert stats["unsigned"] >= 1 and stats["bad_signature"] >= 1 and stats["replay"] >= 1
    assert strip_swarm_extras(read_outcome(rec / "outcome.json")) == ref
    assert len(tlog_messages(rec / "mav0.tlog", ["GLOBAL_POSITION_INT"])) >= ref["mavs"][0]["end_step"]
