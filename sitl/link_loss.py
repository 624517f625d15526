"""Link impairments: which of a MAV's sensor messages and commands arrive, and when (``docs/MODEL.md``,
"Link impairments").

Each step k the link between a vehicle and its autopilot carries the vehicle's sensor message of
state k (GPS fix, compass heading, three sonar readings) one way and the autopilot's command for
step k (steering and tag) the other. Four world keys impair it, each direction with a loss
probability p and a delay of d steps: a message of step j arrives at step j + d unless it is lost,
and the receiver uses the newest message that has arrived (``sensor_source``, ``command_source``).
A loss is the draw ``uniform01(seed, j, mav, STREAM_LINK_*) < p`` of the message's own step j, so
the batch world and the swarm lose the same messages. Every key is off at its default (p = 0,
d = 0): then every message arrives at once, nothing is drawn, and the default model keeps its bits.

One rule, two users: the batch evaluator keeps each episode's messages in ``LinkState`` and asks
``sensor_delivered`` / ``command_delivered``; the SITL vehicle keeps them in a ``LinkShim``. Both
ask the two ``*_source`` functions which message arrives.

Why the vehicle applies both directions: the autopilot never imports the world's rules nor the
counter-based generator (``pyproject.toml``, the import contracts), so the shim sits at the
vehicle's end of the link. For commands the vehicle is the receiver: it applies the command that
has arrived by step k. For sensor messages it sends its autopilot, as step k's telemetry, the
reading that the impaired link has delivered by step k, so the unchanged autopilot decides on the
last inputs it received.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from maps.jit import allocating_kernel, kernel
from sitl.params import STREAM_LINK_COMMAND, STREAM_LINK_SENSOR
from sitl.rng import uniform01

# Columns of LinkState.sensor_ring and sensor_held: one sensor message as the batch world keeps it.
SENSOR_X, SENSOR_Y, SENSOR_HEADING, SENSOR_RANGE0 = 0, 1, 2, 3  # ranges in columns 3, 4, 5
SENSOR_COLUMNS = 6


@kernel(inline=True)
def link_lost(p, seed, step, mav, stream):
    """Whether the message of ``step`` on link ``stream`` of MAV ``mav`` is lost (probability p;
    p = 0 draws nothing)."""
    return p > 0.0 and uniform01(seed, step, mav, stream) < p


@kernel(inline=True)
def sensor_link_on(rules):
    return rules.sensor_link_loss_p > 0.0 or rules.sensor_link_delay_steps > 0


@kernel(inline=True)
def command_link_on(rules):
    return rules.command_link_loss_p > 0.0 or rules.command_link_delay_steps > 0


@kernel(inline=True)
def sensor_source(rules, seed, k, mav):
    """The state j whose sensor message reaches MAV ``mav``'s autopilot at step k, or -1 when none
    does (it decides on the last one it received). State 0's message is never lost nor delayed:
    the autopilot holds it from before take-off, when the MAV stood at its start pose."""
    if k == 0:
        return 0
    j = k - rules.sensor_link_delay_steps
    if j >= 1 and not link_lost(rules.sensor_link_loss_p, seed, j, mav, STREAM_LINK_SENSOR):
        return j
    return -1


@kernel(inline=True)
def command_source(rules, seed, k, mav):
    """The step j whose command reaches MAV ``mav``'s vehicle at step k, or -1 when none does (it
    holds the last steering, never a repeated tag, and flies straight before its first command)."""
    j = k - rules.command_link_delay_steps
    if j >= 0 and not link_lost(rules.command_link_loss_p, seed, j, mav, STREAM_LINK_COMMAND):
        return j
    return -1


# ------------------------------------------------------------ the batch world's copy of the link
class LinkState(NamedTuple):
    """One episode's link messages (N MAVs; Ds, Dc: the sensor and command delays in steps)."""

    sensor_ring: np.ndarray  # (N, Ds + 1, 6): state j's message at row j % (Ds + 1): SENSOR_* columns
    sensor_held: np.ndarray  # (N, 6): the message each autopilot decides on
    command_turn: np.ndarray  # (N, Dc + 1): the turn (rad, wire precision) of step j at j % (Dc + 1)
    command_tag: np.ndarray  # (N, Dc + 1) bool: its tag
    held_turn: np.ndarray  # (N,): the turn each vehicle holds (rad); 0 before its first command


@allocating_kernel
def link_state(n, sensor_delay_steps, command_delay_steps):
    """A ``LinkState`` for ``n`` MAVs, zeros (the batch evaluator: one per episode)."""
    return LinkState(
        np.zeros((n, sensor_delay_steps + 1, SENSOR_COLUMNS)),
        np.zeros((n, SENSOR_COLUMNS)),
        np.zeros((n, command_delay_steps + 1)),
        np.zeros((n, command_delay_steps + 1), dtype=np.bool_),
        np.zeros(n),
    )


