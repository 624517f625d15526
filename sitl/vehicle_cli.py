"""The command line of ``mav-sitl`` (``sitl.vehicle``, one simulated MAV): its flags, parsed and
documented here; the vehicle checks the values it needs in range."""

from __future__ import annotations

import argparse

from sitl.mavlink_io import DEFAULT_BASE_PORT
from sitl.settings import add_world_args


def build_parser() -> argparse.ArgumentParser:
    from sitl.cli_help import FORMATTER, add_version, examples

    p = argparse.ArgumentParser(
        prog="mav-sitl",
        description="One simulated MAV (MAVLink 2 over UDP on "
        "127.0.0.1), stepped in lockstep or real time by the swarm's target process.\n"
        "mav-swarm up starts one per vehicle; by hand, start the target process "
        "(python -m sitl.arbiter)\nand the autopilots with the same flags.",
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-sitl --instance 0 --count 4 --map plain",
            "mav-sitl --instance 1 --count 4 --map plain --base-port 15000 --gs none",
            "mav-sitl --instance 0 --map plain --peer 127.0.0.1:14550   # also to MAVProxy",
        ),
    )
    add_version(p)
    p.add_argument("--instance", type=int, required=True, help="instance I: system id I + 1, ports P + 10·I")
    p.add_argument(
        "--count", type=int, default=4, help="MAVs in the swarm (start poses; default %(default)s)"
    )
    add_world_args(p.add_argument_group("world (the arbiter's: mav-swarm up passes both the same)"))
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="the episode's seed, the arbiter's --seed: the sensor impairments draw from it "
        "(sitl.sensors; needed when one is on)",
    )
    p.add_argument(
        "--base-port", type=int, default=DEFAULT_BASE_PORT, help="base port P (default %(default)s)"
    )
    p.add_argument(
        "--grid",
        metavar="FILE",
        default=None,
        help="the map's grid saved by the launcher (sitl.grid_file; built from the map when absent)",
    )
    p.add_argument(
        "--zenoh-port", type=int, default=None, help="the arbiter's zenoh router port (default P + 9)"
    )
    p.add_argument("--prefix", default="mavswarm/default", help="zenoh key prefix of the swarm")
    p.add_argument(
        "--autopilot",
        metavar="HOST:PORT",
        default=None,
        help="the autopilot's address (default 127.0.0.1:P + 10·I + 1)",
    )
    p.add_argument(
        "--gs",
        metavar="HOST:PORT",
        default=None,
        help="the ground station's address (default 127.0.0.1:P + 10·I + 2; 'none' for none)",
    )
    p.add_argument(
        "--gs-from-start",
        action="store_true",
        help="send the ground station telemetry from the first step instead of from its first frame "
        "(mav-swarm up --record, whose recorder is in the swarm's ready barrier: no state is then "
        "missed because a heartbeat was sent before this vehicle listened)",
    )
    p.add_argument(
        "--peer",
        metavar="HOST:PORT",
        action="append",
        default=[],
        help="another telemetry peer (an external tool such as MAVProxy); repeatable",
    )
    p.add_argument(
        "--signing-key",
        metavar="FILE",
        default=None,
        help="MAVLink 2 signing key: sign everything, refuse unsigned, wrongly signed and replayed frames",
    )
    p.add_argument(
        "--command-timeout",
        type=float,
        default=2.0,
        metavar="S",
        help="autopilot silence (s of wall time) that engages the failsafe (default %(default)s)",
    )
    p.add_argument(
        "--arbiter-timeout",
        type=float,
        default=30.0,
        metavar="S",
        help="give up when the target process is silent this long (default %(default)s)",
    )
    p.add_argument(
        "--start-timeout",
        type=float,
        default=600.0,
        metavar="S",
        help="give up when the episode has not begun after this long (default %(default)s)",
    )
    p.add_argument("--realtime", action="store_true", help="real-time steps (the arbiter paces them)")
    p.add_argument("--speedup", type=float, default=1.0, help="real-time speed-up (default %(default)s)")
    p.add_argument(
        "--secrets-fd",
        type=int,
        default=None,
        metavar="N",
        help="read the swarm's credentials from this inherited pipe (mav-swarm up does this)",
    )
    return p
