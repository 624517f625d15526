"""Shared pieces of the swarm tests, as the suite's conftest.py (pytest loads it once; the swarm
tests import its helpers as ``tests.conftest``): genomes that fly for a while, running
``mav-swarm`` in its own process group with a hard timeout, the batch reference, and reading
positions back from .tlog files. Every process a test starts is killed on teardown."""

from __future__ import annotations

import functools
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from autopilot.genome_file import GenomeFile, save_genome
from autopilot.network import layout_for

REPO = Path(__file__).resolve().parents[1]


def tree_digests(folder: Path) -> dict[str, str]:
    """SHA-256 of every file below ``folder``, by path: equal before and after = nothing written."""
    return {
        str(p): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def homing_genome(
    cooperative: bool,
    *,
    noise: float = 0.0,
    seed: int = 0,
    tag_within_m: float = 2.5,
    diagonal_m: float = 1.0,
) -> np.ndarray:
    """A hand-built network that turns toward the target's bearing sector, away from close sonar
    returns, and tags when the target is within ``tag_within_m`` (the distance input is
    round(d) / diagonal). Hidden neurons: h0 target right, h1 target left, h2..h4 obstacle
    left/front/right, h5 close enough to tag; the rest unused. ``noise`` adds N(0, noise) to
    every gene (other behaviours from the same idea)."""
    lay = layout_for(cooperative)
    n_in, n_h = lay.n_in, lay.n_hidden
    g = np.zeros(lay.genome_length)
    W = 10.0

    def hidden(j, bias, weights):
        at = j * (n_in + 1)
        g[at] = bias
        for idx, w in weights.items():
            g[at + 1 + idx] = w

    hidden(0, -0.5 * W, {1: -2 * W, 2: W, 3: W})  # b2 = 0 and (b1 or b0): sectors 1-3, right
    hidden(1, -0.5 * W, {1: W})  # b2 = 1: sectors 4-7, left
    hidden(2, -0.4 * W, {4: W})  # sonar left closer than ~18 m
    hidden(3, -0.3 * W, {5: W})  # sonar front closer than ~21 m
    hidden(4, -0.4 * W, {6: W})  # sonar right
    thr = (tag_within_m) / diagonal_m
    k = 40.0 / max(1.0 / diagonal_m, 1e-9) / 10.0
    hidden(5, k * thr, {0: -k})  # distance level below the threshold
    out0 = n_h * (n_in + 1)
    g[out0] = 0.0
    g[out0 + 1 + 0] = 20.0
    g[out0 + 1 + 1] = -20.0
    g[out0 + 1 + 2] = 12.0
    g[out0 + 1 + 3] = 14.0
    g[out0 + 1 + 4] = -12.0
    out1 = out0 + n_h + 1
    g[out1] = -10.0
    g[out1 + 1 + 5] = 20.0
    if noise:
        g = g + np.random.default_rng(seed).normal(0.0, noise, g.shape)
    return g


def with_signal(genome: np.ndarray, coop: bool, seed: int, deaf: bool = False) -> np.ndarray:
    """The homing ``genome`` as a net with one signal channel: the extra input's weights and the
    signal neuron's genes drawn N(0, 3) (seeded); ``deaf``: the extra input's weights 0."""
    lay0, lay1 = layout_for(coop), layout_for(coop, signals=1)
    rng = np.random.default_rng(seed)
    out = []
    for j in range(lay0.n_hidden):
        row = genome[j * (lay0.n_in + 1) : (j + 1) * (lay0.n_in + 1)]
        w = rng.normal(0.0, 3.0)
        out += [row, [0.0 if deaf else w]]
    out.append(genome[lay0.n_hidden * (lay0.n_in + 1) :])  # steering and tag neurons
    out.append(rng.normal(0.0, 3.0, lay1.n_hidden + 1))  # the signal neuron
    g = np.concatenate(out)
    assert g.shape == (lay1.genome_length,)
    return g


def save_test_genome(
    path: Path,
    genome: np.ndarray,
    cooperative: bool,
    tag_trigger: str = "level",
    controller: str = "feedforward",
    signals: int = 0,
) -> Path:
    return save_genome(
        path,
        GenomeFile(
            genome=genome,
            layout=layout_for(cooperative, signals=signals),
            experiment="swarm-test",
            tag_trigger=tag_trigger,
            controller=controller,
        ),
    )


def batch_reference(
    map_data,
    genome: np.ndarray,
    *,
    seed: int,
    cooperative: bool,
    evader_divisor: float | None,
    team_size: int = 4,
    target_xy=None,
    tag_trigger: str = "level",
    sonar_beam_deg: float = 0.0,
    evader_clearance_m: float = 0.0,
    controller: str = "feedforward",
    **world_keys,
):
    """(outcome dict, Trace) of one episode in the batch evaluator: the parity reference (with its
    scenario, as replay and the swarm record it). ``world_keys``: further world keys (the sensor
    impairments, ...)."""
    from evolve.evaluator import BatchEvaluator
    from sitl.outcome import outcome_from_stats
    from sitl.scenario import place_target

    be = BatchEvaluator(
        map_data,
        cooperative=cooperative,
        evader_divisor=evader_divisor,
        team_size=team_size,
        tag_trigger=tag_trigger,
        sonar_beam_deg=sonar_beam_deg,
        evader_clearance_m=evader_clearance_m,
        controller=controller,
        **world_keys,
    )
    tgt = np.array([place_target(map_data, seed) if target_xy is None else target_xy], dtype=np.float64)
    stats, trace = be.evaluate(genome[None, :], [seed], targets=tgt, trace_episodes=[0])
    out = outcome_from_stats(
        stats, 0, map_name=map_data.name, seed=seed, cooperative=cooperative, scenario=be.world.to_record()
    )
    return out, trace


@functools.lru_cache(maxsize=1)
def ensure_warm() -> None:
    """Compile and cache the swarm's kernels once per test session (``mav-swarm warm``), so that
    on a cold cache the processes of the first swarm do not all compile them at once."""
    from sitl.swarm import cmd_warm

    cmd_warm(None)


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class SwarmRun:
    """``mav-swarm up ...`` in a new session; ``kill()`` ends the whole process group.
    ``sigint_ignored``: start it as a background job of a non-interactive shell would, with SIGINT
    ignored (inherited across exec)."""

    def __init__(self, args: list[str], log_path: Path, *, sigint_ignored: bool = False, warm: bool = True):
        if warm:
            ensure_warm()
        self.log_path = log_path
        self.log = open(log_path, "wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sitl.swarm", "up", *args],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=self.log,
            start_new_session=True,
            preexec_fn=_ignore_sigint if sigint_ignored else None,
        )
        self.pgid = self.proc.pid

    def wait(self, timeout: float) -> tuple[int, str]:
        try:
            out, _ = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"mav-swarm did not finish in {timeout} s; log:\n{self.stderr()}") from None
        return self.proc.returncode, out.decode()

    def stderr(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return self.log_path.read_text(errors="replace")

    def kill(self) -> None:
        try:
            os.killpg(self.pgid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass
        self.log.close()


def processes_with(text: str) -> list[int]:
    """PIDs whose command line contains ``text`` (this test run's swarm marker)."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd:
            pids.append(int(d.name))
    return pids


def wait_no_processes(text: str, timeout: float = 10.0) -> list[int]:
    deadline = time.monotonic() + timeout
    left = processes_with(text)
    while left and time.monotonic() < deadline:
        time.sleep(0.1)
        left = processes_with(text)
    return left


def tlog_messages(path: Path, types: list[str]) -> list:
    """Messages of the given types, decoded by pymavlink's own tlog reader."""
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(path), dialect="common")
    out = []
    while True:
        m = mlog.recv_match(type=types)
        if m is None:
            break
        out.append(m)
    return out


def strip_swarm_extras(outcome: dict) -> dict:
    extra = ("late_steps", "clock", "lost", "failsafe", "wall_s", "interrupted", "refused_bus_messages")
    return {k: v for k, v in outcome.items() if k not in extra}


def read_outcome(path: Path) -> dict:
    return json.loads(Path(path).read_text())


@functools.cache
def evolved_genome(experiment: str, generations: int = 30, run_seed: int = 0) -> np.ndarray:
    """The best team of a small evolution of ``experiment`` (population 20, 4 tests), run here in
    a temporary directory: an evolved genome for the parity tests that needs no committed result.
    The same arguments give the same genome (a run is a pure function of config and seed)."""
    import tempfile

    from autopilot.genome_file import load_genome
    from evolve.config import load_experiment, with_overrides
    from evolve.trainer import Trainer

    cfg = with_overrides(
        load_experiment(experiment),
        name=f"{experiment}-small",
        population=20,
        parents=4,
        copies=5,
        generations=generations,
        tests=4,
        checkpoint_every=0,
        flights_every=0,
    )
    with tempfile.TemporaryDirectory(prefix="mavswarm-evolved-") as d:
        Trainer(cfg, run_seed, Path(d) / "run", handle_sigint=False).run()
        return load_genome(Path(d) / "run" / "best.npz").genome


def episode_seed_where(
    map_data,
    genome: np.ndarray,
    want,
    *,
    evader_divisor: float | None = None,
    clearance_m: float = 0.0,
    seeds: int = 200,
) -> int:
    """The first episode seed below ``seeds`` whose batch outcome satisfies ``want(outcome)``: an
    episode with the properties a test needs, found from the genome itself (deterministic)."""
    from evolve.evaluator import BatchEvaluator
    from sitl.outcome import outcome_from_stats

    be = BatchEvaluator(map_data, evader_divisor=evader_divisor, evader_clearance_m=clearance_m)
    stats, _ = be.evaluate(genome[None, :], np.arange(seeds))
    for seed in range(seeds):
        if want(outcome_from_stats(stats, seed, map_name=map_data.name, seed=seed, cooperative=False)):
            return seed
    raise AssertionError(f"no episode seed below {seeds} has the wanted outcome")


def long_flight_genome(map_data, *, min_steps: int = 1500, seed: int = 1) -> np.ndarray:
    """A random individual-mode genome whose 4-MAV team flies at least ``min_steps`` (most MAVs
    to the end of their energy) on ``map_data`` with episode seed 0: the best of a fixed random
    batch, so always the same genome."""
    from evolve.evaluator import BatchEvaluator

    be = BatchEvaluator(map_data)
    rng = np.random.default_rng(seed)
    genomes = rng.normal(0.0, 2.0, size=(3000, be.layout.genome_length))
    stats, _ = be.evaluate(genomes, [0])
    score = stats.end_step.min(axis=1) + stats.end_step.mean(axis=1)
    best = int(np.argmax(score))
    assert stats.end_step[best].min() >= min_steps, stats.end_step[best]
    return genomes[best]


def wait_until(cond, what: str, timeout: float, proc=None) -> None:
    """Poll ``cond()`` until it holds (an event, never a fixed sleep); fail after ``timeout``."""
    deadline = time.monotonic() + timeout
    while not cond():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the process exited ({proc.returncode}) before {what}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.02)


