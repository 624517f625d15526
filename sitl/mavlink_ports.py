"""The swarm's MAVLink addresses: the base ports, every port of instance I (``ports_for``, the one
place that maps an instance to its ports), the zenoh router's port, the system and component
ids, and the checks of a HOST:PORT a user gives.

Ports: instance I of a swarm with base port P uses ``ports_for(P, I)``:
  P + 10·I      the vehicle's socket for the ground station and external tools
  P + 10·I + 1  its autopilot's socket (telemetry to the autopilot, commands from it)
  P + 10·I + 2  the ground station's socket for this vehicle (``mav-gs fly``)
  P + 10·I + 3  an optional external tool (MAVProxy, QGroundControl) when configured as a peer
  P + 10·I + 4  the vehicle's socket for its own autopilot's link, and nothing else: the
                autopilot's commands never queue behind a ground station's or a tool's traffic
and the swarm's zenoh router listens on P + 9 (no instance uses a port ending in 5..9 of its
decade, so P + 9 is free for every swarm size).
"""

from __future__ import annotations

from typing import NamedTuple

import pymavlink.dialects.v20.common as mavdef

DEFAULT_BASE_PORT = 14560
GCS_PORT = 14550  # the port ground-control stations listen on by default (mav-swarm up --gcs)
ZENOH_PORT_OFFSET = 9
GCS_SYSID = 255
GCS_COMPID = mavdef.MAV_COMP_ID_MISSIONPLANNER
VEHICLE_COMPID = mavdef.MAV_COMP_ID_AUTOPILOT1
AUTOPILOT_COMPID = mavdef.MAV_COMP_ID_ONBOARD_COMPUTER


class Ports(NamedTuple):
    vehicle: int  # the vehicle's socket for the ground station and external tools
    autopilot: int  # the autopilot's own socket
    gs: int  # the ground station's socket
    external: int  # an external tool's socket (the tool binds it)
    vehicle_onboard: int  # the vehicle's socket for its autopilot's link only


def ports_for(base_port: int, instance: int) -> Ports:
    """The one place that maps (base port, instance) to ports: P + 10·I (+1, +2, +3, +4)."""
    p = int(base_port) + 10 * int(instance)
    return Ports(p, p + 1, p + 2, p + 3, p + 4)


def zenoh_port_for(base_port: int) -> int:
    return int(base_port) + ZENOH_PORT_OFFSET


def sysid_for(instance: int) -> int:
    return int(instance) + 1


def swarm_port_span(base_port: int, count: int, *, gs: bool = True) -> list[int]:
    """The ports a swarm of ``count`` vehicles at ``base_port`` binds (the external-tool port is
    the tool's to bind, so it is not among them)."""
    ports = [zenoh_port_for(base_port)]
    for i in range(count):
        p = ports_for(base_port, i)
        ports.extend(
            (p.vehicle, p.autopilot, p.gs, p.vehicle_onboard)
            if gs
            else (p.vehicle, p.autopilot, p.vehicle_onboard)
        )
    return ports


def parse_hostport(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


def is_loopback(host: str) -> bool:
    return host == "localhost" or host.startswith("127.")
