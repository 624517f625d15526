"""The launcher's parts shared by ``mav-swarm up`` (``sitl.swarm``) and ``mav-swarm host``
(``sitl.hosts``): the options both take and their checks (``add_flight_args``,
``check_flight_args``), warming the kernels once before the processes start, picking and checking
ports, the vehicle's and the autopilot's argument lists, the children (started with the launcher's death
signal, as fresh interpreters or forked by the fork servers of ``sitl.forkserver``, stopped by
process group), and watching the target process to its end. Neither launcher imports the other."""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from sitl.credentials import pipe_for_child
from sitl.forkserver import ROLES, ForkServer
from sitl.mavlink_io import (
    GCS_PORT,
    load_signing_key,
    parse_hostport,
    swarm_port_span,
    zenoh_port_for,
)
from sitl.proc import UsageError, child_preexec
from sitl.signal_msg import SIGNAL_WAIT_S

STOP_GRACE_S = 3.0
RECORD_GRACE_S = 30.0  # the target process and the ground station store what they have


def warm_swarm_kernels() -> float:
    """Load every kernel the vehicles, autopilots and target process call, compiling and caching
    the ones the cache lacks (``maps.jit``: keyed by the sources' digest), for every built-in
    controller. Returns seconds taken."""
    from autopilot.main import warm_every_controller
    from maps.loader import load_map
    from sitl.arbiter import warm_kernels as warm_arbiter
    from sitl.geometry import build_grid
    from sitl.vehicle import warm_kernels as warm_vehicle

    t0 = time.perf_counter()
    grid = build_grid(load_map("plain"))  # the argument types are those of every map
    warm_vehicle(grid, 4)
    for coop in (False, True):
        warm_arbiter(grid, 4, coop)
    warm_every_controller()
    return time.perf_counter() - t0


# ---------------------------------------------------------------- the launchers' shared options
def add_flight_args(p: argparse.ArgumentParser) -> None:
    """The options of how a swarm flies, which ``mav-swarm up`` and ``mav-swarm host`` share: the
    clock, the recorder, MAVLink signing, the ground-control port, the timeouts, the logs and the
    fork server (one definition, so that the two commands cannot drift apart)."""
    clock = p.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", action="store_true", help="lockstep steps (the default)")
    clock.add_argument("--realtime", action="store_true", help="wall-clock steps")
    p.add_argument("--speedup", type=float, default=1.0, help="real-time speed-up K (default %(default)s)")
    p.add_argument(
        "--record",
        metavar="DIR",
        default=None,
        help="run the ground station: one .tlog per vehicle, flight.rrd and outcome.json in DIR "
        "(mav-swarm host: on the arbiter host, the .tlog files of its own vehicles)",
    )
    p.add_argument("--signing-key", metavar="FILE", default=None, help="MAVLink 2 signing on every link")
    p.add_argument(
        "--gcs",
        metavar="HOST:PORT",
        nargs="?",
        const=f"127.0.0.1:{GCS_PORT}",
        default=None,
        help="also send every vehicle's telemetry to one ground-control port, each with its own system "
        f"id I + 1, as QGroundControl and MAVProxy expect (bare --gcs: 127.0.0.1:{GCS_PORT}); the "
        "tool answers each vehicle at the address its frames come from",
    )
    p.add_argument(
        "--lost-timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="a vehicle silent this long in a step is lost (default %(default)s)",
    )
    p.add_argument(
        "--command-timeout",
        type=float,
        default=2.0,
        metavar="S",
        help="autopilot silence that engages a vehicle's failsafe (default %(default)s)",
    )
    p.add_argument(
        "--log-dir",
        metavar="DIR",
        default=None,
        help="keep every process's log here (default: DIR/logs with --record, else discarded)",
    )
    p.add_argument(
        "--fork-server",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="fork the vehicles and the autopilots from one process per program that has loaded their "
        "kernels (the default: fast start, memory shared); --no-fork-server starts each as a fresh "
        "interpreter",
    )


def check_flight_args(args: argparse.Namespace) -> str | None:
    """``add_flight_args``'s options checked before anything starts, each fault one line; the
    ``--gcs`` address as "HOST:PORT" (None: not asked for)."""
    if args.realtime and not args.speedup > 0:
        raise UsageError(f"--speedup must be > 0, got {args.speedup}")
    if not args.lost_timeout > args.command_timeout > 0:
        raise UsageError(
            f"need --lost-timeout > --command-timeout > 0 (a vehicle whose autopilot is silent must "
            f"engage its failsafe before it is taken for lost), got {args.lost_timeout:g} and "
            f"{args.command_timeout:g}"
        )
    if args.signing_key:
        try:
            load_signing_key(args.signing_key)
        except (OSError, ValueError) as exc:
            raise UsageError(f"--signing-key: {exc}") from None
    if args.gcs is None:
        return None
    try:
        host, port = parse_hostport(args.gcs)
    except ValueError as exc:
        raise UsageError(f"--gcs: {exc}") from None
    return f"{host}:{port}"


