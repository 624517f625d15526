"""``mav-gs fly``: the ground station of a running swarm (``mav-swarm up`` starts one with
``--record``). One MAVLink link per vehicle, system id 255: it binds 127.0.0.1:P + 10·I + 2
(the ground-station peer every vehicle sends to, ``sitl.mavlink_io.ports_for``), sends a GCS
HEARTBEAT to each vehicle once a second, and records every valid frame it receives from that
vehicle into DIR/mav{I}.tlog (with ``--signing-key``, only frames with a good signature), and
prints the vehicles' STATUSTEXT events. When the swarm's target process publishes the end of the
episode on zenoh it writes DIR/outcome.json and DIR/flight.rrd (``ground_station.recording``),
prints the outcome and stops. Started after the swarm, it records the rest of the flight.

Interrupted (Ctrl-C, SIGTERM, or its launcher gone) it still writes the record: the target
process's own interrupted outcome if it comes within a moment, else one built from the per-step
trace rows it has received (``sitl.bus_messages.TraceRowMsg``), with ``"interrupted": {"step": k, "by":
...}`` and flight.rrd up to that state (with signals, the signals the rows carry, logged as from
the target process's trace); it exits 130 (SIGINT) or 143. The target process's outcome
carries the scenario flown; a record built from the trace rows takes it from the scenario flags
(``mav-swarm up`` passes the swarm's)."""

from __future__ import annotations

import argparse
import io
import json
import os
import select
import signal
import socket
import sys
import time
from pathlib import Path

from ground_station.errors import UserError
from maps.files import atomic_write_text
from sitl.cli_help import FORMATTER, examples
from sitl.scenario_args import add_scenario_args, swarm_world

HEARTBEAT_S = 1.0
DRAIN_S = 0.3  # after the final message: telemetry of the last state still in flight
FINAL_AFTER_SIGNAL_S = 1.0  # interrupted: how long the target process's own outcome is waited for


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fly",
        help="attach the ground station to a running swarm and record it",
        description=__doc__,
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-gs fly --credentials creds/gs.json --record flights/attached",
            "mav-gs fly --credentials creds/gs.json                  # events and outcome only, no files",
            "mav-gs fly --credentials creds/gs.json --signing-key key.txt --idle-timeout 10",
        ),
    )
    p.add_argument(
        "--count", type=int, default=None, help="vehicles in the swarm (default 4, or the credentials')"
    )
    p.add_argument("--base-port", type=int, default=None, help="the swarm's base port P (default 14560)")
    p.add_argument("--zenoh-port", type=int, default=None, help="the swarm's zenoh router (default P + 9)")
    p.add_argument(
        "--prefix", default=None, help="the swarm's zenoh key prefix (default: any swarm on the router)"
    )
    p.add_argument(
        "--record",
        metavar="DIR",
        default=None,
        help="write mav{I}.tlog, outcome.json and flight.rrd here (without it: events and outcome only)",
    )
    p.add_argument(
        "--signing-key",
        metavar="FILE",
        default=None,
        help="the swarm's MAVLink 2 signing key file (mav-gs keygen): keep only well-signed frames",
    )
    p.add_argument(
        "--credentials",
        metavar="FILE",
        default=None,
        help="the swarm's ground-station credentials (mav-swarm up --export-credentials DIR writes "
        "DIR/gs.json); they also say where the swarm is (base port, zenoh port, prefix, count) and "
        "what it flies (scenario, seed), which the record then names",
    )
    p.add_argument("--secrets-fd", type=int, default=None, metavar="N", help=argparse.SUPPRESS)
    p.add_argument(
        "--join-barrier",
        action="store_true",
        help="take part in the swarm's ready barrier "
        "(mav-swarm does this, so that nothing is flown before the recorder listens)",
    )
    # The swarm's scenario, for the outcome of a record built from the trace rows when the flight is
    # interrupted (mav-swarm up passes its own; the target process's outcome carries it otherwise).
    add_scenario_args(p, seed_from="the swarm's, from --credentials")
    p.add_argument(
        "--idle-timeout",
        type=float,
        default=30.0,
        metavar="S",
        help="stop when nothing arrives for this long once the flight has begun (default %(default)s)",
    )
    p.add_argument(
        "--start-timeout",
        type=float,
        default=300.0,
        metavar="S",
        help="stop when the flight has not begun after this long (default %(default)s)",
    )
    p.set_defaults(func=run)


