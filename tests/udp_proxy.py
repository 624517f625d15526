"""A UDP proxy between a vehicle and its autopilot, for the swarm tests that watch or alter the
wire (``tests/test_swarm_proxy.py``, ``tests/test_swarm_link_loss.py``): the two are started by
hand with each other's address pointing at the proxy's sockets (``to_vehicle``: the vehicle's
"autopilot"; ``to_autopilot``: the autopilot's "vehicle"), both on 127.0.0.1.

A test subclasses ``UdpProxy`` and overrides ``from_vehicle`` (telemetry) and ``from_autopilot``
(commands): each returns the bytes to pass on, or None to drop the datagram; ``fly_through`` runs
the arbiter, the vehicle and the autopilot (started by hand) through it until the flight ends."""

from __future__ import annotations

import os
import select
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path


class UdpProxy(threading.Thread):
    """Passes every datagram on, through the two hooks, until ``stop`` is set (a daemon thread)."""

    def __init__(self, vehicle_port: int, autopilot_port: int):
        super().__init__(daemon=True)
        self.to_vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the vehicle's "autopilot"
        self.to_vehicle.bind(("127.0.0.1", 0))
        self.to_autopilot = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the autopilot's "vehicle"
        self.to_autopilot.bind(("127.0.0.1", 0))
        for s in (self.to_vehicle, self.to_autopilot):
            s.settimeout(0.2)
        self.vehicle = ("127.0.0.1", vehicle_port)
        self.autopilot = ("127.0.0.1", autopilot_port)
        self.stop = False

    def from_vehicle(self, data: bytes) -> bytes | None:
        """What of the vehicle's datagram ``data`` goes on to the autopilot (None: nothing)."""
        return data

    def from_autopilot(self, data: bytes) -> bytes | None:
        """What of the autopilot's datagram ``data`` goes on to the vehicle (None: nothing)."""
        return data

    def run(self):
        while not self.stop:
            ready, _, _ = select.select([self.to_vehicle, self.to_autopilot], [], [], 0.2)
            for s in ready:
                try:
                    data, _ = s.recvfrom(65535)
                except OSError:
                    continue
                if s is self.to_vehicle:
                    out = self.from_vehicle(data)
                    if out is not None:
                        self.to_autopilot.sendto(out, self.autopilot)
                else:
                    out = self.from_autopilot(data)
                    if out is not None:
                        self.to_vehicle.sendto(out, self.vehicle)


def fly_through(proxy: UdpProxy, argvs: dict[str, list[str]], log_dir: Path, cwd: Path) -> None:
    """Run ``python -m`` each of ``argvs`` (name -> module and its arguments: "arbiter", "vehicle",
    "autopilot"), each logging to ``log_dir``/NAME.log, until the arbiter ends the flight (exit 0,
    or an AssertionError with its log); then stop the proxy and kill every process group."""
    procs = {}
    try:
        for name, argv in argvs.items():
            procs[name] = subprocess.Popen(
                [sys.executable, "-m", *argv],
                cwd=cwd,
                start_new_session=True,
                stdout=open(log_dir / f"{name}.log", "wb"),
                stderr=subprocess.STDOUT,
            )
        assert procs["arbiter"].wait(timeout=120) == 0, (log_dir / "arbiter.log").read_text()
        for name in ("vehicle", "autopilot"):
            procs[name].wait(timeout=20)
    finally:
        proxy.stop = True
        for p in procs.values():
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(timeout=10)