def check_signal_wait(args: argparse.Namespace, signals: int) -> None:
    """With signals on, --command-timeout must exceed ``SIGNAL_WAIT_S``: a teammate waits that
    long once for a dead autopilot's signal (docs/signals.md "Faults"), and a failsafe that
    engaged within that wait would ground the living MAVs too."""
    if signals and not args.command_timeout > SIGNAL_WAIT_S:
        raise UsageError(
            f"with --signals {signals}, --command-timeout must exceed the teammates' "
            f"{SIGNAL_WAIT_S:g} s wait for a silent autopilot's signal, got {args.command_timeout:g}"
        )


def clock_args(args: argparse.Namespace) -> list[str]:
    """The clock options of the target process and the vehicles (none: lockstep)."""
    return ["--realtime", "--speedup", repr(args.speedup)] if args.realtime else []


def signing_args(args: argparse.Namespace) -> list[str]:
    """The signing option of the vehicles, autopilots and ground station (an absolute path)."""
    return ["--signing-key", str(Path(args.signing_key).resolve())] if args.signing_key else []


# ---------------------------------------------------------------- the programs' argument lists
def vehicle_args(
    sc,
    i: int,
    count: int,
    common: list[str],
    grid: list[str],
    *,
    command_timeout_s: float,
    clock: list[str] = (),
    signing: list[str] = (),
    peers: list[str] = (),
    gs_from_start: bool = False,
) -> list[str]:
    """``mav-sitl``'s arguments for vehicle ``i`` of scenario ``sc`` (``sitl.scenario_args``):
    ``common`` names the swarm (base port, zenoh port, prefix), ``grid`` its map file."""
    out = (
        ["--instance", str(i), "--count", str(count)]
        + sc.world.to_argv()
        + ["--seed", str(sc.seed)]  # the sensor impairments' draws (sitl.sensors)
        + list(common)
        + list(grid)
        + list(clock)
        + list(signing)
        + ["--command-timeout", repr(command_timeout_s)]
    )
    for peer in peers:
        out += ["--peer", peer]
    if gs_from_start:  # its recorder is a member of the barrier: telemetry from state 0
        out.append("--gs-from-start")
    return out


def autopilot_args(sc, i: int, count: int, genome: Path, common: list[str], *, signing=()) -> list[str]:
    """``mav-autopilot``'s arguments for autopilot ``i`` of scenario ``sc`` flying ``genome``."""
    out = [
        "--instance",
        str(i),
        "--count",
        str(count),
        "--genome",
        str(Path(genome).resolve()),
        "--map",
        sc.world.map,
        "--tag-trigger",
        sc.world.tag_trigger,
        *common,
        *signing,
    ]
    if sc.cooperative:
        out.append("--cooperative")
    if sc.world.signal_range_m:
        out += ["--signal-range-m", repr(sc.world.signal_range_m)]
    return out


def _port_free(port: int, kind: int) -> bool:
    """Whether the swarm could bind ``port`` now. TCP: probed as a listener with SO_REUSEADDR,
    as zenoh's router binds it, so that a connection of the last swarm in TIME-WAIT (about a
    minute after it ended) is not a conflict, while another listener is."""
    s = socket.socket(socket.AF_INET, kind)
    try:
        if kind == socket.SOCK_STREAM:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
        if kind == socket.SOCK_STREAM:
            s.listen(1)
        return True
    except OSError:
        return False
    finally:
        s.close()


def ports_taken(base: int, count: int, *, gs: bool = True) -> list[int]:
    """The ports of the swarm's span that are already taken (empty: all free)."""
    zp = zenoh_port_for(base)
    busy = []
    for p in swarm_port_span(base, count, gs=gs):
        kind = socket.SOCK_STREAM if p == zp else socket.SOCK_DGRAM
        if not _port_free(p, kind):
            busy.append(p)
    return busy


def pick_base_port(count: int, tries: int = 200) -> int:
    rng = random.Random()
    hi = 60000 - 10 * count - 10
    for _ in range(tries):
        base = rng.randrange(20000, hi) // 10 * 10
        if not ports_taken(base, count):
            return base
    raise UsageError("no free range of ports found on 127.0.0.1")


