"""Really separate: the autopilot steers from what arrives on the wire, nothing else. A UDP proxy
(in this test) sits between vehicle 0 and its autopilot, the two started by hand with each
other's address pointing at the proxy. For the first steps it passes frames through unchanged
and the autopilot's commands equal the batch evaluator's turns; from step SWITCH on it rewrites
every DISTANCE_SENSOR to an obstacle 5 m away (re-framed with a good CRC), and the autopilot's
steering changes. On the way it drops the first telemetry datagram of step DROP_TELEMETRY and the
first command datagram of step DROP_COMMAND: the lockstep's repeats recover both, with no
failsafe and no change to the flight."""

from __future__ import annotations

import os

import pytest

from maps.loader import load_map
from maps.wire import yaw_rate_to_turn
from sitl.mavlink_io import MSGS, Encoder, parse_datagram, ports_for, step_of_time_ms, unpack_payload
from sitl.swarm import pick_base_port
from tests.conftest import (
    REPO,
    batch_reference,
    ensure_warm,
    homing_genome,
    read_outcome,
    save_test_genome,
)
from tests.udp_proxy import UdpProxy, fly_through

pytestmark = pytest.mark.swarm

PLAIN = load_map("plain")
SWITCH = 15
DROP_TELEMETRY = 3
DROP_COMMAND = 6
_DS = MSGS["DISTANCE_SENSOR"]
_SAT = MSGS["SET_ATTITUDE_TARGET"]


class Proxy(UdpProxy):
    """Rewrites DISTANCE_SENSOR from step SWITCH on, notes the autopilot's yaw rates and drops the
    first telemetry datagram of step DROP_TELEMETRY and the first command of step DROP_COMMAND."""

    def __init__(self, vehicle_port: int, autopilot_port: int):
        super().__init__(vehicle_port, autopilot_port)
        self.reframe = Encoder(1, 1)
        self.yaw_rates: dict[int, float] = {}
        self.altered = 0
        self.dropped: list[str] = []

    def from_vehicle(self, data: bytes) -> bytes | None:  # telemetry from the vehicle
        out = []
        frames = parse_datagram(data)
        if "telemetry" not in self.dropped and any(
            fr.msgid == _DS.id
            and step_of_time_ms(unpack_payload(_DS, fr.payload)["time_boot_ms"]) == DROP_TELEMETRY
            for fr in frames
        ):
            self.dropped.append("telemetry")
            return None
        for fr in frames:
            if fr.msgid == _DS.id:
                f = unpack_payload(_DS, fr.payload)
                if step_of_time_ms(f["time_boot_ms"]) >= SWITCH:
                    f["current_distance"] = 500
                    self.reframe.seq = fr.seq
                    out.append(self.reframe.encode("DISTANCE_SENSOR", **f))
                    self.altered += 1
                    continue
            out.append(fr.raw)
        return b"".join(out)

    def from_autopilot(self, data: bytes) -> bytes | None:  # commands from the autopilot
        drop = False
        for fr in parse_datagram(data):
            if fr.msgid == _SAT.id:
                f = unpack_payload(_SAT, fr.payload)
                k = step_of_time_ms(f["time_boot_ms"])
                self.yaw_rates[k] = f["body_yaw_rate"]
                if k == DROP_COMMAND and "command" not in self.dropped:
                    self.dropped.append("command")
                    drop = True
        return None if drop else data


def test_altered_distance_sensor_changes_the_steering(tmp_path):
    genome = homing_genome(False, noise=0.5, seed=1, diagonal_m=PLAIN.diagonal_m)
    _, trace = batch_reference(PLAIN, genome, seed=1, cooperative=False, evader_divisor=None, team_size=1)
    gpath = save_test_genome(tmp_path / "g.npz", genome, False)
    ensure_warm()
    base = pick_base_port(1)
    pt = ports_for(base, 0)
    proxy = Proxy(pt.vehicle_onboard, pt.autopilot)
    proxy.start()
    common = ["--count", "1", "--base-port", str(base), "--prefix", f"mavswarm/proxytest-{os.getpid()}"]
    argvs = {
        "arbiter": [
            "sitl.arbiter",
            "--map",
            "plain",
            "--seed",
            "1",
            *common,
            "--outcome",
            str(tmp_path / "outcome.json"),
        ],
        "vehicle": [
            "sitl.vehicle",
            "--instance",
            "0",
            "--map",
            "plain",
            "--gs",
            "none",
            *common,
            "--autopilot",
            f"127.0.0.1:{proxy.to_vehicle.getsockname()[1]}",
        ],
        "autopilot": [
            "autopilot.main",
            "--instance",
            "0",
            "--map",
            "plain",
            "--genome",
            str(gpath),
            *common,
            "--vehicle",
            f"127.0.0.1:{proxy.to_autopilot.getsockname()[1]}",
        ],
    }
    fly_through(proxy, argvs, tmp_path, REPO)
    assert proxy.altered > 0
    assert proxy.dropped == ["telemetry", "command"]
    assert read_outcome(tmp_path / "outcome.json")["failsafe"] == []
    turns = {k: yaw_rate_to_turn(v) for k, v in proxy.yaw_rates.items()}
    # Passed through unchanged: the commands are the batch world's turns.
    assert all(turns[k] == trace.turn_rad[0, k, 0] for k in range(SWITCH)), turns
    # Altered sonar from SWITCH on: the autopilot steers differently.
    assert turns[SWITCH] != trace.turn_rad[0, SWITCH, 0]