def tlog_steps(path: Path) -> int:
    """The highest step of a GLOBAL_POSITION_INT in a .tlog being written (0 if none yet)."""
    from sitl.mavlink_io import step_of_time_ms

    try:
        msgs = tlog_messages(path, ["GLOBAL_POSITION_INT"])
    except (OSError, ValueError, IndexError):  # a record still being written
        return 0
    return max((step_of_time_ms(m.time_boot_ms) for m in msgs), default=0)


def live_step(tool, seen: list[int]) -> int:  # noqa: ANN001 - a bound, non-blocking UDP socket
    """The latest step a vehicle has reported on its external link (its GLOBAL_POSITION_INT, to
    ``tool``, bound to that port; ``seen[0]``: the latest so far):
    reads what is queued now (non-blocking, so a stream of one datagram a step cannot hold it)."""
    from sitl.mavlink_io import MSGS, parse_datagram, step_of_time_ms, unpack_payload

    gpi = MSGS["GLOBAL_POSITION_INT"]
    for _ in range(100_000):
        try:
            data = tool.recv(65535)
        except BlockingIOError:
            break
        for fr in parse_datagram(data):
            if fr.msgid == gpi.id:
                seen[0] = max(seen[0], step_of_time_ms(unpack_payload(gpi, fr.payload)["time_boot_ms"]))
    return seen[0]