# ---------------------------------------------------------------- children
class Children:
    """Every process the launcher started, in start order. After ``start_fork_servers`` the
    vehicles and autopilots are forked by a fork server per program (``sitl.forkserver``), else
    each is a fresh interpreter (``python -m sitl.vehicle``)."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.procs: dict = {}  # name -> subprocess.Popen or sitl.forkserver.ForkedProcess
        self.logs = {}
        self.servers: dict[str, ForkServer] = {}

    def start_fork_servers(self, prefix: str) -> None:
        """One fork server per program (``sitl.forkserver``); from now on ``start_program`` forks."""
        for role in ROLES:
            name = f"forkserver-{role}"
            self.servers[role] = server = ForkServer(role, prefix, self._log(name))
            self.procs[name] = server.proc

    def _log(self, name: str):
        log = open(self.log_dir / f"{name}.log", "wb")
        self.logs[name] = log
        return log

    def wait_fork_servers(self) -> float:
        """Wait until every fork server has loaded its program's kernels; the seconds the slowest
        took to load them (``sitl.forkserver.ForkServerError`` if one failed)."""
        return max(
            (s.wait_ready(self.log_dir / f"forkserver-{r}.log")["warm_s"] for r, s in self.servers.items()),
            default=0.0,
        )

    def start_program(self, name: str, role: str, args: list[str], creds=None):
        """Start ``mav-sitl`` (role "vehicle") or ``mav-autopilot`` (role "autopilot") with ``args``."""
        server = self.servers.get(role)
        if server is None:
            return self.start(name, _py(ROLES[role]) + list(args), creds=creds)
        log = self._log(name)
        fd = pipe_for_child(creds) if creds is not None else None
        try:
            p = server.start(name, list(args), log.fileno(), fd)
        finally:
            if fd is not None:
                os.close(fd)
        self.procs[name] = p
        return p

    def start(self, name: str, argv: list[str], stdout=None, creds=None) -> subprocess.Popen:
        """Start child ``name``; with ``creds`` it reads them from an inherited pipe (``--secrets-fd``)."""
        log = self._log(name)
        fds = ()
        if creds is not None:
            fd = pipe_for_child(creds)
            fds = (fd,)
            argv = [*argv, "--secrets-fd", str(fd)]
        try:
            p = subprocess.Popen(
                argv,
                stdin=subprocess.DEVNULL,
                stdout=stdout if stdout is not None else log,
                stderr=log,
                close_fds=True,
                pass_fds=fds,
                preexec_fn=child_preexec,
            )
        finally:
            for fd in fds:
                os.close(fd)
        self.procs[name] = p
        return p

    def signal(self, names, sig: int) -> None:
        for name in names:
            p = self.procs.get(name)
            if p is not None and p.poll() is None:
                try:
                    p.send_signal(sig)
                except OSError:
                    pass

    def wait(self, names, timeout_s: float) -> None:
        """Wait for these children to exit on their own, at most ``timeout_s`` in all."""
        deadline = time.monotonic() + timeout_s
        for name in names:
            p = self.procs.get(name)
            if p is None:
                continue
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                return

    def stop_all(self) -> None:
        self.signal(list(self.procs), signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        for p in self.procs.values():
            left = deadline - time.monotonic()
            try:
                p.wait(timeout=max(0.05, left))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for log in self.logs.values():
            log.close()
        for server in self.servers.values():
            server.close()


def _py(module: str) -> list[str]:
    return [sys.executable, "-m", module]


def _read_outcome(path: Path | None) -> dict | None:
    try:
        return json.loads(path.read_text()) if path is not None else None
    except (OSError, ValueError):
        return None


class _LineReader:
    """Reads the arbiter's stdout in a thread and echoes it to stderr."""

    def __init__(self, stream):
        self.lines: list[str] = []
        self.cv = threading.Condition()
        threading.Thread(target=self._run, args=(stream,), daemon=True).start()

    def _run(self, stream):
        for raw in stream:
            line = raw.decode(errors="replace").rstrip()
            with self.cv:
                self.lines.append(line)
                self.cv.notify_all()
            print(f"mav-swarm: {line}", file=sys.stderr, flush=True)

    def seen(self, text: str) -> bool:
        with self.cv:
            return any(text in ln for ln in self.lines)


def _watch(kids: Children, arb: subprocess.Popen, lines: _LineReader) -> int:
    """The arbiter's exit status. A child that fails before the barrier stops the launch (the
    swarm could never start); after it, a crashed vehicle or autopilot is a fault the swarm
    flies through (lost, failsafe)."""
    reported = set()
    while True:
        rc = arb.poll()
        if rc is not None:
            return rc
        started = lines.seen("all ready")
        for name, p in kids.procs.items():
            code = p.poll()
            if code is not None and name not in reported and name != "arbiter":
                reported.add(name)
                if code != 0:
                    print(f"mav-swarm: {name} exited with status {code}", file=sys.stderr, flush=True)
                    _tail(kids.log_dir / f"{name}.log", 2)
                    if not started:
                        print("mav-swarm: stopping: the swarm cannot start without it", file=sys.stderr)
                        return 1
        time.sleep(0.05)


def _tail(path: Path, n: int = 5) -> None:
    try:
        for line in path.read_text(errors="replace").splitlines()[-n:]:
            print(f"  {line}", file=sys.stderr)
    except OSError:
        pass


def _summary(o: dict) -> None:
    cut = o.get("interrupted")
    how = f" (interrupted at step {cut['step']}: {cut['by']})" if cut else ""
    print(
        f"mav-swarm: {o['steps']} steps{how}, target {o['target']['state']}, late steps {o.get('late_steps', 0)}",
        file=sys.stderr,
    )
    for m in o["mavs"]:
        td = f", tag distance {m['tag_distance_m']:.2f} m" if m.get("tag_distance_m") is not None else ""
        print(f"mav-swarm:   MAV {m['id']}: {m['end_reason']} at step {m['end_step']}{td}", file=sys.stderr)
