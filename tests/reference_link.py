"""The oracle's link impairments: docs/MODEL.md "Link impairments" written again in plain Python.

Part of the plain-Python reference world (``tests/reference_world.py``, which calls it from
``RefEpisode.inputs`` and ``RefEpisode.step``): the same rule as ``sitl/link_loss.py``, sharing no
code with it (its uniforms come from the oracle's own ``uniform01``), so the fast world's link is
checked against a second reading of MODEL.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field

SENSOR_STREAM, COMMAND_STREAM = 20, 21  # MODEL.md's streams
OWN = ("x_wire", "y_wire", "heading_wire", "ranges_cm")  # what a sensor message carries


@dataclass
class RefLink:
    """The four link keys (MODEL.md units); all 0: every message arrives at once."""

    sensor_link_loss_p: float = 0.0
    sensor_link_delay_steps: int = 0
    command_link_loss_p: float = 0.0
    command_link_delay_steps: int = 0
    _sent: dict = field(default_factory=dict)  # (mav, state) -> its sensor message
    _held: dict = field(default_factory=dict)  # mav -> the message its autopilot decides on
    _commands: dict = field(default_factory=dict)  # (mav, step) -> (turn applied, tag)
    _held_turn: dict = field(default_factory=dict)  # mav -> the turn its vehicle holds

    def observation(self, uniform01, seed, k, i, ob: dict) -> dict:
        """MAV i's observation at step k (``RefEpisode.observe``) with its own readings replaced by
        those of the newest sensor message that has reached its autopilot."""
        self._sent[(i, k)] = {key: ob[key] for key in OWN}
        if k == 0:  # state 0's message is held from before take-off
            self._held[i] = self._sent[(i, 0)]
        j = k - self.sensor_link_delay_steps
        p = self.sensor_link_loss_p
        if j >= 1 and not (p > 0.0 and uniform01(seed, j, i, SENSOR_STREAM) < p):
            self._held[i] = self._sent[(i, j)]
        return {**ob, **self._held[i]}

    def command(self, uniform01, seed, k, i, turn: float, tag: bool) -> tuple[float, bool]:
        """The (turn, tag) MAV i's vehicle applies at step k, given its command for step k."""
        self._commands[(i, k)] = (turn, tag)
        j = k - self.command_link_delay_steps
        p = self.command_link_loss_p
        if j >= 0 and not (p > 0.0 and uniform01(seed, j, i, COMMAND_STREAM) < p):
            self._held_turn[i] = self._commands[(i, j)][0]
            return self._commands[(i, j)]
        return self._held_turn.get(i, 0.0), False  # straight before the first; never a held tag