@kernel(inline=True)
def sensor_delivered(rules, seed, k, i, ln, x_m, y_m, heading_rad, r0, r1, r2):
    """Keep MAV i's sensor message of state k (position at wire precision, m; compass heading, rad;
    three sonar readings, cm) in ``ln`` and return the message its autopilot decides on at step k,
    the same six values (``sensor_source``)."""
    d1 = rules.sensor_link_delay_steps + 1
    s = k % d1
    ring = ln.sensor_ring
    ring[i, s, SENSOR_X] = x_m
    ring[i, s, SENSOR_Y] = y_m
    ring[i, s, SENSOR_HEADING] = heading_rad
    ring[i, s, SENSOR_RANGE0] = r0
    ring[i, s, SENSOR_RANGE0 + 1] = r1
    ring[i, s, SENSOR_RANGE0 + 2] = r2
    held = ln.sensor_held
    j = sensor_source(rules, seed, k, i)
    if j >= 0:
        s = j % d1
        for c in range(SENSOR_COLUMNS):
            held[i, c] = ring[i, s, c]
    return (
        held[i, SENSOR_X],
        held[i, SENSOR_Y],
        held[i, SENSOR_HEADING],
        np.int64(held[i, SENSOR_RANGE0]),
        np.int64(held[i, SENSOR_RANGE0 + 1]),
        np.int64(held[i, SENSOR_RANGE0 + 2]),
    )


@kernel(inline=True)
def command_delivered(rules, seed, k, i, ln, turn_rad, tag):
    """Keep MAV i's command for step k (turn at wire precision, rad; tag) in ``ln`` and return the
    (turn, tag) its vehicle applies at step k (``command_source``)."""
    d1 = rules.command_link_delay_steps + 1
    s = k % d1
    ln.command_turn[i, s] = turn_rad
    ln.command_tag[i, s] = tag
    j = command_source(rules, seed, k, i)
    if j < 0:
        return ln.held_turn[i], False
    s = j % d1
    ln.held_turn[i] = ln.command_turn[i, s]
    return ln.command_turn[i, s], ln.command_tag[i, s]


# ------------------------------------------------------------ the vehicle's end of the link
class LinkShim:
    """One vehicle's end of its autopilot link with the impairments applied (``sitl.vehicle``):
    ``reading`` gives the sensor message the autopilot holds at step k, ``command`` the command
    the vehicle applies. Counts, per direction, the messages due to arrive and those lost."""

    def __init__(self, rules, seed: int, mav: int):  # noqa: ANN001 - sitl.world_rules.WorldRules
        self.rules, self.seed, self.mav = rules, np.uint64(seed), int(mav)
        self._readings: dict[int, Any] = {}  # state j -> its message, while it may still arrive
        self._held_reading: Any = None
        self._commands: dict[int, tuple[float, bool]] = {}  # step j -> (yaw rate, tag) received
        self.held_yaw_rate = 0.0  # rad/s: straight on before the first command
        self.counts = {"sensor_due": 0, "sensor_lost": 0, "command_due": 0, "command_lost": 0}

    def reading(self, k: int, message: Any) -> Any:
        """State k's sensor message in; the message the autopilot decides on at step k out."""
        d = int(self.rules.sensor_link_delay_steps)
        self._readings[k] = message
        j = int(sensor_source(self.rules, self.seed, k, self.mav))
        if k - d >= 1:
            self.counts["sensor_due"] += 1
            self.counts["sensor_lost"] += j < 0
        if j >= 0:
            self._held_reading = self._readings[j]
        self._readings.pop(k - d, None)  # it has arrived or is lost: never needed again
        return self._held_reading

    def command(self, k: int, received: tuple[float, bool] | None) -> tuple[float, bool]:
        """The command for step k as received (yaw rate rad/s, tag), or None if none arrived in
        time; returns the (yaw rate, tag) the vehicle applies at step k."""
        d = int(self.rules.command_link_delay_steps)
        if received is not None:
            self._commands[k] = received
        j = int(command_source(self.rules, self.seed, k, self.mav))
        if k - d >= 0:
            self.counts["command_due"] += 1
            self.counts["command_lost"] += j < 0
        got = self._commands.pop(j, None) if j >= 0 else None
        self._commands.pop(k - d, None)
        if got is None:  # lost, or (real time) never arrived: hold the steering, never the tag
            return self.held_yaw_rate, False
        self.held_yaw_rate = got[0]
        return got