def wait_for_line(path: Path, text: str, timeout: float, proc=None) -> str:
    """The first line of the log at ``path`` containing ``text`` (polls the file)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            for line in path.read_text(errors="replace").splitlines():
                if text in line:
                    return line
        except OSError:
            pass
        if proc is not None and proc.poll() is not None:
            break
        time.sleep(0.05)
    raise AssertionError(
        f"no line with {text!r} in {path} after {timeout} s:\n"
        f"{path.read_text(errors='replace') if path.exists() else ''}"
    )


def ready_pids(log_text_line: str) -> dict:
    """{'vehicle0': pid, 'autopilot0': pid, ...} from the arbiter's 'all ready' line."""
    return json.loads(log_text_line.split("all ready", 1)[1])


def process_stats(log_dir: Path, name: str, marker: str) -> dict:
    """The JSON stats line a vehicle ('mav-sitl stats') or autopilot prints when it stops."""
    for line in (log_dir / f"{name}.log").read_text(errors="replace").splitlines():
        if line.startswith(marker):
            return json.loads(line[len(marker) :])
    raise AssertionError(f"no {marker!r} line in {name}.log")


def swarm_marker(swarm_pid: int) -> str:
    """Text in the command line of every child of the mav-swarm process ``swarm_pid``: its zenoh
    key prefix is mavswarm/<base port>-<launcher pid>."""
    return f"-{swarm_pid} "


def socket_addresses(pid: int) -> list[tuple[str, str, str]]:
    """(protocol, local address, remote address) of every inet socket process ``pid`` holds,
    from /proc (addresses as dotted quads or IPv6 hex, ports dropped)."""
    inodes = set()
    fd_dir = Path(f"/proc/{pid}/fd")
    for fd in fd_dir.iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = []
    for proto in ("tcp", "udp", "tcp6", "udp6"):
        try:
            lines = Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if f[9] in inodes:
                out.append((proto, _addr(f[1]), _addr(f[2])))
    return out


def _addr(hexaddr: str) -> str:
    h = hexaddr.split(":")[0]
    if len(h) == 8:
        return ".".join(str(int(h[i : i + 2], 16)) for i in (6, 4, 2, 0))
    return h.upper()


def is_loopback_address(a: str) -> bool:
    # IPv4 127.x; IPv6 ::1 or ::ffff:127.x in /proc's byte order; an unconnected remote is 0.0.0.0.
    return (
        a.startswith("127.")
        or a == "0.0.0.0"
        or a in ("00000000000000000000000001000000", "00000000000000000000000000000000")
        or a.startswith("0000000000000000FFFF0000")
        and a.endswith("7F")
    )
