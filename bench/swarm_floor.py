"""The lockstep swarm's transport floor: its process topology and messages with no work in them
(never a timed test; figures in docs/benchmarks.md).

  python bench/swarm_floor.py                      4 MAVs, 3,000 steps, 3 runs
  python bench/swarm_floor.py --with-lockstep      each run followed by a real 4-MAV lockstep
                                                   episode (bench/swarm.py lockstep), so that
                                                   the two are measured in one sitting
  python bench/swarm_floor.py --closed             the closed bus, as the swarm runs by default

A lockstep step is a chain of hand-overs between processes: the target process publishes the
state (zenoh) and the broadcast (zenoh); each vehicle takes the state and sends its autopilot one
telemetry datagram (UDP); the autopilot takes the broadcast and the datagram and answers with
one command datagram; the vehicle publishes its move (zenoh); the target process waits for every
move. This runs exactly that chain, as separate OS processes on 127.0.0.1 through the project's
own ``sitl.bus.Bus`` on the swarm's keys (the swarm's zenoh router and client configuration; open,
or with ``--closed`` the swarm's fresh credentials, access control and tagged messages), with
payloads of the swarm's sizes and nothing else: no world, no sensing, no network, no MAVLink
encoding or signing. Its steps per second bound what any work inside the
same topology can reach on this machine: the real episode's speed-up over real time is at most
the floor's, and ``work_ms_per_step`` (real minus floor) is what the swarm's own code costs a
step.

Each run prints one JSON line: wall time per step of the target process's loop (first state to
last move), the speed-up over real time it would be (a step is ``sitl.params.STEP_S``), and the
CPU time per step of each role's processes together (their own ``process_time`` over the loop,
every thread included).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sitl.bus import Bus  # noqa: E402
from sitl.credentials import Credentials, make_swarm_credentials  # noqa: E402
from sitl.params import STEP_S  # noqa: E402
from sitl.proc import die_with_parent  # noqa: E402
from sitl.swarm import pick_base_port  # noqa: E402

END = (2**32 - 1).to_bytes(4, "little")
# Payload sizes of a 4-MAV swarm (sitl.bus_messages): state, broadcast, move; MAVLink datagrams:
# the autopilot's telemetry (GLOBAL_POSITION_INT + 3 DISTANCE_SENSOR) and its command.
STATE_B, BROADCAST_B, MOVE_B, TELEMETRY_B, COMMAND_B = 100, 60, 64, 150, 51
READY_TIMEOUT_S = 60.0
STEP_TIMEOUT_S = 10.0


def _prefix(port: int) -> str:
    return f"mavswarm/floor-{port}"


def target(port: int, n: int, steps: int, creds: Credentials | None) -> dict:
    bus = Bus.open_router(port, _prefix(port), creds, n)
    keys = bus.keys
    for i in range(n):
        bus.subscribe(keys.move(i))
        bus.subscribe(keys.ready_of("vehicle", i))
        bus.subscribe(keys.ready_of("autopilot", i))
    for key in (keys.state, keys.broadcast):
        bus.declare(key)
    ready: set[str] = set()
    deadline = time.monotonic() + READY_TIMEOUT_S
    while len(ready) < 2 * n:
        item = bus.get(max(0.0, deadline - time.monotonic()))
        if item is None:
            raise SystemExit(f"swarm_floor: {len(ready)} of {2 * n} processes ready in {READY_TIMEOUT_S:g} s")
        if "/ready/" in item[0]:
            ready.add(item[0])
    state, broadcast = bytes(STATE_B - 4), bytes(BROADCAST_B - 4)
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(steps):
        kb = k.to_bytes(4, "little")
        bus.publish(keys.state, kb + state)
        bus.publish(keys.broadcast, kb + broadcast)
        for _ in range(n):
            if bus.get(STEP_TIMEOUT_S) is None:
                raise SystemExit(f"swarm_floor: no move in {STEP_TIMEOUT_S:g} s at step {k}")
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    bus.publish(keys.state, END)
    bus.publish(keys.broadcast, END)
    time.sleep(0.2)  # let the end reach every client before the router closes
    bus.close()
    return {"wall_s": wall, "target_cpu_s": cpu}


def _loop_cpu(role: str, c0: float) -> None:
    print(json.dumps({"role": role, "cpu_s": time.process_time() - c0}), flush=True)


def _member_creds() -> Credentials | None:
    """A closed floor's member reads its credentials from stdin (never argv or the environment)."""
    text = sys.stdin.read()
    return Credentials.from_json(text, "stdin") if text.strip() else None


