"""The world rules as the numba kernels read them: ``WorldRules``, the plain NamedTuple of numbers
that every kernel takes as one argument (numba passes it as a tuple), and the sonar beam in the
form the sonar kernels take. ``sitl.settings.WorldSettings.rules`` builds it.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from sitl.params import SONAR_BEAM_MAX_DEG


class WorldRules(NamedTuple):
    """The world settings as the kernels read them (numbers only; one kernel argument)."""

    cooperative: bool  # two tags capture; the inputs gain the tagged flag and "teammate near"
    evader_speed_m: float  # m per step of the evader; 0.0: a fixed target
    evader_clearance_m: float  # m the evader keeps from buildings and the map edge
    beam_cos: float  # cos of half the sonar beam (1.0: rays)
    beam_sin: float  # sin of half the sonar beam (0.0: rays)
    tag_rising: bool  # the tag fires only when its output turns high
    # Sensor impairments (sitl.sensors); 0 = off, and off draws nothing.
    gps_sigma_m: float = 0.0  # GPS position noise, m (Gaussian per axis)
    gps_quantum_m: float = 0.0  # GPS position rounded to multiples of this, m
    compass_sigma_rad: float = 0.0  # compass heading noise, rad (Gaussian)
    sonar_sigma_cm: float = 0.0  # sonar range noise, cm (Gaussian, on an echo)
    sonar_dropout_p: float = 0.0  # probability that a sonar reading reads as no echo
    # Link impairments (sitl.link_loss); 0 = off, and off draws nothing.
    sensor_link_loss_p: float = 0.0  # probability that a sensor message to the autopilot is lost
    sensor_link_delay_steps: int = 0  # steps a sensor message takes to arrive
    command_link_loss_p: float = 0.0  # probability that a command to the vehicle is lost
    command_link_delay_steps: int = 0  # steps a command takes to arrive
    # Signals between MAVs (autopilot.signals); 0 channels = none, today's bits.
    signals: int = 0  # signal outputs per controller, heard by teammates at the next step
    signal_range_m: float = 0.0  # m, a teammate farther than this is not heard; 0 = unlimited


def sonar_beam(beam_deg: float) -> tuple[float, float]:
    """(cos, sin) of half a sonar beam of ``beam_deg`` degrees (full width), as the sonar
    kernels take it; 0 degrees is a ray, (1.0, 0.0)."""
    beam_deg = float(beam_deg)
    if not 0.0 <= beam_deg <= SONAR_BEAM_MAX_DEG:
        raise ValueError(f"sonar beam must be in [0, {SONAR_BEAM_MAX_DEG:g}] degrees, got {beam_deg!r}")
    if beam_deg == 0.0:
        return 1.0, 0.0
    half = math.radians(beam_deg) / 2.0
    return math.cos(half), math.sin(half)
