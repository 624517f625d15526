"""``mav-swarm host``: one swarm spread over several hosts, each launched by its own command.

  mav-swarm host --hosts HOSTS.toml --name NAME --genome G.npz [scenario options of up]
                 [--credentials-out DIR | --credentials DIR/NAME.json] [--json] [--outcome FILE]
                 [--realtime [--speedup K]] [--record DIR] [--signing-key FILE] [--gcs [HOST:PORT]]
                 [--no-fork-server]

The hosts file names every host, its address and the MAV instances it flies; exactly one host is
the arbiter's (``arbiter = true``)::

  [[host]]
  name = "a"
  address = "10.0.0.1"     # placeholder: this host's address on the network the hosts share
  mavs = [0, 1]
  arbiter = true

  [[host]]
  name = "b"
  address = "10.0.0.2"
  mavs = [2, 3]

Every host runs its own vehicle/autopilot pairs (MAVLink between a pair on that host's loopback,
the ports of ``sitl.mavlink_io.ports_for``). The arbiter host runs the target process, whose zenoh
router listens on loopback and on the arbiter host's address (port P + 9). Every other host runs
a zenoh router of its own inside this launcher, listening on its loopback only (its members'
clients connect there, as on one machine) and linked to the arbiter's router at the arbiter host's
address: the routers carry the lockstep between hosts, and the arbiter's barrier is still the one
barrier.

Credentials: the arbiter host's launcher makes the swarm's credentials (``sitl.credentials``) and
writes, for every other host, ``DIR/<host>.json`` (``--credentials-out DIR``, mode 0600, deleted
when the swarm ends): the link user and password of that host's router, and its members'
credentials. That host's launcher reads it (``--credentials FILE``; copy it there over a channel
you trust) and refuses a scenario other than the arbiter host's. Authenticated: the link between
the routers (zenoh user/password: the arbiter's router admits only the link users it made, and its
access control grants each link only the keys of the members behind it); each member's session
with its host's router (user/password and the access control per role of ``sitl.bus_config.swarm_acl``);
a host router admits data from the arbiter's router by its zenoh id; every bus message carries the
swarm's HMAC. Not encrypted: the link is plain TCP (zenoh TLS is not configured here).

The options of how the swarm flies are ``mav-swarm up``'s own (``sitl.launch.add_flight_args``): as
there, each host forks its vehicles and autopilots from its fork servers (``--no-fork-server``:
fresh interpreters). The clock (``--realtime``, ``--speedup``) is the arbiter host's: it travels in
every other host's credentials file, and another host refuses a different one. ``--record DIR`` is
for the arbiter host: its ground station joins the target process's barrier and writes outcome.json
and flight.rrd of the whole swarm and the .tlog files of that host's vehicles (each host's MAVLink
stays on its loopback). ``--signing-key`` and ``--gcs`` hold for the host that is given them: its
own key file, its own ground-control port on its loopback.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sitl.forkserver import ForkServerError
from sitl.hosts_file import host_bundles, load_hosts, read_bundle
from sitl.launch import add_flight_args, check_flight_args, check_signal_wait, clock_args, signing_args
from sitl.proc import Stopped, UsageError

LINK_CONNECT_TIMEOUT_S = 120.0  # the arbiter host may be started after this one


def open_host_router(bundle: dict, zport: int, upstream: str | None = None):
    """This host's zenoh router: loopback only, linked to the arbiter's router, closed (its members'
    dictionary, written to a private file only for the open; ACL per role; the arbiter's router
    admitted by its zenoh id for the keys of this host's members). ``upstream``: the arbiter's
    router as "ADDR:PORT" (default: the bundle's arbiter address, port ``zport``)."""
    import zenoh

    from sitl.bus import BusError
    from sitl.bus_config import link_grants, router_config, swarm_acl

    prefix, count = bundle["swarm"]["prefix"], bundle["swarm"]["count"]
    mine = sorted({m.instance for m in bundle["members"].values()})
    fd, path = tempfile.mkstemp(prefix="mavswarm-host-", suffix=".txt")  # mode 0600
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write("".join(f"{m.user}:{m.password}\n" for m in bundle["members"].values()))
        acl = swarm_acl(
            prefix, count, link_grants(prefix, {bundle["arbiter_zid"]: mine}, "zids", mirror=True)
        )
        cfg = router_config(
            zport,
            dictionary_file=path,
            acl=acl,
            user=bundle["link_user"],
            password=bundle["link_password"],
            connect=(upstream or f"{bundle['arbiter_address']}:{zport}",),
        )
        try:
            return zenoh.open(cfg)
        except zenoh.ZError as exc:
            raise BusError(f"cannot open this host's zenoh router on tcp/127.0.0.1:{zport}: {exc}") from None
    finally:
        os.unlink(path)


def _address_here(address: str) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((address, 0))
        return True
    except OSError:
        return False
    finally:
        s.close()


def add_host_parser(sub) -> None:
    """``mav-swarm host``: the options of ``up`` that a host needs, and the hosts file's."""
    from sitl.cli_help import FORMATTER, examples
    from sitl.mavlink_io import DEFAULT_BASE_PORT
    from sitl.scenario_args import add_scenario_args

    p = sub.add_parser(
        "host",
        help="run this host's part of a swarm spread over several hosts (a hosts file)",
        description=__doc__,
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-swarm host --hosts hosts.toml --name a --genome g.npz --credentials-out creds --json",
            "mav-swarm host --hosts hosts.toml --name b --genome g.npz --credentials creds/b.json",
        ),
    )
    p.add_argument(
        "--hosts", required=True, metavar="FILE", help="the hosts file (TOML, one [[host]] per host)"
    )
    p.add_argument("--name", required=True, metavar="NAME", help="which host of the file this is")
    p.add_argument("--genome", required=True, metavar="G.npz", help="the genome file the autopilots fly")
    add_scenario_args(p, from_genome=True)
    p.add_argument(
        "--base-port",
        type=int,
        default=DEFAULT_BASE_PORT,
        help="arbiter host: base port P (default %(default)s)",
    )
    p.add_argument(
        "--credentials-out",
        metavar="DIR",
        default=None,
        help="arbiter host: write every other host's credentials to DIR/<host>.json (mode 0600; deleted at exit)",
    )
    p.add_argument(
        "--credentials", metavar="FILE", default=None, help="other hosts: this host's credentials file"
    )
    p.add_argument(
        "--outcome", metavar="FILE", default=None, help="arbiter host: also write outcome.json here"
    )
    p.add_argument("--json", action="store_true", help="arbiter host: print the outcome JSON on stdout")
    add_flight_args(
        p
    )  # mav-swarm up's: the clock, --record, --signing-key, --gcs, timeouts, logs, fork server
    p.add_argument(
        "--link-timeout",
        type=float,
        default=LINK_CONNECT_TIMEOUT_S,
        metavar="S",
        help="other hosts: give up when the link to the arbiter's router is not up after S (default %(default)s)",
    )
    p.set_defaults(func=cmd_host)


def _start_pair(kids, sc, args, i: int, count: int, common: list[str], grid: list[str], members, fly) -> None:
    """Vehicle ``i`` and its autopilot, with the argument lists of ``mav-swarm up`` (``sitl.launch``);
    ``fly``: this host's ``_Flight``."""
    from sitl.launch import autopilot_args, vehicle_args

    v = vehicle_args(
        sc,
        i,
        count,
        common,
        grid,
        command_timeout_s=args.command_timeout,
        clock=fly.clock,
        signing=fly.signing,
        peers=[fly.gcs] if fly.gcs else [],
        gs_from_start=fly.record is not None,
    )
    kids.start_program(f"vehicle{i}", "vehicle", v, creds=members[f"vehicle{i}"])
    a = autopilot_args(sc, i, count, args.genome, common, signing=fly.signing)
    kids.start_program(f"autopilot{i}", "autopilot", a, creds=members[f"autopilot{i}"])


class _Flight:
    """How this host's part flies: the clock's arguments, the signing option, the ground-control
    address and the record directory (``--record``: the arbiter host only)."""

    def __init__(self, clock: list[str], signing: list[str], gcs: str | None, record: Path | None):
        self.clock, self.signing, self.gcs, self.record = clock, signing, gcs, record


def cmd_host(args: argparse.Namespace) -> int:
    from autopilot.genome_file import load_genome
    from sitl.credentials import make_swarm_credentials, write_secret_file
    from sitl.grid_file import save_grid
    from sitl.launch import Children, pick_base_port, ports_taken, warm_swarm_kernels
    from sitl.mavlink_io import zenoh_port_for
    from sitl.scenario_args import scenario_with_genome

    plan = load_hosts(args.hosts)
    me = plan.host(args.name)
    count = plan.count
    gcs = check_flight_args(args)
    clock = clock_args(args)
    if not _address_here(me.address):
        raise UsageError(
            f"{plan.source}: host {me.name}'s address {me.address} is not on this machine (--name?)"
        )
    gf = load_genome(args.genome)
    gsc = scenario_with_genome(
        args, gf.scenario, source=args.genome, tag_trigger=gf.tag_trigger, cooperative=gf.cooperative
    )
    sc = gsc.scenario
    check_signal_wait(args, sc.world.signals)
    flown = sc.world.replace(team_size=count).to_record()
    others = [h for h in plan.hosts if not h.arbiter]
    bundle = None
    if me.arbiter:
        if others and not args.credentials_out:
            raise UsageError(
                "the arbiter host needs --credentials-out DIR: the other hosts' credentials go there"
            )
        base = args.base_port if args.base_port else pick_base_port(count)
        prefix = f"mavswarm/{base}-{os.getpid()}"
    else:
        if args.record:
            raise UsageError(
                "--record: only the arbiter host records (its ground station joins the target "
                "process's barrier)"
            )
        if not args.credentials:
            raise UsageError(
                f"host {me.name} needs --credentials FILE (the arbiter host's --credentials-out DIR/{me.name}.json)"
            )
        bundle = read_bundle(args.credentials, plan, me)
        sw = bundle["swarm"]
        if sw["scenario"] != flown or sw["seed"] != sc.seed:
            raise UsageError(
                f"--credentials {args.credentials}: the arbiter host flies another scenario or seed "
                "(give this host the same genome and scenario options)"
            )
        if clock and clock != sw.get("clock", []):
            raise UsageError(
                f"--realtime/--speedup: the arbiter host flies {' '.join(sw.get('clock', [])) or 'lockstep'} "
                "(this host takes the clock from its credentials file: give it the same or none)"
            )
        base, prefix, clock = int(sw["base_port"]), sw["prefix"], list(sw.get("clock", []))
    zport = zenoh_port_for(base)
    record = Path(args.record).resolve() if args.record else None
    busy = ports_taken(base, count, gs=record is not None)
    if busy:
        raise UsageError(f"ports already in use on 127.0.0.1: {', '.join(map(str, busy[:8]))}")
    if record is not None:
        record.mkdir(parents=True, exist_ok=True)
        (record / "outcome.json").unlink(missing_ok=True)  # a DIR used before
    tmp_logs = args.log_dir is None and record is None
    if args.log_dir or record is not None:
        log_dir = Path(args.log_dir) if args.log_dir else record / "logs"
    else:
        log_dir = Path(tempfile.mkdtemp(prefix=f"mavswarm-{me.name}-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    fly = _Flight(clock, signing_args(args), gcs, record)
    grid_path = log_dir / "grid.npz"
    save_grid(grid_path, sc.map_data)
    for line in (gsc.line, *gsc.warnings):
        print(f"mav-swarm: {line}", file=sys.stderr)
    if not args.fork_server:  # else the fork servers and the target process load them
        print(
            f"mav-swarm: host {me.name}: kernels ready in {warm_swarm_kernels():.1f} s",
            file=sys.stderr,
            flush=True,
        )
    common = ["--base-port", str(base), "--zenoh-port", str(zport), "--prefix", prefix]
    grid = ["--grid", str(grid_path)]
    written: list[Path] = []
    kids = Children(log_dir)
    router = None
    rc = None
    try:
        if args.fork_server:  # first, and before any zenoh session of this process (sitl.forkserver)
            kids.start_fork_servers(prefix)
        if me.arbiter:
            creds = make_swarm_credentials(count)
            where = {"prefix": prefix, "base_port": base, "zenoh_port": zport, "count": count, "clock": clock}
            arb_creds, bundles = host_bundles(plan, creds, {**where, "scenario": flown, "seed": sc.seed})
            if others:
                out = Path(args.credentials_out)
                out.mkdir(parents=True, exist_ok=True)
                for name, text in bundles.items():
                    try:
                        written.append(write_secret_file(out / f"{name}.json", text))
                    except FileExistsError:
                        raise UsageError(
                            f"--credentials-out: {out / name}.json exists (another swarm's?)"
                        ) from None
            members = {k: v for k, v in creds.items() if k != "arbiter"}
            rc = _run_arbiter_host(args, plan, me, sc, kids, common, grid, log_dir, arb_creds, members, fly)
            return rc
        members = bundle["members"]
        _wait_fork_servers(kids)
        for i in me.mavs:
            _start_pair(kids, sc, args, i, count, common, grid, members, fly)
        # Opened after the forks: a child is never forked from a process running zenoh's threads.
        router = open_host_router(bundle, zport)
        print(
            f"mav-swarm: host {me.name}: MAVs {list(me.mavs)}, zenoh router tcp/127.0.0.1:{zport}, linking to "
            f"tcp/{bundle['arbiter_address']}:{zport}",
            file=sys.stderr,
            flush=True,
        )
        rc = _wait_members(kids, router, bundle, args.link_timeout)
        return rc
    except ForkServerError as exc:
        print(f"mav-swarm: {exc}", file=sys.stderr)
        rc = 1
        return rc
    except KeyboardInterrupt:
        return 130
    except Stopped:
        return 143
    finally:
        kids.stop_all()
        if router is not None:
            router.close()
        for p in written:
            p.unlink(missing_ok=True)
        if tmp_logs and rc == 0:
            shutil.rmtree(log_dir, ignore_errors=True)  # logs of a temporary folder, kept on a failure


def _wait_fork_servers(kids) -> None:
    """Wait until this host's fork servers have loaded their kernels (none: fresh interpreters)."""
    if kids.servers:
        print(
            f"mav-swarm: fork servers ready in {kids.wait_fork_servers():.1f} s", file=sys.stderr, flush=True
        )


def _run_arbiter_host(args, plan, me, sc, kids, common, grid, log_dir, arb_creds, members, fly) -> int:
    from maps.files import atomic_write_text
    from sitl.launch import RECORD_GRACE_S, _LineReader, _py, _read_outcome, _summary, _watch

    count = plan.count
    outcome_path = log_dir / "outcome.json"
    outcome_path.unlink(missing_ok=True)
    arb = kids.start(
        "arbiter",
        _py("sitl.arbiter")
        + ["--count", str(count)]
        + sc.to_argv()
        + common
        + grid
        + fly.clock
        + ([] if me.address == "127.0.0.1" else ["--listen", me.address])  # the router listens there anyway
        + ["--lost-timeout", repr(args.lost_timeout), "--outcome", str(outcome_path)]
        + ["--expect-gs", "1" if fly.record else "0"],
        stdout=subprocess.PIPE,
        creds=arb_creds,
    )
    _wait_fork_servers(kids)
    for i in me.mavs:
        _start_pair(kids, sc, args, i, count, common, grid, members, fly)
    if fly.record:  # as mav-swarm up's: in the barrier, the whole swarm's outcome and flight.rrd
        kids.start(
            "gs",
            _py("ground_station.cli")
            + ["fly", "--count", str(count), "--record", str(fly.record), "--join-barrier"]
            + sc.to_argv()
            + common
            + fly.signing,
            creds=members["gs"],
        )
    lines = _LineReader(arb.stdout)
    others = ", ".join(f"{h.name} {h.address} MAVs {list(h.mavs)}" for h in plan.hosts if not h.arbiter)
    print(
        f"mav-swarm: host {me.name} (arbiter): MAVs {list(me.mavs)}; other hosts: {others}", file=sys.stderr
    )
    rc = _watch(kids, arb, lines)
    if fly.record:
        kids.wait(["gs"], RECORD_GRACE_S)  # it stores what it has
    outcome = _read_outcome(fly.record / "outcome.json" if fly.record else None) or _read_outcome(
        outcome_path
    )
    if rc != 0 or outcome is None:
        print(f"mav-swarm: the swarm failed (target process exit {rc}); logs in {log_dir}", file=sys.stderr)
        return 1
    text = json.dumps(outcome, indent=2) + "\n"
    for dest in [
        fly.record / "outcome.json" if fly.record else None,
        Path(args.outcome) if args.outcome else None,
    ]:
        if dest is not None:
            atomic_write_text(dest, text, durable=False)
    _summary(outcome)
    if args.json:
        sys.stdout.write(text)
    return 0


def _wait_members(kids, router, bundle: dict, link_timeout_s: float) -> int:
    """A non-arbiter host: every pair ends when the arbiter says the episode is over. A link to
    the arbiter's router that is not up within ``link_timeout_s`` stops this host with one line
    (a wrong credentials file, or the arbiter host not started)."""
    deadline = time.monotonic() + link_timeout_s
    want = bundle["arbiter_zid"]
    servers = {s.proc for s in kids.servers.values()}  # they serve until stopped: not waited for
    pairs = {n: p for n, p in kids.procs.items() if p not in servers}
    while any(p.poll() is None for p in pairs.values()):
        if deadline is not None:
            if any(str(z) == want for z in router.info.routers_zid()):
                deadline = None  # linked: from now on the arbiter's own timeouts hold
            elif time.monotonic() > deadline:
                raise UsageError(
                    f"no link to the arbiter host's router at {bundle['arbiter_address']} for "
                    f"{link_timeout_s:g} s (not started, unreachable, or another swarm's credentials file)"
                )
        time.sleep(0.1)
    bad = {n: p.returncode for n, p in pairs.items() if p.returncode != 0}
    for name, code in bad.items():
        print(f"mav-swarm: {name} exited with status {code}", file=sys.stderr)
    return 1 if bad else 0
