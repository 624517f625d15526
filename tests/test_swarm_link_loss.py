"""The swarm's link loss, measured: a UDP proxy (a thread of this test) sits between vehicle 0 and
its autopilot, started by hand with each other's address pointing at the proxy, with
``--sensor-link-loss-p`` and ``--command-link-loss-p`` on. A lost sensor message shows on the wire
as step k's telemetry carrying the same reading as step k - 1's (the MAV flies 2.24 m a step, so
two states never share a degE7 fix): the steps where the proxy sees that are exactly the
documented draws, and their rate is the configured one within a binomial bound. The command
link's losses are the vehicle's own counts (its stats line), checked the same way. In lockstep and
in real time (x5): the same rule, so the same messages are lost."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from autopilot.network import layout_for
from sitl.link_loss import command_source, sensor_source
from sitl.mavlink_io import MSGS, parse_datagram, ports_for, step_of_time_ms, unpack_payload
from sitl.settings import WorldSettings
from sitl.swarm import pick_base_port
from tests.conftest import REPO, ensure_warm, save_test_genome
from tests.udp_proxy import UdpProxy, fly_through

pytestmark = pytest.mark.swarm

SEED = 1
P_LOSS = 0.3
STEPS = 300
_GPI = MSGS["GLOBAL_POSITION_INT"]


class Proxy(UdpProxy):
    """Passes every datagram through, noting each step's GLOBAL_POSITION_INT reading on the way to
    the autopilot."""

    def __init__(self, vehicle_port: int, autopilot_port: int):
        super().__init__(vehicle_port, autopilot_port)
        self.readings: dict[int, tuple[int, int, int]] = {}  # step -> (lat, lon, hdg) sent to the autopilot

    def from_vehicle(self, data: bytes) -> bytes:
        for fr in parse_datagram(data):
            if fr.msgid == _GPI.id:
                f = unpack_payload(_GPI, fr.payload)
                self.readings[step_of_time_ms(f["time_boot_ms"])] = (f["lat"], f["lon"], f["hdg"])
        return data


def _binomial_ok(lost: int, n: int, p: float) -> bool:
    return abs(lost / n - p) <= 4.0 * math.sqrt(p * (1.0 - p) / n)


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_proxy_measures_the_configured_loss_rate(clock, tmp_path):
    lay = layout_for(False)
    genome = np.zeros(lay.genome_length)  # straight on, never a tag: a long flight across the map
    genome[lay.n_hidden * (lay.n_in + 1) + lay.n_hidden + 1] = -5.0
    gpath = save_test_genome(tmp_path / "g.npz", genome, False)
    ensure_warm()
    base = pick_base_port(1)
    pt = ports_for(base, 0)
    proxy = Proxy(pt.vehicle_onboard, pt.autopilot)
    proxy.start()
    common = ["--count", "1", "--base-port", str(base), "--prefix", f"mavswarm/linkloss-{os.getpid()}"]
    world = ["--map", "plain", "--seed", str(SEED)]
    loss = ["--sensor-link-loss-p", repr(P_LOSS), "--command-link-loss-p", repr(P_LOSS)]
    paced = ["--realtime", "--speedup", "5"] if clock == "realtime" else []  # the autopilot has no clock
    argvs = {
        "arbiter": ["sitl.arbiter", *world, *loss, *common, *paced, "--max-steps", str(STEPS)],
        "vehicle": [
            "sitl.vehicle",
            "--instance",
            "0",
            *world,
            *loss,
            "--gs",
            "none",
            *common,
            *paced,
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
    rules = WorldSettings(sensor_link_loss_p=P_LOSS, command_link_loss_p=P_LOSS).rules()
    seed = np.uint64(SEED)
    seen = proxy.readings
    assert set(range(STEPS)) <= set(seen), sorted(set(range(STEPS)) - set(seen))[:10]
    # Sensor link, on the wire: a step whose reading repeats the last one's was lost.
    stale = [k for k in range(1, STEPS) if seen[k] == seen[k - 1]]
    assert stale == [k for k in range(1, STEPS) if sensor_source(rules, seed, k, 0) < 0]
    assert _binomial_ok(len(stale), STEPS - 1, P_LOSS), len(stale)
    # Command link: the vehicle's counts.
    line = next(
        ln for ln in (tmp_path / "vehicle.log").read_text().splitlines() if ln.startswith("mav-sitl stats ")
    )
    stats = json.loads(line[len("mav-sitl stats ") :])
    assert stats["link_sensor_due"] == STEPS - 1 and stats["link_sensor_lost"] == len(stale)
    assert stats["link_command_due"] == STEPS
    lost = stats["link_command_lost"]
    assert lost == sum(command_source(rules, seed, k, 0) < 0 for k in range(STEPS))
    assert _binomial_ok(lost, STEPS, P_LOSS), lost
    assert stats["failsafe_step"] == -1
    assert clock == "realtime" or stats["late_steps"] == 0
