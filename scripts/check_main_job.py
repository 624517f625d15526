"""Check that the main job (``mav-gs demo``) really flew the swarm: every vehicle's .tlog holds
MAVLink frames that pymavlink reads, outcome.json is the swarm's own (its lockstep clock, no
interruption), flight.rrd and evolution.rrd exist. CI runs it after ``scripts/demo.sh`` with an
empty numba cache, the first run of a new user.

    python scripts/check_main_job.py [DIR]      (DIR: the demo's --out, default runs/demo)
"""

import json
import sys
from pathlib import Path


def check(out: Path) -> list[str]:
    from pymavlink import mavutil

    problems = []
    flight = out / "flight"
    try:
        outcome = json.loads((flight / "outcome.json").read_text())
    except (OSError, ValueError) as exc:
        return [f"{flight / 'outcome.json'}: {exc}"]
    if outcome.get("clock") != "lockstep" or "interrupted" in outcome:
        problems.append(
            f"outcome.json is not a finished lockstep swarm flight: clock {outcome.get('clock')!r}, "
            f"interrupted {outcome.get('interrupted')!r}"
        )
    for m in outcome.get("mavs", []):
        tlog = flight / f"mav{m['id']}.tlog"
        log = mavutil.mavlink_connection(str(tlog), dialect="common") if tlog.is_file() else None
        n = 0
        while log is not None and log.recv_match(type="GLOBAL_POSITION_INT") is not None:
            n += 1
        if n < 2:
            problems.append(f"{tlog}: {n} GLOBAL_POSITION_INT frames")
    for rrd in (flight / "flight.rrd", out / "run" / "evolution.rrd"):
        if not rrd.is_file() or rrd.stat().st_size < 1000:
            problems.append(f"{rrd}: missing or empty")
    return problems


if __name__ == "__main__":
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/demo")
    problems = check(out)
    for p in problems:
        print(f"check_main_job: {p}", file=sys.stderr)
    print(f"check_main_job: {'FAILED' if problems else 'ok'}: {out}", file=sys.stderr)
    sys.exit(1 if problems else 0)