def _announce(bus: Bus, key: str) -> bytes:
    """Say ready until the first message comes, and return it: a put made before the router's
    subscription has reached this client is not delivered (the closed bus's access control)."""
    while True:
        bus.publish(key, b"")
        item = bus.get(0.1)
        if item is not None:
            return item[1]


def vehicle(port: int, i: int, udp_port: int) -> None:
    bus = Bus.open_client(port, _prefix(port), _member_creds())
    keys = bus.keys
    bus.subscribe(keys.state)
    bus.declare(keys.move(i))
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", udp_port))
    autopilot_addr = ("127.0.0.1", udp_port + 1)
    telemetry, move = bytes(TELEMETRY_B - 4), bytes(MOVE_B - 4)
    p = _announce(bus, keys.ready_of("vehicle", i))
    c0 = time.process_time()  # from the first message on
    while True:
        if p[:4] == END:
            bus.close()  # a session left open keeps zenoh's threads, and the process, alive
            return _loop_cpu("vehicle", c0)
        s.sendto(p[:4] + telemetry, autopilot_addr)
        s.recv(2048)
        bus.publish(keys.move(i), p[:4] + move)
        _, p = bus.get(None)


def autopilot(port: int, i: int, udp_port: int) -> None:
    bus = Bus.open_client(port, _prefix(port), _member_creds())
    keys = bus.keys
    bus.subscribe(keys.broadcast)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", udp_port + 1))
    command = bytes(COMMAND_B)
    p = _announce(bus, keys.ready_of("autopilot", i))
    c0 = time.process_time()  # from the first message on
    while True:
        if p[:4] == END:
            bus.close()
            return _loop_cpu("autopilot", c0)
        _, addr = s.recvfrom(2048)
        s.sendto(command, addr)
        _, p = bus.get(None)


def run_floor(n: int, steps: int, closed: bool) -> dict:
    base = pick_base_port(n)
    port, udp0 = base, base + 10
    creds = make_swarm_credentials(n) if closed else None
    kids = []
    for i in range(n):
        for role in ("vehicle", "autopilot"):
            argv = ["--role", role, "--port", str(port), "--i", str(i), "--udp", str(udp0 + 2 * i)]
            k = subprocess.Popen(
                [sys.executable, __file__, *argv], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
            )
            k.stdin.write(creds[f"{role}{i}"].to_json() if creds else "")
            k.stdin.close()
            kids.append(k)
    try:
        res = target(port, n, steps, creds["arbiter"] if creds else None)
        cpu = {"target": res["target_cpu_s"], "vehicle": 0.0, "autopilot": 0.0}
        for k in kids:
            out = k.stdout.read()  # to its end: the child exits after the end message
            k.wait(timeout=30)
            line = json.loads(out.strip().splitlines()[-1])
            cpu[line["role"]] += line["cpu_s"]
    finally:
        for k in kids:
            if k.poll() is None:
                k.kill()
                k.wait()
    ms = 1000.0 * res["wall_s"] / steps
    return {
        "kind": "floor",
        "bus": "closed" if closed else "open",
        "mavs": n,
        "steps": steps,
        "ms_per_step": round(ms, 3),
        "speedup": round(STEP_S * 1000.0 / ms, 1),
        "cpu_ms_per_step": {r: round(1000.0 * c / steps, 2) for r, c in cpu.items()},
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mavs", type=int, default=4)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument(
        "--with-lockstep", action="store_true", help="a real lockstep episode after each floor run"
    )
    p.add_argument("--closed", action="store_true", help="the swarm's credentials, access control and tags")
    p.add_argument("--role", choices=("vehicle", "autopilot"), help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, help=argparse.SUPPRESS)
    p.add_argument("--i", type=int, help=argparse.SUPPRESS)
    p.add_argument("--udp", type=int, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.role:
        die_with_parent()  # a floor killed mid-run leaves no member behind
        {"vehicle": vehicle, "autopilot": autopilot}[a.role](a.port, a.i, a.udp)
        return 0
    from swarm import _cpu_name, bench_lockstep  # bench/swarm.py, beside this file

    print(f"# {os.cpu_count()} CPUs ({_cpu_name()}), load average {os.getloadavg()[0]:.1f}", flush=True)
    for rep in range(a.repeat):
        print(json.dumps({**run_floor(a.mavs, a.steps, a.closed), "rep": rep}), flush=True)
        if a.with_lockstep:
            bench_lockstep(argparse.Namespace(record=False, repeat=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
