"""Benchmarks of the SITL swarm (never a timed test; reference figures are in docs/benchmarks.md).

  python bench/swarm.py lockstep [--record]      a 4-MAV lockstep episode of >= 2,000 steps:
                                                  wall time of the flight (the arbiter's clock,
                                                  barrier to last step), speed-up over real time,
                                                  and the launcher's total wall time
  python bench/swarm.py realtime --sizes 8,16,32  real-time swarms (speed-up 1) of each size for
                                                  --steps steps, each size without the fork server
                                                  and then with it (--fork-server both|on|off):
                                                  seconds from launch to "all ready", late steps
                                                  (%), memory per vehicle, autopilot, fork server
                                                  (RSS, PSS median and maximum at 25/50/75 % of
                                                  the flight), the whole swarm's PSS and the CPU
                                                  time per step of each role's processes

Each run is a real ``mav-swarm up`` (separate processes, MAVLink over UDP, zenoh), on
127.0.0.1 with a free base port. Genomes: the best of a fixed random batch for that team size
(most MAV-steps flown in the batch world), so every run flies the same team.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from autopilot.genome_file import GenomeFile, save_genome  # noqa: E402
from evolve.evaluator import BatchEvaluator  # noqa: E402
from maps.loader import load_map  # noqa: E402
from sitl.params import STEP_S  # noqa: E402


def busy_genome(map_name: str, team: int, horizon: int, seed: int = 1, batch: int = 2000) -> np.ndarray:
    m = load_map(map_name)
    be = BatchEvaluator(m, team_size=team)
    rng = np.random.default_rng(seed)
    g = rng.normal(0.0, 2.0, size=(batch, be.layout.genome_length))
    stats, _ = be.evaluate(g, [0])
    flown = np.minimum(stats.end_step, horizon).sum(axis=1)
    best = int(np.argmax(flown))
    return g[best], int(stats.steps[best]), float(flown[best]) / team


def _mem_kib(pid: int) -> tuple[int, int]:
    rss = pss = 0
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1])
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                pss = int(line.split()[1])
    except OSError:
        pass
    return rss, pss


ROLES = ("vehicle", "autopilot", "arbiter", "forkserver", "launcher")


def _role_of(pid: int) -> str | None:
    """A swarm process's role: by its command line (a fresh interpreter, a fork server) or, for a
    child forked by a fork server (whose command line is its server's), by its name ("vehicle3")."""
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        comm = Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return None
    for role in ("vehicle", "autopilot"):
        if comm.startswith(role) and comm[len(role) :].isdigit():
            return role
    for role, text in (
        ("forkserver", "-m sitl.forkserver "),
        ("vehicle", "-m sitl.vehicle "),
        ("autopilot", "-m autopilot.main "),
        ("arbiter", "-m sitl.arbiter "),
        ("launcher", "-m sitl.swarm "),
    ):
        if text in cmd:
            return role
    return None


def _swarm_by_role(launcher: int) -> dict[str, list[int]]:
    """Every process of the swarm whose launcher is ``launcher`` (it and its descendants), by role."""
    parent = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                pass
    ours, grew = {launcher}, True
    while grew:
        more = {p for p, pp in parent.items() if pp in ours and p not in ours}
        ours |= more
        grew = bool(more)
    roles: dict[str, list[int]] = {r: [] for r in ROLES}
    for pid in ours:
        role = _role_of(pid)
        if role is not None:
            roles[role].append(pid)
    return roles


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system, every thread) process ``pid`` has used so far."""
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def run_swarm(args: list[str], sample_memory: bool = False, flight_s: float = 0.0) -> dict:
    """One ``mav-swarm up``: its outcome's figures, seconds from launch to the arbiter's "all ready"
    line, and with ``sample_memory`` the memory of every process at 25, 50 and 75 % of a flight
    of ``flight_s`` seconds (three samples, not a stream: reading smaps_rollup of hundreds of
    processes costs CPU the real-time swarm needs)."""
    with tempfile.TemporaryDirectory(prefix="bench-swarm-") as tmp:
        out = Path(tmp) / "outcome.json"
        t0 = time.perf_counter()
        p = subprocess.Popen(
            [sys.executable, "-m", "sitl.swarm", "up", *args, "--base-port", "0", "--outcome", str(out)],
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        mem: dict[str, list[tuple[int, int]]] = {r: [] for r in ROLES}
        total_pss: list[int] = []
        err = []
        ready_at: list[float] = []

        def read():
            for line in p.stderr:
                err.append(line.decode(errors="replace"))
                if not ready_at and "all ready" in err[-1]:
                    ready_at.append(time.perf_counter())

        threading.Thread(target=read, daemon=True).start()
        samples = [0.25, 0.5, 0.75] if sample_memory else []
        cpu_ready: dict[tuple[str, int], float] = {}  # CPU seconds at "all ready", and the latest
        cpu_last: dict[tuple[str, int], float] = {}
        next_cpu = 0.0
        while p.poll() is None:
            time.sleep(0.1)
            if ready_at and time.perf_counter() >= next_cpu:  # where the flight's time goes, by role
                next_cpu = time.perf_counter() + 0.5
                for role, pids in _swarm_by_role(p.pid).items():
                    for pid in pids:
                        try:
                            cpu_last[(role, pid)] = c = _cpu_s(pid)
                        except (OSError, IndexError, ValueError):
                            continue
                        cpu_ready.setdefault((role, pid), c)
            if samples and ready_at and time.perf_counter() >= ready_at[0] + samples[0] * flight_s:
                samples.pop(0)
                pss_sum = 0
                for role, pids in _swarm_by_role(p.pid).items():
                    for pid in pids:
                        m = _mem_kib(pid)
                        mem[role].append(m)
                        pss_sum += m[1]
                total_pss.append(pss_sum)
        total = time.perf_counter() - t0
        if p.returncode != 0 or not out.exists():
            raise RuntimeError(f"mav-swarm failed ({p.returncode}):\n{''.join(err[-20:])}")
        o = json.loads(out.read_text())
    res = {
        "steps": o["steps"],
        "ready_s": round(ready_at[0] - t0, 2) if ready_at else None,
        "flight_wall_s": o["wall_s"],
        "launcher_wall_s": round(total, 2),
        "late_steps": o["late_steps"],
        "speedup": round(o["steps"] * STEP_S / o["wall_s"], 1),
    }
    for role, vals in mem.items():
        if vals:
            res[f"{role}_rss_mib"] = round(float(np.median([v[0] for v in vals])) / 1024, 1)
            res[f"{role}_pss_mib"] = round(float(np.median([v[1] for v in vals])) / 1024, 1)
            res[f"{role}_pss_max_mib"] = round(max(v[1] for v in vals) / 1024, 1)
    if total_pss:
        res["swarm_pss_max_mib"] = round(max(total_pss) / 1024, 1)
    cpu: dict[str, float] = {}
    for key, c in cpu_last.items():
        cpu[key[0]] = cpu.get(key[0], 0.0) + c - cpu_ready[key]
    # CPU per step of all the processes of a role together (sampled every 0.5 s: a lower bound).
    res["cpu_ms_per_step"] = {r: round(1000.0 * c / max(1, o["steps"]), 1) for r, c in cpu.items() if c > 0}
    return res


def bench_lockstep(a) -> None:
    genome, steps, _ = busy_genome("downtown", 4, 2336)
    assert steps >= 2000, steps
    with tempfile.TemporaryDirectory() as tmp:
        g = save_genome(
            Path(tmp) / "g.npz", GenomeFile(genome=genome, layout=BatchEvaluator(load_map("downtown")).layout)
        )
        extra = ["--record", str(Path(tmp) / "rec")] if a.record else []
        for rep in range(a.repeat):
            r = run_swarm(["--count", "4", "--genome", str(g), "--map", "downtown", "--seed", "0", *extra])
            r.update(kind="lockstep", mavs=4, record=bool(a.record), rep=rep)
            print(json.dumps(r), flush=True)


def bench_realtime(a) -> None:
    modes = {
        "both": ["--no-fork-server", "--fork-server"],
        "on": ["--fork-server"],
        "off": ["--no-fork-server"],
    }
    for n in [int(v) for v in a.sizes.split(",")]:
        # The best of a fixed random batch (fewer for large teams: the batch world flies them all).
        genome, _, flown = busy_genome(a.map, n, a.steps, batch=min(2000, 64000 // n))
        with tempfile.TemporaryDirectory() as tmp:
            g = save_genome(
                Path(tmp) / "g.npz",
                GenomeFile(genome=genome, layout=BatchEvaluator(load_map(a.map)).layout),
            )
            for mode in modes[a.fork_server]:
                r = run_swarm(
                    [
                        "--count",
                        str(n),
                        "--genome",
                        str(g),
                        "--map",
                        a.map,
                        "--seed",
                        "0",
                        "--realtime",
                        "--speedup",
                        str(a.speedup),
                        "--max-steps",
                        str(a.steps),
                        "--lost-timeout",
                        "10",
                        "--command-timeout",
                        "5",
                        mode,
                    ],
                    sample_memory=True,
                    flight_s=a.steps * STEP_S / a.speedup,
                )
                r.update(
                    kind="realtime",
                    mavs=n,
                    map=a.map,
                    flown_pct=round(100.0 * flown / a.steps, 1),
                    fork_server=mode == "--fork-server",
                    speedup_asked=a.speedup,
                    mean_steps_flown_per_mav=round(flown, 1),
                    late_pct=round(100.0 * r["late_steps"] / max(1, r["steps"]), 2),
                )
                print(json.dumps(r), flush=True)


def bench_startup(a) -> None:
    """Start-up of one vehicle process (warm numba cache) beside a running target process:
    the vehicle's own 'ready N s after start' line (process start to ready for step 0)."""
    from sitl.grid_file import save_grid
    from sitl.swarm import pick_base_port

    base = pick_base_port(1)
    with tempfile.TemporaryDirectory() as tmp:
        grid = Path(tmp) / "grid.npz"
        save_grid(grid, load_map("downtown"))
        common = ["--count", "1", "--base-port", str(base), "--prefix", f"mavswarm/bench-{os.getpid()}"]
        times = []
        for _ in range(a.repeat):
            arb = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "sitl.arbiter",
                    *common,
                    "--no-autopilots",
                    "--max-steps",
                    "1",
                    "--grid",
                    str(grid),
                ],
                cwd=REPO,
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
            )
            arb.stdout.readline()  # the router listens: the vehicle's start-up is its own from here
            try:
                v = subprocess.run(
                    [
                        sys.executable,
                        "-m",
                        "sitl.vehicle",
                        "--instance",
                        "0",
                        "--gs",
                        "none",
                        "--grid",
                        str(grid),
                        *common,
                        "--arbiter-timeout",
                        "0.5",
                    ],
                    cwd=REPO,
                    capture_output=True,
                    text=True,
                    timeout=120,
                )
                line = next((ln for ln in v.stderr.splitlines() if "ready" in ln), None)
                if line is None:
                    raise RuntimeError(f"vehicle did not start: {v.stderr[-2000:]}")
                times.append(float(line.split("ready")[1].split()[0]))
            finally:
                arb.kill()
                arb.wait()
    print(
        json.dumps({"kind": "startup", "vehicle_ready_s": times, "median_s": float(np.median(times))}),
        flush=True,
    )


