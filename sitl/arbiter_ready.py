"""The ready barrier of the swarm's target process (``sitl.arbiter``): nothing is flown before every
vehicle, every autopilot (unless the arbiter runs without them) and the ground stations of the
barrier have announced themselves (``sitl.bus.ReadyAnnouncer``, ``<prefix>/ready/<role>/<i>``)."""

from __future__ import annotations

import time

from sitl.bus import Bus, parse_ready
from sitl.proc import UsageError


def wait_ready(
    bus: Bus, n: int, autopilots: bool, gs_want: int, timeout_s: float
) -> tuple[dict[str, int], int]:
    """Wait until the vehicles 0 .. ``n`` - 1 (with ``autopilots``, their autopilots too) and
    ``gs_want`` ground stations are ready; ``UsageError`` naming the missing ones when none has
    become ready for ``timeout_s`` (the timeout follows readiness: a big swarm starts slowly).
    Returns ({"vehicle0": pid, ...}, the ready messages refused: garbage, or a member claiming to
    be another)."""
    want = {("vehicle", i) for i in range(n)}
    if autopilots:
        want |= {("autopilot", i) for i in range(n)}
    seen: dict[tuple[str, int], int] = {}
    gs_seen = set()
    refused = 0
    deadline = time.monotonic() + timeout_s
    progress = 0
    while not (want <= set(seen) and len(gs_seen) >= gs_want):
        if len(seen) + len(gs_seen) > progress:
            progress = len(seen) + len(gs_seen)
            deadline = time.monotonic() + timeout_s
        left = deadline - time.monotonic()
        if left <= 0:
            missing = sorted(f"{r} {i}" for r, i in want - set(seen))
            if len(gs_seen) < gs_want:
                missing.append("ground station")
            raise UsageError(
                f"no participant became ready for {timeout_s:g} s; missing: {', '.join(missing)}"
            )
        item = bus.get(min(left, 0.5))
        if item is None or not item[0].startswith(bus.keys.prefix + "/ready/"):
            continue
        r = parse_ready(item[1])
        if (
            r is None
            or item[0] != bus.keys.ready_of(r[0], r[1])
            or not ((r[0], r[1]) in want or (r[0], r[1]) == ("gs", 0))
        ):
            refused += 1
            continue
        if r[0] == "gs":
            gs_seen.add(r[2])
        else:
            seen[(r[0], r[1])] = r[2]
    return {f"{r}{i}": pid for (r, i), pid in sorted(seen.items())}, refused