class FlightRows:
    """The trace rows of one flight as they arrive, for a record of an interrupted flight:
    ``Trace`` arrays of one episode (``evolve.evaluator.Trace``, with ``n_signals`` signal
    channels: what each MAV sent, which the rows carry with signals on) filled state by state, and
    the latest row (what an outcome needs)."""

    def __init__(self, n_signals: int = 0) -> None:
        self.n_signals = int(n_signals)
        self.trace = None
        self.last = None
        self.first_k: int | None = None

    def add(self, row) -> None:
        from evolve.evaluator import Trace

        n = row.x_m.shape[0]
        if self.trace is None:
            self.trace = Trace.empty(1, n, self.n_signals)
            self.first_k = row.k
        t, k = self.trace, row.k
        if not 0 <= k < t.pos_m.shape[1] or t.pos_m.shape[2] != n:
            return
        t.pos_m[0, k, :, 0] = row.x_m
        t.pos_m[0, k, :, 1] = row.y_m
        t.heading_rad[0, k] = row.heading_rad
        t.reason[0, k] = row.reason
        t.target_m[0, k] = (row.tx_m, row.ty_m)
        t.target_state[0, k] = row.target_state
        if k > 0:
            t.ranges_cm[0, k - 1] = row.ranges_cm
            t.turn_rad[0, k - 1] = row.turn_rad
            t.tag[0, k - 1] = row.tag
            if self.n_signals:
                t.signal[0, k - 1] = row.signal
        if self.last is None or k >= self.last.k:
            self.last = row

    @property
    def complete_from_start(self) -> bool:
        return self.first_k == 0

    def outcome(self, world, seed: int, interrupted_by: str) -> dict | None:  # noqa: ANN001 - WorldSettings
        import numpy as np

        from sitl.outcome import outcome_dict
        from sitl.params import FLYING

        r = self.last
        if r is None:
            return None
        out = outcome_dict(
            map_name=world.load_map().name,
            seed=seed,
            cooperative=world.cooperative,
            scenario=world.to_record(),
            steps=r.k,
            target_state=r.target_state,
            target_pos_m=(r.tx_m, r.ty_m),
            end_reason=r.reason,
            end_step=np.where(r.reason != FLYING, r.end_step, r.k),
            end_pos_m=np.stack([r.x_m, r.y_m], 1),
            energy_left=r.energy,
            tag_distance_m=r.tag_distance_m,
        )
        out["interrupted"] = {"step": int(r.k), "by": interrupted_by}
        return out


class BusDrain:
    """Hands what a ``sitl.bus.Bus`` delivered to ``handle(key, payload)``, each message once
    handled whole. A stop signal (``Stopped``, KeyboardInterrupt) can land while a message is
    handled (a trace row's first check once took a second, loading its kernel): the message then
    stays in hand and the next call, the drain after the signal, handles it first, so no trace row
    taken from the inbox is lost. ``handle`` must take a message twice as once (a signal can land
    after it is done, before the message is let go)."""

    def __init__(self, bus, handle) -> None:  # noqa: ANN001 - a Bus and a callable
        self.bus = bus
        self.handle = handle
        self.taken: list = []  # the message in hand

    def __call__(self, timeout: float = 0.0) -> None:
        if not self.taken:
            item = self.bus.get(timeout)
            if item is None:
                return
            self.taken.append(item)
        while self.taken:
            self.handle(*self.taken[0])
            self.taken.clear()
            item = self.bus.get(0)
            if item is not None:
                self.taken.append(item)


