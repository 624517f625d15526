"""Console entry points of the swarm's programs (``mav-swarm``, ``mav-sitl``, ``mav-autopilot``).

Each imports its program only inside the call: numba, zenoh and pymavlink take about a second to
import, and a Ctrl-C in that second must end with one line and exit status 130, not a traceback.
Nothing heavy is imported at module level here (``sitl.proc`` needs only the standard library)."""

import sys

from sitl.proc import restore_sigint


def _interrupted(prog: str) -> int:
    print(f"{prog}: interrupted", file=sys.stderr)
    return 130


def mav_swarm() -> int:
    restore_sigint()
    try:
        from sitl.swarm import main
    except KeyboardInterrupt:
        return _interrupted("mav-swarm")
    return main()


def mav_sitl() -> int:
    restore_sigint()
    try:
        from sitl.vehicle import main
    except KeyboardInterrupt:
        return _interrupted("mav-sitl")
    return main()


def mav_autopilot() -> int:
    restore_sigint()
    try:
        from autopilot.main import main
    except KeyboardInterrupt:
        return _interrupted("mav-autopilot")
    return main()
