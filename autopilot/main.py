"""``mav-autopilot``: the onboard controller of vehicle I, a process of its own.

It knows only what its messages say: its vehicle's GLOBAL_POSITION_INT (position in degE7,
heading in cdeg) and three DISTANCE_SENSOR ranges over MAVLink (``autopilot.link``), and on
zenoh the target broadcast (degE7 and tagged state) with every MAV's own broadcast position
(for the cooperative "teammate nearby" input). It turns them into the network's inputs with the
shared wire and encoding functions (``maps.wire``, ``autopilot.inputs``), runs the same network
module as evolution and commands its vehicle every step: the tag (when it fires, by the genome
file's tag trigger: whenever the output is high, or only when it turns high) as
MAV_CMD_DO_FLIGHTTERMINATION, waited for until acknowledged, then the steering as
SET_ATTITUDE_TARGET body_yaw_rate. With signals (a genome with signal outputs, ``autopilot.signals``)
it publishes what it sends at step k on zenoh (``<prefix>/signal/<i>``, ``sitl.signal_msg``),
before its commands, and decides step k only once it holds what every teammate flying at state k
sent at step k - 1 (or SIGNAL_WAIT_S has passed: a missing one then reads 0 and is counted, and that
teammate is not waited for until it is heard again). It never imports the world model (``sitl.world``,
``sitl.geometry``) nor ``evolve``; a test checks ``sys.modules``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

from autopilot.controller import Policy
from autopilot.genome_file import GenomeError, load_genome
from autopilot.inputs import N_INPUTS_COOPERATIVE, N_INPUTS_INDIVIDUAL, encode_inputs, teammate_nearby
from autopilot.link import AutopilotLink
from autopilot.network import TAG_TRIGGERS, decide, tag_fires
from autopilot.signals import heard_signals
from maps.loader import load_map
from maps.wire import cdeg_to_heading, e7_to_metres, signal_roundtrip, turn_to_yaw_rate
from sitl.bus import Bus, ReadyAnnouncer
from sitl.bus_messages import BroadcastMsg
from sitl.credentials import read_secrets_fd
from sitl.mavlink_io import (
    DEFAULT_BASE_PORT,
    is_loopback,
    load_signing_key,
    parse_hostport,
    ports_for,
    zenoh_port_for,
)
from sitl.params import TAGGED
from sitl.proc import UsageError, die_with_parent, process_start_s, run_main
from sitl.signal_msg import SIGNAL_WAIT_S, SignalMsg  # a missing signal reads 0 after it

SILENCE_EXIT_S = 60.0  # nothing from the swarm for this long: stop


def build_parser() -> argparse.ArgumentParser:
    from sitl.cli_help import FORMATTER, add_version, examples

    p = argparse.ArgumentParser(
        prog="mav-autopilot",
        description="Onboard controller of one MAV: an evolved "
        "network fed only by MAVLink telemetry and zenoh broadcasts.\n"
        "mav-swarm up starts one per vehicle; by hand, give it the flags of its vehicle.",
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-autopilot --instance 0 --genome g.npz --map plain",
            "mav-autopilot --instance 1 --genome coop.npz --cooperative --base-port 15000",
            "mav-autopilot --instance 0 --genome g.npz --vehicle 127.0.0.1:14564",
        ),
    )
    add_version(p)
    p.add_argument(
        "--instance",
        type=int,
        required=True,
        metavar="I",
        help="instance I: drives vehicle I (system id I + 1), ports P + 10·I",
    )
    p.add_argument(
        "--genome",
        required=True,
        metavar="G.npz",
        help="the genome file to fly (its controller and tag trigger)",
    )
    p.add_argument("--map", default="downtown", help="map name or file (geodetic origin and size)")
    p.add_argument("--cooperative", action="store_true", help="cooperative inputs (9-input genomes)")
    p.add_argument(
        "--tag-trigger",
        choices=TAG_TRIGGERS,
        default=None,
        help="when the tag output fires: level or rising (default: the genome file's; mav-swarm up "
        "passes the swarm's)",
    )
    p.add_argument(
        "--signal-range-m",
        type=float,
        default=0.0,
        metavar="M",
        help="teammates' signals are heard only within M metres (default: at any distance; mav-swarm up "
        "passes the swarm's; the genome file says how many signals there are)",
    )
    p.add_argument(
        "--count", type=int, default=4, help="MAVs in the swarm (teammates' broadcasts; default %(default)s)"
    )
    p.add_argument(
        "--base-port", type=int, default=DEFAULT_BASE_PORT, help="base port P (default %(default)s)"
    )
    p.add_argument(
        "--zenoh-port", type=int, default=None, help="the target process's zenoh router port (default P + 9)"
    )
    p.add_argument(
        "--prefix", default="mavswarm/default", help="zenoh key prefix of the swarm (default %(default)s)"
    )
    p.add_argument(
        "--vehicle",
        metavar="HOST:PORT",
        default=None,
        help="the vehicle's MAVLink address for this link (default 127.0.0.1:P + 10·I + 4)",
    )
    p.add_argument("--bind-port", type=int, default=None, help="own UDP port (default P + 10·I + 1)")
    p.add_argument(
        "--signing-key",
        metavar="FILE",
        default=None,
        help="MAVLink 2 signing key of the vehicle link (mav-gs keygen): sign, refuse unsigned frames",
    )
    p.add_argument(
        "--secrets-fd",
        type=int,
        default=None,
        metavar="N",
        help="read the swarm's credentials from this inherited pipe (mav-swarm up does this)",
    )
    p.add_argument(
        "--start-timeout",
        type=float,
        default=600.0,
        metavar="S",
        help="give up when the episode has not begun after this long (default %(default)s)",
    )
    return p


def warm_kernels(controller, n: int, cooperative: bool, lat0: float, lon0: float, diagonal_m: float) -> None:  # noqa: ANN001
    """Load (or compile and cache) every kernel a decision calls, with the argument types
    ``decide`` uses: before the barrier, and from ``mav-swarm warm``. It steps a throwaway policy
    of ``controller`` (an ``autopilot.controller.Controller``), never the one that flies: a
    recurrent controller's memory must start the flight empty."""
    net = Policy(controller, np.zeros(controller.genome_length))
    x, y = e7_to_metres(0, 0, lat0, lon0)
    teammate_nearby(0, np.zeros(n), np.zeros(n), np.zeros(n, dtype=np.bool_))
    inp = np.zeros(controller.n_in)
    sent = np.zeros((n, controller.n_signals))
    heard_signals(0, sent, np.zeros(n, dtype=np.bool_), np.zeros(n), np.zeros(n), 0.0, inp, 0)
    signal_roundtrip(0.5)
    encode_inputs(
        x,
        y,
        cdeg_to_heading(0),
        0.0,
        1.0,
        x,
        y,
        3001,
        3001,
        3001,
        diagonal_m,
        bool(cooperative),
        False,
        False,
        inp,
    )
    turn, high = decide(*net.outputs(inp))
    net.signals()
    tag_fires(high, True, False)
    turn_to_yaw_rate(turn)