def _install_signal_handlers() -> None:
    """Ctrl-C raises KeyboardInterrupt even if this process was started with SIGINT ignored;
    SIGTERM (the launcher stopping it, or its parent-death signal) raises ``Stopped``; only the
    first of them, so that the record is written whole (``sitl.proc.stop_once_handlers``)."""
    from sitl.proc import stop_once_handlers

    stop_once_handlers()


def run(args: argparse.Namespace) -> int:
    from ground_station.tlog import TlogWriter
    from sitl.bus import Bus, ReadyAnnouncer
    from sitl.bus_messages import TraceRowMsg, unpack_final
    from sitl.credentials import read_credentials_file, read_secrets_fd
    from sitl.mavlink_io import (
        DEFAULT_BASE_PORT,
        GCS_COMPID,
        GCS_SYSID,
        MSGS,
        VEHICLE_COMPID,
        Encoder,
        ParseCounters,
        SignatureChecker,
        Signer,
        load_signing_key,
        parse_datagram,
        ports_for,
        unpack_payload,
        zenoh_port_for,
    )
    from sitl.proc import Stopped, ignore_stop_signals

    _install_signal_handlers()
    statustext = MSGS["STATUSTEXT"]
    creds = None
    if args.secrets_fd is not None:
        creds = read_secrets_fd(args.secrets_fd)
    elif args.credentials:
        creds = read_credentials_file(args.credentials)
    where = (creds.swarm or {}) if creds is not None else {}
    for name in ("count", "base_port", "zenoh_port", "prefix"):  # flags given on the command line win
        if name in where and getattr(args, name) is None:
            setattr(args, name, where[name])
    if args.count is None:
        args.count = 4
    if args.count < 1:
        raise UserError(f"--count must be >= 1, got {args.count}")
    if args.join_barrier and not args.prefix:
        raise UserError("--join-barrier needs the swarm's --prefix")
    if args.seed is None:
        args.seed = int(where.get("seed", 0))
    # Checked now, not after a Ctrl-C: the swarm's own scenario when its credentials carry it.
    world, warnings = swarm_world(args, where.get("scenario"), source=str(args.credentials or "--secrets-fd"))
    world = world.replace(team_size=args.count)
    for line in warnings:
        print(f"mav-gs fly: {line}", file=sys.stderr)
    base = args.base_port if args.base_port is not None else DEFAULT_BASE_PORT
    key = None
    if args.signing_key:
        try:
            key = load_signing_key(args.signing_key)
        except (OSError, ValueError) as exc:
            raise UserError(f"--signing-key: {exc}") from None
    rec = Path(args.record) if args.record else None
    if rec is not None:
        rec.mkdir(parents=True, exist_ok=True)
        # The recorder's modules (rerun, the trace type, the map loader) now, not after a Ctrl-C:
        # on a loaded machine their import alone can outlast the launcher's grace period.
        import evolve.evaluator  # noqa: F401
        import ground_station.recording  # noqa: F401
        import maps.loader  # noqa: F401
    import pymavlink.dialects.v20.common as mavdef

    if world.signals:
        # The trace rows' signal check runs a compiled kernel (sitl.signal_msg.signals_problem):
        # loaded now, not on the first row, where its second or so of loading was a window in
        # which a stop signal cut that row (state 0) out of the record (docs/swarm.md).
        from sitl.signal_msg import signals_problem

        signals_problem([0.0])

    socks, vehicles, encs, tlogs = [], [], [], []
    bus = None
    rows = FlightRows(world.signals)
    interrupted: str | None = None
    final = None
    try:
        for i in range(args.count):
            pt = ports_for(base, i)
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            try:
                s.bind(("127.0.0.1", pt.gs))
            except OSError as exc:
                raise UserError(
                    f"cannot listen on 127.0.0.1:{pt.gs} for vehicle {i}: {exc.strerror}"
                ) from None
            s.setblocking(False)
            socks.append(s)
            vehicles.append(("127.0.0.1", pt.vehicle))
            encs.append(Encoder(GCS_SYSID, GCS_COMPID, Signer(key, i) if key else None))
            if rec is not None:
                tlogs.append(TlogWriter(rec / f"mav{i}.tlog"))
        checker = SignatureChecker(key) if key else None
        counters = ParseCounters()
        refused = 0
        bus = Bus.open_client(args.zenoh_port or zenoh_port_for(base), args.prefix or "mavswarm/*", creds)
        bus.subscribe(bus.keys.final)
        bus.subscribe(bus.keys.trace)
        announcer = None
        if args.join_barrier:
            announcer = ReadyAnnouncer(bus, "gs", 0, os.getpid())
        index_of = {s.fileno(): i for i, s in enumerate(socks)}
        next_hb = 0.0
        t_open = time.monotonic()
        last_rx = None  # the flight has begun once the first trace row or vehicle frame is in
        drain_until = None

        def take(k: str, payload: bytes) -> None:
            nonlocal final, drain_until, announcer, last_rx
            # Handling a message twice (a stop signal between its end and its drop) changes nothing:
            # a row rewrites its own state, and only the first final message is kept.
            if k.endswith("/trace"):
                row = TraceRowMsg.unpack(payload)
                if row is not None and row.check(args.count, world.signals) is None:
                    rows.add(row)
                    announcer = None  # the run has started
                    last_rx = time.monotonic()
            elif k.endswith("/final") and final is None:
                final = unpack_final(payload)
                drain_until = time.monotonic() + DRAIN_S

        take_bus = BusDrain(bus, take)

        try:
            while True:
                now = time.monotonic()
                if now >= next_hb:  # before the first ready: a vehicle sends to us once it has heard us
                    for i, s in enumerate(socks):
                        hb = encs[i].encode(
                            "HEARTBEAT",
                            type=mavdef.MAV_TYPE_GCS,
                            autopilot=mavdef.MAV_AUTOPILOT_INVALID,
                            base_mode=0,
                            custom_mode=0,
                            system_status=mavdef.MAV_STATE_ACTIVE,
                            mavlink_version=3,
                        )
                        try:
                            s.sendto(hb, vehicles[i])
                        except OSError:
                            pass
                    next_hb = now + HEARTBEAT_S
                if announcer is not None:
                    announcer.tick()
                ready, _, _ = select.select(socks, [], [], 0.05)
                for s in ready:
                    i = index_of[s.fileno()]
                    while True:
                        try:
                            data, addr = s.recvfrom(65535)
                        except (BlockingIOError, InterruptedError):
                            break
                        except OSError:
                            continue
                        if addr != vehicles[i]:
                            continue
                        frames = []
                        for fr in parse_datagram(data, counters):
                            if fr.sysid != i + 1 or fr.compid != VEHICLE_COMPID:
                                continue
                            if checker is not None and checker.check(fr.raw, fr.sysid, fr.compid) != "ok":
                                refused += 1
                                continue
                            frames.append(fr.raw)
                            if fr.msgid == statustext.id:
                                text = unpack_payload(statustext, fr.payload)["text"].decode(errors="replace")
                                print(f"mav-gs fly: {text}", file=sys.stderr, flush=True)
                        if frames:
                            if tlogs:
                                tlogs[i].write_frames(frames)
                            if rows.last is not None:
                                last_rx = time.monotonic()
                take_bus()
                if drain_until is not None and time.monotonic() >= drain_until:
                    break
                now = time.monotonic()
                if last_rx is None and now - t_open > args.start_timeout:
                    print(
                        f"mav-gs fly: the flight has not begun after {args.start_timeout:g} s; stopping",
                        file=sys.stderr,
                    )
                    break
                if last_rx is not None and now - last_rx > args.idle_timeout:
                    print(
                        f"mav-gs fly: nothing from the swarm for {args.idle_timeout:g} s; stopping",
                        file=sys.stderr,
                    )
                    break
        except (KeyboardInterrupt, Stopped) as exc:
            interrupted = "SIGINT" if isinstance(exc, KeyboardInterrupt) else str(exc) or "SIGTERM"
            ignore_stop_signals()
            # The target process got the same signal and publishes its interrupted outcome at once.
            deadline = time.monotonic() + FINAL_AFTER_SIGNAL_S
            while final is None and time.monotonic() < deadline:
                take_bus(max(0.0, deadline - time.monotonic()))
        for t in tlogs:
            t.close()
        outcome = trace_npz = None
        if final is not None:
            outcome, trace_npz = final
        elif interrupted is not None:
            outcome = rows.outcome(world, args.seed, interrupted)
        if outcome is not None:
            if rec is not None:
                if trace_npz is not None:
                    _write_records(rec, outcome, trace_npz)
                else:
                    _write_records_from_rows(rec, outcome, rows, args.map)
            cut = outcome.get("interrupted")
            state = f" (interrupted at step {cut['step']})" if cut else ""
            print(
                f"mav-gs fly: {outcome['steps']} steps, target {outcome['target']['state']}{state}; "
                + ", ".join(f"MAV {m['id']} {m['end_reason']} at {m['end_step']}" for m in outcome["mavs"]),
                file=sys.stderr,
            )
            if final is not None and args.prefix:
                bus.publish(f"{args.prefix}/final_ack", b"ok")
        if tlogs:
            print(
                f"mav-gs fly: recorded {', '.join(f'mav{i}.tlog {t.records} frames' for i, t in enumerate(tlogs))}"
                f"{'' if outcome else ' (no end of episode seen)'}; refused {refused}; {counters.bad_crc} bad CRC",
                file=sys.stderr,
            )
        if interrupted is not None:
            return 130 if interrupted == "SIGINT" else 143
        return 0 if final is not None else 1
    finally:
        if bus is not None:
            bus.close()
        for t in tlogs:
            t.close()
        for s in socks:
            s.close()
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):  # from here a signal ends it quietly
            signal.signal(sig, signal.SIG_DFL)