def _cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown CPU"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    lk = sub.add_parser("lockstep")
    lk.add_argument("--record", action="store_true", help="with the ground station recording .tlog files")
    lk.add_argument("--repeat", type=int, default=1)
    rt = sub.add_parser("realtime")
    rt.add_argument("--sizes", default="8,16,32")
    rt.add_argument("--steps", type=int, default=200)
    rt.add_argument("--speedup", type=float, default=1.0)
    rt.add_argument(
        "--map",
        default="downtown",
        help="downtown (default) or plain: on plain (no buildings) the team of each size flies "
        "most of its MAV-steps (flown_pct), on downtown its MAVs that start among the buildings crash",
    )
    rt.add_argument(
        "--fork-server",
        choices=("both", "on", "off"),
        default="both",
        help="both: each size without the fork server (separate interpreters), then with it",
    )
    st = sub.add_parser("startup")
    st.add_argument("--repeat", type=int, default=5)
    a = p.parse_args()
    print(f"# {os.cpu_count()} CPUs ({_cpu_name()}), load average {os.getloadavg()[0]:.1f}", flush=True)
    {"lockstep": bench_lockstep, "realtime": bench_realtime, "startup": bench_startup}[a.what](a)
    return 0


if __name__ == "__main__":
    sys.exit(main())