def warm_every_controller() -> None:
    """``warm_kernels`` for every built-in controller, individual and cooperative, with the argument
    types of every map: what ``mav-swarm warm`` and the autopilots' fork server load."""
    from autopilot.controller import BUILT_IN, make_controller
    from autopilot.network import layout_for

    m = load_map("plain")
    diagonal_m = math.sqrt(float(m.width_m) ** 2 + float(m.height_m) ** 2)
    for coop in (False, True):
        lay = layout_for(coop)
        for name in BUILT_IN:
            controller = make_controller(name, lay.n_in, lay.n_hidden)
            warm_kernels(controller, 4, coop, float(m.origin_lat_deg), float(m.origin_lon_deg), diagonal_m)


class Autopilot:
    def __init__(self, args: argparse.Namespace):
        self.i = i = args.instance
        if args.count < 1 or not 0 <= i < args.count:
            raise UsageError(f"--instance must be in [0, --count), got {i} of {args.count}")
        gf = load_genome(args.genome)
        self.n_sig = gf.signals  # the genome's layout says how many signals it sends and hears
        self.n_base = N_INPUTS_COOPERATIVE if args.cooperative else N_INPUTS_INDIVIDUAL
        want = self.n_base + self.n_sig
        if gf.layout.n_in != want:
            raise GenomeError(
                f"{args.genome}: layout {gf.layout.describe()} does not fit this scenario, which needs "
                f"{want} inputs ({'cooperative' if args.cooperative else 'individual'})"
            )
        self.net = Policy(gf.make_controller(), gf.genome)  # the genome file names its controller
        # The genome file says how its tag output fires, unless the swarm's scenario overrides it.
        self.tag_rising = (args.tag_trigger or gf.tag_trigger) == "rising"
        self.prev_high = True  # tag output at this MAV's previous step; none yet counts as high
        self.cooperative = bool(args.cooperative)
        m = load_map(args.map)
        self.lat0, self.lon0 = float(m.origin_lat_deg), float(m.origin_lon_deg)
        w, h = float(m.width_m), float(m.height_m)
        self.diagonal_m = math.sqrt(w * w + h * h)
        ports = ports_for(args.base_port, i)
        vehicle = ("127.0.0.1", ports.vehicle_onboard)
        if args.vehicle:
            try:
                vehicle = parse_hostport(args.vehicle)
            except ValueError as exc:
                raise UsageError(str(exc)) from None
            if not is_loopback(vehicle[0]):
                raise UsageError(f"--vehicle {args.vehicle} is not on 127.0.0.1")
        key = None
        if args.signing_key:
            try:
                key = load_signing_key(args.signing_key)
            except (OSError, ValueError) as exc:
                raise UsageError(f"--signing-key: {exc}") from None
        self.creds = read_secrets_fd(args.secrets_fd) if args.secrets_fd is not None else None
        self.link = AutopilotLink(
            i,
            args.bind_port or ports.autopilot,
            vehicle,
            key,
            autopilot_key=self.creds.link_key if self.creds else None,
        )
        self.bus = Bus.open_client(args.zenoh_port or zenoh_port_for(args.base_port), args.prefix, self.creds)
        self.refused = 0  # broadcasts dropped by BroadcastMsg.check
        self.bus.subscribe(self.bus.keys.broadcast)
        if self.n_sig:
            if not 0.0 <= args.signal_range_m < math.inf:
                raise UsageError(f"--signal-range-m must be >= 0 metres, got {args.signal_range_m}")
            self.range_m = float(args.signal_range_m)
            self.bus.subscribe(self.bus.keys.signal_all)
            self.bus.declare(self.bus.keys.signal(i))  # before the barrier (sitl.bus.Bus.declare)
        self.heard: dict[int, dict[int, np.ndarray]] = {}  # step -> {teammate: its signals of that step}
        self.sent = np.zeros((args.count, self.n_sig))  # what each teammate sent at the last step
        self.decided_k = -1
        self.late_signals = 0  # teammates' signals that missed SIGNAL_WAIT_S
        self._signal_wait_from: float | None = None
        self.unheard: set[int] = set()  # teammates that missed SIGNAL_WAIT_S: not waited for
        self.inp = np.zeros(self.net.controller.n_in)
        self.xw = np.zeros(args.count)
        self.yw = np.zeros(args.count)
        self.fly = np.zeros(args.count, dtype=np.bool_)
        self.start_timeout_s = float(args.start_timeout)
        self.steps = 0
        self.tags = 0
        self.broadcast: BroadcastMsg | None = None

    def _drain_bus(self, timeout: float) -> bool:
        """Take the broadcasts that have arrived, in sequence (0, 1, 2, ...), each checked;
        anything else is dropped and counted."""
        item = self.bus.get(timeout)
        got = False
        while item is not None:
            if item[0] != self.bus.keys.broadcast:
                self._take_signal(*item)
                item = self.bus.get(0)
                continue
            b = BroadcastMsg.unpack(item[1])
            want = 0 if self.broadcast is None else self.broadcast.k + 1
            problem = "not a broadcast" if b is None else b.check(self.xw.shape[0], want)
            if problem is None:
                self.broadcast = b
                got = True
            elif b is None or b.k >= want:
                self.refused += 1
                if self.refused <= 10:
                    print(f"mav-autopilot {self.i}: refused a broadcast: {problem}", file=sys.stderr)
            item = self.bus.get(0)
        return got

    def _take_signal(self, key: str, payload: bytes) -> None:
        """Keep a teammate's signal (``sitl.signal_msg``), checked; a stale one is dropped, anything
        else wrong is dropped and counted."""
        j = key.rsplit("/", 1)[-1]
        if not j.isdigit() or int(j) == self.i:
            return  # our own, echoed by the router
        j = int(j)
        m = SignalMsg.unpack(payload)
        lo = max(self.decided_k, 0)
        problem = (
            "not a signal message"
            if m is None or j >= self.sent.shape[0]
            else m.check(j, self.n_sig, lo, self.decided_k + 1)
        )
        if problem is None and j in self.heard.get(m.k, {}):
            problem = f"a second signal of step {m.k}"
        if problem is None:
            self.heard.setdefault(m.k, {})[j] = m.values.copy()
            self.unheard.discard(j)
        elif m is None or m.k >= lo:
            self.refused += 1
            if self.refused <= 10:
                print(f"mav-autopilot {self.i}: refused a signal: {problem}", file=sys.stderr)

    def _signals_missing(self, b: BroadcastMsg) -> bool:
        """Whether a teammate flying at state b.k has not yet been heard for step b.k - 1; after
        SIGNAL_WAIT_S of waiting, no longer (the missing ones are counted and read 0)."""
        if not self.n_sig or b.k == 0:
            return False
        got = self.heard.get(b.k - 1, {})
        missing = [
            j
            for j in range(self.sent.shape[0])
            if j != self.i and b.flying[j] and j not in got and j not in self.unheard
        ]
        if not missing:
            self._signal_wait_from = None
            return False
        now = time.monotonic()
        if self._signal_wait_from is None:
            self._signal_wait_from = now
        if now - self._signal_wait_from < SIGNAL_WAIT_S:
            return True
        self.late_signals += len(missing)
        self.unheard.update(missing)
        self._signal_wait_from = None
        return False

    def warm_up(self) -> None:
        warm_kernels(
            self.net.controller, self.xw.shape[0], self.cooperative, self.lat0, self.lon0, self.diagonal_m
        )

    def run(self) -> int:
        self.warm_up()
        print(
            f"mav-autopilot {self.i}: ready {process_start_s():.2f} s after start",
            file=sys.stderr,
            flush=True,
        )
        announcer = ReadyAnnouncer(self.bus, "autopilot", self.i, os.getpid())
        give_up = time.monotonic() + self.start_timeout_s
        while self.broadcast is None:
            if time.monotonic() > give_up:
                print(
                    f"mav-autopilot {self.i}: the episode has not begun after {self.start_timeout_s:g} s; "
                    "stopping",
                    file=sys.stderr,
                )
                return 3
            announcer.tick()
            self.link.poll()
            self._drain_bus(0.02)
        done_k = -1
        served = 0  # copies of step done_k's telemetry already answered
        last_news = time.monotonic()
        while True:
            b = self.broadcast
            if b.over or not b.flying[self.i]:
                break
            if b.k <= done_k:
                if self._drain_bus(0.05):
                    last_news = time.monotonic()
                    continue
                self.link.poll()
                t = self.link.steps.get(done_k)
                if t is not None and t.copies > served:  # the vehicle repeated it: our command was lost
                    served = t.copies
                    self.link.repeat(done_k)
                if time.monotonic() - last_news > SILENCE_EXIT_S:
                    print(f"mav-autopilot {self.i}: the swarm is silent; stopping", file=sys.stderr)
                    return 3
                continue
            t = self.link.steps.get(b.k)
            if t is None or not t.complete():
                self.link.wait(0.005)
                self._drain_bus(0)
                continue
            if self._signals_missing(b):
                self._drain_bus(0.002)
                continue
            self.decide(b, t)
            done_k = b.k
            served = t.copies
            last_news = time.monotonic()
        print(
            "mav-autopilot stats "
            + json.dumps(
                {
                    "instance": self.i,
                    "steps": self.steps,
                    "tags": self.tags,
                    "refused_bus": self.refused + self.bus.refused,
                    "late_signals": self.late_signals,
                    **self.link.stats(),
                }
            ),
            file=sys.stderr,
        )
        return 0

    def decide(self, b: BroadcastMsg, t) -> None:
        """Inputs from the decoded messages, the network, and the step's commands."""
        i = self.i
        xw, yw = e7_to_metres(t.lat_e7, t.lon_e7, self.lat0, self.lon0)
        txw, tyw = e7_to_metres(int(b.target_lat_e7), int(b.target_lon_e7), self.lat0, self.lon0)
        near = False
        if self.cooperative or (self.n_sig and self.range_m):
            for m in range(self.xw.shape[0]):
                self.xw[m], self.yw[m] = e7_to_metres(
                    int(b.lat_e7[m]), int(b.lon_e7[m]), self.lat0, self.lon0
                )
            self.xw[i], self.yw[i] = xw, yw
        self.fly[:] = b.flying != 0
        if self.cooperative:
            near = bool(teammate_nearby(i, self.xw, self.yw, self.fly))
        heading = cdeg_to_heading(t.hdg_cdeg)
        encode_inputs(
            xw,
            yw,
            heading,
            math.sin(heading),
            math.cos(heading),
            txw,
            tyw,
            t.ranges_cm[0],
            t.ranges_cm[1],
            t.ranges_cm[2],
            self.diagonal_m,
            self.cooperative,
            b.target_state == TAGGED,
            near,
            self.inp,
        )
        if self.n_sig:  # what the teammates flying now sent at step k - 1 (autopilot.signals)
            self.sent[:] = 0.0
            for j, values in self.heard.get(b.k - 1, {}).items():
                self.sent[j] = values
            heard_signals(i, self.sent, self.fly, self.xw, self.yw, self.range_m, self.inp, self.n_base)
        turn, high = decide(*self.net.outputs(self.inp))
        if self.n_sig:  # sent before the commands: the teammates hear it at step k + 1
            values = np.array([signal_roundtrip(v) for v in self.net.signals()])
            self.bus.publish(self.bus.keys.signal(i), SignalMsg(b.k, i, values).pack())
            self.decided_k = b.k
            for old in [s for s in self.heard if s < b.k]:
                del self.heard[old]
        tag = bool(tag_fires(high, self.prev_high, self.tag_rising))
        self.prev_high = high
        if tag:
            self.tags += 1
            self.link.tag(b.k)
        self.link.steer(b.k, float(turn_to_yaw_rate(turn)))
        self.steps += 1

    def close(self) -> None:
        self.bus.close()
        self.link.sock.close()


def main(argv: list[str] | None = None) -> int:
    def go() -> int:
        die_with_parent()
        args = build_parser().parse_args(argv)
        a = Autopilot(args)
        try:
            return a.run()
        finally:
            a.close()

    return run_main("mav-autopilot", go)


if __name__ == "__main__":
    sys.exit(main())