def _write_json(path: Path, obj: dict) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2) + "\n", durable=False)


def _write_records(rec: Path, outcome: dict, trace_npz: bytes) -> None:
    """outcome.json, and flight.rrd from the arbiter's per-step trace (one episode)."""
    import numpy as np

    _write_json(rec / "outcome.json", outcome)
    from evolve.evaluator import Trace
    from ground_station.recording import write_flight_rrd
    from maps.loader import load_map
    from sitl.world import SIGNAL_TRACE_FIELDS, TRACE_FIELDS

    with np.load(io.BytesIO(trace_npz), allow_pickle=False) as z:
        # A world without signals leaves their fields out (sitl.arbiter): none, an empty last axis.
        fields = {f: z[f][None] for f in TRACE_FIELDS if f in z or f not in SIGNAL_TRACE_FIELDS}
        for f in SIGNAL_TRACE_FIELDS:
            fields.setdefault(f, np.zeros((*fields["reason"].shape, 0)))
        map_spec = str(z["map"])
    try:
        write_flight_rrd(rec / "flight.rrd", load_map(map_spec), Trace(**fields), 0, outcome)
    except (ValueError, OSError) as exc:  # the .tlog files and outcome.json stand without it
        print(f"mav-gs fly: flight.rrd not written: {exc}", file=sys.stderr)


def _write_records_from_rows(rec: Path, outcome: dict, rows: FlightRows, map_spec: str) -> None:
    """An interrupted flight's outcome.json and, when the rows cover it from state 0, its flight.rrd."""
    _write_json(rec / "outcome.json", outcome)
    if not rows.complete_from_start:
        print(
            "mav-gs fly: no flight.rrd (attached after the start: the trace rows do not cover state 0)",
            file=sys.stderr,
        )
        return
    from ground_station.recording import write_flight_rrd
    from maps.loader import load_map

    try:
        write_flight_rrd(rec / "flight.rrd", load_map(map_spec), rows.trace, 0, outcome)
    except (ValueError, OSError) as exc:  # the .tlog files and outcome.json stand without it
        print(f"mav-gs fly: flight.rrd not written: {exc}", file=sys.stderr)
