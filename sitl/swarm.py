"""``mav-swarm up``: launch a swarm of separate processes on 127.0.0.1, watch it, stop it.

  mav-swarm up --count N --genome G.npz [scenario options of replay] [--lockstep | --realtime
               [--speedup K]] [--base-port P] [--record DIR]

flies the scenario the genome file records (``mav-gs evolve``'s best.npz: the world it was
evolved in; one line says so, and a scenario flag given over a recorded value is warned about;
a file that records none flies the flags' defaults), starts the target process (``sitl.arbiter``: zenoh router and step arbiter), N vehicles
(``mav-sitl``), N autopilots (``mav-autopilot``) and, with ``--record``, the ground station
(``mav-gs fly``), each as its own OS process under its own zenoh key prefix; prints every
vehicle's MAVLink port; waits for the episode to end; reports the outcome and writes
outcome.json (the schema of ``mav-gs replay --json`` with ``lost`` end reasons and
``late_steps``). The vehicles and the autopilots are forked by a fork server per program, which
loads the program's numba kernels once (``sitl.forkserver``; compiling them into the shared cache
on a first run); with ``--no-fork-server`` each is a fresh interpreter, and the launcher loads the
kernels itself before it starts any process, so that the processes only load them.

Stopping: on Ctrl-C or SIGTERM the target process and the ground station record the steps
resolved so far (outcome.json with ``"interrupted": {"step": k, ...}``, flight.rrd up to state
k) and every child ends within seconds (SIGTERM, then SIGKILL), however the launcher was started
(SIGINT is taken back from an inherited SIG_IGN, ``sitl.proc``); the exit status is 130 or 143. A
target process that dies mid-flight leaves the ground station's record of the steps it had
published, marked ``"by": "target process lost"``, and exit status 1. Every child gets SIGTERM
from the kernel the moment its parent (the launcher, or its fork server, which dies with the
launcher) dies, from its fork on (``sitl.proc.child_preexec``, ``sitl.forkserver``).
A crashed vehicle is reported ``lost`` by the arbiter and the others fly on; a crashed
autopilot makes its vehicle's failsafe engage (``sitl.vehicle``).

Ports: ``sitl.mavlink_io.ports_for`` (P + 10·I ...), zenoh router on P + 9; ``--base-port 0``
picks a free base.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

from autopilot.genome_file import GenomeError, load_genome
from maps.files import atomic_write_text
from sitl.credentials import make_swarm_credentials, write_credentials_file
from sitl.forkserver import ForkServerError
from sitl.grid_file import save_grid
from sitl.launch import (  # noqa: F401 - re-exported: the launcher's parts, shared with sitl.hosts
    RECORD_GRACE_S,
    Children,
    _LineReader,
    _port_free,
    _py,
    _read_outcome,
    _summary,
    _tail,
    _watch,
    add_flight_args,
    autopilot_args,
    check_flight_args,
    check_signal_wait,
    clock_args,
    pick_base_port,
    ports_taken,
    signing_args,
    vehicle_args,
    warm_swarm_kernels,
)
from sitl.mavlink_io import (
    DEFAULT_BASE_PORT,
    ports_for,
    zenoh_port_for,
)
from sitl.proc import Stopped, UsageError, run_main
from sitl.scenario_args import add_scenario_args, scenario_with_genome


class LaunchFailed(Exception):
    """A part of the swarm that could not start (one line; the swarm is stopped)."""


def build_parser() -> argparse.ArgumentParser:
    from sitl.cli_help import FORMATTER, add_version, examples

    p = argparse.ArgumentParser(
        prog="mav-swarm",
        description="Fly an evolved genome as a swarm of MAVLink "
        "processes on 127.0.0.1.\n`mav-swarm COMMAND --help` describes each command.",
        formatter_class=FORMATTER,
        epilog=examples("mav-swarm warm", "mav-swarm up --count 4 --genome g.npz --map plain --seed 1"),
    )
    add_version(p)
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    up = sub.add_parser(
        "up",
        help="start a swarm, fly one episode, report the outcome",
        description=__doc__,
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-swarm up --count 4 --genome g.npz --map plain --seed 1 --record flights/s1",
            "mav-swarm up --count 4 --genome g.npz --target evader --evader-speed-divisor 4 --json",
            "mav-swarm up --count 8 --genome g.npz --map plain --realtime --speedup 2 --external",
            "mav-swarm up --count 4 --genome g.npz --realtime --gcs   # all on 127.0.0.1:14550",
            "mav-swarm up --count 4 --genome g.npz --signing-key key.txt --export-credentials creds",
        ),
    )
    up.add_argument(
        "--count",
        type=int,
        default=None,
        metavar="N",
        help="MAVs (default: the team the genome was evolved for, 4 if its file does not record it)",
    )
    up.add_argument(
        "--genome",
        required=True,
        metavar="G.npz",
        help="the genome file the autopilots fly (mav-gs evolve's best.npz, mav-gs genome random)",
    )
    add_scenario_args(up, from_genome=True)
    add_flight_args(up)  # the clock, --record, --signing-key, --gcs, timeouts, logs, fork server
    up.add_argument(
        "--base-port",
        type=int,
        default=DEFAULT_BASE_PORT,
        help="base port P (default %(default)s; 0 picks a free one)",
    )
    up.add_argument("--outcome", metavar="FILE", default=None, help="also write outcome.json here")
    up.add_argument("--json", action="store_true", help="print the outcome JSON on stdout")
    up.add_argument(
        "--external",
        action="store_true",
        help="also send each vehicle's telemetry to P + 10·I + 3, for an external tool",
    )
    up.add_argument(
        "--max-steps",
        type=int,
        default=None,
        metavar="STEPS",
        help="end the episode after STEPS steps (benchmarks)",
    )
    up.add_argument(
        "--export-credentials",
        metavar="DIR",
        default=None,
        help="write every member's bus credentials to DIR/<member>.json (mode 0600; deleted at exit), "
        "e.g. for `mav-gs fly --credentials DIR/gs.json`: whoever reads them joins the swarm",
    )
    up.set_defaults(func=cmd_up)
    warm = sub.add_parser(
        "warm",
        help="compile and cache the numba kernels of vehicles, autopilots and the "
        "target process (so that a first swarm starts in seconds)",
        description="Compile and cache the numba kernels that the vehicles, the autopilots and "
        "the target process\ncall, for every built-in controller, so that a first swarm starts "
        "in seconds\n(mav-swarm up does this itself when the cache lacks them).",
        formatter_class=FORMATTER,
        epilog=examples("mav-swarm warm"),
    )
    warm.set_defaults(func=cmd_warm)
    from sitl.hosts import add_host_parser  # here: sitl.hosts builds on this module's launcher

    add_host_parser(sub)
    return p


def cmd_warm(args: argparse.Namespace) -> int:
    print(f"mav-swarm: kernels compiled and cached in {warm_swarm_kernels():.1f} s", file=sys.stderr)
    return 0


def _team_size(args: argparse.Namespace, recorded: dict | None, evolved_for: int) -> list[str]:
    """Set ``args.count`` to the team the genome was evolved for when --count is not given;
    the warning when it is given as another size (none for a file that records no team)."""
    if args.count is None:
        args.count = evolved_for
        return []
    if recorded is not None and "team_size" in recorded and args.count != evolved_for:
        return [
            f"warning: --count {args.count} overrides the team of {evolved_for} MAVs that {args.genome} "
            "was evolved for"
        ]
    return []


def cmd_up(args: argparse.Namespace) -> int:
    if args.count is not None and args.count < 1:
        raise UsageError(f"--count must be >= 1, got {args.count}")
    gcs = check_flight_args(args)
    gf = load_genome(args.genome)
    if args.cooperative and not gf.cooperative:
        raise GenomeError(
            f"{args.genome}: layout {gf.layout.describe()} does not fit this scenario, which needs "
            "9 inputs (cooperative: drop --cooperative or use another genome)"
        )
    # The genome's recorded scenario, each flag given over it (sitl.scenario_args).
    gsc = scenario_with_genome(
        args,
        gf.scenario,
        source=args.genome,
        tag_trigger=gf.tag_trigger,
        cooperative=gf.cooperative,
        signals=gf.signals,
    )
    sc = gsc.scenario
    if sc.world.signals != gf.signals:
        raise GenomeError(
            f"{args.genome}: layout {gf.layout.describe()} has {gf.signals} signals; --signals "
            f"{sc.world.signals} asks for another controller"
        )
    team_warnings = _team_size(args, gf.scenario, sc.world.team_size)
    check_signal_wait(args, sc.world.signals)
    base = args.base_port if args.base_port else pick_base_port(args.count)
    busy = ports_taken(base, args.count, gs=bool(args.record))
    if busy:
        raise UsageError(
            f"ports already in use on 127.0.0.1: {', '.join(map(str, busy[:8]))} "
            f"(choose another --base-port, or 0 for a free one)"
        )
    zport = zenoh_port_for(base)
    prefix = f"mavswarm/{base}-{os.getpid()}"
    record = Path(args.record).resolve() if args.record else None
    if record:
        record.mkdir(parents=True, exist_ok=True)
    tmp_logs = None
    if args.log_dir:
        log_dir = Path(args.log_dir)
    elif record:
        log_dir = record / "logs"
    else:
        log_dir = tmp_logs = Path(tempfile.mkdtemp(prefix="mavswarm-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    outcome_path = log_dir / "outcome.json"
    for stale in (outcome_path, record / "outcome.json" if record else None):  # a DIR used before
        if stale is not None:
            stale.unlink(missing_ok=True)
    common = ["--base-port", str(base), "--zenoh-port", str(zport), "--prefix", prefix]
    clock = clock_args(args)
    signing = signing_args(args)
    grid_path = log_dir / "grid.npz"
    save_grid(grid_path, sc.map_data)
    grid = ["--grid", str(grid_path)]
    # Once every input is checked, so that an error stays the one line printed.
    for line in (gsc.line, *gsc.warnings, *team_warnings):
        print(f"mav-swarm: {line}", file=sys.stderr)
    print(
        "mav-swarm: loading the swarm's kernels (a first run compiles them into the cache, "
        "about a minute on two cores)",
        file=sys.stderr,
        flush=True,
    )
    if not args.fork_server:  # else the fork servers and the target process load them
        print(f"mav-swarm: kernels ready in {warm_swarm_kernels():.1f} s", file=sys.stderr, flush=True)
    creds = make_swarm_credentials(args.count)
    exported = (
        _export_credentials(
            Path(args.export_credentials),
            creds,
            prefix,
            base,
            zport,
            args.count,
            scenario=sc.world.replace(team_size=args.count).to_record(),
            seed=sc.seed,
        )
        if args.export_credentials
        else []
    )
    kids = Children(log_dir)
    rc = None
    interrupted = None
    try:
        try:
            if args.fork_server:  # first: they load the kernels while the target process starts
                kids.start_fork_servers(prefix)
            arb = kids.start(
                "arbiter",
                _py("sitl.arbiter")
                + ["--count", str(args.count)]
                + sc.to_argv()
                + common
                + grid
                + clock
                + [
                    "--lost-timeout",
                    repr(args.lost_timeout),
                    "--outcome",
                    str(outcome_path),
                    "--trace",
                    str(log_dir / "trace.npz"),
                    "--expect-gs",
                    "1" if record else "0",
                ]
                + (["--max-steps", str(args.max_steps)] if args.max_steps else []),
                stdout=subprocess.PIPE,
                creds=creds["arbiter"],
            )
            if kids.servers:
                try:
                    ready_s = kids.wait_fork_servers()
                except ForkServerError as exc:
                    raise LaunchFailed(str(exc)) from None
                print(f"mav-swarm: fork servers ready in {ready_s:.1f} s", file=sys.stderr, flush=True)
            peers = [f"127.0.0.1:{ports_for(base, i).external}" for i in range(args.count)]
            for i in range(args.count):  # the clients connect as soon as the router listens
                vargs = vehicle_args(
                    sc,
                    i,
                    args.count,
                    common,
                    grid,
                    command_timeout_s=args.command_timeout,
                    clock=clock,
                    signing=signing,
                    peers=([peers[i]] if args.external else []) + ([gcs] if gcs else []),
                    gs_from_start=bool(record),
                )
                kids.start_program(f"vehicle{i}", "vehicle", vargs, creds=creds[f"vehicle{i}"])
                aargs = autopilot_args(sc, i, args.count, args.genome, common, signing=signing)
                kids.start_program(f"autopilot{i}", "autopilot", aargs, creds=creds[f"autopilot{i}"])
            if record:
                kids.start(
                    "gs",
                    _py("ground_station.cli")
                    + [
                        "fly",
                        "--count",
                        str(args.count),
                        "--record",
                        str(record),
                        "--join-barrier",
                    ]
                    + sc.to_argv()  # the scenario, for a record built from trace rows
                    + common
                    + signing,
                    creds=creds["gs"],
                )
            lines = _LineReader(
                arb.stdout
            )  # threads only now: child_preexec runs in a forked copy of this one
            print(
                f"mav-swarm: {args.count} MAVs on 127.0.0.1, zenoh tcp/127.0.0.1:{zport}, prefix {prefix}",
                file=sys.stderr,
            )
            for i in range(args.count):
                pt = ports_for(base, i)
                extra = f", external tool {pt.external}" if args.external else ""
                print(
                    f"mav-swarm: MAV {i} (system id {i + 1}): MAVLink udp 127.0.0.1:{pt.vehicle}, autopilot "
                    f"{pt.autopilot}, ground station {pt.gs}{extra}",
                    file=sys.stderr,
                )
            if gcs:
                print(
                    f"mav-swarm: every MAV's telemetry also to {gcs} (system ids 1-{args.count})",
                    file=sys.stderr,
                )
            sys.stderr.flush()
            rc = _watch(kids, arb, lines)
        except LaunchFailed as exc:
            print(f"mav-swarm: {exc}", file=sys.stderr)
            rc = 1
        except (KeyboardInterrupt, Stopped) as exc:
            interrupted = "SIGINT" if isinstance(exc, KeyboardInterrupt) else str(exc) or "SIGTERM"
            # The target process and the ground station store what they have (a terminal's Ctrl-C
            # reached them already; a signal to the launcher alone is passed on).
            kids.signal(["arbiter", "gs"], signal.SIGINT if interrupted == "SIGINT" else signal.SIGTERM)
            kids.signal([n for n in kids.procs if n not in ("arbiter", "gs")], signal.SIGTERM)
            kids.wait(["arbiter", "gs"], RECORD_GRACE_S)
        else:
            if rc != 0 and "gs" in kids.procs:  # the target process died: the recorder keeps the steps it had
                kids.signal(["gs"], signal.SIGTERM)
            kids.wait(["gs"], RECORD_GRACE_S)
    finally:
        kids.stop_all()
        for path in exported:
            path.unlink(missing_ok=True)
    outcome = _read_outcome(record / "outcome.json" if record else None) or _read_outcome(outcome_path)
    if interrupted is None and rc != 0:
        print(f"mav-swarm: the swarm failed (target process exit {rc}); logs in {log_dir}", file=sys.stderr)
        _tail(log_dir / "arbiter.log")
        if outcome is None or "interrupted" not in outcome:
            return 1
        outcome["interrupted"]["by"] = f"target process lost (exit {rc})"
    if outcome is None:
        if interrupted is not None:
            print(f"mav-swarm: interrupted ({interrupted}) before the flight began", file=sys.stderr)
            return 130 if interrupted == "SIGINT" else 143
        print(f"mav-swarm: the swarm failed (no outcome); logs in {log_dir}", file=sys.stderr)
        return 1
    text = json.dumps(outcome, indent=2) + "\n"
    for dest in [record / "outcome.json" if record else None, Path(args.outcome) if args.outcome else None]:
        if dest is not None:
            atomic_write_text(dest, text, durable=False)
    _summary(outcome)
    if args.json:
        sys.stdout.write(text)
    if interrupted is not None:
        return 130 if interrupted == "SIGINT" else 143
    if rc != 0:
        return 1
    if tmp_logs is not None:
        shutil.rmtree(tmp_logs, ignore_errors=True)
    return 0


def _export_credentials(
    folder: Path,
    creds: dict,
    prefix: str,
    base: int,
    zport: int,
    count: int,
    *,
    scenario: dict,
    seed: int,
) -> list[Path]:
    """Every member's credentials as DIR/<member>.json (``--export-credentials``), with where the
    swarm is and what it flies (its scenario record and episode seed, which ``mav-gs fly
    --credentials`` records); the files are removed when the swarm ends. Each file appears whole,
    and gs.json is written last: once it exists, so do all the others."""
    import dataclasses

    folder.mkdir(parents=True, exist_ok=True)
    where = {
        "prefix": prefix,
        "base_port": base,
        "zenoh_port": zport,
        "count": count,
        "scenario": scenario,
        "seed": seed,
    }
    out = []
    try:
        for name, c in sorted(creds.items(), key=lambda item: item[0] == "gs"):
            if name == "arbiter":
                continue  # the router's own credentials and the dictionary stay with the router
            out.append(write_credentials_file(folder / f"{name}.json", dataclasses.replace(c, swarm=where)))
    except FileExistsError as exc:
        for p in out:
            p.unlink(missing_ok=True)
        raise UsageError(
            f"--export-credentials: {exc.filename} exists (a folder of another swarm?)"
        ) from None
    return out


def main(argv: list[str] | None = None) -> int:
    def go() -> int:
        args = build_parser().parse_args(argv)
        return args.func(args)

    try:
        return run_main("mav-swarm", go)
    except Stopped:
        return 143


if __name__ == "__main__":
    sys.exit(main())
