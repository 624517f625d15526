"""Signals between MAVs: what each MAV hears of its teammates' signals (``docs/MODEL.md``, "Signals").

With ``world.signals = K`` (1 or 2) each MAV's controller has K signal outputs beside steering and
tag. What a MAV sends at step t is that output at wire precision (``maps.wire.signal_roundtrip``:
one byte per channel); at step t + 1 each flying MAV hears, as K extra inputs after the paper's 7
or 9, per channel the strongest value sent at step t by a teammate (any other MAV of the team)
that is flying at step t + 1 and, with ``world.signal_range_m`` > 0, within that distance of it
(between the two GPS fixes at wire precision, the positions the "teammate nearby" input reads).
No such teammate, or step 0: the input is 0. The strongest value (a maximum) rather than one
input per teammate keeps the genome independent of the team's size, and a maximum is exact: no
sum whose order could change a bit.

The batch evaluator (``evolve.evaluator``) and ``mav-autopilot`` both call ``heard_signals``, the
one implementation of the rule; the swarm carries the sent values on zenoh (``<prefix>/signal/<i>``,
``sitl.signal_msg``). Nothing here imports the world model.
"""

import math

from maps.jit import kernel


def signal_inputs(n_inputs_base: int, signals: int) -> int:
    """Inputs of a controller with ``signals`` channels over the paper's ``n_inputs_base`` (7 or 9)."""
    return int(n_inputs_base) + int(signals)


@kernel(inline=True)
def heard_signals(i, sent, flying, x_wire_m, y_wire_m, range_m, out, at):
    """Write into out[at], ..., out[at + K - 1] what MAV i hears on each of the K channels of
    ``sent`` (N, K): the largest sent[j, c] over the MAVs j != i with ``flying[j]`` that are within
    ``range_m`` (0: any distance) of MAV i's wire position (``x_wire_m``, ``y_wire_m``: (N,) m);
    0.0 when none is. ``sent`` holds values at wire precision, each in [0, 1]."""
    n_sig = sent.shape[1]
    for c in range(n_sig):
        out[at + c] = 0.0
    for j in range(sent.shape[0]):
        if j == i or not flying[j]:
            continue
        if range_m > 0.0:
            dx = x_wire_m[j] - x_wire_m[i]
            dy = y_wire_m[j] - y_wire_m[i]
            if not math.sqrt(dx * dx + dy * dy) <= range_m:
                continue
        for c in range(n_sig):
            if sent[j, c] > out[at + c]:
                out[at + c] = sent[j, c]
