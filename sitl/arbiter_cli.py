"""The command line of the swarm's target process (``python -m sitl.arbiter``, ``sitl.arbiter``):
its flags, parsed and documented here; the arbiter checks the values it needs in range."""

from __future__ import annotations

import argparse

from sitl.mavlink_io import DEFAULT_BASE_PORT
from sitl.scenario_args import add_scenario_args


def build_parser() -> argparse.ArgumentParser:
    from sitl.cli_help import FORMATTER, examples

    p = argparse.ArgumentParser(
        prog="mav-sitl-arbiter",
        description="The swarm's target process: zenoh "
        "router, lockstep barrier, collisions, tags, capture and the evader.\n"
        "mav-swarm up starts it as python -m sitl.arbiter; by hand, start it first, then "
        "the vehicles\nand autopilots with the same flags.",
        formatter_class=FORMATTER,
        epilog=examples(
            "python -m sitl.arbiter --count 4 --map plain --seed 1 --outcome outcome.json",
            "python -m sitl.arbiter --count 4 --target evader --max-steps 200 --no-autopilots",
        ),
    )
    p.add_argument("--count", type=int, default=4, help="MAVs in the swarm (default %(default)s)")
    add_scenario_args(p)
    p.add_argument(
        "--base-port",
        type=int,
        default=DEFAULT_BASE_PORT,
        help="base port P: the zenoh router listens on P + 9 (default %(default)s)",
    )
    p.add_argument("--grid", metavar="FILE", default=None, help="the map's grid saved by the launcher")
    p.add_argument("--zenoh-port", type=int, default=None, help="router port (default base port + 9)")
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ADDR",
        help="also listen on ADDR for the routers of other hosts (sitl.hosts; default loopback only)",
    )
    p.add_argument(
        "--prefix", default="mavswarm/default", help="zenoh key prefix of the swarm (default %(default)s)"
    )
    p.add_argument(
        "--realtime", action="store_true", help="pace the steps by the wall clock (default: lockstep)"
    )
    p.add_argument("--speedup", type=float, default=1.0, help="real-time speed-up (default %(default)s)")
    p.add_argument(
        "--lost-timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="a vehicle silent this long (s of wall time) in a step is lost (default %(default)s)",
    )
    p.add_argument(
        "--ready-timeout",
        type=float,
        default=120.0,
        metavar="S",
        help="give up when no participant has become ready for this long (default %(default)s)",
    )
    p.add_argument("--expect-gs", type=int, default=0, help="ground stations that join the ready barrier")
    p.add_argument("--no-autopilots", action="store_true", help="do not wait for autopilots at the barrier")
    p.add_argument(
        "--max-steps",
        type=int,
        default=None,
        metavar="STEPS",
        help="end the episode after STEPS steps (benchmarks; MAVs still flying end as 'flying')",
    )
    p.add_argument("--outcome", metavar="FILE", default=None, help="write outcome.json here")
    p.add_argument("--trace", metavar="FILE", default=None, help="write the per-step trace (.npz) here")
    p.add_argument(
        "--final-wait",
        type=float,
        default=5.0,
        metavar="S",
        help="wait this long for ground stations to acknowledge the final message (default %(default)s)",
    )
    p.add_argument(
        "--secrets-fd",
        type=int,
        default=None,
        metavar="N",
        help="read the swarm's credentials from this inherited pipe (mav-swarm up does this; "
        "without it the bus is open)",
    )
    return p
