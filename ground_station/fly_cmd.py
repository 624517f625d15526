"""``mav-gs fly``: the ground station of a running swarm (``mav-swarm up`` starts one with
``--record``). One MAVLink link per vehicle, system id 255: it binds 127.0.0.1:P + 10·I + 2
(the ground-station peer every vehicle sends to, ``sitl.mavlink_io.ports_for``), sends a GCS
HEARTBEAT to each vehicle once a second, and records every valid frame it receives from that
vehicle into DIR/mav{I}.tlog (with ``--signing-key``, only frames with a good signature), and
prints the vehicles' STATUSTEXT events. When the swarm's target process publishes the end of the
episode on zenoh it writes DIR/outcome.json and DIR/flight.rrd (``ground_station.recording``),
prints the outcome and stops. Started after the swarm, it records the rest of the flight."""

from __future__ import annotations

import argparse
import io
import json
import os
import select
import socket
import sys
import time
from pathlib import Path

from ground_station.cli import UserError

HEARTBEAT_S = 1.0
DRAIN_S = 0.3  # after the final message: telemetry of the last state still in flight


def register(subparsers) -> None:
    p = subparsers.add_parser("fly", help="attach the ground station to a running swarm and record it",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--count", type=int, default=4, help="vehicles in the swarm (default %(default)s)")
    p.add_argument("--base-port", type=int, default=None, help="the swarm's base port P (default 14560)")
    p.add_argument("--zenoh-port", type=int, default=None, help="the swarm's zenoh router (default P + 9)")
    p.add_argument("--prefix", default=None, help="the swarm's zenoh key prefix (default: any swarm on the router)")
    p.add_argument("--record", metavar="DIR", default=None,
                   help="write mav{I}.tlog, outcome.json and flight.rrd here (without it: events and outcome only)")
    p.add_argument("--signing-key", metavar="FILE", default=None)
    p.add_argument("--join-barrier", action="store_true", help="take part in the swarm's ready barrier "
                   "(mav-swarm does this, so that nothing is flown before the recorder listens)")
    p.add_argument("--idle-timeout", type=float, default=30.0, metavar="S",
                   help="stop when nothing arrives for this long (default %(default)s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ground_station.tlog import TlogWriter
    from sitl.bus import Bus, ReadyAnnouncer, unpack_final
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

    statustext = MSGS["STATUSTEXT"]
    if args.count < 1:
        raise UserError(f"--count must be >= 1, got {args.count}")
    if args.join_barrier and not args.prefix:
        raise UserError("--join-barrier needs the swarm's --prefix")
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
    import pymavlink.dialects.v20.common as mavdef

    socks, vehicles, encs, tlogs = [], [], [], []
    try:
        for i in range(args.count):
            pt = ports_for(base, i)
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            try:
                s.bind(("127.0.0.1", pt.gs))
            except OSError as exc:
                raise UserError(f"cannot listen on 127.0.0.1:{pt.gs} for vehicle {i}: {exc.strerror}") from None
            s.setblocking(False)
            socks.append(s)
            vehicles.append(("127.0.0.1", pt.vehicle))
            encs.append(Encoder(GCS_SYSID, GCS_COMPID, Signer(key, i) if key else None))
            if rec is not None:
                tlogs.append(TlogWriter(rec / f"mav{i}.tlog"))
        checker = SignatureChecker(key) if key else None
        counters = ParseCounters()
        refused = 0
        bus = Bus.open_client(args.zenoh_port or zenoh_port_for(base), args.prefix or "mavswarm/*")
        bus.subscribe(bus.keys.final)
        announcer = None
        if args.join_barrier:
            announcer = ReadyAnnouncer(bus, "gs", 0, os.getpid())
            bus.subscribe(bus.keys.broadcast)
        index_of = {s.fileno(): i for i, s in enumerate(socks)}
        next_hb = 0.0
        last_rx = time.monotonic()
        final = None
        drain_until = None
        while True:
            now = time.monotonic()
            if now >= next_hb:  # before the first ready: a vehicle sends to us once it has heard us
                for i, s in enumerate(socks):
                    hb = encs[i].encode("HEARTBEAT", type=mavdef.MAV_TYPE_GCS, autopilot=mavdef.MAV_AUTOPILOT_INVALID,
                                        base_mode=0, custom_mode=0, system_status=mavdef.MAV_STATE_ACTIVE,
                                        mavlink_version=3)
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
                        last_rx = time.monotonic()
            item = bus.get(0)
            while item is not None:
                k, payload = item
                if k.endswith("/broadcast"):
                    if announcer is not None:  # the run has started
                        announcer = None
                        bus.unsubscribe(bus.keys.broadcast)
                elif k.endswith("/final") and final is None:
                    final = unpack_final(payload)
                    drain_until = time.monotonic() + DRAIN_S
                item = bus.get(0)
            if drain_until is not None and time.monotonic() >= drain_until:
                break
            if time.monotonic() - last_rx > args.idle_timeout:
                print(f"mav-gs fly: nothing from the swarm for {args.idle_timeout:g} s; stopping", file=sys.stderr)
                break
        for t in tlogs:
            t.close()
        if final is not None:
            outcome, trace_npz = final
            if rec is not None:
                _write_records(rec, outcome, trace_npz)
            print(f"mav-gs fly: {outcome['steps']} steps, target {outcome['target']['state']}; "
                  + ", ".join(f"MAV {m['id']} {m['end_reason']} at {m['end_step']}" for m in outcome["mavs"]),
                  file=sys.stderr)
            if args.prefix:
                bus.publish(f"{args.prefix}/final_ack", b"ok")
        bus.close()
        if tlogs:
            print(f"mav-gs fly: recorded {', '.join(f'mav{i}.tlog {t.records} frames' for i, t in enumerate(tlogs))}"
                  f"{'' if final else ' (no end of episode seen)'}; refused {refused}; {counters.bad_crc} bad CRC",
                  file=sys.stderr)
        return 0 if final is not None else 1
    finally:
        for t in tlogs:
            t.close()
        for s in socks:
            s.close()


def _write_records(rec: Path, outcome: dict, trace_npz: bytes) -> None:
    """outcome.json, and flight.rrd from the arbiter's per-step trace (one episode)."""
    import numpy as np

    tmp = rec / f".outcome.json.{os.getpid()}"
    tmp.write_text(json.dumps(outcome, indent=2) + "\n")
    os.replace(tmp, rec / "outcome.json")
    try:
        from evolve.evaluator import Trace
        from ground_station.recording import write_flight_rrd
        from maps.loader import load_map
    except ImportError as exc:  # the recorder is optional: the .tlog files and outcome.json are the record
        print(f"mav-gs fly: no flight.rrd ({exc})", file=sys.stderr)
        return
    with np.load(io.BytesIO(trace_npz), allow_pickle=False) as z:
        fields = {f: z[f][None] for f in ("pos_m", "heading_rad", "reason", "ranges_cm", "turn_rad", "tag",
                                          "target_m", "target_state")}
        map_spec = str(z["map"])
    try:
        write_flight_rrd(rec / "flight.rrd", load_map(map_spec), Trace(**fields), 0, outcome)
    except (ValueError, OSError) as exc:  # the .tlog files and outcome.json stand without it
        print(f"mav-gs fly: flight.rrd not written: {exc}", file=sys.stderr)
